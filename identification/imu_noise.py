"""Measure the IMU's noise per axis from samples at hover (no prior knowledge).

The filters need each sensor axis' measurement noise; a datasheet figure misses what
dominates on a flying multirotor (rotor lines, frame vibration, mount), which differs per
axis (the z accelerometer carries the thrust ripple). :func:`measure_imu_noise` takes it
from a few seconds of hover, product side only, next to the airframe mode
(:mod:`dynest.identification.airframe_mode`), from the same kind of spectrum:

1. The rate from the samples' own timestamps (jitter within ``max_grid_error_s`` of a
   uniform grid allowed, :func:`~dynest.identification.airframe_mode.imu_record`); each
   of the six channels detrended and its Welch PSD taken over the sample index
   (``segment_s`` segments, Hann, half overlap).
2. Noise variance per channel: the PSD integrated from ``motion_cutoff_hz`` (below it is
   the vehicle's own motion while hovering: the autopilot holding against gusts) to
   Nyquist. When an airframe mode is given (the filters model it separately,
   :mod:`dynest.filters.resonator`), its band (``+- mode_exclusion`` half-power widths) is
   left out. The left-out bands, and the band under the motion down to 0 Hz, are filled
   with the floor: the median PSD of the kept bins near them.
3. :class:`~dynest.identification.parameters.ImuNoise`: the per-sample standard deviations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from dynest.identification.airframe_mode import imu_record
from dynest.identification.classifier import IdentificationError
from dynest.identification.parameters import AirframeMode, ImuNoise

__all__ = ["ImuNoiseConfig", "measure_imu_noise"]


@dataclass(frozen=True, slots=True)
class ImuNoiseConfig:
    motion_cutoff_hz: float = 3.0  # below: the vehicle's motion at hover, not noise
    segment_s: float = 1.0  # Welch segment
    min_duration_s: float = 2.0
    max_grid_error_s: float = 0.0015  # sample times' stray from a uniform grid (see airframe_mode)
    mode_exclusion: float = 8.0  # the airframe mode's band left out: +- this many FWHM

    def __post_init__(self) -> None:
        for name in ("motion_cutoff_hz", "segment_s", "min_duration_s", "max_grid_error_s",
                     "mode_exclusion"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")


def measure_imu_noise(
    t_us: ArrayLike,
    accel_frd_m_s2: ArrayLike,
    gyro_frd_rad_s: ArrayLike,
    mode: AirframeMode | None = None,
    config: ImuNoiseConfig = ImuNoiseConfig(),  # noqa: B008
) -> ImuNoise:
    """Per-axis noise of IMU samples ``(N,)`` / ``(N, 3)`` / ``(N, 3)`` taken at hover (see
    the module docstring); ``mode``: the airframe mode identified from the same samples,
    whose power is left out. Raises IdentificationError with the reason on bad input."""
    from scipy.signal import welch

    t, acc, gyr, rate, _ = imu_record(t_us, accel_frd_m_s2, gyro_frd_rad_s,
                                      config.min_duration_s, config.max_grid_error_s)
    fc = config.motion_cutoff_hz
    if fc >= 0.25 * rate:
        raise IdentificationError(
            f"IMU rate {rate:.0f} Hz too low for a motion cut-off of {fc:g} Hz")
    nper = min(t.size, int(round(config.segment_s * rate)))
    channels = np.column_stack([acc, gyr])  # ax, ay, az, gx, gy, gz
    f, psd = welch(channels, fs=rate, nperseg=nper, axis=0, detrend="linear")
    df = float(f[1] - f[0])
    above = f >= fc
    keep = above.copy()
    f_hi = 4.0 * fc
    if mode is not None:  # the mode's band is left out and filled with the floor
        half = config.mode_exclusion * 2.0 * mode.damping * mode.freq_hz  # x FWHM
        keep &= np.abs(f - mode.freq_hz) > half
        f_hi = max(f_hi, mode.freq_hz + 2.0 * half)
    near = keep & (f <= f_hi)
    if np.count_nonzero(near) < 3:
        raise IdentificationError("spectrum too coarse to find the noise floor")
    n_filled = np.count_nonzero(above & ~keep)
    std = []
    for c in range(6):
        floor = float(np.median(psd[near, c]))
        var = float(np.sum(psd[keep, c]) * df) + floor * (fc + n_filled * df)
        if not (math.isfinite(var) and var > 0.0):
            name = ("accel x", "accel y", "accel z", "gyro x", "gyro y", "gyro z")[c]
            raise IdentificationError(f"{name}: no noise above {fc:g} Hz (a dead channel?)")
        std.append(math.sqrt(var))
    return ImuNoise(accel_std_m_s2=(std[0], std[1], std[2]),
                    gyro_std_rad_s=(std[3], std[4], std[5]))
