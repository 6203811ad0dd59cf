"""6-axis MEMS IMU model (BMI160 class): white noise, bias random walk, vibration, latency.

Measurement, per axis, body FRD::

    accel = C_a (f(t - L) + alpha x r + omega x (omega x r)) + b_a(t) + vib_a(t) + n_a
    gyro  = C_g  omega(t - L)                                  + b_g(t) + vib_g(t) + n_g

with ``f`` the true specific force (``truth.specific_force_frd_m_s2``; 0 in free fall,
``-g`` on the z axis when level at rest), ``r`` the IMU offset from the centre of mass,
``C = diag(1 + scale_error) R(misalignment)^T`` and ``L = latency_s``.

Conventions:

- **White noise.** ``*_noise_density`` is the datasheet noise density N (unit/sqrt(Hz)).
  The discrete white sequence has per-sample std ``sigma_d = N * sqrt(rate_hz)`` (the
  Kalibr / IEEE-952 convention: Allan deviation ``N / sqrt(tau)``, one-sided PSD ``2 N^2``
  up to Nyquist).
- **Bias random walk.** ``*_bias_random_walk`` is K (unit/s/sqrt(Hz)): per sample
  ``b += K * sqrt(dt) * n``, so the bias std grows as ``K sqrt(t)``. The turn-on bias is
  drawn once from N(0, ``*_initial_bias_std``^2) per axis.
- **Latency.** Truth is kept in a short ring buffer; the sample delivered at ``truth.t_us``
  holds the truth of ``latency_s`` earlier (linearly interpolated between buffered truths
  when the latency is not a whole number of samples) and is stamped with that measurement
  time, as HIGHRES_IMU ``time_usec`` is. Before the buffer spans the latency (the first
  ``latency_s`` after boot) the t = 0 measurement is repeated, stamped 0.
- :meth:`Imu.sample` is called once per IMU sample (every ``1 / rate_hz``); the noise,
  bias walk and body mode are discretised for that period, rotor phases use the actual
  truth time step.

Randomness: the generator is split with ``rng.spawn(3)`` into turn-on bias, noise (white +
bias walk, drawn 1024 samples at a time) and vibration streams, so switching vibration or
bias walk on or off does not change the other streams.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from dynest.tools.sim.samples import ImuSample, VehicleTruth
from dynest.tools.sim.sensors.vibration import VibrationConfig, VibrationModel

__all__ = ["ImuConfig", "Imu", "GRAVITY_M_S2"]

GRAVITY_M_S2 = 9.80665
_BLOCK = 1024


def _finite_nonneg(name: str, value: float) -> None:
    if not (math.isfinite(value) and value >= 0.0):
        raise ValueError(f"imu.{name} must be finite and >= 0, got {value}")


def _small_vec(name: str, value: tuple[float, ...], limit: float) -> None:
    if len(value) != 3:
        raise ValueError(f"imu.{name} must have 3 elements, got {len(value)}")
    for v in value:
        if not (math.isfinite(v) and abs(v) <= limit):
            raise ValueError(f"imu.{name} entries must be within +-{limit}, got {value}")


@dataclass(frozen=True)
class ImuConfig:
    """IMU parameters (SI units; densities per sqrt(Hz)). Defaults: Bosch BMI160 class."""

    rate_hz: float = 1000.0
    latency_s: float = 0.001  # delivered this much after it was measured
    accel_noise_density: float = 180e-6 * GRAVITY_M_S2  # m/s^2/sqrt(Hz) (180 ug/sqrt(Hz))
    gyro_noise_density: float = math.radians(0.007)  # rad/s/sqrt(Hz) (0.007 deg/s/sqrt(Hz))
    accel_bias_random_walk: float = 1e-3  # m/s^3/sqrt(Hz)
    gyro_bias_random_walk: float = 4e-5  # rad/s^2/sqrt(Hz)
    accel_initial_bias_std: float = 0.03  # m/s^2, residual turn-on bias after calibration
    gyro_initial_bias_std: float = 0.002  # rad/s, residual after the FC's boot gyro cal
    accel_scale_error: tuple[float, float, float] = (0.0, 0.0, 0.0)  # fraction, per axis
    gyro_scale_error: tuple[float, float, float] = (0.0, 0.0, 0.0)  # fraction, per axis
    misalignment_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)  # sensor vs body, rotvec
    position_frd_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # offset from the CoM
    accel_range_m_s2: float = 16.0 * GRAVITY_M_S2  # saturation (+-16 g)
    gyro_range_rad_s: float = math.radians(2000.0)  # saturation (+-2000 deg/s)
    accel_resolution_m_s2: float = 0.0  # quantisation step, 0 = none
    gyro_resolution_rad_s: float = 0.0  # quantisation step, 0 = none
    temperature_c: float = 35.0
    vibration: VibrationConfig = field(default_factory=VibrationConfig)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and 10.0 <= self.rate_hz <= 100_000.0):
            raise ValueError(f"imu.rate_hz must be in [10, 100000], got {self.rate_hz}")
        if not (math.isfinite(self.latency_s) and 0.0 <= self.latency_s <= 0.1):
            raise ValueError(f"imu.latency_s must be in [0, 0.1] s, got {self.latency_s}")
        for name in (
            "accel_noise_density",
            "gyro_noise_density",
            "accel_bias_random_walk",
            "gyro_bias_random_walk",
            "accel_initial_bias_std",
            "gyro_initial_bias_std",
            "accel_resolution_m_s2",
            "gyro_resolution_rad_s",
        ):
            _finite_nonneg(name, getattr(self, name))
        _small_vec("accel_scale_error", self.accel_scale_error, 0.2)
        _small_vec("gyro_scale_error", self.gyro_scale_error, 0.2)
        _small_vec("misalignment_rad", self.misalignment_rad, 0.2)
        _small_vec("position_frd_m", self.position_frd_m, 1.0)
        if not (self.accel_range_m_s2 > 0.0 and self.gyro_range_rad_s > 0.0):
            raise ValueError(
                "imu.accel_range_m_s2 and imu.gyro_range_rad_s must be > 0, got "
                f"{self.accel_range_m_s2}, {self.gyro_range_rad_s}"
            )
        if not -60.0 <= self.temperature_c <= 125.0:
            raise ValueError(f"imu.temperature_c must be in [-60, 125], got {self.temperature_c}")


def _sensor_matrix(scale: tuple[float, float, float], rotvec: tuple[float, float, float]):
    """``diag(1 + scale) R(rotvec)^T`` as a row-major 9-tuple, or None for identity."""
    if not any(scale) and not any(rotvec):
        return None
    rx, ry, rz = rotvec
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    k = np.array([[0.0, -rz, ry], [rz, 0.0, -rx], [-ry, rx, 0.0]])
    if angle > 0.0:
        kn = k / angle
        rot = np.eye(3) + math.sin(angle) * kn + (1.0 - math.cos(angle)) * (kn @ kn)
    else:
        rot = np.eye(3)
    m = np.diag(1.0 + np.asarray(scale)) @ rot.T
    return tuple(m.reshape(-1).tolist())


class Imu:
    """Simulated IMU. ``Imu(config, rng).sample(truth) -> ImuSample``, once per sample."""

    def __init__(self, config: ImuConfig, rng: np.random.Generator):
        self.config = config
        bias_rng, noise_rng, vib_rng = rng.spawn(3)
        self._noise_rng = noise_rng
        c = config
        self._lat_us = int(round(c.latency_s * 1e6))
        self._dt_nom = 1.0 / c.rate_hz
        n_buf = int(math.ceil(c.latency_s * c.rate_hz)) + 4
        self._buf: deque[VehicleTruth] = deque(maxlen=n_buf)
        sa = c.accel_noise_density * math.sqrt(c.rate_hz)
        sg = c.gyro_noise_density * math.sqrt(c.rate_hz)
        sqdt = math.sqrt(self._dt_nom)
        self._scale = np.array(
            [sa] * 3
            + [sg] * 3
            + [c.accel_bias_random_walk * sqdt] * 3
            + [c.gyro_bias_random_walk * sqdt] * 3
        )
        self._walk = c.accel_bias_random_walk > 0.0 or c.gyro_bias_random_walk > 0.0
        b = bias_rng.standard_normal(6)
        self._ba = [float(v) * c.accel_initial_bias_std for v in b[:3]]
        self._bg = [float(v) * c.gyro_initial_bias_std for v in b[3:]]
        self._ca = _sensor_matrix(c.accel_scale_error, c.misalignment_rad)
        self._cg = _sensor_matrix(c.gyro_scale_error, c.misalignment_rad)
        self._r = c.position_frd_m if any(c.position_frd_m) else None
        self._vib = VibrationModel(c.vibration, c.rate_hz, vib_rng) if c.vibration.enabled else None
        self._last_t_us: int | None = None
        self._block: list[list[float]] = []
        self._k = _BLOCK

    def set_rate(self, rate_hz: float) -> None:
        """Change the sample rate in flight (scenario ``imu_rate``): the white-noise std
        and the bias-walk step follow the new rate; the vibration model keeps the
        discretisation of the configured rate."""
        r = float(rate_hz)
        if not (math.isfinite(r) and 10.0 <= r <= 100_000.0):
            raise ValueError(f"imu rate must be in [10, 100000] Hz, got {rate_hz!r}")
        c = self.config
        self._dt_nom = 1.0 / r
        n_buf = int(math.ceil(c.latency_s * r)) + 4
        self._buf = deque(self._buf, maxlen=max(n_buf, len(self._buf)))
        sqdt = math.sqrt(self._dt_nom)
        sa = c.accel_noise_density * math.sqrt(r)
        sg = c.gyro_noise_density * math.sqrt(r)
        self._scale = np.array(
            [sa] * 3
            + [sg] * 3
            + [c.accel_bias_random_walk * sqdt] * 3
            + [c.gyro_bias_random_walk * sqdt] * 3
        )
        self._k = _BLOCK  # redraw with the new scale

    @property
    def accel_bias_frd_m_s2(self) -> tuple[float, float, float]:
        """Current true accelerometer bias (for ground-truth logging)."""
        return (self._ba[0], self._ba[1], self._ba[2])

    @property
    def gyro_bias_frd_rad_s(self) -> tuple[float, float, float]:
        """Current true gyro bias (for ground-truth logging)."""
        return (self._bg[0], self._bg[1], self._bg[2])

    def _refill(self) -> None:
        self._block = (self._noise_rng.standard_normal((_BLOCK, 12)) * self._scale).tolist()
        self._k = 0

    def _delayed(self, t_m: int):
        """(specific force, omega, alpha) of truth at ``t_m`` from the ring buffer."""
        buf = self._buf
        j = len(buf) - 1
        while j >= 0 and buf[j].t_us > t_m:
            j -= 1
        if j < 0:
            old = buf[0]
            return old.specific_force_frd_m_s2, old.omega_frd_rad_s, old.alpha_frd_rad_s2
        a = buf[j]
        if a.t_us == t_m or j == len(buf) - 1:
            return a.specific_force_frd_m_s2, a.omega_frd_rad_s, a.alpha_frd_rad_s2
        b = buf[j + 1]
        u = (t_m - a.t_us) / (b.t_us - a.t_us)
        v = 1.0 - u
        fa, fb = a.specific_force_frd_m_s2, b.specific_force_frd_m_s2
        wa, wb = a.omega_frd_rad_s, b.omega_frd_rad_s
        aa, ab = a.alpha_frd_rad_s2, b.alpha_frd_rad_s2
        return (
            (v * fa[0] + u * fb[0], v * fa[1] + u * fb[1], v * fa[2] + u * fb[2]),
            (v * wa[0] + u * wb[0], v * wa[1] + u * wb[1], v * wa[2] + u * wb[2]),
            (v * aa[0] + u * ab[0], v * aa[1] + u * ab[1], v * aa[2] + u * ab[2]),
        )

    def sample(self, truth: VehicleTruth) -> ImuSample:
        """Measure ``truth`` (delayed by ``latency_s``).

        The sample is delivered now (at ``truth.t_us``) but stamped, as a real FC stamps
        HIGHRES_IMU, with its measurement time ``truth.t_us - latency``.
        """
        c = self.config
        t = truth.t_us
        if self._lat_us:
            self._buf.append(truth)
            f, w, al = self._delayed(t - self._lat_us)
        else:
            f, w, al = truth.specific_force_frd_m_s2, truth.omega_frd_rad_s, truth.alpha_frd_rad_s2
        fx, fy, fz = f
        wx, wy, wz = w
        r = self._r
        if r is not None:  # lever arm: alpha x r + omega x (omega x r)
            rx, ry, rz = r
            cx = wy * rz - wz * ry
            cy = wz * rx - wx * rz
            cz = wx * ry - wy * rx
            fx += al[1] * rz - al[2] * ry + wy * cz - wz * cy
            fy += al[2] * rx - al[0] * rz + wz * cx - wx * cz
            fz += al[0] * ry - al[1] * rx + wx * cy - wy * cx
        m = self._ca
        if m is not None:
            fx, fy, fz = (
                m[0] * fx + m[1] * fy + m[2] * fz,
                m[3] * fx + m[4] * fy + m[5] * fz,
                m[6] * fx + m[7] * fy + m[8] * fz,
            )
        m = self._cg
        if m is not None:
            wx, wy, wz = (
                m[0] * wx + m[1] * wy + m[2] * wz,
                m[3] * wx + m[4] * wy + m[5] * wz,
                m[6] * wx + m[7] * wy + m[8] * wz,
            )

        if self._k >= _BLOCK:
            self._refill()
        n = self._block[self._k]
        self._k += 1
        ba, bg = self._ba, self._bg
        ax = fx + ba[0] + n[0]
        ay = fy + ba[1] + n[1]
        az = fz + ba[2] + n[2]
        gx = wx + bg[0] + n[3]
        gy = wy + bg[1] + n[4]
        gz = wz + bg[2] + n[5]

        vib = self._vib
        if vib is not None:
            last = self._last_t_us
            dt = self._dt_nom if last is None else (t - last) * 1e-6
            if dt < 0.0:
                dt = 0.0
            va = vib.step(truth.rotor_speed_rad_s, dt)
            ax += va[0]
            ay += va[1]
            az += va[2]
            gx += va[3]
            gy += va[4]
            gz += va[5]
        self._last_t_us = t

        if self._walk:
            ba[0] += n[6]
            ba[1] += n[7]
            ba[2] += n[8]
            bg[0] += n[9]
            bg[1] += n[10]
            bg[2] += n[11]

        lim = c.accel_range_m_s2
        ax = -lim if ax < -lim else (lim if ax > lim else ax)
        ay = -lim if ay < -lim else (lim if ay > lim else ay)
        az = -lim if az < -lim else (lim if az > lim else az)
        lim = c.gyro_range_rad_s
        gx = -lim if gx < -lim else (lim if gx > lim else gx)
        gy = -lim if gy < -lim else (lim if gy > lim else gy)
        gz = -lim if gz < -lim else (lim if gz > lim else gz)
        q = c.accel_resolution_m_s2
        if q > 0.0:
            ax, ay, az = round(ax / q) * q, round(ay / q) * q, round(az / q) * q
        q = c.gyro_resolution_rad_s
        if q > 0.0:
            gx, gy, gz = round(gx / q) * q, round(gy / q) * q, round(gz / q) * q
        t_meas = t - self._lat_us if t >= self._lat_us else 0  # no negative boot time
        return ImuSample(t_meas, (ax, ay, az), (gx, gy, gz), c.temperature_c)
