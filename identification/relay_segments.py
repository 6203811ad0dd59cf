"""Relay-like segments found in recorded data (no markers), as records the product's
identification takes: for logs of a relay test that dynest did not run (``dynest identify``).

A relay segment of one loop (roll, pitch: the differential command of the mixer; altitude:
the collective; all from the motor outputs) is where its input switches between two levels
and its output oscillates around its mean at the switching period:

1. the input on the classifier's grid (``rate_hz``, sample-and-hold of the newest sample,
   as the in-flight experiment's fixed-rate relay); switches are steps above
   ``jump_sigmas`` robust standard deviations of the grid's increments (at least
   ``min_jump``), steps within ``merge_ticks`` merged;
2. a run: switches of alternating sign whose sizes stay within ``level_tolerance`` of the
   run's median (``2 h``; a bias compensation moves the levels by less), at most
   ``max_half_period_s`` apart, the input flat between them (peak-to-peak at most
   ``flat_fraction`` of the step), with at least ``min_cycles`` complete cycles;
3. the output on the same grid, its drift removed (a centred moving mean over one period):
   an oscillation with one cycle per relay cycle (two zero crossings, within 30 %) and an
   amplitude above ``min_snr`` times its noise;
4. the relay's ``beta`` estimated from the switching points (paper eq.
   ``eq_mrft_algorithm``: a switch to ``+h`` at ``e = -beta e_min``, to ``-h`` at
   ``e = -beta e_max``, ``e = r - y``); the classifier is trained at one ``beta`` only, so a
   run whose estimate differs by more than ``beta_tolerance`` is refused with the numbers.

:func:`record_from_run` turns a run into an
:class:`~dynest.identification.experiment.ExperimentRecord` (relay settings: the
classifier's manifest, with the run's ``h`` and peak band) for
:func:`~dynest.identification.plan.identify_record`. Pure numpy; no I/O.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from dynest.identification.experiment import LOOP_SIGN, ExperimentRecord

__all__ = ["DetectConfig", "RelayRun", "on_grid", "align_switches", "find_relay_runs",
           "check_output", "record_from_run", "DATA_LOOPS"]

#: loops the data route can see: the relay's input in the motor outputs
DATA_LOOPS = ("altitude", "roll", "pitch")


@dataclass(frozen=True, slots=True)
class DetectConfig:
    """Thresholds of the detection (module docstring)."""

    min_cycles: int = 6
    jump_sigmas: float = 8.0
    min_jump: float = 0.01  # input units (normalised command)
    merge_ticks: int = 3
    level_tolerance: float = 0.3
    flat_fraction: float = 0.5
    max_half_period_s: float = 2.0
    min_snr: float = 3.0
    beta_tolerance: float = 0.15


@dataclass(frozen=True, slots=True)
class RelayRun:
    """One relay-like run on the grid ``t0_us + k dt``: ticks ``i0`` (the tick before the
    first up-switch) to
    ``i1`` (the last up-switch, so that the run holds whole cycles); ``h`` half the median
    step; ``trim`` the median of the levels' midpoints; ``cycles`` complete cycles (up-switch
    to up-switch of the input)."""

    i0: int
    i1: int
    h: float
    trim: float
    switches: int
    cycles: int
    period_s: float


def on_grid(t_us: NDArray, v: NDArray, ticks_us: NDArray, *, ahead: bool = False) -> NDArray:
    """``v`` (stamps ``t_us``, non-decreasing) at ``ticks_us``: the newest sample at or
    before each tick (NaN before the first); ``ahead``: the first sample at or after each
    tick (NaN past the last), as the in-flight experiment fills its grid (a sample stamped
    ``t`` sets every tick up to ``t`` not set yet)."""
    if ahead:
        idx = np.searchsorted(t_us, ticks_us, side="left")
        out = np.where(idx < len(t_us), v[np.clip(idx, 0, len(t_us) - 1)], np.nan)
    else:
        idx = np.searchsorted(t_us, ticks_us, side="right") - 1
        out = np.where(idx >= 0, v[np.clip(idx, 0, None)], np.nan)
    return out.astype(float)


def align_switches(sign: NDArray, ticks_us: NDArray, t_out_us: NDArray) -> NDArray:
    """The relay's sign with each switch moved to where a relay on the experiment's grid
    made it: the switch seen in the input at tick ``t`` was decided on the newest output
    sample at or before ``t``, which sets the grid ticks after the sample before it; the
    switch is put on the first of those (a transport delay between the output sample and
    the input longer than one output interval is not known, and not removed)."""
    out = np.array(sign, dtype=np.int8)
    sw = np.flatnonzero(np.diff(out) != 0) + 1
    if sw.size == 0 or len(t_out_us) < 2:
        return out
    j = np.searchsorted(t_out_us, ticks_us[sw], side="right") - 1
    prev = t_out_us[np.clip(j - 1, 0, None)]
    new = np.searchsorted(ticks_us, prev, side="right")
    new = np.where(j >= 1, new, sw)
    new = np.minimum(np.maximum.accumulate(np.maximum(new, 1)), sw)  # in order, never later
    res = np.empty_like(out)
    res[:new[0]] = out[0]
    for k, a in enumerate(new):
        b = new[k + 1] if k + 1 < len(new) else out.size
        res[a:b] = out[sw[k]]
    return res


def _switches(u: NDArray, cfg: DetectConfig) -> tuple[NDArray, NDArray]:
    """Indices (the tick after the step) and sizes of the input's steps."""
    du = np.diff(u)
    ok = np.isfinite(du)
    if not ok.any():
        return np.zeros(0, dtype=int), np.zeros(0)
    d = du[ok]
    sigma = 1.4826 * float(np.median(np.abs(d - np.median(d))))
    thr = max(cfg.jump_sigmas * sigma, cfg.min_jump)
    big = np.flatnonzero(ok & (np.abs(np.nan_to_num(du)) > thr))
    idx: list[int] = []
    size: list[float] = []
    for k in big:
        if idx and k - idx[-1] < cfg.merge_ticks and np.sign(du[k]) == np.sign(size[-1]):
            size[-1] += float(du[k])
            idx[-1] = int(k) + 1
            continue
        idx.append(int(k) + 1)
        size.append(float(du[k]))
    return np.asarray(idx, dtype=int), np.asarray(size)


def find_relay_runs(u: NDArray, dt_s: float, cfg: DetectConfig = DetectConfig()  # noqa: B008
                    ) -> list[RelayRun]:
    """The relay-like runs of input ``u`` on a grid of ``dt_s`` (module docstring, 1-2)."""
    u = np.asarray(u, dtype=float)
    idx, size = _switches(u, cfg)
    runs: list[RelayRun] = []
    max_gap = int(cfg.max_half_period_s / dt_s)
    start = 0
    n = len(idx)
    while start < n - 1:
        end = start + 1
        while end < n:
            a, b = end - 1, end
            if np.sign(size[a]) == np.sign(size[b]) or not 2 <= idx[b] - idx[a] <= max_gap:
                break
            ref = float(np.median(np.abs(size[start:end + 1])))
            if abs(abs(size[b]) / ref - 1) > cfg.level_tolerance:
                break
            seg = u[idx[a]:max(idx[a] + 1, idx[b] - 1)]
            if seg.size and float(np.ptp(seg)) > cfg.flat_fraction * abs(size[b]):
                break
            end += 1
        run = _make_run(u, idx[start:end], size[start:end], dt_s, cfg)
        if run is not None:
            runs.append(run)
            start = end
        else:
            start += 1
    return runs


def _make_run(u: NDArray, idx: NDArray, size: NDArray, dt_s: float,
              cfg: DetectConfig) -> RelayRun | None:
    if len(idx) < 2 * cfg.min_cycles + 1:
        return None
    h = 0.5 * float(np.median(np.abs(size)))
    mids = [0.5 * (u[k - 1] + u[k]) for k in idx]
    trim = float(np.median(mids))
    # up-switches in the input's own direction; the loop sign is applied by the caller
    ups = idx[size > 0]
    if len(ups) < cfg.min_cycles + 1:
        return None
    # from the -h sample before the first up-switch (as the experiment's window), whole
    # cycles to the last up-switch
    i0, i1 = int(ups[0]) - 1, int(ups[-1])
    period = float(np.median(np.diff(ups))) * dt_s
    return RelayRun(i0, i1, h, trim, int(len(idx)), int(len(ups) - 1), period)


def _moving_mean(y: NDArray, w: int) -> NDArray:
    w = max(1, int(w))
    if y.size <= w:
        return np.full_like(y, float(np.mean(y)))
    c = np.cumsum(np.concatenate([[0.0], y]))
    m = (c[w:] - c[:-w]) / w
    pad_l = (y.size - m.size) // 2
    pad_r = y.size - m.size - pad_l
    return np.concatenate([np.full(pad_l, m[0]), m, np.full(pad_r, m[-1])])


def check_output(y: NDArray, sign: NDArray, run: RelayRun, dt_s: float,
                 cfg: DetectConfig = DetectConfig()  # noqa: B008
                 ) -> tuple[NDArray | None, float, str]:
    """Step 3-4: ``(y minus its drift, beta estimate, '')`` or ``(None, nan, reason)``.
    ``y`` and ``sign`` (+/-1, the relay in the loop's positive-gain sense) over the run."""
    if y.size < 10 or not np.all(np.isfinite(y)):
        return None, math.nan, "the output stream does not cover the relay run"
    w = int(round(run.period_s / dt_s))
    yd = y - _moving_mean(y, w)
    noise = float(np.std(np.diff(y))) / math.sqrt(2)
    amp = 0.5 * float(np.median([np.ptp(yd[k:k + w]) for k in range(0, yd.size - w + 1, w)]
                                or [np.ptp(yd)]))
    if not amp > cfg.min_snr * max(noise, 1e-12):
        return None, math.nan, (f"the output does not oscillate with the relay (half "
                                f"peak-to-peak {amp:.3g} vs noise {noise:.3g})")
    s = np.sign(yd)
    crossings = int(np.sum(s[1:] * s[:-1] < 0))
    want = 2 * run.cycles
    if not 0.7 * want <= crossings <= 1.3 * want + 2:
        return None, math.nan, (f"the output crosses its mean {crossings} times over "
                                f"{run.cycles} relay cycles (a relay oscillation: about "
                                f"{want})")
    # beta from the switching points: e = -yd; up at e = -beta e_min, down at -beta e_max
    e = -yd
    sw = np.flatnonzero(np.diff(sign) != 0) + 1
    betas = []
    for a, b in zip(sw[:-1], sw[1:], strict=False):
        seg = e[a:b]
        if seg.size < 3:
            continue
        if sign[b] > 0:  # up-switch at b: extremum e_min since the last down-switch
            em = float(np.min(seg))
            if em < 0:
                betas.append(float(e[b]) / -em)
        else:
            em = float(np.max(seg))
            if em > 0:
                betas.append(-float(e[b]) / em)
    if len(betas) < 4:
        return None, math.nan, "too few relay switches to estimate the relay's beta"
    return yd, float(np.median(betas)), ""


def record_from_run(loop: str, run: RelayRun, ticks_us: NDArray, y: NDArray, u: NDArray,
                    relay, dt_s: float, *, beta: float, sign: NDArray | None = None,
                    series: dict[str, NDArray] | None = None,
                    peak_band_fraction: float = 0.1) -> ExperimentRecord:
    """The run as the in-flight experiment would have recorded it (``y``: the output minus
    its drift, ``u`` the input as applied, both over the run's ticks). ``relay``: the
    classifier's relay settings, given the run's ``h``, ``beta`` (the classifier's: a run
    refused when its estimate differs) and the peak band from the amplitude. ``series``:
    the raw ``output``, ``command`` and ``gyro`` streams over the run (the refinement's);
    ``sign``: the relay's state (default: the input's side of the trim), each half cycle's
    input its median level."""
    sgn = LOOP_SIGN[loop]
    ur = sgn * (u - run.trim)  # relay output as applied, before trim and loop sign
    sign = (np.where(ur >= 0, 1, -1) if sign is None else np.asarray(sign)).astype(np.int8)
    # a relay's output is one level per half cycle: the recorded input's quantisation and
    # noise (PWM steps of the motor outputs) replaced by the level's median
    cuts = np.concatenate([[0], np.flatnonzero(np.diff(sign) != 0) + 1, [sign.size]])
    ur = ur.copy()
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        ur[a:b] = float(np.median(ur[a:b]))
    w = max(1, int(round(run.period_s / dt_s)))
    amp = 0.5 * float(np.median([np.ptp(y[k:k + w]) for k in range(0, y.size - w + 1, w)]
                                or [np.ptp(y)]))
    rc = dataclasses.replace(relay, beta=beta, h=float(run.h),
                             peak_noise_band=peak_band_fraction * amp)
    s = series or {}
    t0 = int(ticks_us[0])
    return ExperimentRecord(
        loop=loop, y=np.asarray(y, dtype=float), u=ur, sign=sign, dt_s=dt_s, relay=rc,
        loop_sign=sgn, trim=run.trim, reference=0.0, t_start_us=t0, cycles=run.cycles,
        steady_cycle=None, excite_s=y.size * dt_s, settle_s=0.0, max_excursion={},
        window_start=0, injection="actuator",
        output_series=s.get("output", np.zeros((0, 2))),
        command_series=s.get("command", np.zeros((0, 4))),
        gyro_series=s.get("gyro", np.zeros((0, 4))))
