"""Steady-cycle detection and the classifier's input features.

A cycle runs between two consecutive ``-h -> +h`` switches of the relay (paper Sec. IV-B).
The oscillation is steady once ``steady_cycles`` successive cycles agree with their
predecessor in period and in amplitude (half peak-to-peak of the process output) within
the relative tolerances. The last of those cycles is extracted and normalised:

* process output: centred by ``(max + min) / 2`` and divided by ``a = (max - min) / 2``;
* relay output: divided by ``h``;

then resampled (linear interpolation) to ``rate_hz`` and zero-padded at the front to
``length`` samples (the original DNN-MRFT input), or, with ``per_cycle``, resampled to exactly
``length`` samples over the one cycle (a time-scale-free input: the key-process sets are
classes of time-scale-free shapes, and the time scale comes from the measured period).
:func:`coherent_average` makes one input of several steady cycles' (noise down by
``sqrt(N)``), which is what the identification classifies. :func:`remove_drift` takes a
linear drift out of one cycle (a periodic cycle ends where it started; a slow disturbance
such as a gust adds a ramp that would otherwise read as shape).
Every malformed input (too short, non-periodic, saturated, NaN) raises :class:`CycleError`,
an :class:`~dynest.companion.errors.InputError`, whose message says which.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dynest.companion.errors import InputError

__all__ = [
    "CycleConfig",
    "CycleError",
    "SteadyCycle",
    "coherent_average",
    "detect_steady_cycle",
    "held_stream_config",
    "network_input",
    "stream_rate_hz",
    "remove_drift",
    "up_switches",
]


class CycleError(InputError):
    """The recorded relay oscillation cannot give a steady cycle (the message says why)."""


@dataclass(frozen=True, slots=True)
class CycleConfig:
    """Steadiness and feature settings; buildable by ``from_mapping``."""

    steady_cycles: int = 3  # successive cycles that must agree with their predecessor
    period_tolerance: float = 0.02  # relative
    amplitude_tolerance: float = 0.05  # relative
    skip_cycles: int = 1  # start-up cycles never counted as steady
    rate_hz: float = 1000.0  # network input rate
    length: int = 2000  # network input length (samples per channel)
    saturation_fraction: float = 0.05  # share of a cycle pinned at max or min = saturated
    per_cycle: bool = False  # True: `length` samples over exactly one cycle, no padding

    def __post_init__(self) -> None:
        if self.steady_cycles < 1 or self.skip_cycles < 0 or self.length < 2:
            raise ValueError("steady_cycles >= 1, skip_cycles >= 0 and length >= 2 required")
        for name in ("period_tolerance", "amplitude_tolerance", "rate_hz", "saturation_fraction"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class SteadyCycle:
    """Where and how fast the oscillation became steady, and the cycle itself."""

    start: int  # sample index of the cycle's -h -> +h switch
    stop: int  # index of the next -h -> +h switch (exclusive end)
    period_s: float
    amplitude: float  # half peak-to-peak of the process output
    centre: float  # (max + min) / 2
    cycles_to_steady: int  # complete cycles recorded up to and including the extracted one
    seconds_to_steady: float  # from the first sample to the end of the extracted cycle
    periods_s: NDArray[np.float64]  # every complete cycle
    amplitudes: NDArray[np.float64]

    @property
    def frequency_rad_s(self) -> float:
        return 2 * np.pi / self.period_s


def held_stream_config(cfg: CycleConfig, stream_rate_hz: float | None, period_s: float
                       ) -> CycleConfig:
    """The steadiness tolerances for an output streamed at ``stream_rate_hz`` and held on
    the relay's grid. The relay sees a crossing up to one stream sample late, so each of a
    cycle's two switches moves by up to ``1 / rate``: the period by up to ``q = 2 / (rate
    period)`` of itself, and the amplitude of a loop that is about a double integrator at
    its oscillation (the integrator, the drag pole far below) by about ``2 q``. Both
    tolerances are widened by that; unchanged for a stream at the grid's rate. Measured:
    small_1kg's loopback pitch relay on its 250 Hz attitude, calm air, period 0.17 s:
    periods on the 4 ms sample grid (168-184 ms), amplitudes 0.86-1.19 of their median,
    longer cycles larger; ``q`` 0.047."""
    if (stream_rate_hz is None or not np.isfinite(stream_rate_hz) or stream_rate_hz <= 0
            or stream_rate_hz >= cfg.rate_hz * (1.0 - 1e-6) or not period_s > 0):
        return cfg
    q = 2.0 / (float(stream_rate_hz) * float(period_s))
    return replace(cfg, period_tolerance=cfg.period_tolerance + q,
                   amplitude_tolerance=cfg.amplitude_tolerance + 2.0 * q)


def stream_rate_hz(stamps_us: ArrayLike) -> float | None:
    """A stream's rate from its sample stamps (us): the median interval's inverse; ``None``
    with fewer than 8 samples."""
    t = np.asarray(stamps_us, dtype=float)
    if t.ndim != 1 or t.size < 8:
        return None
    dt = np.diff(t)
    dt = dt[dt > 0]
    if dt.size < 4:
        return None
    return float(1e6 / np.median(dt))


def up_switches(sign: ArrayLike) -> NDArray[np.int64]:
    """Indices ``k`` where the relay went from ``-h`` (k-1) to ``+h`` (k)."""
    s = np.asarray(sign)
    return np.nonzero((s[1:] > 0) & (s[:-1] < 0))[0] + 1


def _check(y: NDArray[np.float64], sign: NDArray, dt_s: float) -> None:
    if y.ndim != 1 or sign.shape != y.shape:
        raise CycleError(f"y and sign must be 1-D of equal length, got {y.shape} and {sign.shape}")
    if not dt_s > 0:
        raise CycleError(f"dt_s must be > 0, got {dt_s!r}")
    if not np.all(np.isfinite(y)):
        raise CycleError(f"process output has {int(np.sum(~np.isfinite(y)))} non-finite samples")


def detect_steady_cycle(y: ArrayLike, sign: ArrayLike, dt_s: float,
                        config: CycleConfig = CycleConfig()) -> SteadyCycle:  # noqa: B008
    """First steady cycle of a recorded MRFT run (process output ``y``, relay sign +/-1)."""
    y = np.asarray(y, dtype=float)
    sign = np.asarray(sign)
    _check(y, sign, dt_s)
    up = up_switches(sign)
    n_cycles = len(up) - 1
    need = config.skip_cycles + config.steady_cycles + 1
    if n_cycles < need:
        raise CycleError(f"too short: {max(n_cycles, 0)} complete relay cycles, need {need}")
    periods = np.diff(up) * dt_s
    amps = np.empty(n_cycles)
    for i in range(n_cycles):
        seg = y[up[i]:up[i + 1]]
        amps[i] = 0.5 * (seg.max() - seg.min())
    if np.any(amps <= 0):
        raise CycleError("process output is constant over a cycle")
    p_ok = np.abs(np.diff(periods)) <= config.period_tolerance * periods[1:]
    a_ok = np.abs(np.diff(amps)) <= config.amplitude_tolerance * amps[1:]
    ok = p_ok & a_ok  # ok[i]: cycle i+1 agrees with cycle i
    run = 0
    found = -1
    for i in range(config.skip_cycles, len(ok)):
        run = run + 1 if ok[i] else 0
        if run >= config.steady_cycles:
            found = i + 1
            break
    if found < 0:
        spread = float(np.max(np.abs(np.diff(periods[config.skip_cycles:])) / periods[-1]))
        raise CycleError(f"not periodic: no {config.steady_cycles} successive cycles agree "
                         f"within {config.period_tolerance:.0%} in period and "
                         f"{config.amplitude_tolerance:.0%} in amplitude over {n_cycles} cycles "
                         f"(period spread up to {spread:.0%})")
    start, stop = int(up[found]), int(up[found + 1])
    seg = y[start:stop]
    pinned = max(np.sum(seg >= seg.max()), np.sum(seg <= seg.min()))
    if pinned > max(2, config.saturation_fraction * seg.size):
        raise CycleError(f"saturated: {int(pinned)} of {seg.size} samples of the steady cycle "
                         "sit at its extreme value")
    return SteadyCycle(
        start=start, stop=stop, period_s=float(periods[found]), amplitude=float(amps[found]),
        centre=float(0.5 * (seg.max() + seg.min())), cycles_to_steady=found + 1,
        seconds_to_steady=float(stop * dt_s), periods_s=periods, amplitudes=amps,
    )


def network_input(y: ArrayLike, u: ArrayLike, dt_s: float, cycle: SteadyCycle, h: float,
                  config: CycleConfig = CycleConfig()) -> NDArray[np.float64]:  # noqa: B008
    """Normalised, resampled, front-zero-padded features, shape ``(2, length)``.

    Row 0 the process output, row 1 the relay output, as the classifier consumes them.
    With ``config.per_cycle`` the cycle fills all ``length`` samples (``rate_hz`` unused).
    """
    y = np.asarray(y, dtype=float)[cycle.start:cycle.stop]
    u = np.asarray(u, dtype=float)[cycle.start:cycle.stop]
    if not (np.all(np.isfinite(y)) and np.all(np.isfinite(u))):
        raise CycleError("non-finite samples in the cycle")
    if not h > 0:
        raise CycleError(f"h must be > 0, got {h!r}")
    if config.per_cycle:
        n = config.length
        step_s = cycle.period_s / n
    else:
        n = int(round(cycle.period_s * config.rate_hz))
        step_s = 1.0 / config.rate_hz
    if n > config.length:
        raise CycleError(f"cycle of {cycle.period_s:.3f} s needs {n} samples at "
                         f"{config.rate_hz:g} Hz, more than the network input ({config.length})")
    if n < 2:
        raise CycleError(f"cycle of {cycle.period_s:.4f} s is shorter than two input samples")
    t_src = np.arange(y.size) * dt_s
    t_dst = np.arange(n) * step_s
    out = np.zeros((2, config.length))
    out[0, -n:] = (np.interp(t_dst, t_src, y) - cycle.centre) / cycle.amplitude
    # the relay is piecewise constant: take the held value, no interpolation across a switch
    idx = np.minimum((t_dst / dt_s + 1e-9).astype(int), u.size - 1)
    out[1, -n:] = u[idx] / h
    return out


def remove_drift(y: ArrayLike, cycle: SteadyCycle,
                 samples: int = 2) -> tuple[NDArray[np.float64], SteadyCycle]:
    """``y`` with the cycle's linear drift removed, and the cycle with its centre and
    amplitude taken again on the corrected samples.

    A steady cycle is periodic: the output at its closing ``-h -> +h`` switch equals the one at
    its opening switch. The difference (each the mean over ``+/- samples`` around the switch,
    against output noise) is drift from a slow disturbance; the ramp from 0 at ``start`` to
    that difference at ``stop`` is subtracted over the cycle (only the cycle's samples change;
    the copy is the full length so the cycle's indices stay valid)."""
    y = np.array(y, dtype=float)
    a, b = cycle.start, cycle.stop
    if not 0 <= a < b <= y.size or samples < 0:
        raise CycleError(f"cycle [{a}, {b}) outside the record of {y.size} samples")
    lo = float(np.mean(y[max(0, a - samples):a + samples + 1]))
    hi = float(np.mean(y[max(0, b - samples):min(y.size, b + samples + 1)]))
    y[a:b] -= (hi - lo) * np.arange(b - a) / (b - a)
    seg = y[a:b]
    amp = 0.5 * float(seg.max() - seg.min())
    if not amp > 0:
        raise CycleError("process output is constant over a cycle")
    return y, replace(cycle, amplitude=amp, centre=float(0.5 * (seg.max() + seg.min())))


def coherent_average(x: ArrayLike) -> NDArray[np.float64]:
    """One network input from several per-cycle ones ``(N, 2, L)``: their mean, with the
    process output row normalised again (centred, over its half peak-to-peak) and the relay
    row made two-level again (the cycles' mean high and low levels, split at their middle).

    Each cycle is resampled over its own period, so the mean is a coherent average: white
    output noise drops by ``sqrt(N)`` while the shape stays; the relay's switch inside the
    cycle, which jitters by a sample or two, would otherwise be smeared over several input
    samples (a shape the network never saw)."""
    x = np.asarray(x, dtype=float)
    if x.ndim != 3 or x.shape[0] < 1 or x.shape[1] != 2:
        raise CycleError(f"need per-cycle inputs of shape (N, 2, L), got {x.shape}")
    m = x.mean(axis=0)
    lo0, hi0 = float(m[0].min()), float(m[0].max())
    if not hi0 > lo0:
        raise CycleError("the averaged process output is constant")
    out = np.empty_like(m)
    out[0] = (m[0] - 0.5 * (hi0 + lo0)) / (0.5 * (hi0 - lo0))
    hi, lo = float(x[:, 1].max(axis=1).mean()), float(x[:, 1].min(axis=1).mean())
    out[1] = np.where(m[1] > 0.5 * (hi + lo), hi, lo)
    return out
