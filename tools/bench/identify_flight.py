"""``dynest bench identify-flight``: the whole in-service identification, trigger to last release.

For every vehicle preset and autopilot personality (``loopback``: actuator overrides;
``ardupilot``: GUIDED, thrust and body-rate setpoints, GUID_* parameters; ``px4``: OFFBOARD),
the service (``Service`` over real loopback UDP, :class:`~dynest.tools.bench.flight_rig.
FlightRig`) connects to the simulated vehicle **in its default world: wind with gusts,
battery sag, motor mismatch, IMU vibration and noise, sensor latency**, with no parameters
file (a first flight), streams what it asks the autopilot for (the personality grants or
caps the rates: ArduPilot at SCHED_LOOP_RATE / 2), and after a 3 s hover is asked to identify
(``request_identification``, what MAV_CMD_DO_AUTOTUNE_ENABLE and ``dynest ctl identify`` do).

Per run: loops identified (of the plan's), flight time from the trigger to the last release,
per loop the identified and true parameters (``dynest sim lumped``), their relative errors,
``J`` (honest: the identified model's optimal PD with its own gain and time scale on the true
process, :func:`~dynest.identification.cost.honest_cost`) and ``J_normalised`` (shapes only,
blind to gain and time scale), the refusal or abort reason, the largest tilt and altitude
excursion. Aggregates: ``loops_identified_min``, ``identify_flight_s_max``, ``j_max``,
``k_err_max``, ``t_drag_err_max`` (attitude and altitude loops), ``tilt_max_deg``. A loop that
is not identified counts as ``J = inf`` and as an error of ``inf`` in the maxima (so that a
missing loop cannot improve a figure).
"""

from __future__ import annotations

import asyncio
import math
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from dynest.tools.bench.identification import _finite_or_none

__all__ = ["PERSONALITIES", "bench_identify_flight", "format_report", "fly_identification"]

PERSONALITIES = ("loopback", "ardupilot", "px4")
HOVER_S = 3.0
LIMIT_S = 150.0  # simulated seconds from the trigger at most (the service's own limit aborts)


async def fly_identification(rig, limit_s: float = LIMIT_S) -> dict[str, Any]:
    """Hover, trigger, fly until the identification ends; what the session reports."""
    await rig.run(HOVER_S)
    ok, reason = rig.core.request_identification("bench")
    t0 = rig.now()
    rx0, fc0 = dict(rig.core.rx_counts), rig.core.fc_clock.t_us
    if not ok:
        return {"started": False, "reason": reason, "t_trigger": t0, "events": []}
    ident = rig.core.ident
    await rig.run(limit_s, until=lambda: not ident.active)
    if ident.active:
        rig.core.abort_identification(f"bench limit {limit_s:g} s")
        await rig.run(0.5)
    releases = [t for t, e in ident.events if ": released" in e]
    fc1 = rig.core.fc_clock.t_us
    rates = {}
    if fc0 is not None and fc1 is not None and fc1 > fc0:
        rates = {k: round((v - rx0.get(k, 0)) * 1e6 / (fc1 - fc0), 1)
                 for k, v in rig.core.rx_counts.items()}
    return {"started": True, "reason": ident.reason, "t_trigger": t0, "rates_hz": rates,
            "flight_s": (releases[-1] - t0) if releases else None,
            "events": [(round(t - t0, 3), e) for t, e in ident.events],
            "status": ident.status(), "outcomes": list(ident.outcomes),
            "records": dict(ident.records)}


def _loop_rows(outcomes, lumped, beta: float, planned=(),
               position_latency_s: float = 0.0) -> list[dict[str, Any]]:
    """One row per loop of the plan (``planned``: loop names; a loop the test never reached,
    because an earlier abort ended it, is a row ``ok: False`` saying so);
    ``position_latency_s``: the height's delivery latency, in the altitude tau the relay sees
    (:func:`~dynest.tools.bench.identification_vehicle._true_row`).

    Roll / pitch / altitude rows carry the class model (``identified``, ``rel_errors``,
    ``J``: for control) and the refined one (``refined``, ``refined_rel_errors``,
    ``J_refined``: for the filters). Through body-rate setpoints the class is the closed rate
    loop's (``closed_rate_loop``) and the open-loop model is the refinement's only, so its
    ``J`` is the refined model's."""
    from dynest.identification.plan import LoopOutcome
    from dynest.tools.bench.identification_vehicle import (
        _identified,
        _j_pairs,
        _refined_fields,
        _true_row,
    )

    outcomes = list(outcomes)
    seen = {o.loop for o in outcomes}
    outcomes += [LoopOutcome(lp, "", False, reason="not run (the test ended before it)")
                 for lp in planned if lp not in seen]
    rows, pairs, ref_pairs = [], [], []
    for o in outcomes:
        true = _true_row(lumped, o.loop, position_latency_s)
        row: dict[str, Any] = {"loop": o.loop, "injection": o.injection, "ok": o.ok,
                               "reason": o.reason or None, "true": true, "identified": None,
                               "rel_errors": None, "J": None, "J_normalised": None,
                               "refined": None, "refined_rel_errors": None, "J_refined": None,
                               "cycles": o.cycles, "excite_s": o.excite_s}
        if o.refine_note:
            row["refine_note"] = o.refine_note
        if o.ok and o.identified is not None:
            sign = -1 if o.loop == "x" else 1

            class _Rec:  # what _identified reads of a record
                loop_sign = sign

            if o.injection == "rate":  # the class is the closed rate loop's
                m = o.identified.model
                row["closed_rate_loop"] = {"K": float(m.K), "wn_rad_s": float(m.wn_rad_s),
                                           "zeta": float(m.zeta), "tau_s": float(m.tau_s)}
                pv = o.identified.provenance
                row.update(class_index=pv.class_index, agreement=pv.agreement,
                           period_s=pv.period_s, amplitude=pv.amplitude)
            else:
                fields, pair = _identified(o.identified, _Rec, o.loop, true)
                row.update({k: fields[k] for k in ("identified", "rel_errors", "class_index",
                                                    "agreement", "period_s", "amplitude")})
                if "observed" in fields:  # the lateral fit: a stand-in is not a measurement
                    row["observed"] = fields["observed"]
                if pair is not None:
                    pairs.append((row, pair))
            if o.refined is not None:
                rf, rpair = _refined_fields(o.refined, o.loop, true)
                row.update(rf)
                ref_pairs.append((row, rpair))
        rows.append(row)
    for (row, _), (j, jn) in zip(pairs, _j_pairs([p for _, p in pairs], beta), strict=True):
        row["J"] = j if math.isfinite(j) else math.inf
        row["J_normalised"] = jn if math.isfinite(jn) else math.inf
    for (row, _), (j, _jn) in zip(ref_pairs, _j_pairs([p for _, p in ref_pairs], beta),
                                  strict=True):
        row["J_refined"] = j if math.isfinite(j) else math.inf
        if row["injection"] == "rate":  # no open-loop class: the refined model is the model
            row["J"] = row["J_refined"]
    return rows


def _one(preset: str, personality: str, seed: int, calm: bool,
         progress: bool) -> dict[str, Any]:
    from dynest.identification.plan import classifier_for
    from dynest.tools.bench.flight_rig import FlightRig, rig_sim_config
    from dynest.tools.sim.world import sim_lumped_parameters

    cfg = rig_sim_config(preset=preset, personality=personality, seed=seed, calm=calm)
    lumped, _ = sim_lumped_parameters(cfg)
    t_wall = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        params = Path(tmp) / "parameters.yaml"

        async def main():
            async with FlightRig(cfg, {"parameters_file": str(params)}) as rig:
                return await fly_identification(rig)

        fl = asyncio.run(main())
    wall = time.perf_counter() - t_wall
    st = fl.get("status") or {}
    rows = _loop_rows(fl.get("outcomes", []), lumped, classifier_for("soiptd").beta,
                      st.get("loops", ()), cfg.mocap.latency_s)
    run = {
        "preset": preset, "personality": personality, "started": fl["started"],
        "reason": fl.get("reason") or None,
        "loops_planned": len(st.get("loops", [])) or 5,
        "loops_identified": sum(r["ok"] for r in rows),
        "flight_s": fl.get("flight_s"),
        "tilt_max_deg": st.get("max_tilt_deg"),
        "altitude_excursion_max_m": st.get("max_altitude_excursion_m"),
        "loops": rows, "events": fl.get("events", []), "rates_hz": fl.get("rates_hz"),
        "wall_s": wall,
    }
    if progress:
        print(f"identify-flight: {preset} {personality}: {run['loops_identified']} of "
              f"{run['loops_planned']} identified, {_g(run['flight_s'], '.1f')} s flight"
              f"{', ' + run['reason'] if run['reason'] else ''} ({wall:.0f} s wall)",
              file=sys.stderr, flush=True)
    return run


def bench_identify_flight(presets=("small_1kg", "heavy_4kg"), personalities=PERSONALITIES,
                          seed: int = 0, calm: bool = False,
                          progress: bool = True) -> dict[str, Any]:
    """Every preset x personality (module docstring); one JSON-able dict."""
    from dynest.companion.errors import InputError
    from dynest.tools.sim.vehicle.presets import PRESETS as SIM_PRESETS

    for p in presets:
        if p not in SIM_PRESETS:
            raise InputError(f"unknown vehicle preset {p!r}; available: {sorted(SIM_PRESETS)}")
    for p in personalities:
        if p not in PERSONALITIES:
            raise InputError(f"unknown personality {p!r}; available: {list(PERSONALITIES)}")
    t0 = time.perf_counter()
    runs = [_one(pr, pe, seed, calm, progress) for pr in presets for pe in personalities]
    inf = math.inf

    def worst(key: str, loops: tuple[str, ...]) -> float:
        vals = []
        for r in runs:
            for lp in r["loops"]:
                if lp["loop"] not in loops:
                    continue
                # the filters' model: the refined one where the refinement ran
                e = (lp["refined_rel_errors"] or lp["rel_errors"] or {}).get(key)
                vals.append(abs(e) if e is not None else inf)
            planned = {lp["loop"] for lp in r["loops"]}
            vals += [inf] * len([x for x in loops if x not in planned])
        return max(vals) if vals else inf

    js = [lp["J"] if lp["J"] is not None else inf for r in runs for lp in r["loops"]]
    js += [inf] * sum(5 - len(r["loops"]) for r in runs)
    flights = [r["flight_s"] if r["flight_s"] is not None else inf for r in runs]
    return _finite_or_none({
        "presets": list(presets), "personalities": list(personalities), "seed": seed,
        "disturbances_on": not calm,
        "runs": runs,
        "loops_identified_min": min(r["loops_identified"] for r in runs),
        "identify_flight_s_max": max(flights),
        "j_max": max(js),
        "k_err_max": worst("K", ("roll", "pitch", "altitude")),
        "t_drag_err_max": worst("T_drag_s", ("roll", "pitch", "altitude")),
        "tilt_max_deg": max((r["tilt_max_deg"] or 0.0) for r in runs),
        "targets": {"loops_identified_min": 5, "identify_flight_s_max": 60.0, "j_max": 1.10,
                    "k_err_max": 0.05, "t_drag_err_max": 0.05},
        "notes": [
            ("the simulator's default world: wind with gusts, battery sag, motor mismatch, "
             "IMU vibration and noise, sensor latency" if not calm else
             "wind OFF (--calm, diagnosis only); every other disturbance on"),
            "the service over real loopback UDP, no parameters file (a first flight), streams "
            "at the rates the personality grants",
            "J honest: the identified model's optimal PD with its own gain and time scale on "
            "the true process; J_normalised: shapes only",
            "a loop not identified counts as inf in j_max, k_err_max, t_drag_err_max (null "
            "in the JSON: not finite)",
            "rates_hz: messages received per second of autopilot time during the test",
            "J: the class model's (control); k_err_max / t_drag_err_max: the refined model's "
            "(the filters'; the class model's where the refinement did not run). Through "
            "body-rate setpoints the class is the closed rate loop's and J is the refined "
            "open-loop model's",
        ],
        "wall_seconds": time.perf_counter() - t0,
        "python": platform.python_version(),
    })


def _g(x, fmt: str = ".3g") -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and math.isinf(x):
        return "inf"
    return format(x, fmt)


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:+.0f}%"


def format_report(r: dict[str, Any]) -> str:
    lines = [
        "in-service identification over UDP, seed {} ({})".format(
            r["seed"], "DISTURBANCES ON: wind gusts, battery sag, motor mismatch, vibration, "
            "latency" if r["disturbances_on"] else "wind off (diagnosis)"),
        f"loops identified min {r['loops_identified_min']} (target 5), flight max "
        f"{_g(r['identify_flight_s_max'], '.1f')} s (<= 60), J max {_g(r['j_max'])} "
        f"(<= 1.10), K err max {_g(r['k_err_max'])}, T_drag err max "
        f"{_g(r['t_drag_err_max'])} (<= 0.05), tilt max {_g(r['tilt_max_deg'], '.1f')} deg",
    ]
    for run in r["runs"]:
        lines.append(f"{run['preset']:<10} {run['personality']:<9} identified "
                     f"{run['loops_identified']}/{run['loops_planned']}  flight "
                     f"{_g(run['flight_s'], '.1f')} s  tilt max {_g(run['tilt_max_deg'], '.1f')}"
                     f" deg  alt exc {_g(run['altitude_excursion_max_m'], '.2f')} m"
                     + (f"  ({run['reason']})" if run["reason"] else ""))
        for lp in run["loops"]:
            if lp["ok"]:
                e = lp["rel_errors"] or {}
                lines.append(f"    {lp['loop']:<8} {lp['injection']:<8} J {_g(lp['J'])} "
                             f"(normalised {_g(lp['J_normalised'])})  "
                             + ("class " if lp.get("refined") else "")
                             + "  ".join(f"{k} {_pct(v)}" for k, v in e.items()))
                if lp.get("refined_rel_errors"):
                    obs = lp.get("refined_observed") or {}
                    lines.append(
                        f"    {'':<8} {'':<8} refined J {_g(lp['J_refined'])}  " + "  ".join(
                            f"{k} {_pct(v)}{'' if obs.get(k, True) else ' (prior)'}"
                            for k, v in lp["refined_rel_errors"].items()))
            else:
                lines.append(f"    {lp['loop']:<8} {lp['injection']:<8} not identified: "
                             f"{(lp['reason'] or '')[:110]}")
    lines.append(f"{r['wall_seconds']:.0f} s wall, Python {r['python']}")
    return "\n".join(lines)
