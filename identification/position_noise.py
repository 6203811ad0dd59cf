"""Measure the position source's noise and stamp jitter from its fixes at hover.

The filters weight a position fix by its variance; a motion-capture system's figure
(0.1-1 mm) and the jitter of its stamps (a capture instant known to within a fraction of a
millisecond, which at 2 m/s is a position error of the same order) differ per installation,
and the jitter's share grows with speed. :func:`measure_position_noise` takes both from a
few seconds of hover, product side only, assuming (as a camera system does) that the fixes
are captured on a regular grid:

1. The capture grid ``t = a + k T``: fitted by least squares on the first 16 fixes, their
   indices ``k = round((t - a) / T)`` from the median step and the stamps' circular mean
   phase, then on twice as many with the indices from that fit, up to all of them
   (dropped fixes leave gaps in ``k``). The stamps' jitter is the RMS of their residual
   about the line (within ``+-T / 2`` by construction; with a jitter of a fifth of the
   period or more some stamps take a neighbour's index and the figure is approximate, on
   the high side: 0.94 ms read for 0.72 ms at 300 Hz in the simulator's family).
2. The position noise per axis from the third differences over runs of consecutive grid
   indices, ``p_{k+2} - 3 p_{k+1} + 3 p_k - p_{k-1}``: for white noise of std ``s`` their
   variance is ``20 s^2``, the hover's own motion contributes ``jerk T^3`` (negligible at a
   camera's rate: ``min_rate_hz``); robust spread / sqrt(20), and the RMS over the axes
   (the filters use one variance per fix).

Below ``min_rate_hz`` (e.g. a 10 Hz RTK-like source) the motion between fixes is not
negligible and the measurement is refused (IdentificationError), as for a record too short.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from dynest.identification.classifier import IdentificationError
from dynest.identification.parameters import PositionNoise

__all__ = ["PositionNoiseConfig", "measure_position_noise"]

_MAD = 1.4826  # std of a normal per median absolute deviation


@dataclass(frozen=True, slots=True)
class PositionNoiseConfig:
    min_rate_hz: float = 50.0  # below: the motion between fixes leaks into the differences
    min_fixes: int = 50  # third differences needed
    min_duration_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("min_rate_hz", "min_fixes", "min_duration_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")


def _robust_std(x: np.ndarray) -> float:
    return float(_MAD * np.median(np.abs(x - np.median(x))))


def measure_position_noise(t_us: ArrayLike, pos_ned_m: ArrayLike,
                           config: PositionNoiseConfig = PositionNoiseConfig()  # noqa: B008
                           ) -> PositionNoise:
    """Noise and stamp jitter of fixes ``(N,)`` stamps (us, measurement time) and ``(N, 3)``
    positions taken at hover (module docstring). Raises IdentificationError with the
    reason on bad input."""
    t = np.asarray(t_us, dtype=float).reshape(-1)
    p = np.asarray(pos_ned_m, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] != t.size:
        raise IdentificationError(f"positions must be (N, 3) with N = {t.size} stamps, "
                                  f"got shape {p.shape}")
    ok = np.isfinite(t) & np.all(np.isfinite(p), axis=1)
    t, p = t[ok], p[ok]
    if t.size < 4:
        raise IdentificationError(f"{t.size} finite fixes: too few for the position noise")
    if np.any(np.diff(t) <= 0):
        raise IdentificationError("fix stamps must be strictly increasing")
    duration = (t[-1] - t[0]) * 1e-6
    if duration < config.min_duration_s:
        raise IdentificationError(f"{duration:.2f} s of fixes: at least "
                                  f"{config.min_duration_s:g} s needed")
    period = float(np.median(np.diff(t)))
    rate = 1e6 / period
    if rate < config.min_rate_hz:
        raise IdentificationError(
            f"fixes at {rate:.1f} Hz: the motion between them hides the noise (at least "
            f"{config.min_rate_hz:g} Hz needed)")
    # the grid: the line t = a + k T fitted on the first fixes (indices from the median
    # step), then on twice as many with the indices from that fit, up to all of them
    n = min(t.size, 16)
    ph = np.exp(2j * np.pi * (t[:n] - t[0]) / period)  # the phase: a circular mean,
    a = t[0] + period * float(np.angle(np.mean(ph))) / (2.0 * np.pi)  # robust to jitter
    while True:
        k = np.round((t[:n] - a) / period).astype(np.int64)
        A = np.column_stack([np.ones(n), k.astype(float)])
        coef, *_ = np.linalg.lstsq(A, t[:n], rcond=None)
        a, period = float(coef[0]), float(coef[1])
        if n == t.size:
            break
        n = min(t.size, 2 * n)
    # a stamp jittered by about half a period can share its index with a neighbour (its
    # residual is then about +-T/2 either way); many such: no grid to speak of
    if np.count_nonzero(np.diff(k) <= 0) > 0.25 * k.size:
        raise IdentificationError("fix stamps are not on a regular capture grid")
    res = t - A @ coef  # within +-T/2 by construction: a plain std
    jitter_s = float(np.sqrt(np.mean(res * res))) * 1e-6
    # third differences over runs of four consecutive grid indices
    run = (k[3:] - k[:-3]) == 3
    d3 = p[3:] - 3.0 * p[2:-1] + 3.0 * p[1:-2] - p[:-3]
    d3 = d3[run]
    if d3.shape[0] < config.min_fixes:
        raise IdentificationError(f"{d3.shape[0]} runs of four consecutive fixes: at least "
                                  f"{config.min_fixes} needed")
    per_axis = [_robust_std(d3[:, i]) / math.sqrt(20.0) for i in range(3)]
    std = math.sqrt(sum(v * v for v in per_axis) / 3.0)
    if not (math.isfinite(std) and std > 0.0):
        raise IdentificationError("the fixes show no noise (a frozen or quantised source?)")
    return PositionNoise(std_m=std, stamp_jitter_std_s=min(jitter_s, 0.1))
