"""``dynest bench vehicle-identification``: closed-loop MRFT on the simulated vehicle.

For each vehicle preset (``small_1kg``, ``heavy_4kg``) and each loop (roll, pitch, altitude,
x, y), a fresh :class:`~dynest.tools.sim.world.World` (seeded; **every disturbance at the
world's defaults: wind with gusts, battery sag, motor mismatch, IMU vibration and noise,
actuator delay and sensor latency**) hovers, is switched to GUIDED, and
:class:`~dynest.identification.experiment.MrftExperiment` runs the relay in closed loop with
it, fed only what the product would receive (:mod:`dynest.companion.samples`):

* the FC's attitude estimate (ATTITUDE_QUATERNION) at the rate a stock link streams it
  (``ATTITUDE_HZ``, 250 Hz), stamped with its measurement time;
* motion-capture poses (the external position source) at their rate, stamped with their
  measurement time;
* the motor outputs (SERVO_OUTPUT_RAW, 1000-2000 us -> 0..1, at ``ACTUATOR_HZ``, 100 Hz)
  unmixed into :class:`~dynest.companion.samples.CommandSample` (trim learning).

Setpoints go to the FC as the link would deliver them: an
:class:`~dynest.identification.experiment.ActuatorSetpoint` to ``set_actuator_controls``
(SET_ACTUATOR_CONTROL_TARGET group 0), an
:class:`~dynest.identification.experiment.AttitudeSetpoint` or ``RateSetpoint`` to
``set_attitude_target``; at the release the bench does what the ``Release`` says (clear the
override, GUIDED position hold at its ``hold``: where the vehicle stops) and watches
``RELEASE_WATCH_S`` of the hand-back: ``release_tilt_max_deg``, ``release_travel_m``.

Identification: :func:`~dynest.identification.identify.identify_loop` with the shipped SOIPTD
classifier (its manifest's beta, sample rate, relay settings; relay amplitude ``h`` per loop
within the manifest's range). Lateral x / y: the relay sees the FC's closed attitude loop in
cascade with the FOIPTD ``K e^{-tau s} / ((T s + 1) s)``; it is identified as a SOIPTD whose
slow pole is ``T`` and whose fast pole (and delay) stand for the closed inner loop: identified
``T`` (= the slow pole) and ``K`` are compared with the true FOIPTD ``T`` and ``K``; the fast
pole and delay are reported apart. ``lateral_identify`` picks the identifier of x / y: by
default :func:`identify_lateral_record`, the dedicated lateral classifier
(``identification/lateral.py``; the experiment then uses the relay settings of its
manifest); ``None`` (CLI ``--soiptd-lateral``) fits the cascade with the SOIPTD classifier.

Truth: :func:`~dynest.tools.sim.world.sim_lumped_parameters` (= ``dynest sim lumped``), the
altitude ``tau`` as the relay sees it: the plant's plus the motion-capture delivery latency
(the relay switches on the delivered height; the filters fuse the fixes at their measurement
time and model the plant's alone, ``plant_tau_s`` in the row).
Figures per loop: true and identified parameters, relative errors (x / y: ``K`` and ``T``
only; the bare FOIPTD's ``tau`` is the position latency, the identified delay also holds the
closed attitude loop's), ``J(identified, true)``
(:func:`~dynest.identification.cost.joint_cost`, each model with its own optimal PD, as
``dynest bench identification`` computes it; for x / y between the identified SOIPTD cascade
and the SOIPTD made of the *true* ``K``, ``T`` with the *identified* inner pole and delay,
i.e. what the FOIPTD errors cost), relay cycles, seconds of excitation and settling, refusal
or abort reason, max excursions (tilt, altitude, lateral). ``calm`` (CLI ``--calm``)
switches the wind off, for diagnosis only; the default and the report say the disturbances
are on.

Every loop gets a fresh world of the same seed, so all loops of a preset meet the same wind.
"""

from __future__ import annotations

import dataclasses
import math
import platform
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from dynest.companion.profiles import OutputMap
from dynest.filters.mixer import unmix
from dynest.identification.plan import LoopPlan, flight_plan
from dynest.identification.plan import experiment_config as plan_experiment_config
from dynest.tools.bench.identification import _finite_or_none, j_both_vs_true

_SIM_OUTPUTS = OutputMap.uniform(1000.0, 2000.0)  # the simulated vehicle's PWM range

__all__ = ["DEFAULT_H", "PRESETS", "LOOPS", "run_loop", "identify_record", "refine_record",
           "identify_lateral_record", "identify_lateral_class_record",
           "bench_vehicle_identification", "format_report"]

PRESETS = ("small_1kg", "heavy_4kg")
LOOPS = ("roll", "pitch", "altitude", "x", "y")
#: relay amplitude per loop on the actuator-override path (the product's flight plan)
DEFAULT_H = {p.loop: p.h for p in flight_plan(actuator_override=True)}
HOVER_BEFORE_S = 3.0
#: what a stock link streams (ArduPilot: ATTITUDE_QUATERNION 250 Hz at SCHED_LOOP_RATE 400
#: with SR rates, SERVO_OUTPUT_RAW 100 Hz); the bench feeds the experiment at these rates
ATTITUDE_HZ = 250.0
ACTUATOR_HZ = 100.0  # simulated hover after boot before GUIDED (start transients)
SIM_LIMIT_S = 40.0  # simulated seconds per loop at most (the envelope's duration aborts first)
RELEASE_WATCH_S = 4.0  # simulated seconds watched after the release (the hand-back's tilt)

_clf_cache: dict[str, Any] = {}


def _classifier(loop: str = ""):
    """The SOIPTD classifier, or the plan's own for the altitude loop."""
    if loop == "altitude":
        from dynest.identification.plan import classifier_for

        return classifier_for("altitude")
    if "clf" not in _clf_cache:
        from dynest.identification.classifier import Classifier

        _clf_cache["clf"] = Classifier.load()
    return _clf_cache["clf"]


def _world_config(preset: str, seed: int, calm: bool = False):
    """The world's defaults (every disturbance on), lockstep; ``calm``: wind off."""
    from dynest.tools.sim.config import SimConfig

    cfg = SimConfig(seed=seed, time_scale=0.0)
    v = dataclasses.replace(cfg.vehicle, preset=preset)
    if calm:
        v = dataclasses.replace(v, wind=dataclasses.replace(v.wind, enabled=False))
    return dataclasses.replace(cfg, vehicle=v,
                               truth=dataclasses.replace(cfg.truth, enabled=False))


def experiment_config(loop: str, h: float | None = None, classifier=None, **kw):
    """The product's experiment of ``loop`` on the actuator-override path
    (:func:`dynest.identification.plan.experiment_config`), matched to ``classifier``'s
    manifest (default: the altitude classifier for altitude, the SOIPTD classifier for the
    other loops)."""
    plan = next(p for p in flight_plan(actuator_override=True) if p.loop == loop)
    plan = LoopPlan(loop, plan.injection, float(h or plan.h))
    return plan_experiment_config(plan, classifier or _classifier(loop), **kw)


@dataclasses.dataclass
class LoopRun:
    """One loop's run on the simulator."""

    record: Any  # ExperimentRecord | None
    phase: str
    abort_reason: str
    sim_seconds: float  # from GUIDED to the release
    wall_seconds: float
    world: Any
    # over RELEASE_WATCH_S after the release (the autopilot's GUIDED position hold at the
    # Release's hold): largest tilt (rad), horizontal distance from the release point (m)
    release_tilt_max_rad: float = 0.0
    release_travel_m: float = 0.0


def run_loop(preset: str, loop: str, *, seed: int = 0, h: float | None = None,
             config=None, hover_s: float = HOVER_BEFORE_S,
             sim_limit_s: float = SIM_LIMIT_S, world_config=None,
             release_watch_s: float = RELEASE_WATCH_S, hold_at_release: bool = False,
             attitude_hz: float | None = ATTITUDE_HZ,
             actuator_hz: float | None = ACTUATOR_HZ) -> LoopRun:
    """Hover ``preset``, switch to GUIDED, run the experiment of ``loop`` until done or
    aborted (product-side samples only; see the module docstring), then do what the
    Release says (clear the override, GUIDED position hold at its ``hold``) and watch
    ``release_watch_s`` of the hand-back (largest tilt). ``hold_at_release``: hold at the
    release point instead of the Release's hold (the former hand-back, for comparison).
    ``attitude_hz`` / ``actuator_hz``: the rates the link streams the attitude estimate and
    the motor outputs at (None: every FC tick, 1 kHz, as no stock link streams them); the
    motion capture comes at its own rate."""
    from dynest.companion.errors import InputError
    from dynest.companion.samples import AttitudeSample, CommandSample, PositionSample
    from dynest.filters.quat import euler_from_quat
    from dynest.identification.experiment import (
        ActuatorSetpoint,
        AttitudeSetpoint,
        MrftExperiment,
        RateSetpoint,
        Release,
    )
    from dynest.tools.sim.fc.modes import FlightMode
    from dynest.tools.sim.world import World

    t_wall = time.perf_counter()
    world = World(world_config or _world_config(preset, seed))
    for _ in range(int(round(hover_s / world.dt_s))):
        world.step()
    ack = world.set_mode(FlightMode.GUIDED)
    if not ack:
        raise RuntimeError(f"GUIDED refused: {ack.reason}")
    exp = MrftExperiment(config or experiment_config(loop, h))
    last_att_t = last_pwm = None
    att_us = 0 if attitude_hz is None else int(round(1e6 / attitude_hz))
    pwm_us = 0 if actuator_hz is None else int(round(1e6 / actuator_hz))
    next_att = next_pwm = 0
    guided = int(FlightMode.GUIDED)
    t0 = world.t_us
    limit_us = t0 + int(sim_limit_s * 1e6)
    out = exp.setpoint

    def apply(sp) -> None:
        if isinstance(sp, ActuatorSetpoint):
            world.set_actuator_controls(sp.as_controls())
        elif isinstance(sp, AttitudeSetpoint):
            world.set_attitude_target(sp.q_ned_from_body, None, sp.thrust)
        elif isinstance(sp, RateSetpoint):
            world.set_attitude_target(None, sp.body_rates_frd_rad_s, sp.thrust)

    while exp.active and world.t_us < limit_us:
        world.step()
        if world.mode != guided:
            out = exp.report_mode(False, FlightMode(world.mode).name)
        pwm = world.motor_pwm_us
        if pwm != last_pwm and world.t_us >= next_pwm:  # SERVO_OUTPUT_RAW at its stream rate
            last_pwm = pwm
            next_pwm = max(next_pwm + pwm_us, world.t_us + 1) if pwm_us else 0
            out = exp.step(CommandSample(world.t_us, *unmix(_SIM_OUTPUTS.normalise(pwm))))
        att = world.attitude
        if att.t_us != last_att_t and att.t_us >= next_att:  # the link's attitude stream
            last_att_t = att.t_us
            next_att += att_us
            if next_att <= att.t_us:
                next_att = att.t_us + att_us
            out = exp.step(AttitudeSample(att.t_us, att.q_ned_from_body))
        mc = world.mocap
        if mc is not None:
            out = exp.step(PositionSample(mc.t_measured_us, mc.pos_ned_m))
        if isinstance(out, Release):
            break
        apply(out)
    if exp.active:
        exp.abort(f"simulation limit {sim_limit_s:g} s reached")
    t_release = world.t_us
    # hand control back as the Release says: clear the override, hold at its hold
    rel = exp.setpoint
    assert isinstance(rel, Release)
    if rel.clear_override:
        world.set_actuator_controls((math.nan,) * 4)
    if world.mode == guided:
        if rel.hold is not None:
            hold = rel.hold.release_pos_ned_m if hold_at_release else rel.hold.pos_ned_m
            world.set_position_target(hold or rel.hold.pos_ned_m, None, None,
                                      rel.hold.yaw_rad, None)
        else:  # no position known: the FC's own hold where it is
            est = world.position_estimate
            if est is not None:
                world.set_position_target(est[0], None, None, None, None)
    est = world.position_estimate
    p_rel = est[0] if est is not None else None
    tilt_max = travel = 0.0
    for _ in range(int(round(release_watch_s / world.dt_s))):
        world.step()
        r, p, _ = euler_from_quat(world.attitude.q_ned_from_body)
        tilt_max = max(tilt_max, abs(r), abs(p))
        est = world.position_estimate
        if est is not None and p_rel is not None:
            travel = max(travel, math.hypot(est[0][0] - p_rel[0], est[0][1] - p_rel[1]))
    try:
        rec = exp.record()
    except InputError:  # nothing recorded (aborted in the settle phase)
        rec = None
    return LoopRun(rec, exp.phase.value, exp.reason, (t_release - t0) * 1e-6,
                   time.perf_counter() - t_wall, world, tilt_max, travel)


def identify_record(record, classifier=None, config=None):
    """The shipped SOIPTD identification of a recorded run's window (``identify_loop``;
    altitude: with the altitude classifier)."""
    from dynest.identification.identify import IdentifyConfig, identify_loop

    y, u, sign = record.window()
    return identify_loop(y, u, record.dt_s, record.relay, sign=sign,
                         classifier=classifier or _classifier(record.loop),
                         config=config or IdentifyConfig())


def identify_lateral_record(record, classifier=None, config=None):
    """A lateral run as the product identifies it (:func:`dynest.identification.plan.
    identify_record`): the lateral fit (:func:`dynest.identification.lateral.
    identify_lateral_fit`; no steady cycles needed), the controller at the lateral
    classifier's beta. ``classifier``, ``config``: ignored (the class route's)."""
    from dynest.identification.lateral import identify_lateral_fit, lateral_classifier

    return identify_lateral_fit(record, beta=lateral_classifier().beta)


def identify_lateral_class_record(record, classifier=None, config=None):
    """A lateral run through the dedicated lateral classifier
    (:func:`dynest.identification.lateral.identify_lateral_loop`): the swap-in for
    :func:`identify_record` on x / y (``bench_vehicle_identification(lateral_identify=...)``).

    The experiment flips the relay's *input* for a negative-gain loop (the recorded ``y`` vs
    ``u`` loop has gain ``|K|``); ``identify_lateral_loop`` expects the output flipped
    instead, so it gets ``loop_sign * y`` with ``gain_sign = loop_sign`` (the same record)."""
    from dynest.identification.identify import IdentifyConfig
    from dynest.identification.lateral import identify_lateral_loop

    y, u, sign = record.window()
    return identify_lateral_loop(record.loop_sign * y, u, record.dt_s, record.relay,
                                 gain_sign=record.loop_sign, sign=sign, classifier=classifier,
                                 config=config or IdentifyConfig())


def _lateral_manifest_classifier():
    from dynest.identification.lateral import lateral_classifier

    return lateral_classifier()


# the relay of an x / y run must match the classifier that will identify it (its manifest)
identify_lateral_record.manifest_classifier = _lateral_manifest_classifier  # type: ignore[attr-defined]
identify_lateral_class_record.manifest_classifier = _lateral_manifest_classifier  # type: ignore[attr-defined]


# ---------------------------------------------------------------------- the benchmark
def _rel(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or not (math.isfinite(a) and math.isfinite(b)) or b == 0:
        return None
    return a / b - 1.0


def _true_row(lumped, loop: str, position_latency_s: float = 0.0) -> dict[str, float]:
    """The true loop as the relay sees it. Altitude: ``tau_s`` is the plant's tau (what
    the filters model: ``dynest sim lumped``) plus ``position_latency_s``, the delivery
    latency of the height the relay switches on (what the MRFT identifies); the plant's
    alone is ``plant_tau_s``."""
    t = getattr(lumped, loop)
    if loop in ("x", "y"):
        return {"K": t.K, "T_s": t.T_s, "tau_s": t.tau_s}
    row = {"K": t.K, "T_prop_s": t.T_prop_s, "T_drag_s": t.T_drag_s, "tau_s": t.tau_s}
    if loop == "altitude":
        row["tau_s"] = t.tau_s + position_latency_s
        row["plant_tau_s"] = t.tau_s
    return row


def _identified_row(ident, loop: str, loop_sign: int) -> dict[str, float]:
    """Identified parameters in the loop's own sign convention. A SOIPTD fit of a lateral
    loop: ``T`` is its slow pole, the fast pole and the delay stand for the FC's closed
    attitude loop (``inner_pole_s``, ``inner_delay_s``); a FOIPTD-type model (``T_s``) from a
    lateral identifier is taken as it is."""
    m = ident.model
    if hasattr(m, "T_s"):  # a lateral identifier's FOIPTD: K signed already, T_i apart
        row = {"K": float(m.K), "T_s": float(m.T_s)}
        if hasattr(ident, "inner_lag_s"):
            row["inner_pole_s"] = float(ident.inner_lag_s)
        row["inner_delay_s"] = float(m.tau_s)  # total: closed inner loop + latency
        return row
    k = loop_sign * float(m.K)
    if loop in ("x", "y"):
        return {"K": k, "T_s": float(m.T_drag_s), "inner_pole_s": float(m.T_prop_s),
                "inner_delay_s": float(m.tau_s)}
    return {"K": k, "T_prop_s": float(m.T_prop_s), "T_drag_s": float(m.T_drag_s),
            "tau_s": float(m.tau_s)}


def _j_pairs(pairs: list[tuple[tuple, tuple]], beta: float) -> list[tuple[float, float]]:
    """``(J honest, J normalised)`` of (identified, true) SOIPTD parameter tuples
    (:func:`~dynest.tools.bench.identification.j_both_vs_true`)."""
    from dynest.identification.processes import SoiptdBatch

    if not pairs:
        return []
    ident = SoiptdBatch.of(*(np.array([p[0][k] for p in pairs]) for k in range(4)))
    true = SoiptdBatch.of(*(np.array([p[1][k] for p in pairs]) for k in range(4)))
    honest, norm = j_both_vs_true(ident, true, beta)
    return [(float(a), float(b)) for a, b in zip(honest, norm, strict=True)]


def refine_record(record, ident):
    """The refined model of a roll / pitch / altitude run
    (:func:`dynest.identification.refine.refine_loop`, started from the class model)."""
    from dynest.identification.refine import refine_loop

    return refine_loop(record, ident.model)


def _refined_fields(ref, loop: str, true: dict[str, float]) -> tuple[dict, tuple]:
    """Row fields of a refinement and its ``(refined, true)`` SOIPTD pair for J."""
    m = ref.model
    ir = {"K": float(m.K), "T_prop_s": float(m.T_prop_s), "T_drag_s": float(m.T_drag_s),
          "tau_s": float(m.tau_s)}
    errors = {k: _rel(ir[k], true[k]) for k in ir}
    errors["K_over_T_drag"] = _rel(ir["K"] / ir["T_drag_s"], true["K"] / true["T_drag_s"])
    fields = {"refined": ir, "refined_rel_errors": errors,
              "refined_observed": dict(ref.observed),
              "refined_std_errors": {k: (v if math.isfinite(v) else None)
                                     for k, v in ref.std_errors.items()},
              "refined_harmonics": list(ref.harmonics), "refined_cycles": ref.cycles,
              "refined_residual_rms": ref.residual_rms, "J_refined": None}
    pair = (tuple(ir.values()), (true["K"], true["T_prop_s"], true["T_drag_s"], true["tau_s"]))
    return fields, pair


def _identified(ident, rec, loop: str, true: dict[str, float]) -> tuple[dict, tuple | None]:
    """Row fields of one identification and its ``(identified, true)`` SOIPTD pair for J."""
    ir = _identified_row(ident, loop, rec.loop_sign)
    compared = (("K", "T_s") if loop in ("x", "y")  # lateral tau: apart
                else ("K", "T_prop_s", "T_drag_s", "tau_s"))
    errors = {k: _rel(ir.get(k), true[k]) for k in compared}
    pv = ident.provenance
    out: dict[str, Any] = {
        "identified": ir, "rel_errors": errors, "class_index": pv.class_index,
        "cycle_classes": list(pv.cycle_classes), "agreement": pv.agreement,
        "cycles_to_steady": pv.cycles_to_steady, "cycles_used": pv.cycles_used,
        "period_s": pv.period_s, "amplitude": pv.amplitude, "J": None,
    }
    if getattr(ident, "observed", None) is not None:  # the lateral fit: what it did not see
        out["observed"] = dict(ident.observed)
    m = getattr(ident, "cascade", ident.model)  # a lateral identifier's SOIPTD cascade
    if not hasattr(m, "T_prop_s"):  # a FOIPTD-only lateral model: no SOIPTD J here
        return out, None
    ident_t = (float(m.K), float(m.T_prop_s), float(m.T_drag_s), float(m.tau_s))
    if loop in ("x", "y"):  # the FOIPTD part: true K, T with the identified inner loop
        return out, (ident_t, (abs(true["K"]), ident_t[1], true["T_s"], ident_t[3]))
    errors["K_over_T_drag"] = _rel(ir["K"] / ir["T_drag_s"], true["K"] / true["T_drag_s"])
    return out, (ident_t, (true["K"], true["T_prop_s"], true["T_drag_s"], true["tau_s"]))


def bench_vehicle_identification(presets: tuple[str, ...] | list[str] = PRESETS, seed: int = 0,
                                 loops: tuple[str, ...] | list[str] = LOOPS,
                                 h: dict[str, float] | None = None,
                                 lateral_identify: Callable | None = identify_lateral_record,
                                 calm: bool = False,
                                 progress: bool = True) -> dict[str, Any]:
    """Closed-loop MRFT on each preset and loop (see the module docstring); one JSON-able
    dict. ``lateral_identify(record) -> identified`` identifies x / y (default: the dedicated
    lateral classifier; ``None``: the SOIPTD classifier on the cascade); ``h`` overrides relay
    amplitudes per loop;
    ``calm`` switches the wind off (diagnosis only: every other disturbance stays on)."""
    import sys

    from dynest.companion.errors import InputError
    from dynest.identification.classifier import IdentificationError
    from dynest.tools.sim.vehicle.presets import PRESETS as SIM_PRESETS
    from dynest.tools.sim.world import sim_lumped_parameters

    for p in presets:
        if p not in SIM_PRESETS:
            raise InputError(f"unknown vehicle preset {p!r}; available: {sorted(SIM_PRESETS)}")
    for lp in loops:
        if lp not in LOOPS:
            raise InputError(f"unknown loop {lp!r}; loops: {list(LOOPS)}")
    amp = dict(DEFAULT_H, **(h or {}))
    clf = _classifier()
    t_start = time.perf_counter()
    rows: list[dict[str, Any]] = []
    j_pairs: list[tuple[dict, tuple]] = []  # (where to put J, (identified, true))
    disturbances: dict[str, Any] = {}
    for preset in presets:
        wcfg = _world_config(preset, seed, calm=calm)
        lumped, tau_note = sim_lumped_parameters(wcfg)
        for loop in loops:
            exp_clf = None  # the x / y relay follows the lateral identifier's manifest
            if loop in ("x", "y") and lateral_identify is not None:
                get = getattr(lateral_identify, "manifest_classifier", None)
                exp_clf = get() if get is not None else None
            run = run_loop(preset, loop, seed=seed, world_config=wcfg,
                           config=experiment_config(loop, amp[loop], classifier=exp_clf))
            disturbances.setdefault(preset, run.world.disturbances())
            rec = run.record
            row: dict[str, Any] = {
                "preset": preset, "loop": loop, "h": amp[loop],
                "true": _true_row(lumped, loop, wcfg.mocap.latency_s),
                "identified": None, "rel_errors": None,
                "J": None, "phase": run.phase, "abort_reason": run.abort_reason or None,
                "refusal_reason": None,
                "relay_cycles": rec.cycles if rec else 0,
                "excite_seconds": rec.excite_s if rec else 0.0,
                "settle_seconds": rec.settle_s if rec else run.sim_seconds,
                "sim_seconds": run.sim_seconds, "wall_seconds": run.wall_seconds,
                "trim": rec.trim if rec else None,
                "max_excursion": rec.max_excursion if rec else None,
                "peak_band": rec.relay.peak_noise_band if rec else None,
                "release_tilt_max_deg": math.degrees(run.release_tilt_max_rad),
                "release_travel_m": run.release_travel_m,
                "tau_note": tau_note,
            }
            if rec is not None and run.phase == "done":
                lateral = loop in ("x", "y") and lateral_identify is not None
                ident_fn = lateral_identify if lateral else identify_record
                try:
                    ident = ident_fn(rec)
                except (IdentificationError, InputError) as exc:
                    row["refusal_reason"] = str(exc)
                else:
                    fields, pair = _identified(ident, rec, loop, row["true"])
                    row.update(fields)
                    if pair is not None:
                        j_pairs.append(((row, "J"), pair))
                    if loop not in ("x", "y"):
                        try:
                            ref = refine_record(rec, ident)
                        except (InputError, ValueError) as exc:
                            row["refine_error"] = str(exc)
                        else:
                            rfields, rpair = _refined_fields(ref, loop, row["true"])
                            row.update(rfields)
                            j_pairs.append(((row, "J_refined"), rpair))
            rows.append(row)
            if progress:
                what = row["abort_reason"] or row["refusal_reason"] or "identified"
                print(f"vehicle identification: {preset} {loop}: {run.phase}, {what} "
                      f"({run.sim_seconds:.1f} s simulated, {run.wall_seconds:.1f} s wall)",
                      file=sys.stderr, flush=True)
    if progress and j_pairs:
        print(f"vehicle identification: J for {len(j_pairs)} loop(s) ...", file=sys.stderr,
              flush=True)
    for ((where, key), _), (j, jn) in zip(j_pairs, _j_pairs([p for _, p in j_pairs], clf.beta),
                                          strict=True):
        where[key] = j if math.isfinite(j) else None
        where[key + "_infinite"] = not math.isfinite(j)
        where[key + "_normalised"] = jn if math.isfinite(jn) else None
    n_ident = sum(r["identified"] is not None for r in rows)
    js = [r["J"] for r in rows if r["J"] is not None]
    off = ["wind (--calm)"] if calm else []
    return _finite_or_none({
        "presets": list(presets), "loops": list(loops), "seed": seed,
        "rows": rows,
        "loops_run": len(rows), "identified": n_ident,
        "aborted": sum(r["phase"] == "aborted" for r in rows),
        "refused": sum(r["refusal_reason"] is not None for r in rows),
        "j_within_1_10": sum(j <= clf.j_max for j in js), "j_max_threshold": clf.j_max,
        "disturbances_on": not calm,
        "disturbances_off": off,
        "disturbances": disturbances,
        "setup": {"classifier": clf.source, "beta": clf.beta,
                  "sample_rate_hz": clf.sample_rate_hz, "h": amp,
                  "peak_band_fraction_of_amplitude": clf.peak_band_fraction,
                  "hover_before_s": HOVER_BEFORE_S,
                  "lateral_identifier": getattr(lateral_identify, "__name__", "custom")
                  if lateral_identify else "soiptd classifier (SOIPTD fit of the cascade)"},
        "notes": [
            ("all simulator disturbances at the world defaults" if not calm else
             "wind OFF (--calm, diagnosis); every other disturbance at the world defaults")
            + " (wind mean + gusts, battery sag, motor mismatch, IMU vibration and noise, "
            "blade flapping, gyroscopic, actuator delay, sensor latency); product-side "
            "samples only",
            "J(identified, true) honest: the identified model's optimal PD in physical units "
            "applied to the true process over the true process's own (cost.honest_cost); "
            "J_normalised: the key-set cost on unit-gain, unit-frequency processes (blind to "
            "gain and time scale); x / y: the identified SOIPTD vs the true FOIPTD K, T with "
            "the identified inner pole and delay",
            "refined (roll / pitch / altitude): identification.refine on the record's steady "
            "window, relay output on the grid -> output series; a parameter with a relative "
            "standard error above 10 % is refined_observed False and keeps the class value; "
            "J_refined: honest J of the refined model",
            "K and T_drag separately are not pinned by a J-equivalent class shape; "
            "K / T_drag (and J) are",
            "x / y: the FOIPTD's tau is the position latency only; the identified delay "
            "(inner_delay_s / tau_s) also holds the closed attitude loop's, so it is not "
            "compared",
        ],
        "wall_seconds": time.perf_counter() - t_start,
        "python": platform.python_version(),
    })


def _g(x, fmt: str = ".4g") -> str:
    return "-" if x is None else format(x, fmt)


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:+.0f}%"


def format_report(result: dict[str, Any]) -> str:
    """Human-readable table of :func:`bench_vehicle_identification`'s dict."""
    r = result
    dist = ("DISTURBANCES ON (wind gusts, battery sag, motor mismatch, vibration, latency: "
            "world defaults)" if r["disturbances_on"] else
            "disturbances on EXCEPT " + ", ".join(r["disturbances_off"]) + " (diagnosis)")
    lines = [
        f"closed-loop MRFT on the simulated vehicle, seed {r['seed']}; {dist}",
        f"loops {r['loops_run']}: identified {r['identified']}, refused {r['refused']}, "
        f"aborted {r['aborted']}; J <= {r['j_max_threshold']:g}: {r['j_within_1_10']}",
    ]
    for row in r["rows"]:
        t, i, e = row["true"], row["identified"], row["rel_errors"]
        head = (f"{row['preset']:<10} {row['loop']:<8} h={row['h']:g}  {row['phase']:<7} "
                f"cycles {row['relay_cycles']:>2}  excite {row['excite_seconds']:.1f} s  "
                f"settle {row['settle_seconds']:.1f} s")
        ex = row["max_excursion"]
        if ex:
            head += (f"  max tilt {math.degrees(ex['tilt_rad']):.1f} deg, alt "
                     f"{ex['altitude_m']:.2f} m, lat {ex['lateral_m']:.2f} m")
        if row.get("release_tilt_max_deg") is not None:
            head += f"  after release: tilt {row['release_tilt_max_deg']:.1f} deg"
        lines.append(head)
        keys = list(t)
        lines.append("    true        " + "  ".join(f"{k} {_g(t[k])}" for k in keys))
        if i is not None:
            obs = row.get("observed") or {}
            lines.append("    identified  " + "  ".join(
                f"{k} {_g(i.get(k))}{' (not observed)' if obs.get(k) is False else ''}"
                for k in i))
            lines.append("    rel error   " + "  ".join(f"{k} {_pct(v)}" for k, v in e.items())
                         + f"   J {_g(row.get('J'), '.3f')}"
                         + (" (inf)" if row.get("J_infinite") else "")
                         + f" (normalised {_g(row.get('J_normalised'), '.3f')})")
        if row.get("refined") is not None:
            ro, re_ = row["refined_observed"], row["refined_rel_errors"]
            lines.append("    refined     " + "  ".join(
                f"{k} {_g(v)}{'' if ro.get(k, True) else ' (not observed)'}"
                for k, v in row["refined"].items()))
            lines.append("    rel error   " + "  ".join(f"{k} {_pct(v)}" for k, v in re_.items())
                         + f"   J {_g(row.get('J_refined'), '.3f')}")
        if row.get("refine_error"):
            lines.append(f"    refinement failed: {row['refine_error']}")
        if row["abort_reason"]:
            lines.append(f"    aborted: {row['abort_reason']}")
        if row["refusal_reason"]:
            lines.append(f"    refused: {row['refusal_reason']}")
    lines.append(f"{r['wall_seconds']:.0f} s wall, Python {r['python']}")
    return "\n".join(lines)
