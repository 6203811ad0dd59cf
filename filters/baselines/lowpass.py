"""Causal Butterworth low-pass of the raw sensors (comparison baseline).

``omega`` = low-passed gyro, ``accel_ned`` = low-passed ``R(attitude) f_imu + g`` (filtered
in NED, so the rotation of gravity through the body frame is not smeared by the filter),
``specific_force`` = ``R^T (accel_ned - g)``, ``alpha`` = first difference of the filtered
gyro; position and velocity as :class:`~dynest.filters.baselines.raw.RawSensors` (fix held,
first difference). The filter is a 2nd-order (configurable) Butterworth designed once with
:func:`scipy.signal.butter` as second-order sections and run per sample in direct form II
transposed on plain floats, the same structure as :func:`scipy.signal.sosfilt`, so the
per-sample output equals ``sosfilt(sos, x, zi=sosfilt_zi(sos) * x[0])`` sample for sample
(the filter starts in steady state on its first input, not from zero).

The cut-off is chosen to match a noise level (the issue: "at a cut-off matched to the dynest
estimate's noise"): :func:`cutoff_for_noise` bisects the cut-off (on a log scale) until a
caller-supplied noise measure of the low-pass output equals the target, e.g. the RMS of the
high-passed error of the low-passed recording against truth, as the bench does;
:func:`cutoff_for_white_noise` is the closed-form case for white input noise
(``std_out = std_in * noise_gain(sos)``).

The filter assumes the configured sample rate; gaps are not re-timed (it is a baseline).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from dynest.companion.samples import ImuSample, PositionSample
from dynest.filters.baselines._common import (
    BaselineInputs,
    GRAVITY_M_S2,
    AttitudeTracker,
    Estimate,
    rot_matrix,
    rotate,
)
from dynest.filters.baselines.raw import PositionHold

__all__ = [
    "LowPassConfig",
    "LowPassBaseline",
    "SosFilter",
    "butter_sos",
    "noise_gain",
    "cutoff_for_noise",
    "cutoff_for_white_noise",
]

Cutoff = float | tuple[float, float, float]


def butter_sos(cutoff_hz: float, rate_hz: float, order: int = 2) -> np.ndarray:
    """Digital Butterworth low-pass as second-order sections (``scipy.signal.butter``)."""
    from scipy.signal import butter

    if not (math.isfinite(rate_hz) and rate_hz > 0.0):
        raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
    if not (math.isfinite(cutoff_hz) and 0.0 < cutoff_hz < 0.5 * rate_hz):
        raise ValueError(f"cutoff_hz must be in (0, rate_hz / 2 = {0.5 * rate_hz:g}), "
                         f"got {cutoff_hz!r}")
    if order < 1:
        raise ValueError(f"order must be >= 1, got {order!r}")
    return butter(order, cutoff_hz, btype="low", fs=rate_hz, output="sos")


def noise_gain(sos: np.ndarray) -> float:
    """``sqrt(sum h[n]^2)``: output std per unit std of white input noise."""
    from scipy.signal import sosfilt

    # long enough for the slowest pole to decay to ~1e-8
    poles = np.concatenate([np.roots(np.r_[1.0, s[4:6]]) for s in sos])
    r = float(np.max(np.abs(poles)))
    n = int(min(2_000_000, max(64, math.ceil(math.log(1e-8) / math.log(max(r, 1e-12))))))
    x = np.zeros(n)
    x[0] = 1.0
    h = sosfilt(sos, x)
    return float(math.sqrt(np.dot(h, h)))


def cutoff_for_noise(
    noise_rms: Callable[[float], float],
    target_rms: float,
    lo_hz: float,
    hi_hz: float,
    *,
    rel_tol: float = 1e-3,
    max_iter: int = 60,
) -> float:
    """The cut-off in ``[lo_hz, hi_hz]`` at which ``noise_rms(cutoff) == target_rms``.

    ``noise_rms`` must increase with the cut-off (more bandwidth, more noise); bisection on
    ``log(cutoff)``. A target outside ``[noise_rms(lo), noise_rms(hi)]`` returns the nearer
    bound (the caller can compare ``noise_rms`` of the result with the target).
    """
    if not (math.isfinite(target_rms) and target_rms > 0.0):
        raise ValueError(f"target_rms must be > 0, got {target_rms!r}")
    if not 0.0 < lo_hz < hi_hz:
        raise ValueError(f"need 0 < lo_hz < hi_hz, got {lo_hz!r}, {hi_hz!r}")
    if noise_rms(lo_hz) >= target_rms:
        return lo_hz
    if noise_rms(hi_hz) <= target_rms:
        return hi_hz
    a, b = math.log(lo_hz), math.log(hi_hz)
    for _ in range(max_iter):
        m = 0.5 * (a + b)
        if noise_rms(math.exp(m)) < target_rms:
            a = m
        else:
            b = m
        if b - a < rel_tol:
            break
    return math.exp(0.5 * (a + b))


def cutoff_for_white_noise(
    input_std: float, target_std: float, rate_hz: float, order: int = 2
) -> float:
    """Cut-off at which white noise of ``input_std`` leaves the filter with ``target_std``."""
    if not (math.isfinite(input_std) and input_std > 0.0):
        raise ValueError(f"input_std must be > 0, got {input_std!r}")
    return cutoff_for_noise(
        lambda fc: input_std * noise_gain(butter_sos(fc, rate_hz, order)),
        target_std, 1e-3 * rate_hz, 0.499 * rate_hz,
    )


class SosFilter:
    """Per-sample cascade of second-order sections (DF2T) on ``n`` independent channels.

    Coefficients are precomputed per channel (a channel may have its own cut-off); the
    state starts in steady state on the first sample (``sosfilt_zi`` scaled by it).
    """

    __slots__ = ("_coef", "_zi_unit", "_z", "n")

    def __init__(self, sos_per_channel: Sequence[np.ndarray]) -> None:
        from scipy.signal import sosfilt_zi

        self.n = len(sos_per_channel)
        self._coef = [
            [tuple(float(c) for c in (s[0], s[1], s[2], s[4], s[5])) for s in sos]
            for sos in sos_per_channel
        ]
        self._zi_unit = [
            [(float(z[0]), float(z[1])) for z in sosfilt_zi(sos)] for sos in sos_per_channel
        ]
        self._z: list[list[list[float]]] | None = None

    def reset(self) -> None:
        self._z = None

    def step(self, x: Sequence[float]) -> tuple[float, ...]:
        z = self._z
        if z is None:
            z = self._z = [
                [[zu[0] * x[i], zu[1] * x[i]] for zu in self._zi_unit[i]] for i in range(self.n)
            ]
        out = []
        for i in range(self.n):
            v = x[i]
            zc = z[i]
            for j, (b0, b1, b2, a1, a2) in enumerate(self._coef[i]):
                zs = zc[j]
                y = b0 * v + zs[0]
                zs[0] = b1 * v - a1 * y + zs[1]
                zs[1] = b2 * v - a2 * y
                v = y
            out.append(v)
        return tuple(out)


def _per_axis(name: str, c: Cutoff) -> tuple[float, float, float]:
    t = (float(c),) * 3 if isinstance(c, int | float) else tuple(float(v) for v in c)
    if len(t) != 3 or not all(math.isfinite(v) and v > 0.0 for v in t):
        raise ValueError(f"{name} must be > 0 (one value or one per axis), got {c!r}")
    return t  # type: ignore[return-value]


@dataclass(frozen=True, slots=True)
class LowPassConfig:
    """Cut-offs in Hz (one for all axes or one per axis), the IMU rate, the filter order."""

    accel_cutoff_hz: Cutoff = 10.0
    gyro_cutoff_hz: Cutoff = 20.0
    rate_hz: float = 1000.0
    order: int = 2
    position_std_m: float = 0.001

    def __post_init__(self) -> None:
        for name in ("accel_cutoff_hz", "gyro_cutoff_hz"):
            for v in _per_axis(name, getattr(self, name)):
                butter_sos(v, self.rate_hz, self.order)  # validates the range


class LowPassBaseline(BaselineInputs):
    """Butterworth low-pass baseline (see the module docstring)."""

    name = "lowpass"

    def __init__(self, model: object | None = None, config: LowPassConfig | None = None) -> None:
        c = self.config = config or LowPassConfig()
        acc = _per_axis("accel_cutoff_hz", c.accel_cutoff_hz)
        gyr = _per_axis("gyro_cutoff_hz", c.gyro_cutoff_hz)
        self._acc = SosFilter([butter_sos(v, c.rate_hz, c.order) for v in acc])
        self._gyr = SosFilter([butter_sos(v, c.rate_hz, c.order) for v in gyr])
        self.attitude = AttitudeTracker()
        self.position = PositionHold(c.position_std_m)
        self._t_us: int | None = None
        self._w_prev = (0.0, 0.0, 0.0)
        self.imu_rejected = 0

    def push_position(self, s: PositionSample) -> None:
        self.position.push(s)

    def push_imu(self, s: ImuSample) -> Estimate | None:
        if not self._accept_imu(s):
            return None
        g = s.gyro_frd_rad_s
        w = self._gyr.step(g)
        first = self._t_us is None
        k = 0.0 if first else 1e6 / (s.t_us - self._t_us)
        wp = self._w_prev
        alpha = ((w[0] - wp[0]) * k, (w[1] - wp[1]) * k, (w[2] - wp[2]) * k)
        self._t_us = s.t_us
        self._w_prev = w
        q = self.attitude.advance(s.t_us, g)
        if q is None:
            return None
        r = rot_matrix(q)
        f = rotate(r, s.accel_frd_m_s2)
        a = self._acc.step((f[0], f[1], f[2] + GRAVITY_M_S2))
        pos = self.position.pos
        if pos is None:
            return None
        fn = (a[0], a[1], a[2] - GRAVITY_M_S2)
        sf = (  # R^T fn
            r[0] * fn[0] + r[3] * fn[1] + r[6] * fn[2],
            r[1] * fn[0] + r[4] * fn[1] + r[7] * fn[2],
            r[2] * fn[0] + r[5] * fn[1] + r[8] * fn[2],
        )
        return Estimate(
            t_us=s.t_us,
            q_ned_from_body=q,
            omega_frd_rad_s=w,
            alpha_frd_rad_s2=alpha,
            pos_ned_m=pos,
            vel_ned_m_s=self.position.vel,
            accel_ned_m_s2=a,
            specific_force_frd_m_s2=sf,
            pos_var_ned_m2=self.position.pos_var,
            vel_var_ned_m2_s2=self.position.vel_var,
        )
