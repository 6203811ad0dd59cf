"""The FC's own NED position / velocity estimate (not truth).

A small Kalman filter per NED axis with states position, velocity and accelerometer bias
(NED), all three axes sharing one covariance (same model, same measurement noise):

- prediction every tick with the accelerometer rotated into NED by the FC's attitude
  estimate plus gravity, minus the bias: ``a = R f + (0, 0, g) - b``;
- correction whenever the position source delivers a sample. Samples are fused at their
  *measurement* time: the innovation is taken against the estimate that was current then
  (a short ring buffer of past positions, kept consistent with later corrections), and the
  correction is applied to the current state - the usual low-cost "delayed measurement"
  scheme of small autopilot filters.

The covariance is only propagated when a measurement arrives (closed form over the time
since the previous one), so the per-tick cost is a handful of multiply-adds.
"""

from __future__ import annotations

import math

from dynest.tools.sim.fc.config import GRAVITY_M_S2, PositionEstimatorConfig
from dynest.tools.sim.samples import Vec3

__all__ = ["PositionEstimator"]

_HIST = 512  # ring-buffer length (ticks); covers history_s at up to ~2 kHz


class PositionEstimator:
    """NED position / velocity / accel-bias filter on plain floats."""

    __slots__ = (
        "cfg", "valid", "t_us",
        "px", "py", "pz", "vx", "vy", "vz", "bx", "by", "bz", "ax", "ay", "az",
        "p00", "p01", "p02", "p11", "p12", "p22", "t_cov_us",
        "_ht", "_hx", "_hy", "_hz", "_hi", "_hn", "_cx", "_cy", "_cz",
        "_qa", "_qb", "_max_bias", "_history_us",
    )  # fmt: skip

    def __init__(self, config: PositionEstimatorConfig | None = None) -> None:
        self.cfg = config or PositionEstimatorConfig()
        self._qa = self.cfg.accel_noise_m_s2**2
        self._qb = self.cfg.accel_bias_walk_m_s3**2
        self._max_bias = self.cfg.max_bias_m_s2
        self._history_us = int(self.cfg.history_s * 1e6)
        self._ht = [0] * _HIST
        self._hx = [0.0] * _HIST
        self._hy = [0.0] * _HIST
        self._hz = [0.0] * _HIST
        self.reset()

    def reset(self) -> None:
        self.valid = False
        self.t_us = 0
        self.px = self.py = self.pz = 0.0
        self.vx = self.vy = self.vz = 0.0
        self.bx = self.by = self.bz = 0.0
        self.ax = self.ay = self.az = 0.0
        self.p00 = self.p01 = self.p02 = self.p11 = self.p12 = self.p22 = 0.0
        self.t_cov_us = 0
        self._hi = 0
        self._hn = 0
        self._cx = self._cy = self._cz = 0.0

    # -- per tick ----------------------------------------------------------------------
    def predict(
        self, t_us: int, dt: float, r: tuple[float, ...], fx: float, fy: float, fz: float
    ) -> None:
        """Propagate with the specific force ``f`` (body FRD) and rotation ``r`` (row-major)."""
        ax = r[0] * fx + r[1] * fy + r[2] * fz - self.bx
        ay = r[3] * fx + r[4] * fy + r[5] * fz - self.by
        az = r[6] * fx + r[7] * fy + r[8] * fz + GRAVITY_M_S2 - self.bz
        self.ax = ax
        self.ay = ay
        self.az = az
        self.t_us = t_us
        if not self.valid:
            return
        h = 0.5 * dt * dt
        self.px += self.vx * dt + ax * h
        self.py += self.vy * dt + ay * h
        self.pz += self.vz * dt + az * h
        self.vx += ax * dt
        self.vy += ay * dt
        self.vz += az * dt
        i = self._hi
        self._ht[i] = t_us
        self._hx[i] = self.px - self._cx
        self._hy[i] = self.py - self._cy
        self._hz[i] = self.pz - self._cz
        i += 1
        self._hi = 0 if i == _HIST else i
        if self._hn < _HIST:
            self._hn += 1

    # -- corrections -----------------------------------------------------------------
    def _initialise(self, t_us: int, pos: Vec3, vel: Vec3 | None, pos_std: float) -> None:
        self.px, self.py, self.pz = pos
        if vel is not None:
            self.vx, self.vy, self.vz = vel
        else:
            self.vx = self.vy = self.vz = 0.0
        self.bx = self.by = self.bz = 0.0
        self.p00 = pos_std * pos_std
        self.p11 = self.cfg.initial_vel_std_m_s**2
        self.p22 = self.cfg.initial_bias_std_m_s2**2
        self.p01 = self.p02 = self.p12 = 0.0
        self.t_cov_us = t_us
        self._hi = 0
        self._hn = 0
        self._cx = self._cy = self._cz = 0.0
        self.valid = True

    def _past_position(self, t_meas_us: int) -> tuple[float, float, float]:
        """Estimate (corrected since) at ``t_meas_us``; the current one when not older."""
        if t_meas_us >= self.t_us or self._hn == 0:
            return self.px, self.py, self.pz
        ht = self._ht
        j = self._hi - 1
        for _ in range(self._hn):
            if j < 0:
                j = _HIST - 1
            if ht[j] <= t_meas_us:
                break
            j -= 1
        else:  # older than the buffer: use the oldest entry
            j = (self._hi - self._hn) % _HIST
        return self._hx[j] + self._cx, self._hy[j] + self._cy, self._hz[j] + self._cz

    def _propagate_cov(self, t_us: int) -> None:
        dt = (t_us - self.t_cov_us) * 1e-6
        if dt <= 0.0:
            return
        dt = min(dt, 1.0)
        self.t_cov_us = t_us
        # F = [[1, dt, -dt^2/2], [0, 1, -dt], [0, 0, 1]] (bias enters as -b)
        h = -0.5 * dt * dt
        m = -dt
        p00, p01, p02, p11, p12, p22 = self.p00, self.p01, self.p02, self.p11, self.p12, self.p22
        # A = F P
        a00 = p00 + dt * p01 + h * p02
        a01 = p01 + dt * p11 + h * p12
        a02 = p02 + dt * p12 + h * p22
        a11 = p11 + m * p12
        a12 = p12 + m * p22
        # F P F^T
        n00 = a00 + a01 * dt + a02 * h
        n01 = a01 + a02 * m
        n02 = a02
        n11 = a11 + a12 * m
        n12 = a12
        n22 = p22
        qa = self._qa
        dt2 = dt * dt
        self.p00 = n00 + qa * dt2 * dt / 3.0
        self.p01 = n01 + qa * dt2 * 0.5
        self.p02 = n02
        self.p11 = n11 + qa * dt
        self.p12 = n12
        self.p22 = n22 + self._qb * dt

    def fuse_position(self, t_us: int, t_meas_us: int, pos: Vec3, std_m: float) -> None:
        """Correct with a position measured at ``t_meas_us`` (arriving now, ``t_us``)."""
        if not self.valid:
            self._initialise(t_us, pos, None, std_m)
            return
        self._propagate_cov(t_us)
        hx, hy, hz = self._past_position(t_meas_us)
        ex = pos[0] - hx
        ey = pos[1] - hy
        ez = pos[2] - hz
        s = self.p00 + std_m * std_m
        k0 = self.p00 / s
        k1 = self.p01 / s
        k2 = self.p02 / s
        self._apply(k0, k1, k2, ex, ey, ez)
        p00, p01, p02 = self.p00, self.p01, self.p02
        self.p11 -= k1 * p01
        self.p12 -= k1 * p02
        self.p22 -= k2 * p02
        self.p00 = p00 - k0 * p00
        self.p01 = p01 - k0 * p01
        self.p02 = p02 - k0 * p02

    def fuse_velocity(self, t_us: int, vel: Vec3, std_m_s: float) -> None:
        """Correct with a NED velocity measurement (taken as current)."""
        if not self.valid:
            return
        self._propagate_cov(t_us)
        s = self.p11 + std_m_s * std_m_s
        k0 = self.p01 / s
        k1 = self.p11 / s
        k2 = self.p12 / s
        ex = vel[0] - self.vx
        ey = vel[1] - self.vy
        ez = vel[2] - self.vz
        self._apply(k0, k1, k2, ex, ey, ez)
        p01, p11, p12 = self.p01, self.p11, self.p12
        self.p00 -= k0 * p01
        self.p02 -= k0 * p12
        self.p22 -= k2 * p12
        self.p01 = p01 - k0 * p11
        self.p11 = p11 - k1 * p11
        self.p12 = p12 - k1 * p12

    def _apply(self, k0: float, k1: float, k2: float, ex: float, ey: float, ez: float) -> None:
        dx, dy, dz = k0 * ex, k0 * ey, k0 * ez
        self.px += dx
        self.py += dy
        self.pz += dz
        self._cx += dx
        self._cy += dy
        self._cz += dz
        self.vx += k1 * ex
        self.vy += k1 * ey
        self.vz += k1 * ez
        mb = self._max_bias
        # bias enters the prediction as -b: the gain k2 already carries that sign
        self.bx = max(-mb, min(mb, self.bx + k2 * ex))
        self.by = max(-mb, min(mb, self.by + k2 * ey))
        self.bz = max(-mb, min(mb, self.bz + k2 * ez))

    # -- read-out ------------------------------------------------------------------
    @property
    def pos_ned_m(self) -> Vec3:
        return (self.px, self.py, self.pz)

    @property
    def vel_ned_m_s(self) -> Vec3:
        return (self.vx, self.vy, self.vz)

    @property
    def accel_ned_m_s2(self) -> Vec3:
        """Bias-corrected inertial acceleration used in the last prediction."""
        return (self.ax, self.ay, self.az)

    @property
    def bias_ned_m_s2(self) -> Vec3:
        return (self.bx, self.by, self.bz)

    @property
    def position_std_m(self) -> float:
        return math.sqrt(max(self.p00, 0.0))
