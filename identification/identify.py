"""Identify one SOIPTD loop from a recorded MRFT run: class, time scale, exact gain, PD.

:func:`identify_loop` (or :func:`identify_trace` on a simulated
:class:`~dynest.identification.relay.MrftTrace`):

1. **Checks.** ``y`` / ``u`` finite, 1-D, of one length; the relay's ``beta`` is the
   classifier's (its classes are distinguished at that ``beta``); the sample rate within
   ``rate_tolerance`` of the training rate. Steady cycles:
   :func:`~dynest.identification.cycles.detect_steady_cycle` with the manifest's settings,
   then the following complete cycles while they stay within the period and amplitude
   tolerances of the first (at most ``max_cycles``, at least ``min_cycles``); a measured
   period outside the box's range of MRFT periods is refused at once (step 4). Each
   steady cycle's linear drift is taken out (``remove_drift``: a periodic cycle ends where it
   started, a slow disturbance such as a gust adds a ramp that would read as shape); its
   amplitude and features are those of the corrected cycle, and the class model's simulated
   cycles (steps 4-6) are corrected alike.
2. **Noise.** The output noise (2 sigma over the amplitude, from the robust spread of the
   second differences) must stay within ``noise_factor`` times the training data's largest
   (the manifest's ``noise_max``): far above it the shapes cannot be classified.
3. **Classification.** The steady cycles' network inputs (each resampled over its own
   period) are averaged coherently (:func:`~dynest.identification.cycles.coherent_average`:
   white noise drops by ``sqrt(N)``, the shape stays) and the average is classified
   (``decision="average"``, default); ``decision="product"`` multiplies the cycles'
   probabilities instead. Measured on ``dynest bench identification`` (500 random box
   processes, 2 sigma = 2 % noise, seeds 0 / 1), the averaged cycle's class is within
   ``J <= 1.10`` for 95.8 / 96.8 % of the runs, the product's (up to 12 cycles) for
   92.0 / 95.0 %, a single cycle's for 80 %: the network classifies a clean cycle far
   better than a noisy one, and the noisy cycles of one run share their error (their
   product is confidently wrong). Every cycle is also classified on its own: the
   classes per cycle, the share of successive pairs that are equal or near-equivalent
   (``agreement``, ``J <= j_max`` between the two keys, from the manifest) and the product
   are provenance; ``min_agreement > 0`` makes agreement a refusal rule again. A run is
   refused as ambiguous only when the classes *not* near-equivalent to the most probable one
   hold ``max_conflict`` (half) of the decision's probability or more (``conflict``).
   Choosing among the top classes by how well each class model, simulated under the same
   relay, reproduces the measured normalised cycle does *not* work on random box processes:
   their shapes differ from every key's by more than the keys differ from each other (RMS
   0.02-0.04 of the normalised cycle; the best-fitting key was within ``J <= 1.10`` in under
   10 % of 200 bench runs), because ``J``-equivalence is not shape similarity. So the fit
   is a validation step (below), not a selector.
4. **Time scale.** A class is a shape (ratios ``T1/T2``, ``tau/T2``); its representative's
   time constants are multiplied by ``s`` so that its MRFT period, simulated under the same
   relay, equals the measured period. Harmonic balance gives the start; the unit-gain model
   is simulated at ``s (1 -/+ scan_spread)`` in one batch, ``log T`` and ``log a`` are
   regressed on ``log s`` over every simulated cycle (a sampled relay with peak
   confirmation jitters by a few % from cycle to cycle, so single cycles are not enough),
   then once more at ``s (1 -/+ fine_spread)`` around the interpolated scale. A measured
   period outside the box's range of MRFT periods (its fastest and slowest corners, widened
   by ``box_margin``) is refused at once; ``s`` is clipped to the same range, so a process
   just outside it fails the period check.
5. **Exact gain.** The classified, time-scaled *unit-gain* model under the same relay (same
   ``h``, ``beta``, peak confirmation and hold-off, sampling, input bias and bias
   compensation; the peak band and error envelope divided by the gain, since the relay sees
   ``K`` times the unit model's error) gives the amplitude ``a_sim`` (interpolated at the
   matched period); ``K = a_measured / a_sim`` with ``a`` the mean half peak-to-peak
   (``gain="amplitude"``, default), or with the measured amplitude taken as the
   least-squares scale of the simulated normalised cycle onto each measured one
   (``gain="fit"``: output noise averages out instead of adding to the peaks, about +1 % at
   2 sigma = 2 %). The band depends on ``K``: the first stage uses the describing-function
   ``K`` (off by 5-20 % on these plants; kept in the provenance for comparison), the
   second the first stage's, a third only if ``K`` still moved by more than
   ``gain_settle``.
6. **Fit checks.** The model must reproduce the measured period within
   ``period_tolerance`` (the regression's period at the chosen scale, or the clipped one's)
   and the normalised cycle shape within ``shape_tolerance`` (RMS of the cycles' mean
   process-output row against the class's, beyond what a held output stream's staircase
   explains: the row's RMS slope times the held samples' RMS age over the mean,
   ``sqrt(1/4 + 1/(12 n)) / fs``). When the most
   probable class fails, the next ones (at most
   ``fallback_classes``, each with at least ``fallback_probability``) are fitted in turn; the
   first that passes is identified (``provenance.candidates`` lists those tried). When none
   passes, or on any refusal above, an
   :class:`~dynest.identification.classifier.IdentificationError` (an ``InputError``) says
   why; no parameters are returned.

What is and is not pinned down: the class fixes the shape only up to ``J <= 1.10``, so the
model's gain at the oscillation frequency is exact (a few 0.1 %), ``K / T_drag`` roughly
(within tens of %), but ``K`` and ``T_drag`` separately only as well as the class shape
matches (on random box processes ``T_drag`` can be off by several times; ``J`` does not see
it because at the MRFT frequency the slow pole acts as an integrator).

Output: :class:`IdentifiedLoop` with the :class:`~dynest.identification.parameters.SoiptdModel`
(``T_prop`` the faster pole), the class's optimal PD on the identified model, and provenance;
:meth:`IdentifiedLoop.to_mapping` is plain YAML. ``K > 0`` always: a loop with negative gain is
run with the relay sign flipped by the caller (``identification.processes`` convention).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dynest.identification.classifier import Classifier, IdentificationError
from dynest.identification.cycles import (
    CycleError,
    SteadyCycle,
    coherent_average,
    detect_steady_cycle,
    held_stream_config,
    remove_drift,
    up_switches,
)
from dynest.identification.parameters import SoiptdModel
from dynest.identification.processes import RateLoopModel, SoiptdBatch, mrft_point
from dynest.identification.relay import MrftConfig, MrftTrace, simulate_mrft

__all__ = [
    "IdentificationError",
    "IdentifyConfig",
    "PdController",
    "Provenance",
    "IdentifiedLoop",
    "identify_loop",
    "identify_trace",
    "default_classifier",
    "steady_cycle_run",
    "sign_from_relay_output",
]


@dataclass(frozen=True, slots=True)
class IdentifyConfig:
    """Acceptance and search settings of :func:`identify_loop`."""

    min_cycles: int = 2  # steady cycles needed (agreement needs two)
    max_cycles: int = 12  # steady cycles classified at most
    # share of successive cycle pairs that must agree; 0: agreement is provenance only (a
    # run's cycles are not independent draws, so one outlying cycle says little)
    min_agreement: float = 0.0
    # "average": classify the coherent average of the steady cycles (noise / sqrt(N));
    # "product": the cycles' probabilities multiplied (tempered: geometric mean)
    decision: str = "average"
    # refuse when the classes not near-equivalent to the most probable one hold at least
    # this share of the decision's probability (evidence truly ambiguous)
    max_conflict: float = 0.5
    fallback_classes: int = 2  # further candidates fitted when the first fails the checks
    fallback_probability: float = 0.05  # ... if their decision probability reaches it
    # refuse when the output noise (2 sigma, fraction of the amplitude) exceeds this many
    # times the training data's largest (manifest ``training_ranges.noise_max``)
    noise_factor: float = 5.0
    period_tolerance: float = 0.05  # |simulated / measured period - 1| accepted
    # RMS of the normalised output row, simulated vs measured: in-box runs at the training
    # noise (2 sigma = 2 % of the amplitude) reach 0.035, a 2nd harmonic of 5 % about 0.05
    shape_tolerance: float = 0.05
    rate_tolerance: float = 0.1  # sample rate vs the training rate, relative
    box_margin: float = 1.25  # MRFT period within the box's, widened by this factor
    sim_cycles: int = 4  # steady cycles of the simulated model averaged
    scan_spread: float = 0.1  # first batch: harmonic-balance scale x (1 -/+ this)
    fine_spread: float = 0.015  # then around the interpolated scale
    gain_settle: float = 0.01  # stop when the gain moved less (the peak band ~ 1/K)
    gain: str = "amplitude"  # "amplitude" (a_meas / a_sim) | "fit" (least squares on the cycle)
    # take each steady cycle's linear drift out before its features and amplitude (a slow
    # disturbance, e.g. a gust, adds a ramp); the ramp is from the output around the cycle's
    # two -h -> +h switches, each averaged over +/- drift_samples (cycles.remove_drift)
    remove_drift: bool = True
    drift_samples: int = 2

    def __post_init__(self) -> None:
        if not 2 <= self.min_cycles <= self.max_cycles:
            raise ValueError("need 2 <= min_cycles <= max_cycles")
        if not 0 <= self.min_agreement <= 1:
            raise ValueError("min_agreement must be in [0, 1]")
        if not 0 < self.max_conflict <= 1 or not 0 <= self.fallback_probability <= 1:
            raise ValueError("need 0 < max_conflict <= 1 and 0 <= fallback_probability <= 1")
        if self.decision not in ("average", "product"):
            raise ValueError(f"decision must be 'average' or 'product', got {self.decision!r}")
        if self.fallback_classes < 0:
            raise ValueError("fallback_classes must be >= 0")
        if not self.noise_factor > 0:
            raise ValueError("noise_factor must be > 0")
        for name in ("period_tolerance", "shape_tolerance", "rate_tolerance"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        if not self.box_margin >= 1:
            raise ValueError("box_margin must be >= 1")
        if self.gain not in ("amplitude", "fit"):
            raise ValueError(f"gain must be 'amplitude' or 'fit', got {self.gain!r}")
        if self.drift_samples < 0:
            raise ValueError("drift_samples must be >= 0")
        if not 0 < self.fine_spread <= self.scan_spread < 0.5 or self.sim_cycles < 1:
            raise ValueError("need 0 < fine_spread <= scan_spread < 0.5 and sim_cycles >= 1")


@dataclass(frozen=True, slots=True)
class PdController:
    """The class's optimal PD on the identified model (derivative on the measurement):
    ``u = Kc (r - y) - Kc Td dy/dt``, in the loop's physical units."""

    kc: float
    td_s: float
    kc_n: float  # normalised at the identified model's distinguishing MRFT
    td_n: float
    beta: float  # of the MRFT tuning rule behind it
    phase_margin_deg: float


@dataclass(frozen=True, slots=True)
class Provenance:
    """Where an identified model came from and how well it fits."""

    classifier: str  # manifest the classes came from
    class_index: int
    probabilities: tuple[float, ...]  # the decision's: coherent average (or geometric mean)
    cycle_product: tuple[float, ...]  # normalised product of the per-cycle probabilities
    cycle_classes: tuple[int, ...]  # argmax per steady cycle
    agreement: float  # share of successive cycle pairs with equal / near-equivalent classes
    # probability of the classes not near-equivalent to the identified one (decision's)
    conflict: float
    candidates: tuple[int, ...]  # classes fitted, in order (the last one identified)
    noise: float  # output noise estimate, 2 sigma over the amplitude
    cycles_used: int  # steady cycles classified
    cycles_to_steady: int  # complete cycles recorded up to the first steady one
    cycles_total: int  # complete cycles up to the last one used
    seconds: float  # from the first sample to the end of the last cycle used
    period_s: float  # measured (mean over the cycles used)
    amplitude: float  # measured, half peak-to-peak (mean)
    period_error: float  # classified model simulated under the same relay vs measured
    shape_rms: float  # the cycles' mean normalised output row against the class's
    time_scale: float  # class representative's time constants multiplied by this
    gain_method: str
    gain_describing_function: float  # the harmonic-balance estimate, for comparison
    input_bias: float  # input units, used in the simulation
    simulations: int
    inference_ms_per_cycle: float
    wall_s: float


@dataclass(frozen=True, slots=True)
class IdentifiedLoop:
    model: SoiptdModel | RateLoopModel  # the classifier's form
    controller: PdController
    provenance: Provenance

    def to_mapping(self) -> dict:
        """Plain YAML-ready mapping; ``model`` is the parameters-file entry of the loop
        (:class:`~dynest.identification.parameters.VehicleModel`)."""
        prov = asdict(self.provenance)
        prov["probabilities"] = list(prov["probabilities"])
        prov["cycle_classes"] = list(prov["cycle_classes"])
        prov["candidates"] = list(prov["candidates"])
        prov["cycle_product"] = list(prov["cycle_product"])
        return {"model": {k: float(v) for k, v in asdict(self.model).items()},
                "controller": {k: float(v) for k, v in asdict(self.controller).items()},
                "provenance": {k: (float(v) if isinstance(v, float | np.floating) else v)
                               for k, v in prov.items()}}


_DEFAULT: list[Classifier] = []


def default_classifier() -> Classifier:
    """The shipped SOIPTD classifier, loaded once."""
    if not _DEFAULT:
        _DEFAULT.append(Classifier.load())
    return _DEFAULT[0]


# ---------------------------------------------------------------------- steady cycles
def sign_from_relay_output(u: ArrayLike, h: float) -> NDArray[np.int8]:
    """Relay sign (+1/-1) from its output: a jump of more than ``h`` is a switch (the bias
    compensation moves by less than that)."""
    u = np.asarray(u, dtype=float)
    du = np.diff(u)
    jumps = np.nonzero(np.abs(du) > h)[0]
    sign = np.zeros(u.size, dtype=np.int8)
    if jumps.size == 0:
        return sign + 1
    s = -1 if du[jumps[0]] > 0 else 1
    prev = 0
    for k in jumps:
        sign[prev:k + 1] = s
        s = 1 if du[k] > 0 else -1
        prev = k + 1
    sign[prev:] = s
    return sign


def steady_cycle_run(y: NDArray, sign: NDArray, dt_s: float, clf: Classifier,
                     max_cycles: int, stream_rate_hz: float | None = None
                     ) -> list[SteadyCycle]:
    """The first steady cycle and the complete cycles after it while they stay within the
    manifest's period / amplitude tolerances of it (at most ``max_cycles``), widened for an
    output streamed slower than the grid (``stream_rate_hz``,
    :func:`~dynest.identification.cycles.held_stream_config`)."""
    up = up_switches(sign)
    fc = clf.feature_config
    if stream_rate_hz is not None and up.size >= 2:
        fc = held_stream_config(fc, stream_rate_hz, float(np.median(np.diff(up))) * dt_s)
    first = detect_steady_cycle(y, sign, dt_s, fc)
    k0 = int(np.searchsorted(up, first.start))
    out = [first]
    for k in range(k0 + 1, len(up) - 1):
        if len(out) >= max_cycles:
            break
        a, b = int(up[k]), int(up[k + 1])
        seg = y[a:b]
        period, amp = (b - a) * dt_s, float(0.5 * np.ptp(seg))
        if (abs(period / first.period_s - 1) > fc.period_tolerance
                or abs(amp / first.amplitude - 1) > fc.amplitude_tolerance):
            break
        out.append(replace(first, start=a, stop=b, period_s=period, amplitude=amp,
                           centre=float(0.5 * (seg.max() + seg.min())),
                           cycles_to_steady=k + 1, seconds_to_steady=b * dt_s))
    return out


# ---------------------------------------------------------------------- simulation
@dataclass
class _Sim:
    """Per scale ``i`` and simulated cycle ``j``: period and amplitude ``(S, n)``; the
    normalised output rows ``(S, n, L)``."""

    period_s: NDArray[np.float64]
    amplitude: NDArray[np.float64]
    rows: NDArray[np.float64]


def _simulate(clf: Classifier, c: int, scales: NDArray, relay: MrftConfig, dt_s: float,
              bias: float, cycles: int, period_s: float,
              drift_samples: int | None = None, output_rate_hz: float | None = None) -> _Sim:
    """The unit-gain class model at each time scale under ``relay`` (one batch): after the
    manifest's ``skip_cycles + 1`` start-up cycles, ``cycles`` complete cycles, each within
    the manifest's period / amplitude tolerances of the first of them. ``drift_samples``
    (not None): each cycle through :func:`~dynest.identification.cycles.remove_drift` as the
    measured ones are (the model's own settling drift is treated alike). ``output_rate_hz``:
    the output measured at that rate and held onto the grid, as the measured run was."""
    batch = clf.class_batch(c, scales)
    skip = clf.feature_config.skip_cycles + 1
    longest = period_s * float(scales.max() / np.median(scales))
    if output_rate_hz is not None:
        longest += 2.0 / output_rate_hz
    n = int(math.ceil(1.15 * (skip + cycles + 1) * longest / dt_s)) + 20
    tr = simulate_mrft(batch, relay, dt_s, n, input_bias=bias, output_rate_hz=output_rate_hz)
    fc = clf.feature_config
    per = np.empty((len(scales), cycles))
    amp = np.empty((len(scales), cycles))
    rows = np.empty((len(scales), cycles, fc.length))
    for i in range(len(scales)):
        up = up_switches(tr.sign[i])
        if len(up) < skip + cycles + 1:
            raise IdentificationError(
                f"class {c} at time scale {scales[i]:.3g} does not oscillate under this relay "
                f"({max(len(up) - 1, 0)} cycles in {n * dt_s:.1f} s)")
        for j in range(cycles):
            lo, hi = int(up[skip + j]), int(up[skip + j + 1])
            seg = tr.y[i, lo:hi]
            cyc = SteadyCycle(start=lo, stop=hi, period_s=(hi - lo) * dt_s,
                              amplitude=float(0.5 * np.ptp(seg)),
                              centre=float(0.5 * (seg.max() + seg.min())),
                              cycles_to_steady=skip + j + 1, seconds_to_steady=hi * dt_s,
                              periods_s=np.empty(0), amplitudes=np.empty(0))
            yi = tr.y[i]
            if drift_samples is not None:
                yi, cyc = remove_drift(yi, cyc, drift_samples)
            per[i, j], amp[i, j] = cyc.period_s, cyc.amplitude
            rows[i, j] = clf.features(yi, tr.u[i], dt_s, cyc, relay.h)[0]
        # a sampled relay with peak confirmation never settles to an exactly periodic
        # cycle (the amplitude jitters by a few % from cycle to cycle): only a gross spread
        # (twice the manifest's steadiness tolerances around the median) is refused
        if (np.max(np.abs(per[i] / np.median(per[i]) - 1)) > 2 * fc.period_tolerance
                or np.max(np.abs(amp[i] / np.median(amp[i]) - 1)) > 2 * fc.amplitude_tolerance):
            raise IdentificationError(
                f"class {c} at time scale {scales[i]:.3g} does not settle to a steady "
                "oscillation under this relay")
    return _Sim(per, amp, rows)


def _interpolate(scales: NDArray, sim: _Sim, period_s: float) -> tuple[float, float, float]:
    """Regress ``log T`` and ``log a`` on ``log s`` over every simulated cycle; returns the
    scale whose period is ``period_s``, the model's amplitude and period there."""
    ls = np.repeat(np.log(scales), sim.period_s.shape[1])
    lt, la = np.log(sim.period_s).ravel(), np.log(sim.amplitude).ravel()
    if np.ptp(ls) == 0:  # a single scale: the period is ~ proportional to the time scale
        s = float(scales[0] * period_s / np.exp(lt.mean()))
        return s, float(np.exp(la.mean())), float(np.exp(lt.mean()))
    bt, at = np.polyfit(ls, lt, 1)
    ba, aa = np.polyfit(ls, la, 1)
    if not 0.3 < bt < 3:  # the period barely follows the time scale (hold-off bound): step
        mid = len(scales) // 2  # proportionally from the middle run, let the checks judge
        s = float(scales[mid] * period_s / sim.period_s[mid].mean())
    else:
        s = float(np.exp((math.log(period_s) - at) / bt))
    ls_ = math.log(s)
    return s, float(np.exp(aa + ba * ls_)), float(np.exp(at + bt * ls_))


def _box_periods(clf: Classifier, beta: float) -> tuple[float, float]:
    """Harmonic-balance MRFT periods of the box's fastest and slowest corners (the phase
    lag of a SOIPTD grows with every time constant, so these bound the box's periods)."""
    b = clf.box
    if hasattr(b, "corners"):  # a rate loop's damping moves the phase either way: all corners
        corners = b.corners()
    else:
        corners = SoiptdBatch.of(1.0, [b.T1_s[0], b.T1_s[1]], [b.T2_s[0], b.T2_s[1]],
                                 [b.tau_s[0], b.tau_s[1]])
    w, _ = mrft_point(corners, beta)
    periods = 2 * math.pi / w[np.isfinite(w)]
    return float(periods.min()), float(periods.max())


def _unit_relay(relay: MrftConfig, gain: float) -> MrftConfig:
    """The relay as the unit-gain model sees it: error-unit settings divided by the gain."""
    return replace(relay, peak_noise_band=relay.peak_noise_band / gain,
                   error_envelope=relay.error_envelope / gain)


# ---------------------------------------------------------------------- identification
def identify_trace(trace: MrftTrace, relay: MrftConfig, row: int = 0, **kw) -> IdentifiedLoop:
    """:func:`identify_loop` on row ``row`` of a simulated :class:`MrftTrace` (``kw``: its
    keywords, e.g. the ``output_rate_hz`` the trace was simulated with)."""
    return identify_loop(trace.y[row], trace.u[row], trace.dt_s, relay, sign=trace.sign[row],
                         **kw)


def identify_loop(y: ArrayLike, u: ArrayLike, dt_s: float, relay: MrftConfig, *,
                  sign: ArrayLike | None = None, input_bias: float | None = None,
                  classifier: Classifier | None = None,
                  config: IdentifyConfig = IdentifyConfig(),  # noqa: B008
                  force_class: int | None = None,
                  output_rate_hz: float | None = None,
                  stream_rate_hz: float | None = None) -> IdentifiedLoop:
    """Identify a SOIPTD loop from one MRFT run (see the module docstring).

    ``y``: measured process output; ``u``: relay output as applied (with its bias
    compensation); ``relay``: the relay's settings (``h``, ``beta``, peak confirmation,
    hold-off, peak band, bias compensation); ``sign``: the relay's +/-1 state (derived from
    ``u`` when omitted); ``input_bias``: the constant input disturbance to simulate with
    (default: ``-mean(u)`` over the steady cycles, exact for an integrating plant in a
    periodic oscillation). ``force_class`` skips the network (for testing gain recovery).
    ``output_rate_hz``: the rate the output stream was measured at, when slower than the
    relay's grid (``None``: a fresh sample every tick of ``dt_s``), the record holding each
    measurement over the grid ticks before it (the experiment's fixed-rate relay); the class
    model is simulated with the same sample-and-hold
    (:func:`~dynest.identification.relay.simulate_mrft`), so the period and gain matching
    see the relay the vehicle saw. Refused below the classifier's trained stream rates.
    ``stream_rate_hz``: the output stream's measured rate, for the steadiness tolerances only
    (:func:`~dynest.identification.cycles.held_stream_config`; default ``output_rate_hz``),
    also where the classifier was trained at the grid's rate.
    """
    t_wall = time.perf_counter()
    clf = classifier or default_classifier()
    y = np.asarray(y, dtype=float)
    u = np.asarray(u, dtype=float)
    if y.ndim != 1 or u.shape != y.shape:
        raise IdentificationError(f"y and u must be 1-D of equal length, got {y.shape} and "
                                  f"{u.shape}")
    for name, arr in (("process output y", y), ("relay output u", u)):
        bad = int(np.sum(~np.isfinite(arr)))
        if bad:
            raise IdentificationError(f"{name} has {bad} non-finite samples")
    if not (isinstance(dt_s, int | float) and dt_s > 0 and math.isfinite(dt_s)):
        raise IdentificationError(f"dt_s must be finite and > 0, got {dt_s!r}")
    if abs(relay.beta - clf.beta) > 1e-6:
        raise IdentificationError(f"relay beta {relay.beta:g} is not the classifier's "
                                  f"distinguishing beta {clf.beta:g}: rerun the MRFT with it")
    rate = 1.0 / dt_s
    if abs(rate / clf.sample_rate_hz - 1) > config.rate_tolerance:
        raise IdentificationError(f"sample rate {rate:g} Hz is more than "
                                  f"{config.rate_tolerance:.0%} off the training rate "
                                  f"{clf.sample_rate_hz:g} Hz")
    out_rate = _output_rate(output_rate_hz, rate, clf, config)
    sg = (sign_from_relay_output(u, relay.h) if sign is None else np.asarray(sign))
    try:
        cycles = steady_cycle_run(y, sg, dt_s, clf, config.max_cycles,
                                  stream_rate_hz if stream_rate_hz is not None else out_rate)
        if config.remove_drift:
            pairs = [remove_drift(y, cy, config.drift_samples) for cy in cycles]
            cycles = [cy for _, cy in pairs]
        else:
            pairs = [(y, cy) for cy in cycles]
        x = np.stack([clf.features(yd, u, dt_s, cy, relay.h) for yd, cy in pairs])
    except CycleError as exc:
        raise IdentificationError(str(exc)) from exc
    if len(cycles) < config.min_cycles:
        raise IdentificationError(f"too short: {len(cycles)} steady cycle(s) after the "
                                  f"oscillation settled, need {config.min_cycles}")
    n = len(cycles)
    period = float(np.mean([cy.period_s for cy in cycles]))
    amps = np.array([cy.amplitude for cy in cycles])
    amp = float(np.mean(amps))
    p_lo, p_hi = _box_periods(clf, relay.beta)
    if not p_lo / config.box_margin <= period <= p_hi * config.box_margin:
        raise IdentificationError(
            f"measured period {period:.3f} s is outside the classifier's box: its MRFT "
            f"periods are {p_lo:.3f}-{p_hi:.3f} s (x/÷ {config.box_margin:g} allowed); no "
            f"class can reproduce it (the loop is {'faster' if period < p_lo else 'slower'} "
            "than the processes the classifier was trained on)")

    noise = (_noise(y[cycles[0].start:cycles[-1].stop], amp) if out_rate is None
             else _noise_held(y[cycles[0].start:cycles[-1].stop], amp))
    if clf.noise_max > 0 and noise > config.noise_factor * clf.noise_max:
        raise IdentificationError(
            f"output noise too high: 2 sigma = {noise:.1%} of the oscillation amplitude, "
            f"more than {config.noise_factor:g} x the classifier's training noise "
            f"({clf.noise_max:.1%}); the cycle shapes cannot be classified")

    # --- classification: the coherent average of the cycles decides; per-cycle classes,
    # their agreement and product are provenance
    try:
        avg = coherent_average(x)
    except CycleError as exc:
        raise IdentificationError(str(exc)) from exc
    t0 = time.perf_counter()
    prob_all = clf.classify(np.concatenate([x, avg[None].astype(np.float32)]))
    infer_ms = 1e3 * (time.perf_counter() - t0) / (n + 1)
    prob, p_avg = prob_all[:n], prob_all[n]
    pred = np.argmax(prob, axis=1)
    logp = np.log(np.maximum(prob, 1e-12))
    product = _normalised_exp(logp.sum(axis=0))  # product of the cycles' probabilities
    decide = p_avg if config.decision == "average" else _normalised_exp(logp.mean(axis=0))
    pairs = [clf.agree(int(a), int(b)) for a, b in zip(pred[:-1], pred[1:], strict=True)]
    agreement = float(np.mean(pairs))
    if force_class is None and agreement < config.min_agreement:
        raise IdentificationError(
            f"successive cycles disagree: classes {pred.tolist()}, {agreement:.0%} of "
            f"successive pairs equal or near-equivalent (J <= {clf.j_max:g}), need "
            f"{config.min_agreement:.0%}")
    if force_class is not None:
        candidates = [int(force_class)]
    else:
        order = [int(k) for k in np.argsort(-decide, kind="stable")]
        candidates = [order[0]] + [k for k in order[1:1 + config.fallback_classes]
                                   if decide[k] >= config.fallback_probability]
        conflict = _conflict(clf, decide, candidates[0])
        if conflict >= config.max_conflict:
            raise IdentificationError(
                f"ambiguous classification: the classes not near-equivalent to the most "
                f"probable one ({candidates[0]}; J > {clf.j_max:g} between keys) hold "
                f"{conflict:.0%} of the probability of the {config.decision} of {n} cycles "
                f"(refused at {config.max_conflict:.0%}; per-cycle classes {pred.tolist()})")

    # --- bias as the plant saw it: integrating plant, periodic => mean(u + b) = 0
    if input_bias is None:
        lo, hi = cycles[0].start, cycles[-1].stop
        input_bias = -float(np.mean(u[lo:hi]))

    # --- time scale, exact gain and the fit checks, per candidate class: the most probable
    # one first, the next ones only when it does not reproduce the measured cycles
    measured = _Measured(x=x, amps=amps, period=period, amp=amp, p_lo=p_lo, p_hi=p_hi,
                         input_bias=float(input_bias), n=n)
    failures: list[str] = []
    fit = None
    runs: list[int] = []  # batch simulations, one entry each
    for c in candidates:
        try:
            fit = _fit_class(clf, c, measured, relay, dt_s, config, runs, out_rate)
            break
        except IdentificationError as exc:
            failures.append(str(exc))
    if fit is None:
        if len(failures) == 1:
            raise IdentificationError(failures[0])
        raise IdentificationError(
            f"no candidate class reproduces the measured cycles (tried {candidates}): "
            + "; ".join(failures))
    c, s, gain = fit.c, fit.time_scale, fit.gain

    model = clf.class_model(c, s, gain)
    ident = clf.model_batch([model])
    w_d, mag_d = mrft_point(ident, clf.beta)
    k = clf.class_controller(c)
    ctrl = PdController(kc=k.kc_n / float(mag_d[0]), td_s=k.td_n / float(w_d[0]),
                        kc_n=k.kc_n, td_n=k.td_n, beta=k.beta,
                        phase_margin_deg=k.phase_margin_deg)
    last = cycles[-1]
    prov = Provenance(
        classifier=clf.source, class_index=c, probabilities=tuple(float(p) for p in decide),
        cycle_product=tuple(float(p) for p in product),
        cycle_classes=tuple(int(p) for p in pred), agreement=agreement,
        conflict=_conflict(clf, decide, c), candidates=tuple(candidates[:len(failures) + 1]),
        noise=noise, cycles_used=n,
        cycles_to_steady=cycles[0].cycles_to_steady, cycles_total=last.cycles_to_steady,
        seconds=float(last.stop * dt_s), period_s=period, amplitude=amp,
        period_error=fit.period_error, shape_rms=fit.shape_rms, time_scale=s,
        gain_method=config.gain, gain_describing_function=float(fit.gain_df),
        input_bias=float(input_bias), simulations=len(runs), inference_ms_per_cycle=infer_ms,
        wall_s=time.perf_counter() - t_wall)
    return IdentifiedLoop(model=model, controller=ctrl, provenance=prov)


def _output_rate(output_rate_hz: float | None, grid_hz: float, clf: Classifier,
                 config: IdentifyConfig) -> float | None:
    """The held output stream's rate, ``None`` when every grid tick has a fresh sample."""
    if output_rate_hz is None:
        return None
    r = output_rate_hz
    if not (isinstance(r, int | float) and math.isfinite(r) and r > 0):
        raise IdentificationError(f"output_rate_hz must be finite and > 0, got {r!r}")
    if r > grid_hz * (1 + config.rate_tolerance):
        raise IdentificationError(f"output stream rate {r:g} Hz is faster than the relay's "
                                  f"grid ({grid_hz:g} Hz): the record cannot hold it")
    lo = clf.output_rate_range_hz[0]
    if r < lo * (1 - config.rate_tolerance):
        raise IdentificationError(
            f"output stream rate {r:g} Hz is below the classifier's trained stream rates "
            f"({lo:g}-{clf.output_rate_range_hz[1]:g} Hz): its cycle shapes are not the "
            "ones it learned; stream the output faster or train for this rate")
    return None if r >= grid_hz * (1 - 1e-6) else float(r)


def _noise_held(y: NDArray, amp: float, window: int = 7) -> float:
    """2 sigma of the output noise over ``amp`` for a held (slower) output stream: the
    distinct measurements (each once, at the last grid tick holding it: the record repeats
    a measurement over the ticks before it) minus a local cubic fit (Savitzky-Golay over
    ``window`` measurements; white noise keeps ``1 - c0`` of its variance, ``c0`` the centre
    coefficient). Second differences (:func:`_noise`) would read the oscillation itself as
    noise at a few tens of measurements per cycle."""
    from scipy.signal import savgol_coeffs, savgol_filter

    v = y[np.nonzero(np.r_[np.diff(y) != 0, True])[0]]
    if v.size < 2 * window:
        return 0.0
    res = v - savgol_filter(v, window, 3)
    c0 = float(savgol_coeffs(window, 3)[window // 2])
    core = res[window:-window]  # the filter's ends are fitted differently
    sigma = float(np.std(core)) / math.sqrt(1.0 - c0)
    return 2.0 * sigma / amp


def _noise(y: NDArray, amp: float) -> float:
    """2 sigma of white output noise over ``amp``, from the second differences of ``y``
    (robust spread, ``var(d2) = 6 sigma^2``; at 1 kHz the oscillation itself adds less than
    0.5 % of the amplitude)."""
    d2 = np.diff(y, 2)
    sigma = 1.4826 * float(np.median(np.abs(d2 - np.median(d2)))) / math.sqrt(6.0)
    return 2.0 * sigma / amp


def _normalised_exp(logp: NDArray) -> NDArray[np.float64]:
    e = np.exp(logp - logp.max())
    return e / e.sum()


def _conflict(clf: Classifier, prob: NDArray, c: int) -> float:
    """Probability held by the classes not near-equivalent to ``c`` (``J > j_max``)."""
    return float(sum(prob[k] for k in range(len(prob)) if not clf.agree(c, k)))


@dataclass(frozen=True)
class _Measured:
    x: NDArray  # network inputs of the steady cycles (N, 2, L)
    amps: NDArray  # their half peak-to-peak
    period: float  # mean
    amp: float  # mean
    p_lo: float  # the box's MRFT periods
    p_hi: float
    input_bias: float
    n: int


@dataclass(frozen=True)
class _Fit:
    c: int
    time_scale: float
    gain: float
    gain_df: float
    period_error: float
    shape_rms: float


def _fit_class(clf: Classifier, c: int, m: _Measured, relay: MrftConfig, dt_s: float,
               config: IdentifyConfig, runs: list[int], output_rate_hz: float | None = None
               ) -> _Fit:
    """Time scale and exact gain of class ``c`` on the measured cycles, then the period and
    shape checks (module docstring, steps 3-5); :class:`IdentificationError` when it does
    not reproduce them. Each batch simulation run appends ``c`` to ``runs``."""
    period, amp, p_lo, p_hi = m.period, m.amp, m.p_lo, m.p_hi
    base = clf.class_period_s(c)
    s_lo = p_lo / config.box_margin / base
    s_hi = p_hi * config.box_margin / base
    s0 = period / base
    scaled = clf.class_batch(c, [s0])
    _, mag_hb = mrft_point(scaled, relay.beta)
    gain = math.pi * amp / (4 * relay.h * float(mag_hb[0]))  # describing function
    gain_df = gain
    ns = min(m.n, config.sim_cycles)
    s = s0
    sim = None
    for stage, spread in enumerate((config.scan_spread, config.fine_spread, config.fine_spread)):
        lo_s, hi_s = np.clip(s * np.array([1 - spread, 1 + spread]), s_lo, s_hi)
        scales = np.unique(np.array([lo_s, np.clip(s, s_lo, s_hi), hi_s]))
        sim = _simulate(clf, c, scales, _unit_relay(relay, gain), dt_s, m.input_bias, ns,
                        max(period, float(np.median(scales)) * base),
                        config.drift_samples if config.remove_drift else None,
                        output_rate_hz)
        runs.append(c)
        s_new, model_amp, model_period = _interpolate(scales, sim, period)
        s_new = float(np.clip(s_new, s_lo, s_hi))
        if s_new == s_lo or s_new == s_hi:  # pinned at the box: the model period there
            model_amp, model_period = _at(scales, sim, s_new)
        new_gain = _gain(config.gain, amp, model_amp, sim, m.x[:, 0] * m.amps[:, None])
        inside = scales[0] * (1 - 1e-9) <= s_new <= scales[-1] * (1 + 1e-9)
        gain_free = relay.peak_noise_band == 0 and relay.error_envelope == 0
        settled = stage > 0 and inside and (
            gain_free or abs(new_gain / gain - 1) < config.gain_settle)
        s, gain = s_new, new_gain
        if settled or (stage > 0 and s in (s_lo, s_hi)):
            break
    assert sim is not None
    # period check on an actual simulation: the run nearest the chosen scale (the fine
    # stage brackets it within fine_spread; at a box limit it is that limit itself)
    near = int(np.argmin(np.abs(np.log(scales / s))))
    model_period = float(sim.period_s[near].mean())
    period_error = model_period / period - 1
    if abs(period_error) > config.period_tolerance:
        where = "the box" if s in (s_lo, s_hi) else f"time scale {s:.3g}"
        raise IdentificationError(
            f"class {c} cannot reproduce the measured period {period:.3f} s inside {where} "
            f"(simulated {model_period:.3f} s, {period_error:+.1%}; the box's MRFT periods "
            f"are {p_lo:.3f}-{p_hi:.3f} s, x/÷ {config.box_margin:g} allowed): the loop is "
            "outside the classifier's box or not a SOIPTD")
    ref = sim.rows[len(sim.rows) // 2].mean(axis=0)
    # the shape the class was chosen on: the cycles' mean row (a disturbance that varies
    # from cycle to cycle averages out there, a shape the class lacks does not; the median
    # of the single cycles' RMS refused a calm roll loop at 0.056 whose mean cycle matched
    # its class within 0.021)
    n_rows = m.x.shape[0]
    shape = float(np.sqrt(np.mean((m.x[:, 0].mean(axis=0) - ref) ** 2)))
    # a held output stream (attitude at 200-250 Hz on a 1 kHz grid) makes each cycle a
    # staircase whose steps fall at another phase each cycle: a sample held for a uniform
    # 0 .. 1/fs moves the row by its slope times that age; over the mean of n rows its
    # mean 1 / (2 fs) stays and its spread (1 / (fs sqrt 12)) drops by sqrt(n): RMS slope
    # times sqrt(1/4 + 1/(12 n)) / fs in time (the row has ref.size points per period); the
    # test is on the measured deviation beyond it (no hold: spread 0, the plain RMS)
    spread = 0.0
    if output_rate_hz is not None:
        slope = float(np.sqrt(np.mean(np.gradient(ref) ** 2))) * ref.size / period
        spread = slope * math.sqrt(0.25 + 1.0 / (12.0 * n_rows)) / output_rate_hz
    excess = math.sqrt(max(shape * shape - spread * spread, 0.0))
    if excess > config.shape_tolerance:
        held = (f", {spread:.3f} of it explained by the output stream's hold"
                if spread > 1e-3 else "")
        raise IdentificationError(
            f"class {c} does not reproduce the measured cycle shape (RMS {shape:.3f} of the "
            f"normalised output{held}; beyond it {excess:.3f} > {config.shape_tolerance:g}): "
            "not a SOIPTD of the box, nonlinear, or too noisy")
    if not (math.isfinite(gain) and gain > 0):
        raise IdentificationError(f"gain recovery failed (K = {gain!r})")
    return _Fit(c=c, time_scale=s, gain=gain, gain_df=gain_df, period_error=period_error,
                shape_rms=shape)


def _at(scales: NDArray, sim: _Sim, s: float) -> tuple[float, float]:
    """Amplitude and period of the simulated model at scale ``s`` (nearest run, scaled)."""
    i = int(np.argmin(np.abs(np.log(scales / s))))
    r = s / scales[i]
    return float(sim.amplitude[i].mean() * r), float(sim.period_s[i].mean() * r)


def _gain(method: str, amp: float, model_amp: float, sim: _Sim, measured: NDArray) -> float:
    """``K`` from the measured cycles and the unit-gain model's simulated amplitude.

    ``amplitude``: mean measured half peak-to-peak over the model's. ``fit``: the measured
    amplitude is the least-squares scale of the model's normalised cycle (middle scale,
    mean over its cycles, offset removed) onto each measured centred cycle (median): output
    noise averages out instead of adding to the peaks."""
    if method == "amplitude":
        return amp / model_amp
    ref = sim.rows[len(sim.rows) // 2].mean(axis=0)
    ref = ref - ref.mean()
    m = measured - measured.mean(axis=1, keepdims=True)
    return float(np.median(m @ ref) / np.dot(ref, ref)) / model_amp
