"""Strapdown kinematic EKF (comparison baseline: the IMU drives it, no vehicle model).

State (NED position and velocity, body accelerometer bias), declared once in :data:`LAYOUT`::

    x = [p_ned (3), v_ned (3), b_acc_frd (3)]

Prediction over ``dt`` with the accelerometer ``f`` rotated by the attitude source ``R``
(the autopilot's attitude brought forward with the gyro, :class:`AttitudeTracker`)::

    a = R (f - b) + g,  p += v dt + a dt^2 / 2,  v += a dt,  b += w_b
    F = [[I, I dt, -R dt^2 / 2], [0, I, -R dt], [0, 0, I]]
    Q = q_a [[dt^3/3 I, dt^2/2 I, 0], [dt^2/2 I, dt I, 0], [0, 0, 0]] + q_b dt diag(0, 0, I)

with ``q_a`` the (isotropic, world-frame) acceleration noise PSD, which has to cover the
accelerometer's vibration as well as its white noise, and ``q_b`` the bias random walk.

Position fixes carry their measurement time (``t_us``; or their arrival, with
``position_latency_s`` set: the fix is then taken as measured that much earlier, as the
dynest filters' option of the same name); they are fused **at that time**:
every IMU step stores its input and posterior in a ring buffer (``buffer_s`` long); a fix at
``t_m`` restores the state of the last step at or before ``t_m``, predicts the remaining
fraction of the next step, fuses, and re-propagates the stored inputs up to the newest IMU
sample (exact for this linear-in-state model). A fix newer than the newest IMU sample waits
until the IMU passes it; one older than the buffer, or not newer than the last fused fix,
is rejected (``too_old`` / ``out_of_order``). Fusion is gated per axis (test ratio
``y_i^2 / (gate^2 S_ii)``, any > 1 rejects the fix, as PX4's EKF2 does); after
``reset_after_s`` of continuous rejection the position is reset to the fix. The covariance
update is the Joseph form ``(I - K H) P (I - K H)^T + K R K^T`` (Bucy and Joseph; Maybeck
1979, eq. 5-66), symmetrised.

Outputs at each IMU sample: ``omega = gyro - gyro_bias`` (the configured bias, e.g. the
boot calibration; no online estimate), ``alpha`` = first difference of it,
``specific_force = f - b``, ``accel_ned = R (f - b) + g``, ``pos``/``vel`` from the state
(variances from the diagonal of P). IMU samples with non-finite values or timestamps not
after the previous one are rejected (``push_imu`` returns None); a gap longer than
``max_dt_s`` is predicted as ``max_dt_s`` (counted in ``imu_gaps``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from dynest.companion.samples import ImuSample, PositionSample
from dynest.filters.baselines._common import (
    BaselineInputs,
    GRAVITY_M_S2,
    AttitudeTracker,
    Estimate,
    position_ok,
    rot_matrix,
)

__all__ = ["KinematicEkfConfig", "KinematicEkf", "PositionFusionStatus", "LAYOUT"]


class _Layout:
    """Named blocks of the state vector (the only place indices are written)."""

    __slots__ = ()
    pos = slice(0, 3)  # p_ned_m
    vel = slice(3, 6)  # v_ned_m_s
    bias = slice(6, 9)  # b_acc_frd_m_s2
    n = 9


LAYOUT = _Layout()
_P, _V, _B = LAYOUT.pos, LAYOUT.vel, LAYOUT.bias
_I3 = np.eye(3)


@dataclass(frozen=True, slots=True)
class KinematicEkfConfig:
    # q_a, (m/s^2)^2/Hz: white noise + vibration of the accel + the attitude source's error
    # (g x tilt). The baseline's best case: the minimum of its position and velocity RMSE
    # in a sweep (3e-3 .. 0.3) on a calibration flight (figure-eight, seed 2, 10 and 300 Hz
    # fixes), not the accuracy bench's seed. At 1e-3 (the white-noise level) it was
    # overconfident: 10 Hz fixes failed its gate and it reset (36 mm instead of 0.9 mm).
    accel_noise_psd: float = 0.03
    accel_bias_psd: float = 1.0e-5  # q_b, (m/s^2)^2/s
    position_std_m: float = 0.001  # when a fix does not state its own
    gate_sigma: float = 5.0
    reset_after_s: float = 1.0
    buffer_s: float = 0.25  # longest position latency handled
    # the dynest filters' FilterConfig.position_latency_s: a source stamping its fixes with
    # their arrival, not their capture; each fix is fused at ``t_us - position_latency_s``
    position_latency_s: float = 0.0
    max_dt_s: float = 0.05
    init_vel_std_m_s: float = 0.5
    init_bias_std_m_s2: float = 0.2
    gyro_bias_frd_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("accel_noise_psd", "position_std_m", "gate_sigma", "reset_after_s",
                     "buffer_s", "max_dt_s", "init_vel_std_m_s", "init_bias_std_m_s2"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        if not (math.isfinite(self.position_latency_s)
                and 0.0 <= self.position_latency_s < self.buffer_s):
            raise ValueError("position_latency_s must be >= 0 and below buffer_s, got "
                             f"{self.position_latency_s!r}")
        if not (math.isfinite(self.accel_bias_psd) and self.accel_bias_psd >= 0.0):
            raise ValueError(f"accel_bias_psd must be >= 0, got {self.accel_bias_psd!r}")
        if len(self.gyro_bias_frd_rad_s) != 3 or not all(
            math.isfinite(v) for v in self.gyro_bias_frd_rad_s
        ):
            raise ValueError("gyro_bias_frd_rad_s must be 3 finite values")


@dataclass(slots=True)
class PositionFusionStatus:
    """The last position fusion attempt (one record per aiding source, as in EKF2)."""

    observation: tuple[float, float, float] = (math.nan,) * 3
    observation_variance: float = math.nan
    innovation: tuple[float, float, float] = (math.nan,) * 3
    innovation_variance: tuple[float, float, float] = (math.nan,) * 3
    test_ratio: float = math.nan  # max over axes
    rejected: bool = False
    reason: str = ""
    last_fused_t_us: int | None = None
    fused: int = 0
    rejections: dict[str, int] = field(default_factory=dict)
    resets: int = 0

    def reject(self, reason: str) -> None:
        self.rejected = True
        self.reason = reason
        self.rejections[reason] = self.rejections.get(reason, 0) + 1


class _Step:
    """One IMU step in the ring buffer: its input and the posterior at its end."""

    __slots__ = ("t_us", "dt", "f", "r", "x", "p")

    def __init__(self, t_us, dt, f, r, x, p) -> None:
        self.t_us, self.dt, self.f, self.r, self.x, self.p = t_us, dt, f, r, x, p


class KinematicEkf(BaselineInputs):
    """Strapdown kinematic EKF baseline (see the module docstring)."""

    name = "kinematic_ekf"

    def __init__(
        self, model: object | None = None, config: KinematicEkfConfig | None = None
    ) -> None:
        c = self.config = config or KinematicEkfConfig()
        self.attitude = AttitudeTracker()
        self.status = PositionFusionStatus()
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self._buf: deque[_Step] = deque()
        self._pending: list[PositionSample] = []
        self._t_us: int | None = None
        self._w_prev = (0.0, 0.0, 0.0)
        self._bg = tuple(float(v) for v in c.gyro_bias_frd_rad_s)
        self._g = np.array([0.0, 0.0, GRAVITY_M_S2])
        self._fq: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self._reject_since_us: int | None = None
        self._last_fix_t_us = -(1 << 62)
        self._pos_latency_us = int(round(c.position_latency_s * 1e6))
        self.imu_rejected = 0
        self.imu_gaps = 0

    # -- inputs ------------------------------------------------------------------------

    def push_position(self, s: PositionSample) -> None:
        st = self.status
        if not position_ok(s):
            st.reject("non_finite")
            return
        if self._pos_latency_us:  # arrival stamp -> measurement time (all checks below)
            s = PositionSample(s.t_us - self._pos_latency_us, s.pos_ned_m, s.std_m)
        if self.x is None:
            return self._init(s)
        if s.t_us <= self._last_fix_t_us or any(p.t_us >= s.t_us for p in self._pending):
            st.reject("out_of_order")
            return
        if self._t_us is not None and s.t_us > self._t_us:
            self._pending.append(s)  # fused once the IMU has passed its time
            return
        self._fuse_delayed(s)

    def push_imu(self, s: ImuSample) -> Estimate | None:
        if not self._accept_imu(s):
            return None
        bg = self._bg
        gr = s.gyro_frd_rad_s
        w = (gr[0] - bg[0], gr[1] - bg[1], gr[2] - bg[2])
        t_prev = self._t_us
        if t_prev is None:
            alpha = (0.0, 0.0, 0.0)
            dt = 0.0
        else:
            dt = (s.t_us - t_prev) * 1e-6
            wp = self._w_prev
            alpha = ((w[0] - wp[0]) / dt, (w[1] - wp[1]) / dt, (w[2] - wp[2]) / dt)
            if dt > self.config.max_dt_s:
                dt = self.config.max_dt_s
                self.imu_gaps += 1
        self._t_us = s.t_us
        self._w_prev = w
        q = self.attitude.advance(s.t_us, w)
        if q is None:
            return None
        r = np.array(rot_matrix(q)).reshape(3, 3)
        f = np.array(s.accel_frd_m_s2, dtype=float)
        if self.x is None:
            return None
        if dt > 0.0:
            self.x, self.P = self._predict(self.x, self.P, dt, f, r)
        self._buf.append(_Step(s.t_us, dt, f, r, self.x.copy(), self.P.copy()))
        horizon = s.t_us - int(self.config.buffer_s * 1e6)
        buf = self._buf
        while len(buf) > 1 and buf[1].t_us <= horizon:
            buf.popleft()
        if self._pending:
            due = [p for p in self._pending if p.t_us <= s.t_us]
            if due:
                self._pending = [p for p in self._pending if p.t_us > s.t_us]
                for p in due:
                    self._fuse_delayed(p)
        x = self.x
        fc = f - x[_B]
        a = r @ fc + self._g
        P = self.P
        return Estimate(
            t_us=s.t_us,
            q_ned_from_body=q,
            omega_frd_rad_s=w,
            alpha_frd_rad_s2=alpha,
            pos_ned_m=(float(x[0]), float(x[1]), float(x[2])),
            vel_ned_m_s=(float(x[3]), float(x[4]), float(x[5])),
            accel_ned_m_s2=(float(a[0]), float(a[1]), float(a[2])),
            specific_force_frd_m_s2=(float(fc[0]), float(fc[1]), float(fc[2])),
            pos_var_ned_m2=(float(P[0, 0]), float(P[1, 1]), float(P[2, 2])),
            vel_var_ned_m2_s2=(float(P[3, 3]), float(P[4, 4]), float(P[5, 5])),
        )

    # -- the filter --------------------------------------------------------------------

    def _init(self, s: PositionSample) -> None:
        c = self.config
        x = np.zeros(LAYOUT.n)
        x[_P] = s.pos_ned_m
        var = self._fix_var(s)
        # the state starts at the newest IMU time: the fix is that much old, so its position
        # is uncertain by the initial velocity uncertainty times its age
        age_s = 0.0 if self._t_us is None else max(0.0, (self._t_us - s.t_us) * 1e-6)
        var += (c.init_vel_std_m_s * age_s) ** 2
        self.x = x
        self.P = np.diag([var] * 3 + [c.init_vel_std_m_s**2] * 3 + [c.init_bias_std_m_s2**2] * 3)
        self._last_fix_t_us = s.t_us
        self.status.last_fused_t_us = s.t_us
        self.status.reason = "initialised"

    def _fix_var(self, s: PositionSample) -> float:
        std = self.config.position_std_m if s.std_m is None else s.std_m
        return std * std

    def _predict(self, x, P, dt, f, r):
        b = x[_B]
        a = r @ (f - b) + self._g
        xn = x.copy()
        xn[_P] += x[_V] * dt + 0.5 * dt * dt * a
        xn[_V] += a * dt
        cached = self._fq.get(dt)
        if cached is None:
            cached = self._fq[dt] = self._transition_and_noise(dt)
            if len(self._fq) > 64:  # irregular steps: keep the cache bounded
                self._fq.clear()
                self._fq[dt] = cached
        F0, Q = cached
        F = F0.copy()
        F[_P, _B] = (-0.5 * dt * dt) * r
        F[_V, _B] = -dt * r
        return xn, F @ P @ F.T + Q

    def _transition_and_noise(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The attitude-independent part of F and the discrete Q for a step of ``dt``."""
        c = self.config
        F = np.eye(LAYOUT.n)
        F[_P, _V] = _I3 * dt
        qa = c.accel_noise_psd
        Q = np.zeros((LAYOUT.n, LAYOUT.n))
        Q[_P, _P] = _I3 * (qa * dt**3 / 3.0)
        Q[_P, _V] = Q[_V, _P] = _I3 * (qa * dt * dt / 2.0)
        Q[_V, _V] = _I3 * (qa * dt)
        Q[_B, _B] = _I3 * (c.accel_bias_psd * dt)
        return F, Q

    def _fuse_delayed(self, s: PositionSample) -> None:
        st = self.status
        buf = self._buf
        if not buf or s.t_us < buf[0].t_us:
            st.reject("too_old")
            return
        k = len(buf) - 1
        while buf[k].t_us > s.t_us:
            k -= 1
        e = buf[k]
        x, P = e.x, e.p
        if e.t_us < s.t_us and k + 1 < len(buf):  # split the next step at the fix time
            nxt = buf[k + 1]
            dt1 = (s.t_us - e.t_us) * 1e-6
            x, P = self._predict(x, P, dt1, nxt.f, nxt.r)
            fused = self._update(x, P, s)
            if fused is None:
                return
            x, P = fused
            x, P = self._predict(x, P, nxt.dt - dt1, nxt.f, nxt.r)
            k += 1
            nxt.x, nxt.p = x, P
        else:
            fused = self._update(x, P, s)
            if fused is None:
                return
            x, P = fused
            e.x, e.p = x, P
        for j in range(k + 1, len(buf)):
            st_j = buf[j]
            x, P = self._predict(x, P, st_j.dt, st_j.f, st_j.r)
            st_j.x, st_j.p = x, P
        self.x, self.P = x.copy(), P.copy()

    def _update(self, x, P, s: PositionSample):
        """Gated Joseph-form position update; None when rejected (state untouched)."""
        c = self.config
        st = self.status
        z = np.asarray(s.pos_ned_m, dtype=float)
        var = self._fix_var(s)
        y = z - x[_P]
        S = P[_P, _P] + var * _I3
        sd = np.diag(S)
        ratios = y * y / (c.gate_sigma**2 * sd)
        st.observation = (float(z[0]), float(z[1]), float(z[2]))
        st.observation_variance = var
        st.innovation = (float(y[0]), float(y[1]), float(y[2]))
        st.innovation_variance = (float(sd[0]), float(sd[1]), float(sd[2]))
        st.test_ratio = float(np.max(ratios))
        self._last_fix_t_us = s.t_us
        if not np.all(np.isfinite(ratios)) or st.test_ratio > 1.0:
            if self._reject_since_us is None:
                self._reject_since_us = s.t_us
            if s.t_us - self._reject_since_us >= int(c.reset_after_s * 1e6):
                return self._reset(x, P, z, var, s.t_us)
            st.reject("gate")
            return None
        self._reject_since_us = None
        PHt = P[:, _P]
        K = np.linalg.solve(S, PHt.T).T
        xn = x + K @ y
        IKH = np.eye(LAYOUT.n)
        IKH[:, _P] -= K
        Pn = IKH @ P @ IKH.T + var * (K @ K.T)
        Pn = 0.5 * (Pn + Pn.T)
        st.rejected = False
        st.reason = "fused"
        st.fused += 1
        st.last_fused_t_us = s.t_us
        return xn, Pn

    def _reset(self, x, P, z, var, t_us):
        """Position reset to the fix after continuous rejection (velocity kept, cross-terms
        of the position dropped and its variance set to the fix's)."""
        st = self.status
        xn = x.copy()
        xn[_P] = z
        Pn = P.copy()
        Pn[_P, :] = 0.0
        Pn[:, _P] = 0.0
        Pn[_P, _P] = var * _I3
        Pn[_V, _V] += self.config.init_vel_std_m_s**2 * _I3
        self._reject_since_us = None
        st.resets += 1
        st.rejected = False
        st.reason = "reset"
        st.last_fused_t_us = t_us
        return xn, Pn
