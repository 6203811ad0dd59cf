"""``dynest demo``: the whole job on the built-in simulated vehicle, over UDP, faster than real
time.

1. **Identify.** The simulated vehicle (its default world: wind with gusts, battery sag, motor
   mismatch, IMU vibration and noise, sensor latency) hovers at 1.5 m (it starts airborne);
   the service (``Service`` over loopback UDP, no parameters file: a first flight) is asked to
   identify (what ``dynest ctl identify`` or MAV_CMD_DO_AUTOTUNE_ENABLE do) and runs the
   paper's sequence, altitude, roll, pitch, x, y, through the personality's injection, with
   every STATUSTEXT shown as it happens; the results go to ``OUT/parameters.yaml``.
2. **Compare.** The same vehicle flies the figure-eight on 10 Hz motion capture twice: its
   position controller fed once the raw fixes, once dynest's ODOMETRY (the service on the
   identified parameters). Printed: identified vs true parameters and J per loop, the
   estimate RMSE / lag table against truth (the paper's layout) and the tracking RMSE of both
   runs; with the ``plot`` extra, PNG plots in ``OUT``.

A loop the identification did not give is flown with the simulator's true parameters for
that loop, and the summary says so: the comparison needs all five.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["run_demo", "format_summary"]

FIGURE_EIGHT_HOVER_S = 3.0


def _say(text: str, quiet: bool) -> None:
    if not quiet:
        print(text, file=sys.stderr, flush=True)


async def _identify(preset: str, personality: str, seed: int, calm: bool, out: Path,
                    quiet: bool) -> dict[str, Any]:
    from dynest.tools.bench.flight_rig import FlightRig, rig_sim_config
    from dynest.tools.bench.identify_flight import HOVER_S, LIMIT_S

    cfg = rig_sim_config(preset=preset, personality=personality, seed=seed, calm=calm)
    params = out / "parameters.yaml"
    for p in (params, params.with_name(params.name + ".prev")):
        p.unlink(missing_ok=True)
    async with FlightRig(cfg, {"parameters_file": str(params)}) as rig:
        await rig.run(HOVER_S)
        ok, reason = rig.core.request_identification("dynest demo")
        _say(f"[{rig.now():6.2f} s] identify: {reason}", quiet)
        ident = rig.core.ident
        shown = 0
        t0 = rig.now()
        while ident.active and rig.now() - t0 < LIMIT_S:
            await rig.run(0.5, until=lambda: not ident.active)
            ev = list(ident.events)
            for t, e in ev[shown:]:
                _say(f"[{t:6.2f} s] {e}", quiet)
            shown = len(ev)
        releases = [t for t, e in ident.events if ": released" in e]
        recs = {k: v for k, v in ident.records.items() if v is not None}
        return {"ok": ok, "reason": ident.reason or ("" if ok else reason),
                "flight_s": (releases[-1] - t0) if releases else None,
                "outcomes": list(ident.outcomes), "status": ident.status(),
                "records": recs, "sim": cfg}


def _model_for_comparison(outcomes, lumped) -> tuple[Any, dict[str, str]]:
    """The identified loops, the truth for the others; and where each loop came from."""
    from dynest.identification.parameters import VehicleModel

    truth = VehicleModel.from_simulator_truth(lumped.to_mapping())
    got = {o.loop: o.model for o in outcomes if o.ok and o.model is not None}
    source = {lp: ("identified" if lp in got else "truth (not identified)")
              for lp in ("roll", "pitch", "altitude", "x", "y")}
    model = dataclasses.replace(truth, **got, source="identified" if got else
                                "simulator_truth",
                                notes="dynest demo: " + ", ".join(f"{k} {v}"
                                                                  for k, v in source.items()))
    return model, source


async def _figure_eight(preset: str, personality: str, seed: int, calm: bool, model,
                        position_source: str) -> dict[str, Any]:
    from dynest.tools.bench.flight_rig import FlightRig, rig_sim_config
    from dynest.tools.sim.fc.trajectories import make_trajectory

    cfg = rig_sim_config(preset=preset, personality=personality, seed=seed, calm=calm,
                         mocap_hz=10.0, position_source=position_source)
    cfg = dataclasses.replace(cfg, trajectory=dataclasses.replace(
        cfg.trajectory, name="figure_eight", auto_start=False))
    async with FlightRig(cfg, model=model) as rig:
        await rig.run(FIGURE_EIGHT_HOVER_S)  # the filters converge in hover
        w = rig.world
        traj = make_trajectory("figure_eight", tuple(cfg.trajectory.start_pos_ned_m), 0.0,
                               config=cfg.trajectory)
        if not w.fc.start_trajectory(traj, w.t_us):
            raise RuntimeError("the simulated autopilot refused the figure-eight")
        track, est_rows, truth_rows = [], [], []
        last_t = None
        end = w.t_us + int(traj.duration_s * 1e6)
        while w.t_us < end:
            await rig.run(0.005)
            tg = w.fc.targets
            tr = w.truth
            if tg.pos_ned_m is not None:
                track.append(np.subtract(tr.pos_ned_m, tg.pos_ned_m))
            e = rig.core.last_estimate
            if e is not None and e.t_us != last_t:
                last_t = e.t_us
                est_rows.append((e.t_us, *e.q_ned_from_body, *e.omega_frd_rad_s,
                                 *e.pos_ned_m, *e.vel_ned_m_s, *e.accel_ned_m_s2))
            truth_rows.append((w.t_us, *tr.q_ned_from_body, *tr.omega_frd_rad_s,
                               *tr.pos_ned_m, *tr.vel_ned_m_s, *tr.accel_ned_m_s2))
        track = np.array(track)
        return {"tracking_rmse_m": float(np.sqrt((track ** 2).sum(axis=1).mean())),
                "tracking_rmse_axes_m": [float(v) for v in np.sqrt((track ** 2).mean(axis=0))],
                "external_position_active": bool(w.external_position_active),
                "estimates": np.array(est_rows), "truth": np.array(truth_rows),
                "published": dict(rig.core.published)}


def _accuracy(est: np.ndarray, truth: np.ndarray) -> dict[str, Any]:
    """RMSE and lag against truth (:mod:`dynest.filters.metrics`)."""
    from types import SimpleNamespace

    from dynest.filters import metrics

    if len(est) < 10:
        return {}
    e = SimpleNamespace(t_us=est[:, 0].astype(np.int64), q_ned_from_body=est[:, 1:5],
                        omega_frd_rad_s=est[:, 5:8], pos_ned_m=est[:, 8:11],
                        vel_ned_m_s=est[:, 11:14], accel_ned_m_s2=est[:, 14:17])
    r = SimpleNamespace(truth_t_us=truth[:, 0].astype(np.int64), truth_q=truth[:, 1:5],
                        truth_omega=truth[:, 5:8], truth_pos=truth[:, 8:11],
                        truth_vel=truth[:, 11:14], truth_accel=truth[:, 14:17])
    acc = metrics.accuracy(e, r)
    lag = metrics.lags(e, r)
    return {"rmse": {k: acc[k]["mean"] for k in ("angle", "omega", "acc", "vel", "pos")},
            "lag_ms": {k: lag[k]["mean"] for k in ("acc", "omega")},
            "samples": acc["samples"]}


def run_demo(preset: str = "small_1kg", personality: str = "loopback", seed: int = 0,
             calm: bool = False, out_dir: str | Path = "runs/demo", plot: bool = True,
             quiet: bool = False) -> dict[str, Any]:
    """The demo (module docstring); the summary as a JSON-able dict."""
    from dynest.identification.parameters import save_parameters
    from dynest.tools.bench.identify_flight import _loop_rows
    from dynest.tools.sim.world import sim_lumped_parameters

    t_wall = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    world = "wind OFF (--calm)" if calm else (
        "disturbances on: wind gusts, battery sag, motor mismatch, vibration, latency")
    _say(f"dynest demo: {preset}, {personality} autopilot, seed {seed}, {world}", quiet)
    idf = asyncio.run(_identify(preset, personality, seed, calm, out, quiet))
    lumped, _ = sim_lumped_parameters(idf["sim"])
    from dynest.identification.plan import classifier_for

    rows = _loop_rows(idf["outcomes"], lumped, classifier_for("soiptd").beta,
                      idf["status"].get("loops", ()), idf["sim"].mocap.latency_s)
    model, source = _model_for_comparison(idf["outcomes"], lumped)
    compare_params = out / "parameters_compared.yaml"
    save_parameters(model, compare_params)
    runs = {}
    for name, src in (("raw mocap", "mocap"), ("dynest odometry", "external")):
        _say(f"figure-eight on 10 Hz motion capture, position controller on {name} ...", quiet)
        runs[name] = asyncio.run(_figure_eight(preset, personality, seed, calm, model, src))
        _say(f"  tracking RMSE {1000 * runs[name]['tracking_rmse_m']:.1f} mm", quiet)
    acc = _accuracy(runs["dynest odometry"]["estimates"], runs["dynest odometry"]["truth"])
    summary = {
        "preset": preset, "personality": personality, "seed": seed,
        "disturbances_on": not calm,
        "identification": {
            "loops_identified": sum(r["ok"] for r in rows), "loops": rows,
            "flight_s": idf["flight_s"], "reason": idf["reason"] or None,
            "max_tilt_deg": idf["status"].get("max_tilt_deg"),
            "parameters_file": idf["status"].get("result_file") or None,
        },
        "compared_with": {"parameters_file": str(compare_params), "source": source},
        "estimates_vs_truth": acc,
        "tracking_rmse_m": {k: v["tracking_rmse_m"] for k, v in runs.items()},
        "wall_s": None,
    }
    if plot:
        summary["plots"] = _plots(out, idf, runs)
    summary["wall_s"] = round(time.perf_counter() - t_wall, 1)
    (out / "summary.json").write_text(json.dumps(_jsonable(summary), indent=1, sort_keys=True))
    return summary


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _plots(out: Path, idf: dict, runs: dict) -> list[str]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return ["(no plots: install the plot extra, pip install -e '.[plot]')"]
    files = []
    recs = idf["records"]
    if recs:
        fig, axes = plt.subplots(len(recs), 1, figsize=(9, 2.2 * len(recs)), squeeze=False)
        for ax, (loop, rec) in zip(axes[:, 0], recs.items(), strict=True):
            t = np.arange(len(rec.y)) * rec.dt_s
            ax.plot(t, rec.y, lw=0.8, label="output - reference")
            ax2 = ax.twinx()
            ax2.plot(t, rec.u, lw=0.6, color="tab:orange", label="relay")
            ax.set_ylabel(loop)
        axes[-1, 0].set_xlabel("s of excitation")
        fig.suptitle("MRFT experiments (relay grid)")
        fig.tight_layout()
        p = out / "identification.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        files.append(str(p))
    fig, ax = plt.subplots(figsize=(6, 5))
    for name, r in runs.items():
        tr = r["truth"]
        ax.plot(tr[:, 9], tr[:, 8], lw=0.9, label=f"{name}: {1000 * r['tracking_rmse_m']:.0f} mm")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal")
    ax.legend()
    ax.set_title("figure-eight on 10 Hz motion capture (truth)")
    p = out / "figure_eight.png"
    fig.tight_layout()
    fig.savefig(p, dpi=110)
    plt.close(fig)
    files.append(str(p))
    return files


def _g(x, fmt=".3g") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "inf" if isinstance(x, float) else "-"
    return format(x, fmt)


def format_summary(s: dict[str, Any]) -> str:
    idf = s["identification"]
    lines = [
        f"dynest demo: {s['preset']}, {s['personality']} autopilot, seed {s['seed']}, "
        + ("disturbances ON (wind gusts, battery sag, motor mismatch, vibration, latency)"
           if s["disturbances_on"] else "wind off"),
        "",
        f"identification: {idf['loops_identified']} of {len(idf['loops'])} loops in "
        f"{_g(idf['flight_s'], '.1f')} s of flight, max tilt {_g(idf['max_tilt_deg'], '.1f')} "
        "deg" + (f" ({idf['reason']})" if idf["reason"] else ""),
        f"{'loop':<9}{'J':>7}{'J norm':>8}  identified vs true",
    ]
    for lp in idf["loops"]:
        if lp["ok"]:
            # the refined model (what the filters use) where the refinement ran, with what
            # its fit did not pin; the class model's J (control) either way
            ref = lp.get("refined")
            ident = ref or lp["identified"] or {}
            obs = (lp.get("refined_observed") if ref else lp.get("observed")) or {}
            cells = "  ".join(f"{k} {_g(ident.get(k))}/{_g(v)}"
                              + ("(not observed)" if obs.get(k) is False else "")
                              for k, v in lp["true"].items() if k in ident)
            kind = "refined" if ref else ("fit" if lp["loop"] in ("x", "y") else "class")
            lines.append(f"{lp['loop']:<9}{_g(lp['J']):>7}{_g(lp['J_normalised']):>8}  "
                         f"{kind}: {cells}")
        else:
            lines.append(f"{lp['loop']:<9}{'-':>7}{'-':>8}  not identified: "
                         f"{(lp['reason'] or '')[:90]}")
    src = s["compared_with"]["source"]
    missing = [k for k, v in src.items() if v != "identified"]
    if missing:
        lines.append(f"(compared with the simulator's true parameters for {', '.join(missing)})")
    acc = s["estimates_vs_truth"]
    if acc:
        r = acc["rmse"]
        lines += ["", "dynest estimates vs truth during the figure-eight (10 Hz mocap):",
                  f"  RMSE: angle {r['angle']:.4f} rad, rate {r['omega']:.4f} rad/s, accel "
                  f"{r['acc']:.3f} m/s^2, velocity {r['vel']:.4f} m/s, position "
                  f"{1000 * r['pos']:.2f} mm",
                  f"  lag: accel {_g(acc['lag_ms']['acc'], '.1f')} ms, rate "
                  f"{_g(acc['lag_ms']['omega'], '.1f')} ms"]
    t = s["tracking_rmse_m"]
    lines += ["", "figure-eight tracking RMSE (position controller fed ...):"]
    lines += [f"  {k:<16} {1000 * v:.1f} mm" for k, v in t.items()]
    for p in s.get("plots", []):
        lines.append(f"plot: {p}")
    lines.append(f"{s['wall_s']:.0f} s wall")
    return "\n".join(lines)
