"""The identification flight plan: which loops, in which order, injected how, with which relay.

Paper Sec. IV: the loops are identified one at a time, inner before outer, each by replacing its
controller with the MRFT relay while the others stay closed: altitude first (so that its class's
controller can hold the height where the autopilot does not, item 3 of issue 11), then roll and
pitch, then x and y (the outer loops, behind the closed attitude loop).

**Injection** (how a relay output reaches the vehicle) depends on what the autopilot takes over
MAVLink (``../shared/notes/mavlink.md``, "Injecting setpoints"):

==========  ====================================  ==========================================
loop        ``loopback`` (sim, actuator override)  ``ardupilot`` / ``px4`` (stock)
==========  ====================================  ==========================================
altitude    ``actuator``: collective override       ``thrust``: SET_ATTITUDE_TARGET, attitude
                                                    held level, collective thrust (ArduPilot:
                                                    GUID_OPTIONS bit 3 set for the test)
roll/pitch  ``actuator``: differential override     ``rate``: body-rate setpoints; the relay
                                                    sees the autopilot's closed rate loop
x / y       ``attitude``: tilt setpoint             ``attitude``: tilt setpoint
==========  ====================================  ==========================================

The relay's unit follows the injection: normalised command (``actuator``, ``thrust``), rad/s of
body rate (``rate``) or rad of tilt (``attitude``). Each loop is paired with the classifier whose
key-process set describes what that relay sees (:attr:`LoopPlan.classifier_kind`): ``soiptd``
for the open-loop attitude dynamics (paper eq. siso_attitude), ``altitude`` for the altitude
loop (eq. siso_altitude: the SOIPTD over its own box, at its own beta, -0.3: at the attitude's
-0.8 the low-lag altitude loops oscillate with a few mm at 0.2-0.4 s, under motion-capture
noise and vertical gusts; at -0.3, 3 cm / 0.5 s on ``small_1kg`` and 12 cm / 1.1 s on
``heavy_4kg`` with ``h`` 0.1),
``rate`` for the closed rate loop times an integrator, ``lateral`` for the position behind the
closed attitude loop (eq. siso_outer in cascade). The relay settings (``beta``, peak
confirmation, hold-off, bias compensation, the peak band's fraction of the amplitude) and the
relay grid rate are the classifier's manifest's, so that the identification's simulation of the
class model sees the same relay (:func:`experiment_config`).

Relay amplitudes ``h``: flight configurations use 0.04-0.1 (attitude command), 0.07-0.1
(collective), 0.1-0.2 rad (tilt); on ArduCopter SITL a 0.5 rad/s body-rate relay gave a steady
oscillation and 1.0 rad/s did not settle (acceleration-limited input shaping).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from dynest.companion.errors import ConfigError

__all__ = [
    "SEQUENCE",
    "INJECTIONS",
    "DEFAULT_H",
    "LoopPlan",
    "flight_plan",
    "classifier_for",
    "experiment_config",
    "LoopOutcome",
    "identify_record",
    "classify_record",
    "refine_outcome",
    "needs_refinement",
]

#: the order of the paper: altitude, then attitude, then the outer (lateral) loops
SEQUENCE = ("altitude", "roll", "pitch", "x", "y")
INJECTIONS = ("actuator", "thrust", "rate", "attitude")
#: relay amplitude per (loop, injection), in the injection's unit (module docstring)
DEFAULT_H: dict[tuple[str, str], float] = {
    ("altitude", "actuator"): 0.1, ("altitude", "thrust"): 0.1,
    ("roll", "actuator"): 0.1, ("pitch", "actuator"): 0.1,
    ("roll", "rate"): 0.5, ("pitch", "rate"): 0.5,
    ("x", "attitude"): 0.1, ("y", "attitude"): 0.1,
}
#: x / y: seconds of excitation after which the lateral relay ends, steady or not, and its
#: record goes to the lateral fit (identification.lateral_fit): in gusts the position cycles
#: of the relay rarely become steady; the issue's budget is 60 s for five loops
LATERAL_EXCITE_BUDGET_S = 6.0
#: x / y: bandwidth of the gust feedforward's disturbance observer (rad/s;
#: identification.lateral_observer): fast enough to follow gusts of a few seconds, slow
#: enough for a 10 Hz position source (exp(-bw dt) = 0.67 there)
LATERAL_GUST_FF_BW_RAD_S = 4.0
_CLASSIFIER_KIND = {"actuator": "soiptd", "thrust": "soiptd", "rate": "rate",
                    "attitude": "lateral"}
#: loops whose classifier is their own, whatever the injection
_LOOP_CLASSIFIER = {"altitude": "altitude"}
#: per-loop experiment settings: altitude records 8 cycles past the steady one, so that the
#: identification averages ~10 cycles (vertical gusts move each one's shape by 5-10 %), or 3
#: once the run spans ALTITUDE_RECORD_S: what averages gusts out is the time recorded (8
#: cycles of small_1kg's 0.55 s; a 1.2 s cycle, heavy_4kg's, spans it in 4)
ALTITUDE_RECORD_S = 4.5
_EXPERIMENT_KW: dict[str, dict[str, Any]] = {
    "altitude": {"cycles_after_steady": 8, "record_after_steady_s": ALTITUDE_RECORD_S,
                 "min_cycles_after_steady": 3}}
#: per-loop identification settings: altitude's shape check at 0.1, chosen when the check
#: was the median of the single cycles' RMS from the class model (0.06-0.08 measured in the
#: default world's vertical gusts on the simulated vehicles, SOIPTDs of the box); it is on
#: the cycles' mean now (identification.identify), where gusts weigh less: not re-measured
_IDENTIFY_KW: dict[str, dict[str, Any]] = {"altitude": {"shape_tolerance": 0.1}}
#: which injection each loop gets on an autopilot that takes actuator overrides, or not
_BY_OVERRIDE = {
    True: {"altitude": "actuator", "roll": "actuator", "pitch": "actuator",
           "x": "attitude", "y": "attitude"},
    False: {"altitude": "thrust", "roll": "rate", "pitch": "rate",
            "x": "attitude", "y": "attitude"},
}


@dataclass(frozen=True, slots=True)
class LoopPlan:
    """One loop of the flight plan."""

    loop: str
    injection: str  # one of INJECTIONS
    h: float  # relay amplitude in the injection's unit

    def __post_init__(self) -> None:
        if self.loop not in SEQUENCE:
            raise ConfigError(f"loop must be one of {SEQUENCE}, got {self.loop!r}")
        if self.injection not in INJECTIONS:
            raise ConfigError(f"injection must be one of {INJECTIONS}, got {self.injection!r}")
        if (self.loop, self.injection) not in DEFAULT_H:
            raise ConfigError(f"loop {self.loop!r} cannot be injected as {self.injection!r}")
        if not (self.h > 0 and self.h < float("inf")):
            raise ConfigError(f"relay amplitude h must be finite and > 0, got {self.h!r}")

    @property
    def classifier_kind(self) -> str:
        """The key-process set that describes what this relay sees (module docstring)."""
        return _LOOP_CLASSIFIER.get(self.loop, _CLASSIFIER_KIND[self.injection])


def flight_plan(actuator_override: bool, loops: tuple[str, ...] | list[str] = SEQUENCE,
                h: dict[str, float] | None = None) -> tuple[LoopPlan, ...]:
    """The plan for an autopilot that takes actuator overrides (the loopback simulator) or not
    (stock ArduPilot / PX4): ``loops`` kept in :data:`SEQUENCE` order; ``h`` overrides relay
    amplitudes per loop."""
    bad = [lp for lp in loops if lp not in SEQUENCE]
    if bad:
        raise ConfigError(f"unknown loop(s) {bad}; loops: {list(SEQUENCE)}")
    inj = _BY_OVERRIDE[bool(actuator_override)]
    amp = h or {}
    return tuple(LoopPlan(lp, inj[lp], float(amp.get(lp, DEFAULT_H[(lp, inj[lp])])))
                 for lp in SEQUENCE if lp in loops)


_classifiers: dict[str, Any] = {}


def classifier_for(kind: str):
    """The shipped classifier of a key-process set kind (``soiptd``, ``altitude``,
    ``lateral``, ``rate``), loaded once. A kind not shipped raises ``ConfigError`` naming it."""
    if kind not in _classifiers:
        from dynest.identification.classifier import Classifier

        if kind == "soiptd":
            _classifiers[kind] = Classifier.load()
        elif kind == "altitude":
            _classifiers[kind] = _packaged_classifier("altitude")
        elif kind == "lateral":
            from dynest.identification.lateral import lateral_classifier

            _classifiers[kind] = lateral_classifier()
        elif kind == "rate":
            try:
                from dynest.identification.rate_loop import rate_classifier  # type: ignore
            except ImportError as exc:
                raise ConfigError("no rate-loop classifier is shipped in this build: roll / "
                                  "pitch through body-rate setpoints cannot be classified") from exc
            _classifiers[kind] = rate_classifier()
        else:
            raise ConfigError(f"unknown classifier kind {kind!r}")
    return _classifiers[kind]


def _packaged_classifier(box_kind: str):
    """The classifier shipped as ``identification/models/<box_kind>.yaml`` (package data)."""
    from dynest.identification.classifier import Classifier, IdentificationError

    try:
        return Classifier.load_box(box_kind)
    except IdentificationError as exc:
        raise ConfigError(str(exc)) from exc


def experiment_config(plan: LoopPlan, classifier=None, **kw):
    """The :class:`~dynest.identification.experiment.ExperimentConfig` of one loop, matched to
    its classifier's manifest (beta, relay settings, grid rate, steady-cycle settings);
    ``kw`` overrides experiment fields."""
    from dynest.identification.experiment import ExperimentConfig

    clf = classifier if classifier is not None else classifier_for(plan.classifier_kind)
    relay = dataclasses.replace(clf.relay, beta=clf.beta, h=float(plan.h), peak_noise_band=0.0)
    kw = {**_EXPERIMENT_KW.get(plan.loop, {}), **kw}
    if plan.injection == "rate":
        kw.setdefault("probe_beta", RATE_PROBE_BETA)
    if plan.loop in ("roll", "pitch"):
        kw.setdefault("max_excite_cycles", ATTITUDE_MAX_EXCITE_CYCLES)
        if plan.injection == "actuator":
            kw.setdefault("min_excite_s", ATTITUDE_MIN_EXCITE_S)
    if plan.injection in ("rate", "thrust"):
        # the whole attitude is the service's: the position hold on the tilt it commands is
        # as firm as the relay axis' drift hold (the default 1.0 / 1.5 / 0.1 rad let a gust
        # carry small_1kg 1.5 m sideways during the pitch relay behind PX4, seed 0, and
        # every stock-autopilot run's altitude relay, seed 1)
        for k, v in POSITION_HOLD.items():
            kw.setdefault(k, v)
    if plan.loop in ("x", "y"):
        kw.setdefault("excite_budget_s", LATERAL_EXCITE_BUDGET_S)
        kw.setdefault("disturbance_ff_bw_rad_s", LATERAL_GUST_FF_BW_RAD_S)
    return ExperimentConfig.for_loop(plan.loop, relay, injection=plan.injection,
                                     rate_hz=clf.sample_rate_hz, cycles=clf.feature_config,
                                     peak_band_fraction=clf.peak_band_fraction, **kw)


#: the refinement in flight (identification.refine): every cycle of the excitation past the
#: start-up (not only the classifier's steady window: the time-domain fit models the gusts'
#: drift, so it takes cycles whose period wanders by up to 10 %)
FLIGHT_REFINE = {"window_only": False,
                 "config": {"period_tolerance": 0.1, "skip_cycles": 2}}
#: roll / pitch behind a closed rate loop: the relay identifies the closed loop (for control),
#: the open-loop model for the filters is fitted from the motor outputs; its drag pole lies far
#: below the oscillation (T_drag w0 >> 1), so where the cycles do not pin it T_drag is this
#: stand-in (observed: false), K follows from the K / T_drag the cycles do pin (the filters
#: are insensitive along that direction: filters/README.md, "Sensitivity")
RATE_T_DRAG_PRIOR_S = 0.5
#: the probe segment's beta behind a rate loop (after the classifier's -0.3: an oscillation at
#: about 0.7 times the first frequency, a second clean fundamental for the open-loop fit;
#: identification.experiment, "Probe segment")
RATE_PROBE_BETA = 0.3
#: roll / pitch relay cycles before "no steady oscillation" (the default 40 elsewhere): their
#: cycles are short (0.1-0.4 s on the simulated vehicles), so 40 are 4-16 s of a 30 s loop
#: budget, and in gusts they may take that long to agree (the heavy preset's pitch behind PX4
#: did not within 40, nor small_1kg's loopback pitch on seed 1)
ATTITUDE_MAX_EXCITE_CYCLES = 60
#: roll / pitch through actuator overrides: the relay goes on to this much excitation once
#: steady, for the refinement (every cycle past the start-up; behind a rate loop the probe
#: segment adds the second frequency instead). In gusts a steady run can be complete after
#: 2 s (12 cycles of small_1kg's roll), and its refined K / T_drag then came out -22 % (38
#: cycles over 6.8 s of the same loop, other gust timing: -1 %)
ATTITUDE_MIN_EXCITE_S = 5.0
#: where the service commands the attitude (body rates, thrust injection), the position hold
#: on the horizontal axes it is not exciting: the drift hold's gains and limit
#: (identification.experiment.ExperimentConfig)
POSITION_HOLD = {"off_axis_kp": 2.0, "off_axis_kd": 2.4, "off_axis_max_rad": 0.2}
#: the open-loop K / T_drag behind a rate loop is refused above this standard error (the
#: model is then no better than none; the parameters file marks K as not observed anyway)
RATE_GAIN_MAX_SE = 0.3
_RATE_T_DRAG_HOLD_W0 = 100.0  # T_drag w0 where the drag pole's phase at w0 is 0.6 deg
_REFINED_LOOPS = ("roll", "pitch", "altitude")


@dataclass(frozen=True)
class LoopOutcome:
    """One loop's result: the model for the parameters file (paper's conventions:
    :mod:`dynest.identification.parameters`), or why there is none.

    ``model`` is the refined model where the refinement ran (the filters' model:
    :mod:`dynest.identification.refine`), else the class model; ``class_model`` the
    classifier's (control-grade, ``J``); ``refined`` the refinement (or ``None``, with the
    reason in ``refine_note``)."""

    loop: str
    injection: str
    ok: bool
    reason: str = ""
    model: Any = None  # SoiptdModel (roll, pitch, altitude) | FoiptdModel (x, y)
    # IdentifiedLoop | IdentifiedLateral | IdentifiedRateLoop: class, controller, provenance
    identified: Any = None
    cycles: int = 0
    excite_s: float = 0.0
    class_model: Any = None  # SoiptdModel in the loop's sign (roll, pitch, altitude)
    refined: Any = None  # identification.refine.RefinedLoop (relay's positive-gain sign)
    refine_note: str = ""

    @property
    def observed(self) -> dict[str, bool] | None:
        """What the data pinned (``False``: a prior / stand-in), where known."""
        if self.refined is not None:
            return dict(self.refined.observed)
        obs = getattr(self.identified, "observed", None)
        return dict(obs) if obs is not None else None

    def summary(self) -> dict[str, Any]:
        """JSON-able: what the status and the parameters file's provenance carry."""
        out: dict[str, Any] = {"loop": self.loop, "injection": self.injection, "ok": self.ok,
                               "cycles": self.cycles, "excite_s": round(self.excite_s, 3)}
        if self.reason:
            out["reason"] = self.reason
        if self.model is not None:
            out["model"] = {k: float(getattr(self.model, k)) for k in self.model.__slots__}
            out["model_kind"] = "refined" if self.refined is not None else "class"
        if self.class_model is not None and self.refined is not None:
            out["class_model"] = {k: float(getattr(self.class_model, k))
                                  for k in self.class_model.__slots__}
        if self.refine_note:
            out["refine_note"] = self.refine_note
        obs = self.observed
        if obs is not None:  # a parameter the data did not pin is a stand-in, not measured
            out["observed"] = obs
        pv = getattr(self.identified, "provenance", None)
        if pv is not None:
            agree = float(getattr(pv, "agreement", math.nan))
            out.update(class_index=int(pv.class_index),
                       agreement=agree if math.isfinite(agree) else None,
                       cycles_used=int(pv.cycles_used), period_s=float(pv.period_s),
                       amplitude=float(pv.amplitude))
        return out


def _record_stream_rate_hz(record) -> float | None:
    """The measured rate of a record's output stream (its stamps), ``None`` unknown."""
    from dynest.identification.cycles import stream_rate_hz

    out = np.asarray(getattr(record, "output_series", ()), dtype=float)
    if out.ndim != 2 or out.shape[0] < 8:
        return None
    return stream_rate_hz(out[:, 0])


def _output_rate_hz(record, clf) -> float | None:
    """The output stream's measured rate where the classifier was trained on held streams
    (``None``: a fresh sample per grid tick, as the older manifests assume)."""
    lo, _ = clf.output_rate_range_hz
    if lo >= clf.sample_rate_hz * (1 - 1e-6):
        return None
    r = _record_stream_rate_hz(record)
    return None if r is None else float(min(r, clf.sample_rate_hz))


def _refine(record, class_model, priors=None, fixed=None, probe=False, **config):
    """The refinement of a record, or ``(None, reason)``; ``class_model`` positive-gain;
    ``config`` overrides :data:`FLIGHT_REFINE`'s settings."""
    from dynest.identification.refine import RefineConfig, RefineError, refine_loop

    kw = dict(FLIGHT_REFINE)
    kw["config"] = RefineConfig(**{**kw["config"], **config})
    try:
        return refine_loop(record, class_model, priors=priors, fixed=fixed, probe=probe,
                           **kw), ""
    except (RefineError, ValueError, np.linalg.LinAlgError) as exc:
        return None, f"refinement not run: {exc}"


def _gain_not_pinned(ref) -> str:
    return ("the motor outputs over its cycles do not pin the open-loop gain (K / T_drag's "
            f"standard error {ref.std_errors['K']:.0%} > {RATE_GAIN_MAX_SE:.0%})")


def _refine_open_loop(record):
    """The open-loop model behind a closed rate loop, from the motor outputs (the harmonic
    fit alone: the input is no square wave, and on the simulated vehicles the time-domain
    stage's per-cycle disturbance traded against the lag, K / T_drag off by 14 %).

    With a probe segment (:data:`RATE_PROBE_BETA`): the two fundamentals alone (the higher
    harmonics are the gusts' as much as the relay's, see the experiment's "Probe segment"),
    ``T_drag`` held at the stand-in :data:`RATE_T_DRAG_PRIOR_S` (its pole lies below both
    frequencies), ``K / T_drag``, ``T_prop`` and ``tau`` fitted. Without one (the probe was
    cut short), the classified segment's harmonics: a free fit;
    where its cycles do not pin the drag pole (``T_drag w0 >> 1``, the usual case), the fit
    again with ``T_drag`` held at the free fit's value (so ``K`` carries ``K / T_drag``, what
    the cycles pin, with its standard error), then re-expressed at the stand-in
    :data:`RATE_T_DRAG_PRIOR_S` with the same ``K / T_drag``, lag and delay: the response at
    the oscillation is the fitted one, ``K`` and ``T_drag`` apart are marked not observed.
    ``(refined, "")`` or ``(None, reason)``."""
    from dynest.identification.refine import probe_cycle_bounds_s, RefineConfig

    cfg = RefineConfig(**FLIGHT_REFINE["config"])
    if probe_cycle_bounds_s(record, cfg) is not None:
        ref, note = _refine(record, None, fixed={"T_drag_s": RATE_T_DRAG_PRIOR_S}, probe=True,
                            time_domain=False, max_harmonic=1)
        if ref is None:
            return None, note
        if not ref.std_errors["K"] <= RATE_GAIN_MAX_SE:
            return None, _gain_not_pinned(ref)
        return dataclasses.replace(ref, observed={**ref.observed, "K": False}), ""
    ref, note = _refine(record, None, time_domain=False)
    if ref is None:
        return None, note
    if not ref.observed["T_drag_s"]:
        # held where its pole is far below the cycles but off the fit's bound
        t_hold = min(ref.model.T_drag_s, _RATE_T_DRAG_HOLD_W0 / ref.w0_rad_s)
        ref, note = _refine(record, None, {"T_drag_s": t_hold}, time_domain=False)
        if ref is None:
            return None, note
        if not ref.std_errors["K"] <= RATE_GAIN_MAX_SE:
            return None, _gain_not_pinned(ref)
        m = ref.model
        t = RATE_T_DRAG_PRIOR_S
        ref = dataclasses.replace(
            ref, model=type(m)(m.K * t / m.T_drag_s, m.T_prop_s, t, m.tau_s),
            observed={**ref.observed, "K": False, "T_drag_s": False})
    elif not ref.observed["K"]:
        return None, ("the motor outputs over its cycles do not pin the open-loop gain (K's "
                      f"standard error {ref.std_errors['K']:.0%})")
    return ref, ""


def identify_record(plan: LoopPlan, record, classifier=None, *,
                    refine: bool = True) -> LoopOutcome:
    """Identify one loop's recorded experiment: :func:`classify_record`, then (``refine``)
    :func:`refine_outcome` on the same cycles. Never raises on the data: a refusal is an
    outcome with the reason."""
    out = classify_record(plan, record, classifier)
    return refine_outcome(out, record) if refine else out


def needs_refinement(outcome: LoopOutcome) -> bool:
    """Whether :func:`refine_outcome` has work on this outcome (a classified roll / pitch /
    altitude loop; x / y are fitted already)."""
    return bool(outcome.ok and outcome.refined is None and outcome.loop in _REFINED_LOOPS
                and not outcome.refine_note)


def classify_record(plan: LoopPlan, record, classifier=None) -> LoopOutcome:
    """The class model of one loop's record, with the classifier its relay was matched to
    (the quick part, what control and the next loops need: the altitude class's controller
    holds the height where the autopilot does not). x / y come out fitted and final.

    Roll / pitch through body-rate setpoints (``rate``): the class is the closed rate loop's
    (its controller, for control); the open-loop model the filters use (mixer command ->
    angle) is :func:`refine_outcome`'s, from the motor outputs, so the outcome has no
    ``model`` until then."""
    from dynest.companion.errors import InputError
    from dynest.identification.classifier import IdentificationError
    from dynest.identification.parameters import SoiptdModel

    base = {"loop": plan.loop, "injection": plan.injection,
            "cycles": int(getattr(record, "cycles", 0)),
            "excite_s": float(getattr(record, "excite_s", 0.0))}
    try:
        clf = classifier if classifier is not None else classifier_for(plan.classifier_kind)
        y, u, sign = record.window()
        if plan.classifier_kind == "lateral":
            # the fit route (no steady cycles needed; identification.lateral_fit): the
            # closed attitude loop from the tilt, K / T from tilt to position
            from dynest.identification.lateral import identify_lateral_fit

            ident = identify_lateral_fit(record, beta=clf.beta)
            return LoopOutcome(ok=True, model=ident.model, identified=ident, **base)
        from dynest.identification.identify import IdentifyConfig

        cfg = IdentifyConfig(**_IDENTIFY_KW.get(plan.loop, {}))
        rate = _output_rate_hz(record, clf)
        # the steadiness check widens for a held stream whatever the classifier's training
        stream = _record_stream_rate_hz(record)
        if plan.classifier_kind == "rate":
            from dynest.identification.rate_loop import identify_rate_loop

            ident = identify_rate_loop(y, u, record.dt_s, record.relay, sign=sign,
                                       classifier=clf, config=cfg, output_rate_hz=rate,
                                       stream_rate_hz=stream)
            return LoopOutcome(ok=True, identified=ident, **base)
        from dynest.identification.identify import identify_loop

        ident = identify_loop(y, u, record.dt_s, record.relay, sign=sign, classifier=clf,
                              config=cfg, output_rate_hz=rate, stream_rate_hz=stream)
        m = ident.model
        cm = SoiptdModel(record.loop_sign * m.K, m.T_prop_s, m.T_drag_s, m.tau_s)
        return LoopOutcome(ok=True, model=cm, identified=ident, class_model=cm, **base)
    except (IdentificationError, InputError, ConfigError, ValueError) as exc:
        return LoopOutcome(ok=False, reason=str(exc), **base)


def refine_outcome(outcome: LoopOutcome, record) -> LoopOutcome:
    """The outcome with the refined model fitted on its record's cycles
    (:mod:`dynest.identification.refine`; the slow part, off the flight's critical path).
    Where the refinement cannot run the class model stays (``refine_note`` says why); a rate
    loop, which has no open-loop class model, is then not identified. Never raises on the
    data."""
    from dynest.identification.parameters import SoiptdModel

    if not needs_refinement(outcome):
        return outcome
    sign = record.loop_sign
    if outcome.injection == "rate":
        ref, note = _refine_open_loop(record)
        if ref is None:
            return dataclasses.replace(
                outcome, ok=False, refine_note=note,
                reason=f"closed rate loop identified ({outcome.identified.model}), but not "
                       f"the open-loop model the filters need: {note}")
    else:
        cm = outcome.class_model
        ref, note = _refine(record, SoiptdModel(sign * cm.K, cm.T_prop_s, cm.T_drag_s,
                                                cm.tau_s))
        if ref is None:
            return dataclasses.replace(outcome, refine_note=note)
    m = ref.model
    return dataclasses.replace(outcome, refined=ref, refine_note="", model=SoiptdModel(
        sign * m.K, m.T_prop_s, m.T_drag_s, m.tau_s))
