"""Shared pieces of the baselines: the Estimate record, sample checks, attitude tracking.

The baselines publish the product's :class:`~dynest.filters.estimator.Estimate` record so the
bench runs them side by side with :class:`~dynest.filters.estimator.DynamicEstimator`.

Quaternions are ``(w, x, y, z)`` rotating body FRD into NED; plain floats and :mod:`math`
(a call costs well under a microsecond at 1 kHz).
"""

from __future__ import annotations

import math
from dynest.companion.samples import (
    AttitudeSample,
    CommandSample,
    ImuSample,
    PositionSample,
    Quat,
    Vec3,
)
from dynest.filters.estimator import Estimate

__all__ = [
    "BaselineInputs",
    "Estimate",
    "GRAVITY_M_S2",
    "AttitudeTracker",
    "imu_ok",
    "attitude_ok",
    "position_ok",
    "rotate",
]

GRAVITY_M_S2 = 9.80665  # standard gravity; NED gravity vector is (0, 0, +g)

class BaselineInputs:
    """The input side every baseline shares: commands ignored (no vehicle model), attitude
    tracked, IMU samples accepted only when finite and strictly newer than the last one.

    Subclasses set ``self.attitude`` (an :class:`AttitudeTracker`), ``self._t_us`` (None)
    and ``self.imu_rejected`` (0) in ``__init__``.
    """

    attitude: AttitudeTracker
    _t_us: int | None
    imu_rejected: int

    def push_command(self, s: CommandSample) -> None:
        return None

    def push_attitude(self, s: AttitudeSample) -> None:
        self.attitude.push(s)

    def _accept_imu(self, s: ImuSample) -> bool:
        if not imu_ok(s) or (self._t_us is not None and s.t_us <= self._t_us):
            self.imu_rejected += 1
            return False
        return True


def _finite(v: tuple[float, ...]) -> bool:
    return all(math.isfinite(x) for x in v)


def imu_ok(s: ImuSample) -> bool:
    return _finite(s.accel_frd_m_s2) and _finite(s.gyro_frd_rad_s)


def attitude_ok(s: AttitudeSample) -> bool:
    q = s.q_ned_from_body
    if not _finite(q):
        return False
    n2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]
    return 0.5 < n2 < 2.0  # a unit quaternion up to float32 decoding, not garbage


def position_ok(s: PositionSample) -> bool:
    if not _finite(s.pos_ned_m):
        return False
    return s.std_m is None or (math.isfinite(s.std_m) and s.std_m > 0.0)


def rot_matrix(q: Quat) -> tuple[float, ...]:
    """Row-major R(q) (body FRD -> NED) as a 9-tuple."""
    w, x, y, z = q
    return (
        1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y),
        2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x),
        2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y),
    )


def rotate(r: tuple[float, ...], v: Vec3) -> Vec3:
    """``R v`` for a row-major 9-tuple ``R``."""
    a, b, c = v
    return (
        r[0] * a + r[1] * b + r[2] * c,
        r[3] * a + r[4] * b + r[5] * c,
        r[6] * a + r[7] * b + r[8] * c,
    )


def _integrate(q: Quat, w: Vec3, dt_s: float) -> Quat:
    """``q * exp(w dt / 2)`` (body-rate kinematics, exact for constant ``w``), normalised."""
    hx, hy, hz = 0.5 * w[0] * dt_s, 0.5 * w[1] * dt_s, 0.5 * w[2] * dt_s
    a = math.sqrt(hx * hx + hy * hy + hz * hz)
    if a < 1e-9:
        c, s = 1.0, 1.0
    else:
        c, s = math.cos(a), math.sin(a) / a
    dw, dx, dy, dz = c, s * hx, s * hy, s * hz
    qw, qx, qy, qz = q
    rw = qw * dw - qx * dx - qy * dy - qz * dz
    rx = qw * dx + qx * dw + qy * dz - qz * dy
    ry = qw * dy - qx * dz + qy * dw + qz * dx
    rz = qw * dz + qx * dy - qy * dx + qz * dw
    n = 1.0 / math.sqrt(rw * rw + rx * rx + ry * ry + rz * rz)
    return (rw * n, rx * n, ry * n, rz * n)


class AttitudeTracker:
    """The attitude source (the autopilot's estimate) brought forward to each IMU time.

    The autopilot's attitude arrives at its own rate (ATTITUDE_QUATERNION, ~250 Hz,
    millisecond stamps); between samples the latest one is propagated with the gyro to the
    IMU sample's time (``q * exp(omega dt / 2)``), so a held attitude does not add a
    rate-times-hold-time error to the rotated specific force. A sample older than the
    newest IMU time is re-propagated from its own stamp with the latest gyro; one older
    than the previous attitude sample is dropped (``rejected``).
    """

    __slots__ = ("q", "t_us", "_q_src", "_t_src", "_gyro", "rejected")

    def __init__(self) -> None:
        self.q: Quat | None = None  # at t_us
        self.t_us = 0
        self._q_src: Quat | None = None
        self._t_src = -(1 << 62)
        self._gyro: Vec3 = (0.0, 0.0, 0.0)
        self.rejected = 0

    def push(self, s: AttitudeSample) -> bool:
        if not attitude_ok(s) or s.t_us < self._t_src:
            self.rejected += 1
            return False
        w, x, y, z = s.q_ned_from_body
        n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
        q = (w * n, x * n, y * n, z * n)
        self._q_src, self._t_src = q, s.t_us
        if self.q is not None and self.t_us > s.t_us:
            self.q = _integrate(q, self._gyro, (self.t_us - s.t_us) * 1e-6)
        else:
            self.q, self.t_us = q, s.t_us
        return True

    def advance(self, t_us: int, gyro: Vec3) -> Quat | None:
        """The attitude at ``t_us`` (after integrating ``gyro`` from the last time)."""
        q = self.q
        if q is None:
            return None
        if t_us > self.t_us:
            q = _integrate(q, gyro, (t_us - self.t_us) * 1e-6)
            self.q, self.t_us = q, t_us
        self._gyro = gyro
        return q
