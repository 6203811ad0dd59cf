"""Identify the low-frequency airframe vibration mode from IMU samples (no prior knowledge).

The paper's rate estimates show "oscillations with a frequency close to 7 Hz ... due to
amplified low frequency body vibrations" (Sec. V-B): a lightly damped structural / mount
mode inside the band of the vehicle's own motion, which a low-pass filter cannot remove
without lag and which the dynamic model does not explain. The filters model it as a
narrow-band measurement disturbance (:mod:`dynest.filters.resonator`); this module finds
its frequency, damping and level from a few seconds of IMU data, product side only, as
ArduPilot's in-flight FFT finds its notch frequency.

Method (:func:`identify_airframe_mode`):

1. The samples' own timestamps give the rate (the slope of time against sample index).
   Jittered times are fine as long as they stay within ``max_grid_error_s`` of that uniform
   grid (a stream's stamps quantised to the autopilot's loop, e.g. 400 Hz from a 1 kHz
   loop); a dropped sample or a changing rate is refused. Each gyro x/y and accelerometer
   channel is detrended and its Welch PSD taken over the sample index (``segment_s``
   segments, Hann, half overlap).
2. The channels' PSDs, each divided by its median over the search band (so the loud
   accelerometer z does not outvote the gyro), are averaged; the mode is the highest peak
   of that average in ``band_hz``. The peak must stand ``min_prominence`` times above the
   band's median, else :class:`~dynest.identification.classifier.IdentificationError`
   ("no airframe mode").
3. Frequency: the parabolic interpolation of the log-PSD around the peak bin. Damping: from
   the half-power width of the averaged peak, ``zeta = width / (2 f)``, not less than the
   resolution allows (a Hann window widens a line to about 2 bins; the damping is then an
   upper bound and flagged).
4. Level per channel: the PSD integrated over ``f +/- width_factor * width`` minus the
   floor under it (the median of the neighbouring bins), as an RMS.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dynest.identification.classifier import IdentificationError
from dynest.identification.parameters import AirframeMode

__all__ = ["AirframeModeConfig", "AirframeModeFit", "identify_airframe_mode", "imu_record"]


@dataclass(frozen=True, slots=True)
class AirframeModeConfig:
    band_hz: tuple[float, float] = (3.0, 40.0)  # where a low-frequency airframe mode lives
    segment_s: float = 2.0  # Welch segment (0.5 Hz resolution)
    min_duration_s: float = 4.0  # at least this much data
    min_prominence: float = 4.0  # peak / band median of the averaged, normalised PSD
    width_factor: float = 3.0  # level integrated over f +/- this many half-power widths
    # sample times may stray this far from a uniform grid (a stream's timestamps quantised
    # to the autopilot's loop): the spectrum is taken over the sample index; 1.5 ms keeps a
    # 40 Hz line's phase within 0.4 rad, the ~7 Hz mode's within 0.07
    max_grid_error_s: float = 0.0015

    def __post_init__(self) -> None:
        lo, hi = self.band_hz
        if not 0 < lo < hi:
            raise ValueError(f"band_hz must be 0 < lo < hi, got {self.band_hz!r}")
        for name in ("segment_s", "min_duration_s", "min_prominence", "width_factor",
                     "max_grid_error_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")


@dataclass(frozen=True, slots=True)
class AirframeModeFit:
    """The identified mode and how clearly it showed."""

    mode: AirframeMode
    prominence: float  # peak / band median of the averaged normalised PSD
    resolution_limited: bool  # the peak is as narrow as the segment allows (damping <= value)
    rate_hz: float
    duration_s: float


def imu_record(t_us: ArrayLike, accel_frd_m_s2: ArrayLike, gyro_frd_rad_s: ArrayLike,
               min_duration_s: float, max_grid_error_s: float
               ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], float,
                          float]:
    """IMU samples ``(N,)`` / ``(N, 3)`` / ``(N, 3)`` checked for a spectrum: shapes, finite
    values, strictly increasing times, at least ``min_duration_s``, and sample times within
    ``max_grid_error_s`` of a uniform grid (the least-squares line through time against sample
    index: jitter is allowed, a dropped sample or a changing rate is not);
    IdentificationError naming the problem. Returns ``(t_us, accel, gyro, rate_hz,
    duration_s)`` as float arrays, the rate from that line's slope."""
    t = np.asarray(t_us, dtype=float)
    acc = np.asarray(accel_frd_m_s2, dtype=float)
    gyr = np.asarray(gyro_frd_rad_s, dtype=float)
    if t.ndim != 1 or acc.shape != (t.size, 3) or gyr.shape != (t.size, 3):
        raise IdentificationError(
            f"need t (N,), accel (N, 3), gyro (N, 3); got {t.shape}, {acc.shape}, {gyr.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(acc)) and np.all(np.isfinite(gyr))):
        raise IdentificationError("IMU samples contain non-finite values")
    if t.size < 16:
        raise IdentificationError(f"too short: {t.size} IMU samples")
    if np.any(np.diff(t) <= 0):
        raise IdentificationError("IMU timestamps are not strictly increasing")
    duration = float(t[-1] - t[0]) * 1e-6
    if duration < min_duration_s:
        raise IdentificationError(
            f"too short: {duration:.2f} s of IMU data, need {min_duration_s:g} s")
    k = np.arange(t.size, dtype=float)
    step_us, t0 = np.polyfit(k, t, 1)
    stray = float(np.max(np.abs(t - (t0 + step_us * k)))) * 1e-6
    if stray > max_grid_error_s:
        raise IdentificationError(
            f"IMU sample times stray up to {1e3 * stray:.2f} ms from a uniform grid (dropped "
            f"samples or a changing rate; at most {1e3 * max_grid_error_s:g} ms for a spectrum)")
    return t, acc, gyr, 1e6 / step_us, duration


def identify_airframe_mode(
    t_us: ArrayLike,
    accel_frd_m_s2: ArrayLike,
    gyro_frd_rad_s: ArrayLike,
    config: AirframeModeConfig = AirframeModeConfig(),  # noqa: B008
) -> AirframeModeFit:
    """The airframe mode of IMU samples ``(N,)`` / ``(N, 3)`` / ``(N, 3)`` (see the module
    docstring); a hover or gentle flight of a few seconds is enough."""
    from scipy.signal import welch

    t, acc, gyr, rate, duration = imu_record(t_us, accel_frd_m_s2, gyro_frd_rad_s,
                                             config.min_duration_s, config.max_grid_error_s)
    lo, hi = config.band_hz
    if hi > 0.45 * rate:
        raise IdentificationError(f"IMU rate {rate:.0f} Hz too low for the band up to {hi:g} Hz")
    nper = min(t.size, int(round(config.segment_s * rate)))
    channels = np.column_stack([gyr[:, 0], gyr[:, 1], acc])  # gx, gy, ax, ay, az
    f, psd = welch(channels, fs=rate, nperseg=nper, axis=0, detrend="linear")
    df = float(f[1] - f[0])
    band = (f >= lo) & (f <= hi)
    if np.count_nonzero(band) < 8:
        raise IdentificationError("band too narrow for the spectral resolution")
    med = np.median(psd[band], axis=0)
    med[med <= 0] = np.inf  # a dead channel contributes nothing
    avg = np.mean(psd / med, axis=1)
    ab = avg[band]
    k = int(np.argmax(ab))
    floor = float(np.median(ab))
    prominence = float(ab[k] / floor) if floor > 0 else math.inf
    if not prominence >= config.min_prominence:
        raise IdentificationError(
            f"no airframe mode in {lo:g}-{hi:g} Hz (peak {prominence:.1f}x the median, "
            f"need {config.min_prominence:g}x)")
    kk = int(np.nonzero(band)[0][k])
    # frequency: parabola through the log-PSD at the peak bin and its neighbours
    freq = float(f[kk])
    if 0 < kk < f.size - 1:
        ym, y0, yp = np.log(avg[kk - 1:kk + 2])
        den = ym - 2 * y0 + yp
        if den < 0:
            freq += df * float(np.clip(0.5 * (ym - yp) / den, -0.5, 0.5))
    # half-power width (linear interpolation of the crossing on each side)
    half = 0.5 * (avg[kk] - floor) + floor

    def crossing(step: int) -> float:
        j = kk
        while 0 < j < f.size - 1 and avg[j + step] > half:
            j += step
        a, b = avg[j], avg[j + step] if 0 <= j + step < f.size else floor
        frac = 0.0 if a == b else float(np.clip((a - half) / (a - b), 0.0, 1.0))
        return float(f[j] + step * frac * df)

    width = crossing(+1) - crossing(-1)
    min_width = 2.0 * df  # a Hann window's main lobe at half power
    resolution_limited = width <= min_width
    width = max(width, min_width)
    zeta = float(np.clip(width / (2.0 * freq), 1e-3, 0.5))
    # level per channel: PSD over the peak minus the floor of its neighbourhood
    win = np.abs(f - freq) <= config.width_factor * width
    ring = (np.abs(f - freq) > config.width_factor * width) & (
        np.abs(f - freq) <= 3 * config.width_factor * width)
    rms = []
    for c in range(channels.shape[1]):
        fl = float(np.median(psd[ring, c])) if np.any(ring) else 0.0
        power = float(np.sum(np.maximum(psd[win, c] - fl, 0.0)) * df)
        rms.append(math.sqrt(power))
    mode = AirframeMode(freq_hz=freq, damping=zeta,
                        accel_rms_m_s2=(rms[2], rms[3], rms[4]),
                        gyro_rms_rad_s=(rms[0], rms[1]))
    return AirframeModeFit(mode, prominence, resolution_limited, rate, duration)
