"""The flight controller's own attitude estimate, computed from the simulated IMU.

A Mahony explicit complementary filter on quaternions (w, x, y, z), NED-from-FRD:

- **Propagation** integrates the raw, bias-corrected gyro (as EKF3 integrates the raw
  delta angles) with the exact quaternion exponential, ``dt`` from IMU timestamps.
- **Tilt correction** compares the measured gravity direction ``-f / |f|`` (accelerometer
  low-passed at ``accel_lpf_hz``) with the predicted one ``R^T u``, ``u = (g e_z - a) / |.|``:
  ``e = m x R^T u``, ``omega += kp e``, ``b -= ki e dt``. ``a`` is the NED acceleration
  estimated from motion-capture positions (a second difference over
  ``mocap_accel_window_s``, like DCM's GPS-velocity compensation), zero without mocap.
  The correction is skipped while ``| |f| - |g e_z - a| | > accel_gate_m_s2``. The
  prediction ``R^T u`` uses the estimate one filter group delay ago (``sqrt(2) / (2 pi
  accel_lpf_hz)``), so the low-pass lag does not bias tilt or gyro bias while rotating.
  For ``startup_time_s`` after start or reset the gain is ``startup_kp`` and the bias is
  held (fast levelling).
- **Heading** from a :class:`MocapSample` (external-nav yaw, as EKF3 fuses it): the yaw error
  is taken against the estimate at the sample's measurement time (a short history absorbs
  the mocap latency), applied as a rotation about NED down of ``min(1, yaw_kp dt_m) err``
  (``dt_m`` = interval between mocap samples, so the gain does not depend on the mocap rate)
  with the matching integral term on the gyro bias. The first mocap sample after start or
  :meth:`AttitudeEstimator.reset` aligns the yaw outright (``yaw_align_on_first_mocap``).
- **Reported rate** ``omega_frd_rad_s`` = gyro low-passed at ``gyro_lpf_hz`` (2nd-order
  Butterworth, as the FC's rate loop sees it; 0 disables) minus the bias estimate.

Without :meth:`AttitudeEstimator.reset` the first sample initialises roll and pitch from
the accelerometer (yaw from mocap if given, else 0). Samples with ``dt <= 0`` are ignored
(the previous estimate is returned); a gap above ``max_dt_s`` re-synchronises the clock
without integrating. Both are counted in ``skipped_samples``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from dynest.tools.sim.quat import quat_from_euler, quat_mul, quat_yaw, rotate_ned_to_body, wrap_pi
from dynest.tools.sim.samples import AttitudeEstimate, ImuSample, MocapSample

__all__ = ["AttitudeEstimatorConfig", "AttitudeEstimator"]

_HISTORY = 256  # estimates kept for latency compensation (256 ms at 1 kHz)


@dataclass(frozen=True)
class AttitudeEstimatorConfig:
    """Gains (rad/s per unit error; integral gains 1/s^2) and filters (Hz, 0 disables)."""

    sample_rate_hz: float = 1000.0  # IMU rate the low-pass filters are designed for
    kp: float = 0.2  # accelerometer tilt correction
    startup_kp: float = 1.0  # tilt gain for startup_time_s after reset / init (0: use kp)
    startup_time_s: float = 5.0  # bias integration is held during the startup phase
    ki: float = 0.02  # gyro bias from the tilt error
    yaw_kp: float = 0.2  # mocap heading correction
    yaw_ki: float = 0.02  # gyro bias from the heading error
    gyro_bias_limit_rad_s: float = 0.1  # per axis
    accel_lpf_hz: float = 20.0
    gyro_lpf_hz: float = 80.0
    accel_gate_m_s2: float = 2.0  # skip tilt correction beyond this |f| mismatch
    gravity_m_s2: float = 9.80665
    max_dt_s: float = 0.05
    mocap_yaw: bool = True
    yaw_align_on_first_mocap: bool = True
    mocap_accel_compensation: bool = True
    mocap_accel_window_s: float = 0.1
    init_from_accel: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.sample_rate_hz) and 10.0 <= self.sample_rate_hz <= 1e5):
            raise ValueError(
                f"attitude.sample_rate_hz must be in [10, 100000], got {self.sample_rate_hz}"
            )
        for name in ("kp", "startup_kp", "ki", "yaw_kp", "yaw_ki"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 100.0):
                raise ValueError(f"attitude.{name} must be in [0, 100], got {v}")
        nyq = 0.5 * self.sample_rate_hz
        for name in ("accel_lpf_hz", "gyro_lpf_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v < 0.9 * nyq):
                raise ValueError(
                    f"attitude.{name} must be 0 (off) or in (0, {0.9 * nyq:g}) Hz "
                    f"(0.9 x Nyquist), got {v}"
                )
        if not (self.gyro_bias_limit_rad_s >= 0.0 and math.isfinite(self.gyro_bias_limit_rad_s)):
            raise ValueError(
                f"attitude.gyro_bias_limit_rad_s must be >= 0, got {self.gyro_bias_limit_rad_s}"
            )
        if not self.accel_gate_m_s2 > 0.0:
            raise ValueError(f"attitude.accel_gate_m_s2 must be > 0, got {self.accel_gate_m_s2}")
        if not 1.0 <= self.gravity_m_s2 <= 30.0:
            raise ValueError(f"attitude.gravity_m_s2 must be in [1, 30], got {self.gravity_m_s2}")
        if not (math.isfinite(self.startup_time_s) and 0.0 <= self.startup_time_s <= 600.0):
            raise ValueError(
                f"attitude.startup_time_s must be in [0, 600] s, got {self.startup_time_s}"
            )
        if not 0.0 < self.max_dt_s <= 1.0:
            raise ValueError(f"attitude.max_dt_s must be in (0, 1] s, got {self.max_dt_s}")
        if not 0.01 <= self.mocap_accel_window_s <= 2.0:
            raise ValueError(
                "attitude.mocap_accel_window_s must be in [0.01, 2] s, got "
                f"{self.mocap_accel_window_s}"
            )


def _butter2(cutoff_hz: float, rate_hz: float) -> tuple[float, float, float, float, float] | None:
    """2nd-order Butterworth low-pass (bilinear, pre-warped): (b0, b1, b2, a1, a2)."""
    if cutoff_hz <= 0.0:
        return None
    ohm = math.tan(math.pi * cutoff_hz / rate_hz)
    c = 1.0 + math.sqrt(2.0) * ohm + ohm * ohm
    b0 = ohm * ohm / c
    return (
        b0,
        2.0 * b0,
        b0,
        2.0 * (ohm * ohm - 1.0) / c,
        (1.0 - math.sqrt(2.0) * ohm + ohm * ohm) / c,
    )


class _Lpf3:
    """Three-axis 2nd-order low-pass (transposed direct form II)."""

    __slots__ = ("b0", "b1", "b2", "a1", "a2", "s")

    def __init__(self, coef: tuple[float, float, float, float, float]):
        self.b0, self.b1, self.b2, self.a1, self.a2 = coef
        self.s: list[float] | None = None  # (z1, z2) per axis

    def reset(self, x: tuple[float, float, float]) -> None:
        """Steady state at input ``x``."""
        s = []
        for v in x:
            s += [v * (1.0 - self.b0), v * (self.b2 - self.a2)]
        self.s = s

    def __call__(self, x: tuple[float, float, float]) -> tuple[float, float, float]:
        s = self.s
        if s is None:
            self.reset(x)
            return x
        b0, b1, b2, a1, a2 = self.b0, self.b1, self.b2, self.a1, self.a2
        x0, x1, x2 = x
        y0 = b0 * x0 + s[0]
        s[0] = b1 * x0 - a1 * y0 + s[1]
        s[1] = b2 * x0 - a2 * y0
        y1 = b0 * x1 + s[2]
        s[2] = b1 * x1 - a1 * y1 + s[3]
        s[3] = b2 * x1 - a2 * y1
        y2 = b0 * x2 + s[4]
        s[4] = b1 * x2 - a1 * y2 + s[5]
        s[5] = b2 * x2 - a2 * y2
        return (y0, y1, y2)


class AttitudeEstimator:
    """Mahony complementary filter fed by :class:`ImuSample` (and optional mocap)."""

    def __init__(self, config: AttitudeEstimatorConfig | None = None):
        self.config = config if config is not None else AttitudeEstimatorConfig()
        c = self.config
        ca = _butter2(c.accel_lpf_hz, c.sample_rate_hz)
        cg = _butter2(c.gyro_lpf_hz, c.sample_rate_hz)
        self._accel_lpf = _Lpf3(ca) if ca else None
        self._gyro_lpf = _Lpf3(cg) if cg else None
        self._max_dt_us = int(c.max_dt_s * 1e6)
        # low-frequency group delay of the accel low-pass, in samples: the predicted gravity
        # direction is taken from the estimate that long ago, so the filter lag does not
        # turn into a tilt / gyro-bias error while rotating
        tau = math.sqrt(2.0) / (2.0 * math.pi * c.accel_lpf_hz) if c.accel_lpf_hz > 0 else 0.0
        self._accel_delay_n = int(round(tau * c.sample_rate_hz))
        self._startup_left_s = c.startup_time_s if c.startup_kp > 0.0 else 0.0
        self.skipped_samples = 0
        self._initialized = False
        self._q = (1.0, 0.0, 0.0, 0.0)
        self._b = [0.0, 0.0, 0.0]
        self._last_t_us: int | None = None
        self._last: AttitudeEstimate | None = None
        self._hist: deque[AttitudeEstimate] = deque(maxlen=_HISTORY)
        self._yaw_aligned = False
        self._last_mocap_t_us: int | None = None
        self._mocap_pos: deque[tuple[int, tuple[float, float, float]]] = deque()
        self._acc_ref_t_us: int | None = None
        self._set_reference((0.0, 0.0, 0.0))
        self.accel_correction_active = False

    # -- state -------------------------------------------------------------------------
    def reset(
        self,
        q: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0),
        gyro_bias_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        """Restart from attitude ``q`` (normalised here) and a gyro bias estimate."""
        n = math.sqrt(sum(v * v for v in q))
        if not n > 0.0:
            raise ValueError("reset: q must be a non-zero quaternion")
        self._q = (q[0] / n, q[1] / n, q[2] / n, q[3] / n)
        self._b = [float(v) for v in gyro_bias_rad_s]
        self._initialized = True
        c = self.config
        self._startup_left_s = c.startup_time_s if c.startup_kp > 0.0 else 0.0
        self._last_t_us = None
        self._last = None
        self._hist.clear()
        self._yaw_aligned = False
        self._last_mocap_t_us = None
        self._mocap_pos.clear()
        self._set_reference((0.0, 0.0, 0.0))
        if self._accel_lpf is not None:
            self._accel_lpf.s = None
        if self._gyro_lpf is not None:
            self._gyro_lpf.s = None

    @property
    def q_ned_from_body(self) -> tuple[float, float, float, float]:
        return self._q

    @property
    def gyro_bias_rad_s(self) -> tuple[float, float, float]:
        """Current gyro bias estimate (subtracted from the gyro)."""
        return (self._b[0], self._b[1], self._b[2])

    @property
    def accel_ned_estimate_m_s2(self) -> tuple[float, float, float]:
        """Mocap-derived NED acceleration used for tilt compensation (0 when unused)."""
        return self._acc_ned

    def _set_reference(self, a_ned: tuple[float, float, float]) -> None:
        g = self.config.gravity_m_s2
        ux, uy, uz = -a_ned[0], -a_ned[1], g - a_ned[2]
        n = math.sqrt(ux * ux + uy * uy + uz * uz)
        self._acc_ned = a_ned
        self._ref_norm = n
        self._ref = (ux / n, uy / n, uz / n)
        self._ref_is_down = a_ned == (0.0, 0.0, 0.0)

    # -- mocap -------------------------------------------------------------------------
    def _fuse_mocap(self, m: MocapSample) -> None:
        c = self.config
        tm = m.t_measured_us
        if c.mocap_accel_compensation:
            self._update_accel_reference(tm, m.pos_ned_m)
        if not c.mocap_yaw:
            return
        # estimate at the measurement time (latency compensation)
        q_then = self._q
        for est in reversed(self._hist):
            q_then = est.q_ned_from_body
            if est.t_us <= tm:
                break
        err = wrap_pi(quat_yaw(m.q_ned_from_body) - quat_yaw(q_then))
        last = self._last_mocap_t_us
        if last is not None and tm <= last:
            return  # stale or repeated sample
        self._last_mocap_t_us = tm
        if not self._yaw_aligned and c.yaw_align_on_first_mocap:
            delta = err
            self._yaw_aligned = True
        else:
            if last is None:
                return  # first sample without alignment only starts the clock
            dtm = min(0.5, (tm - last) * 1e-6)
            delta = min(1.0, c.yaw_kp * dtm) * err
            if c.yaw_ki > 0.0:
                ex, ey, ez = rotate_ned_to_body(self._q, (0.0, 0.0, err))
                k = c.yaw_ki * dtm
                self._b[0] -= k * ex
                self._b[1] -= k * ey
                self._b[2] -= k * ez
                self._clamp_bias()
        h = 0.5 * delta
        q = quat_mul((math.cos(h), 0.0, 0.0, math.sin(h)), self._q)  # about NED down
        self._q = q if q[0] >= 0.0 else (-q[0], -q[1], -q[2], -q[3])

    def _update_accel_reference(self, tm: int, pos: tuple[float, float, float]) -> None:
        buf = self._mocap_pos
        if buf and tm <= buf[-1][0]:
            return
        buf.append((tm, pos))
        w_us = int(self.config.mocap_accel_window_s * 1e6)
        while len(buf) > 2 and buf[1][0] <= tm - 2 * w_us:
            buf.popleft()
        t0, p0 = buf[0]
        if len(buf) < 3 or tm - t0 < 1.5 * w_us:
            return
        target = tm - w_us
        t1, p1 = min(list(buf)[1:-1], key=lambda e: abs(e[0] - target))
        d1 = (t1 - t0) * 1e-6
        d2 = (tm - t1) * 1e-6
        k = 2.0 / (d1 + d2)
        a = [k * ((pos[i] - p1[i]) / d2 - (p1[i] - p0[i]) / d1) for i in range(3)]
        lim = 2.0 * self.config.gravity_m_s2
        an = math.sqrt(a[0] ** 2 + a[1] ** 2 + a[2] ** 2)
        if an > lim:
            a = [v * lim / an for v in a]
        self._set_reference((a[0], a[1], a[2]))
        self._acc_ref_t_us = tm

    def _clamp_bias(self) -> None:
        lim = self.config.gyro_bias_limit_rad_s
        b = self._b
        for i in range(3):
            if b[i] > lim:
                b[i] = lim
            elif b[i] < -lim:
                b[i] = -lim

    def _initialize(self, accel: tuple[float, float, float], mocap: MocapSample | None) -> None:
        fx, fy, fz = accel
        roll = math.atan2(-fy, -fz)
        pitch = math.atan2(fx, math.sqrt(fy * fy + fz * fz))
        yaw = quat_yaw(mocap.q_ned_from_body) if mocap is not None else 0.0
        self._q = quat_from_euler(roll, pitch, yaw)
        self._initialized = True
        self._yaw_aligned = mocap is not None

    # -- main update -------------------------------------------------------------------
    def update(self, imu: ImuSample, mocap: MocapSample | None = None) -> AttitudeEstimate:
        """Fuse one IMU sample (and a mocap sample delivered this tick, if any)."""
        c = self.config
        t = imu.t_us
        last = self._last_t_us
        if last is not None and t <= last and self._last is not None:
            self.skipped_samples += 1
            return self._last
        dt_us = 0 if last is None else t - last
        self._last_t_us = t
        if dt_us > self._max_dt_us:
            self.skipped_samples += 1
            dt_us = 0
        dt = dt_us * 1e-6

        acc = imu.accel_frd_m_s2
        gyr = imu.gyro_frd_rad_s
        if not self._initialized and c.init_from_accel:
            self._initialize(acc, mocap)
        acc_f = self._accel_lpf(acc) if self._accel_lpf is not None else acc
        gyr_f = self._gyro_lpf(gyr) if self._gyro_lpf is not None else gyr
        if mocap is not None:
            self._fuse_mocap(mocap)
        if (
            self._acc_ref_t_us is not None
            and t - self._acc_ref_t_us > 3 * int(c.mocap_accel_window_s * 1e6) + 200_000
        ):
            self._set_reference((0.0, 0.0, 0.0))  # stale mocap: plain gravity reference
            self._acc_ref_t_us = None

        b = self._b
        n_delay = self._accel_delay_n
        hist = self._hist
        q_ref = hist[-n_delay].q_ned_from_body if 0 < n_delay <= len(hist) else self._q
        w, x, y, z = q_ref
        kp, ki = c.kp, c.ki
        if self._startup_left_s > 0.0:
            kp, ki = c.startup_kp, 0.0
            self._startup_left_s -= dt
        ex = ey = ez = 0.0
        fx, fy, fz = acc_f
        fn = math.sqrt(fx * fx + fy * fy + fz * fz)
        active = dt > 0.0 and fn > 1e-6 and abs(fn - self._ref_norm) <= c.accel_gate_m_s2
        self.accel_correction_active = active
        if active:
            inv = -1.0 / fn
            mx, my, mz = fx * inv, fy * inv, fz * inv  # measured gravity direction, body
            if self._ref_is_down:  # R^T e_z: third row of R
                vx = 2.0 * (x * z - w * y)
                vy = 2.0 * (y * z + w * x)
                vz = w * w - x * x - y * y + z * z
            else:
                vx, vy, vz = rotate_ned_to_body(q_ref, self._ref)
            ex = my * vz - mz * vy
            ey = mz * vx - mx * vz
            ez = mx * vy - my * vx
            if ki > 0.0:
                k = ki * dt
                b[0] -= k * ex
                b[1] -= k * ey
                b[2] -= k * ez
                self._clamp_bias()

        if dt > 0.0:
            # 1 kHz path: quat_from_rotvec, quat_mul and quat_normalize of
            # dynest.tools.sim.quat inlined on purpose
            w, x, y, z = self._q
            ox = gyr[0] - b[0] + kp * ex
            oy = gyr[1] - b[1] + kp * ey
            oz = gyr[2] - b[2] + kp * ez
            rx, ry, rz = ox * dt, oy * dt, oz * dt
            ang = math.sqrt(rx * rx + ry * ry + rz * rz)
            if ang > 1e-9:
                s = math.sin(0.5 * ang) / ang
                dw = math.cos(0.5 * ang)
            else:
                s = 0.5
                dw = 1.0
            dx, dy, dz = rx * s, ry * s, rz * s
            qw = w * dw - x * dx - y * dy - z * dz
            qx = w * dx + x * dw + y * dz - z * dy
            qy = w * dy - x * dz + y * dw + z * dx
            qz = w * dz + x * dy - y * dx + z * dw
            n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
            if qw < 0.0:
                n = -n
            self._q = (qw / n, qx / n, qy / n, qz / n)

        est = AttitudeEstimate(t, self._q, (gyr_f[0] - b[0], gyr_f[1] - b[1], gyr_f[2] - b[2]))
        self._last = est
        self._hist.append(est)
        return est
