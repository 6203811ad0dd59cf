"""Airframe vibration seen by the IMU: rotor-synchronous lines plus a ~7 Hz body mode.

Two additive components, both in body FRD, both evaluated at the IMU sample instants (so
lines above Nyquist alias exactly as they would through a real IMU's sampler):

(a) **Rotor lines.** Each rotor's phase is integrated from ``truth.rotor_speed_rad_s``;
    every rotor contributes sinusoids at 1x, 2x, ... its rotation frequency (mass /
    aerodynamic imbalance at 1x, blade pass of a two-blade prop at 2x), weighted by
    ``harmonic_weights``. Amplitudes scale with (rotor speed / reference speed)^2 (an
    imbalance force grows with speed squared). Each (rotor, harmonic, axis) term has its own
    fixed random phase and each rotor a fixed random imbalance factor (log-normal,
    ``motor_imbalance_spread``), drawn once per airframe. Rotor phases also diffuse
    (``rotor_phase_noise_rad_sqrt_s``: speed jitter the physics does not resolve), which
    gives the lines a finite width and makes rotors at identical speeds beat. Levels are
    configured as the RMS per axis with all rotors at ``reference_rotor_speed_rad_s``
    (averaged over the beating between rotors).
(b) **Body mode.** A lightly damped 2nd-order resonance (``body_mode_freq_hz``,
    ``body_mode_damping``) driven by white noise, discretised exactly. Three independent
    modal coordinates: roll rocking (gyro x, accel y), pitch rocking (gyro y, accel x) and
    heave/bending (gyro z, accel z). The sensors see the modal *rate* (a band-pass of the
    drive with no DC content), so integrating the vibration gives a bounded oscillation,
    not an angle or velocity random walk. The drive scales with mean (rotor speed /
    reference)^2 (aerodynamic excitation), so a vehicle with stopped rotors does not
    vibrate. Levels are the steady-state RMS per axis at the reference rotor speed.

All randomness comes from the generator passed in; the drive noise is drawn in blocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dynest.tools.sim.quat import TWO_PI

__all__ = ["BodyModeConfig", "VibrationConfig", "VibrationModel"]

_N_ROTORS = 4
_BLOCK = 1024


def _check_vec(name: str, value: tuple[float, ...], n: int = 3) -> None:
    if len(value) != n:
        raise ValueError(f"{name} must have {n} elements, got {len(value)}")
    for v in value:
        if not math.isfinite(v) or v < 0.0:
            raise ValueError(f"{name} entries must be finite and >= 0, got {value}")


def _check_mode(prefix: str, freq_hz: float, damping: float) -> None:
    if not 0.1 <= freq_hz <= 200.0:
        raise ValueError(f"{prefix}freq_hz must be in [0.1, 200], got {freq_hz}")
    if not 0.0 < damping < 1.0:
        raise ValueError(f"{prefix}damping must be in (0, 1) (underdamped), got {damping}")


@dataclass(frozen=True)
class BodyModeConfig:
    """One further airframe mode: frequency, damping ratio, RMS per axis at the reference
    rotor speed (accel: roll rocking on y, pitch rocking on x, heave on z; gyro x, y, z)."""

    freq_hz: float = 20.0
    damping: float = 0.05
    accel_rms_m_s2: tuple[float, float, float] = (0.1, 0.1, 0.1)
    gyro_rms_rad_s: tuple[float, float, float] = (0.02, 0.02, 0.01)

    def __post_init__(self) -> None:
        _check_mode("vibration.extra_body_modes.", self.freq_hz, self.damping)
        _check_vec("vibration.extra_body_modes.accel_rms_m_s2", self.accel_rms_m_s2)
        _check_vec("vibration.extra_body_modes.gyro_rms_rad_s", self.gyro_rms_rad_s)


def _mode_discretisation(freq_hz: float, damping: float, rate_hz: float):
    """``(F, chol(Qd))`` of a unit-variance 2nd-order mode sampled at ``rate_hz``."""
    wn = TWO_PI * freq_hz
    zeta = damping
    dt = 1.0 / rate_hz
    sig = zeta * wn
    wd = wn * math.sqrt(1.0 - zeta * zeta)
    e = math.exp(-sig * dt)
    c, s = math.cos(wd * dt), math.sin(wd * dt)
    f = np.array(
        [[e * (c + sig / wd * s), e * s / wd], [-e * wn * wn / wd * s, e * (c - sig / wd * s)]]
    )
    p_inf = np.diag([1.0, wn * wn])
    qd = p_inf - f @ p_inf @ f.T
    return f, np.linalg.cholesky(0.5 * (qd + qd.T))


@dataclass(frozen=True)
class VibrationConfig:
    """Vibration levels. RMS values are per body axis at ``reference_rotor_speed_rad_s``.

    Defaults give a small (~1 kg) quad at hover (~500 rad/s, rotor lines at ~80/160 Hz)
    a total raw IMU error (with white noise) of about 0.64/0.64/0.95 m/s^2 (accel x/y/z)
    and 0.086/0.086/0.067 rad/s (gyro x/y/z).
    """

    enabled: bool = True
    reference_rotor_speed_rad_s: float = 500.0
    rotor_accel_rms_m_s2: tuple[float, float, float] = (0.6, 0.6, 0.9)
    rotor_gyro_rms_rad_s: tuple[float, float, float] = (0.07, 0.07, 0.06)
    harmonic_weights: tuple[float, ...] = (1.0, 0.5)  # relative amplitude of 1x, 2x, ...
    motor_imbalance_spread: float = 0.3  # log-normal std of the per-rotor imbalance factor
    rotor_phase_noise_rad_sqrt_s: float = 2.0  # rotor phase diffusion (line width, beating)
    body_mode_freq_hz: float = 7.0
    body_mode_damping: float = 0.05  # damping ratio zeta, 0 < zeta < 1
    body_mode_accel_rms_m_s2: tuple[float, float, float] = (0.2, 0.2, 0.3)
    body_mode_gyro_rms_rad_s: tuple[float, float, float] = (0.05, 0.05, 0.03)
    extra_body_modes: tuple[BodyModeConfig, ...] = ()

    def __post_init__(self) -> None:
        if not (
            self.reference_rotor_speed_rad_s > 0.0
            and math.isfinite(self.reference_rotor_speed_rad_s)
        ):
            raise ValueError(
                "vibration.reference_rotor_speed_rad_s must be > 0, got "
                f"{self.reference_rotor_speed_rad_s}"
            )
        _check_vec("vibration.rotor_accel_rms_m_s2", self.rotor_accel_rms_m_s2)
        _check_vec("vibration.rotor_gyro_rms_rad_s", self.rotor_gyro_rms_rad_s)
        _check_vec("vibration.body_mode_accel_rms_m_s2", self.body_mode_accel_rms_m_s2)
        _check_vec("vibration.body_mode_gyro_rms_rad_s", self.body_mode_gyro_rms_rad_s)
        if not 1 <= len(self.harmonic_weights) <= 8:
            raise ValueError(
                "vibration.harmonic_weights needs 1..8 entries (1x, 2x, ...), got "
                f"{len(self.harmonic_weights)}"
            )
        _check_vec("vibration.harmonic_weights", self.harmonic_weights, len(self.harmonic_weights))
        if sum(self.harmonic_weights) <= 0.0:
            raise ValueError("vibration.harmonic_weights must not be all zero")
        if not 0.0 <= self.motor_imbalance_spread <= 2.0:
            raise ValueError(
                "vibration.motor_imbalance_spread must be in [0, 2], got "
                f"{self.motor_imbalance_spread}"
            )
        if not (
            math.isfinite(self.rotor_phase_noise_rad_sqrt_s)
            and 0.0 <= self.rotor_phase_noise_rad_sqrt_s <= 100.0
        ):
            raise ValueError(
                "vibration.rotor_phase_noise_rad_sqrt_s must be in [0, 100], got "
                f"{self.rotor_phase_noise_rad_sqrt_s}"
            )
        _check_mode("vibration.body_mode_", self.body_mode_freq_hz, self.body_mode_damping)
        if len(self.extra_body_modes) > 4:
            raise ValueError(
                f"vibration.extra_body_modes: at most 4, got {len(self.extra_body_modes)}"
            )


class VibrationModel:
    """Stateful vibration generator; call :meth:`step` once per IMU sample.

    Args:
        config: levels and mode parameters.
        rate_hz: IMU sample rate; the body mode is discretised for ``dt = 1 / rate_hz``.
        rng: generator for the airframe draws (phases, imbalance) and the mode drive.
    """

    def __init__(self, config: VibrationConfig, rate_hz: float, rng: np.random.Generator):
        for fm in (config.body_mode_freq_hz, *(m.freq_hz for m in config.extra_body_modes)):
            if rate_hz < 4.0 * fm:
                raise ValueError(f"IMU rate {rate_hz} Hz is too low for a {fm} Hz body mode")
        self.config = config
        self._rng = rng
        self._inv_ref2 = 1.0 / config.reference_rotor_speed_rad_s**2
        self._enabled = config.enabled

        # Airframe draws (once): rotor phases, imbalance factors, per-term phases.
        self._phases = [float(p) for p in rng.uniform(0.0, TWO_PI, _N_ROTORS)]
        m = np.exp(config.motor_imbalance_spread * rng.standard_normal(_N_ROTORS))
        m *= math.sqrt(_N_ROTORS / float(np.sum(m * m)))  # sum m_i^2 = N keeps the RMS
        w = np.asarray(config.harmonic_weights, dtype=float)
        rms = np.asarray(config.rotor_accel_rms_m_s2 + config.rotor_gyro_rms_rad_s)
        # A sin(n phi + theta) = (A cos theta) sin(n phi) + (A sin theta) cos(n phi)
        theta = rng.uniform(0.0, TWO_PI, (_N_ROTORS, len(w), 6))
        amp = (
            math.sqrt(2.0)
            * rms[None, None, :]
            * w[None, :, None]
            * m[:, None, None]
            / math.sqrt(_N_ROTORS * float(np.sum(w * w)))
        )
        coef = np.stack([amp * np.cos(theta), amp * np.sin(theta)], axis=-1)  # (N, H, 6, 2)
        self._coef: list[list[tuple[float, ...]]] = [
            [tuple(coef[i, h].reshape(-1).tolist()) for h in range(len(w))]
            for i in range(_N_ROTORS)
        ]

        # Body mode: x'' + 2 zeta wn x' + wn^2 x = q w, scaled to unit stationary variance,
        # so P_inf = diag(1, wn^2) and the exact discrete noise is Qd = P_inf - F P_inf F^T.
        wn = TWO_PI * config.body_mode_freq_hz
        dt = 1.0 / rate_hz
        f, self._chol = _mode_discretisation(config.body_mode_freq_hz,
                                             config.body_mode_damping, rate_hz)
        self._f = tuple(f.reshape(-1).tolist())
        self._p_inf_sqrt = (1.0, wn)
        ga = config.body_mode_accel_rms_m_s2
        gg = config.body_mode_gyro_rms_rad_s
        # mode 0: roll rocking -> gyro x, accel y; mode 1: pitch -> gyro y, accel x; 2: z, z
        self._mode_gain = tuple(v / wn for v in (ga[1], gg[0], ga[0], gg[1], ga[2], gg[2]))
        self._modes = [0.0] * 6  # (x, x') for modes 0..2
        self._phase_step_std = config.rotor_phase_noise_rad_sqrt_s * math.sqrt(dt)
        self._mode_started = False
        self._drive: list[list[float]] = []
        self._k = _BLOCK
        self._extra = _ExtraModes(config.extra_body_modes, rate_hz, rng) if (
            config.extra_body_modes) else None

    def _refill(self) -> None:
        n = self._rng.standard_normal((_BLOCK, 10))
        d = np.empty((_BLOCK, 10))
        d[:, :6] = (n[:, :6].reshape(_BLOCK, 3, 2) @ self._chol.T).reshape(_BLOCK, 6)
        d[:, 6:] = n[:, 6:] * self._phase_step_std
        self._drive = d.tolist()  # per row: (x, x') increments of modes 0..2, rotor phases
        self._k = 0

    @property
    def phases_rad(self) -> tuple[float, ...]:
        """Current rotor phases, radians in [0, 2 pi)."""
        return tuple(self._phases)

    def step(self, rotor_speed_rad_s: tuple[float, ...], dt_s: float) -> tuple[float, ...]:
        """Advance by ``dt_s`` (rotor phases) / one sample (body mode) and return
        ``(ax, ay, az, gx, gy, gz)``: accel m/s^2 and gyro rad/s, body FRD."""
        if not self._enabled:
            return (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        sin, cos = math.sin, math.cos
        inv_ref2 = self._inv_ref2
        phases = self._phases
        if self._k >= _BLOCK:
            self._refill()
        d = self._drive[self._k]
        self._k += 1
        ax = ay = az = gx = gy = gz = 0.0
        excitation = 0.0
        for i in range(_N_ROTORS):
            w = rotor_speed_rad_s[i]
            p = (phases[i] + w * dt_s + d[6 + i]) % TWO_PI
            phases[i] = p
            r = w * w * inv_ref2
            if r == 0.0:
                continue
            excitation += r
            s1 = sin(p)
            c1 = cos(p)
            sn = r * s1  # r sin(n p), r cos(n p) for n = 1, 2, ...
            cn = r * c1
            for k0, k1, k2, k3, k4, k5, k6, k7, k8, k9, k10, k11 in self._coef[i]:
                ax += k0 * sn + k1 * cn
                ay += k2 * sn + k3 * cn
                az += k4 * sn + k5 * cn
                gx += k6 * sn + k7 * cn
                gy += k8 * sn + k9 * cn
                gz += k10 * sn + k11 * cn
                sn, cn = sn * c1 + cn * s1, cn * c1 - sn * s1

        # Body mode (unit-variance modal coordinates, drive scaled by the excitation).
        excitation *= 1.0 / _N_ROTORS
        x = self._modes
        if not self._mode_started:
            if excitation == 0.0:
                return (ax, ay, az, gx, gy, gz)
            # start in the stationary distribution for the current excitation
            n = self._rng.standard_normal(6).tolist()
            for j in range(3):
                x[2 * j] = excitation * n[2 * j]
                x[2 * j + 1] = excitation * self._p_inf_sqrt[1] * n[2 * j + 1]
            self._mode_started = True
        else:
            f11, f12, f21, f22 = self._f
            e = excitation
            x0, x1, x2, x3, x4, x5 = x
            x[0] = f11 * x0 + f12 * x1 + e * d[0]
            x[1] = f21 * x0 + f22 * x1 + e * d[1]
            x[2] = f11 * x2 + f12 * x3 + e * d[2]
            x[3] = f21 * x2 + f22 * x3 + e * d[3]
            x[4] = f11 * x4 + f12 * x5 + e * d[4]
            x[5] = f21 * x4 + f22 * x5 + e * d[5]
        g = self._mode_gain  # already divided by wn: outputs are the modal rates x' / wn
        m0, m1, m2 = x[1], x[3], x[5]
        if self._extra is not None:
            ea, eb, ec, ed, ee, ef = self._extra.step(excitation)
            ax += ea
            ay += eb
            az += ec
            gx += ed
            gy += ee
            gz += ef
        return (
            ax + g[2] * m1,
            ay + g[0] * m0,
            az + g[4] * m2,
            gx + g[1] * m0,
            gy + g[3] * m1,
            gz + g[5] * m2,
        )


class _ExtraModes:
    """Further body modes (:class:`BodyModeConfig`), each as the main mode: three unit-
    variance modal coordinates, the sensors seeing the modal rates scaled to the levels."""

    def __init__(self, modes: tuple[BodyModeConfig, ...], rate_hz: float,
                 rng: np.random.Generator) -> None:
        (self._rng,) = rng.spawn(1)
        self._n = len(modes)
        self._f: list[tuple[float, ...]] = []
        self._chol: list[np.ndarray] = []
        self._gain: list[tuple[float, ...]] = []
        self._wn: list[float] = []
        for m in modes:
            f, chol = _mode_discretisation(m.freq_hz, m.damping, rate_hz)
            wn = TWO_PI * m.freq_hz
            self._f.append(tuple(f.reshape(-1).tolist()))
            self._chol.append(chol)
            ga, gg = m.accel_rms_m_s2, m.gyro_rms_rad_s
            self._gain.append(tuple(v / wn for v in (ga[1], gg[0], ga[0], gg[1], ga[2], gg[2])))
            self._wn.append(wn)
        self._x = [[0.0] * 6 for _ in modes]
        self._started = False
        self._drive: list[list[float]] = []
        self._k = _BLOCK

    def _refill(self) -> None:
        n = self._rng.standard_normal((_BLOCK, self._n, 3, 2))
        d = np.empty_like(n)
        for j, chol in enumerate(self._chol):
            d[:, j] = n[:, j] @ chol.T
        self._drive = d.reshape(_BLOCK, self._n * 6).tolist()
        self._k = 0

    def step(self, excitation: float) -> tuple[float, float, float, float, float, float]:
        """One sample at ``excitation`` (mean (rotor speed / reference)^2)."""
        if not self._started:
            if excitation == 0.0:
                return (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
            for j, x in enumerate(self._x):
                n = self._rng.standard_normal(6).tolist()
                for i in range(3):
                    x[2 * i] = excitation * n[2 * i]
                    x[2 * i + 1] = excitation * self._wn[j] * n[2 * i + 1]
            self._started = True
        else:
            if self._k >= _BLOCK:
                self._refill()
            d = self._drive[self._k]
            self._k += 1
            e = excitation
            for j, x in enumerate(self._x):
                f11, f12, f21, f22 = self._f[j]
                o = 6 * j
                for i in (0, 2, 4):
                    x0, x1 = x[i], x[i + 1]
                    x[i] = f11 * x0 + f12 * x1 + e * d[o + i]
                    x[i + 1] = f21 * x0 + f22 * x1 + e * d[o + i + 1]
        ax = ay = az = gx = gy = gz = 0.0
        for j, x in enumerate(self._x):
            g = self._gain[j]
            m0, m1, m2 = x[1], x[3], x[5]
            ax += g[2] * m1
            ay += g[0] * m0
            az += g[4] * m2
            gx += g[1] * m0
            gy += g[3] * m1
            gz += g[5] * m2
        return (ax, ay, az, gx, gy, gz)
