"""``dynest bench accuracy --family N``: dynest against the kinematic EKF and an oracle, on a
seeded family of vehicles (:mod:`dynest.tools.sim.family`) it was not tuned on.

Per member (every disturbance on, the member's own wind, vibration, sensors and rates):

1. a separate 10 s hover (:func:`~dynest.tools.bench.scenario.identified_hover_imu`): the
   airframe mode and the per-axis IMU noise as the product measures them;
2. the figure-eight, recorded once per position rate (300 and 10 Hz by default:
   :func:`~dynest.tools.bench.scenario.record_scenario` with the member as base config);
3. replayed into dynest's filters (``DynamicEstimator``, default ``FilterConfig`` at the
   member's IMU rate) with the member's TRUE lumped parameters
   (``sim_lumped_parameters``), and into the kinematic EKF (default configuration) on the
   same data;
3b. unless ``identify`` is False (``--true-params``): the service's in-flight identification
   flown against the member (:mod:`~dynest.tools.bench.family_identify`: loopback, the
   member's own world, a first flight) and dynest replayed on the parameters it identified
   (the true model for a loop it did not identify, said so in
   ``members[].flight_identification``), with the in-flight refinement
   (:mod:`dynest.filters.refinement`, ``refinement_identified``: what it changed) and
   without it (``dynest_identified_unrefined``); keys ``*_identified``;
4. the oracle: the same filters and model with their process noise (every ``*_psd`` of
   ``FilterConfig``) scaled by ``ORACLE_Q_SCALES`` and the measured IMU noise (accelerometer
   and gyro stds; the configured ones when none was measured) by ``ORACLE_R_SCALES``, a
   3 x 3 grid tuned on that member's truth. The oracle's RMSE of each quantity is the
   smallest over the grid (each quantity its own best point, so no single tuning need reach
   all of them: an optimistic bound of what this structure does there). The grid holds the
   default (1, 1), so dynest / oracle >= 1 by construction.

RMSE: the mean over axes (acc, vel, pos: NED; omega: body x, y), after ``warmup_s``
(:func:`~dynest.filters.metrics.accuracy`). Ratios are dynest / kinematic and dynest /
oracle per member and rate; aggregated as the median and the max over members.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from dynest.filters import metrics as M
from dynest.tools.bench.scenario import (
    ScenarioSpec,
    hover_position_noise,
    identified_hover_imu,
    record_scenario,
    replay,
)

__all__ = ["bench_family", "format_family_report", "ORACLE_Q_SCALES", "ORACLE_R_SCALES",
           "QUANTITIES"]

QUANTITIES = ("acc", "omega", "vel", "pos")
ORACLE_Q_SCALES = (0.3, 1.0, 3.0)
ORACLE_R_SCALES = (0.5, 1.0, 2.0)


def _rate_label(rate_hz: float) -> str:
    return f"{rate_hz:g} Hz"


def _scaled_noise(noise, factor: float):
    from dynest.identification.parameters import ImuNoise

    return ImuNoise(accel_std_m_s2=tuple(v * factor for v in noise.accel_std_m_s2),
                    gyro_std_rad_s=tuple(v * factor for v in noise.gyro_std_rad_s))


def _grid_point(model, config, q: float, r: float):
    """``(model, config)`` with Q x ``q`` and R x ``r`` (see the module docstring)."""
    from dynest.tools.bench.accuracy import scale_process_noise

    cfg = scale_process_noise(config, q) if q != 1.0 else config
    if r != 1.0:
        if model.imu_noise is not None and config.use_measured_imu_noise:
            model = dataclasses.replace(model, imu_noise=_scaled_noise(model.imu_noise, r))
        else:
            cfg = dataclasses.replace(cfg, accel_std_m_s2=cfg.accel_std_m_s2 * r,
                                      gyro_std_rad_s=cfg.gyro_std_rad_s * r)
    return model, cfg


def _keeping(factory):
    """``factory`` that also keeps the last estimator it made (``last[0]``)."""
    last: list = []

    def make():
        e = factory()
        last[:] = [e]
        return e

    make.__name__ = getattr(factory, "__name__", "dynest")
    return make, last


def _finite_dict(d: dict) -> dict:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in d.items()}


def _rmse(est, rec, warmup_s: float) -> dict[str, float]:
    acc = M.accuracy(est, rec, warmup_s)
    return {q: float(acc[q]["mean"]) for q in QUANTITIES}


def _ratio(a: float, b: float) -> float | None:
    return None if not (b > 0.0 and math.isfinite(a) and math.isfinite(b)) else a / b


def _bench_member(member, rates: Sequence[float], warmup_s: float, oracle: bool,
                  hover_imu: bool, duration_s: float | None, identify: bool = False,
                  filter_config=None) -> dict[str, Any]:
    from dynest.filters.baselines import KinematicEkf, KinematicEkfConfig
    from dynest.filters.config import FilterConfig
    from dynest.tools.bench.accuracy import dynest_factory

    t0 = time.perf_counter()
    cfg = member.config
    fcfg = (FilterConfig(imu_rate_hz=cfg.imu.rate_hz) if filter_config is None
            else dataclasses.replace(filter_config, imu_rate_hz=cfg.imu.rate_hz))
    mode = noise = pos_noise = None
    hover_info: dict[str, Any] = {"used": False}
    if hover_imu:
        try:
            fit, noise, info = identified_hover_imu(cfg.seed, base_config=cfg)
            mode = fit.mode
            pos_noise = hover_position_noise(info)
            hover_info = {**info, "used": True}
        except Exception as exc:  # noqa: BLE001 - reported, the bench goes on without
            hover_info = {"used": False, "error": f"{type(exc).__name__}: {exc}"}
    from dynest.tools.bench.accuracy import _disturbances_on

    ident_model = None
    ident_info: dict[str, Any] = {"used": False, "reason": "not asked (--true-params)"}
    if identify:
        from dynest.identification.parameters import VehicleModel
        from dynest.tools.bench.family_identify import identify_member

        true_model = VehicleModel.from_simulator_truth(member.lumped.to_mapping())
        try:
            ident_model, ident_info = identify_member(cfg, true_model)
        except Exception as exc:  # noqa: BLE001 - reported, the bench goes on with the truth
            ident_info = {"used": False, "error": f"{type(exc).__name__}: {exc}"}
    kin_cfg = KinematicEkfConfig()
    per_rate: dict[str, Any] = {}
    disturbances: list[str] = []
    for rate in rates:
        rec = record_scenario(ScenarioSpec(trajectory="figure_eight", mocap_rate_hz=float(rate),
                                           seed=cfg.seed, duration_s=duration_s),
                              base_config=cfg)
        disturbances = _disturbances_on(rec.disturbances)
        model = dataclasses.replace(rec.lumped_model(), airframe_mode=mode, imu_noise=noise,
                                    position_noise=pos_noise)
        dyn = _rmse(replay(rec, dynest_factory(model, fcfg), "dynest"), rec, warmup_s)
        kin = _rmse(replay(rec, lambda: KinematicEkf(None, kin_cfg), "kinematic_ekf"), rec,
                    warmup_s)
        row: dict[str, Any] = {
            "dynest": dyn, "kinematic": kin,
            "kinematic_ratio": {q: _ratio(dyn[q], kin[q]) for q in QUANTITIES},
        }
        if ident_model is not None:
            im = dataclasses.replace(ident_model, airframe_mode=mode, imu_noise=noise,
                                     position_noise=pos_noise)
            fac, last = _keeping(dynest_factory(im, fcfg))
            idn = _rmse(replay(rec, fac, "dynest"), rec, warmup_s)
            row["dynest_identified"] = idn
            ref = last[0].refinement if last else None
            row["refinement_identified"] = (None if ref is None else
                                            _finite_dict(dataclasses.asdict(ref)))
            if fcfg.refine_translational or fcfg.refine_attitude:  # before the refinement
                off = dataclasses.replace(fcfg, refine_translational=False,
                                          refine_attitude=False)
                nr = _rmse(replay(rec, dynest_factory(im, off), "dynest"), rec, warmup_s)
                row["dynest_identified_unrefined"] = nr
            row["kinematic_ratio_identified"] = {q: _ratio(idn[q], kin[q]) for q in QUANTITIES}
            row["identified_true_ratio"] = {q: _ratio(idn[q], dyn[q]) for q in QUANTITIES}
        if oracle:
            grid = []
            for qs in ORACLE_Q_SCALES:
                for rs in ORACLE_R_SCALES:
                    if qs == 1.0 and rs == 1.0:
                        r = dyn
                    else:
                        m2, c2 = _grid_point(model, fcfg, qs, rs)
                        r = _rmse(replay(rec, dynest_factory(m2, c2), "dynest"), rec, warmup_s)
                    grid.append(((qs, rs), r))
            best = {q: min(grid, key=lambda g, q=q: g[1][q]) for q in QUANTITIES}
            row["oracle"] = {q: best[q][1][q] for q in QUANTITIES}
            row["oracle_at"] = {q: {"q_scale": best[q][0][0], "r_scale": best[q][0][1]}
                                for q in QUANTITIES}
            row["oracle_ratio"] = {q: _ratio(dyn[q], row["oracle"][q]) for q in QUANTITIES}
            if ident_model is not None:
                row["oracle_ratio_identified"] = {
                    q: _ratio(row["dynest_identified"][q], row["oracle"][q]) for q in QUANTITIES}
                if "dynest_identified_unrefined" in row:
                    row["oracle_ratio_identified_unrefined"] = {
                        q: _ratio(row["dynest_identified_unrefined"][q], row["oracle"][q])
                        for q in QUANTITIES}
        per_rate[_rate_label(rate)] = row
    return {
        **member.summary(),
        "hover_identification": hover_info,
        "flight_identification": ident_info,
        "disturbances_on": disturbances,
        "rates": per_rate,
        "wall_s": round(time.perf_counter() - t0, 2),
    }


def _aggregate(members: list[dict[str, Any]], rates: Sequence[float], key: str
               ) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for rate in rates:
        lab = _rate_label(rate)
        out[lab] = {}
        for q in QUANTITIES:
            v = [m["rates"][lab][key][q] for m in members
                 if m["rates"][lab].get(key) and m["rates"][lab][key][q] is not None]
            out[lab][q] = ({"median": float(np.median(v)), "max": float(np.max(v)),
                            "min": float(np.min(v))} if v else None)
    return out


def bench_family(n: int = 12, seed: int = 1, rates: Sequence[float] = (300.0, 10.0), *,
                 warmup_s: float = 0.25, oracle: bool = True, hover_imu: bool = True,
                 base_config=None, duration_s: float | None = None, identify: bool = True,
                 filter_config=None) -> dict[str, Any]:
    """Run the family bench (module docstring); a JSON-ready dict. ``duration_s`` None
    flies the whole figure-eight (plus the scenario's tail); ``base_config``: the
    :class:`SimConfig` the members keep their other sections from; ``identify``: fly the
    in-flight identification against each member and replay dynest on what it identified
    too (False: the true parameters only, faster); ``filter_config``: the
    :class:`FilterConfig` (its ``imu_rate_hz`` set per member; None: the default)."""
    from dynest.tools.sim.family import family_member

    t0 = time.perf_counter()
    members = []
    draw_s = 0.0
    for k in range(n):
        t1 = time.perf_counter()
        m = family_member(seed, k, base=base_config)
        draw_s += time.perf_counter() - t1
        members.append(_bench_member(m, rates, warmup_s, oracle, hover_imu, duration_s,
                                     identify=identify, filter_config=filter_config))
    identified = any(m["flight_identification"].get("used") for m in members)
    ratios = {"kinematic_ratio": _aggregate(members, rates, "kinematic_ratio")}
    if oracle:
        ratios["oracle_ratio"] = _aggregate(members, rates, "oracle_ratio")
    if identified:
        ratios["kinematic_ratio_identified"] = _aggregate(members, rates,
                                                          "kinematic_ratio_identified")
        ratios["identified_true_ratio"] = _aggregate(members, rates, "identified_true_ratio")
        if oracle:
            ratios["oracle_ratio_identified"] = _aggregate(members, rates,
                                                           "oracle_ratio_identified")
            if any("oracle_ratio_identified_unrefined" in m["rates"][_rate_label(r)]
                   for m in members for r in rates):
                ratios["oracle_ratio_identified_unrefined"] = _aggregate(
                    members, rates, "oracle_ratio_identified_unrefined")
    labels = [_rate_label(r) for r in rates]
    out: dict[str, Any] = {
        "family_seed": seed,
        "family_n": n,
        "rates_hz": [float(r) for r in rates],
        "parameters": ("TRUE lumped parameters of each member (sim_lumped_parameters)"
                       + ("; and, as *_identified, the parameters the service identified in "
                          "flight on the member (loopback personality, its own world, a first "
                          "flight), the true model for the loops it did not identify "
                          "(members[].flight_identification)" if identify else
                          "; in-flight identification not flown (--true-params)")),
        "hover_imu": ("airframe mode and IMU noise identified from a separate 10 s hover of "
                      "each member" if hover_imu else "not used (FilterConfig defaults)"),
        "disturbances_on": members[0]["disturbances_on"] if members else [],
        "disturbances_note": ("each member's own levels (wind, vibration, delays, sensor "
                              "errors: see members[].disturbances_on and the family ranges); "
                              "IMU scale / misalignment, mocap stamp jitter and drops are "
                              "drawn per member too"),
        "oracle": (None if not oracle else
                   f"same filters and true model, Q (every *_psd) x {list(ORACLE_Q_SCALES)} "
                   f"and R (IMU noise stds) x {list(ORACLE_R_SCALES)}; per quantity the "
                   f"smallest RMSE over the grid on that member's truth"),
        "members": members,
        "aggregate": ratios,
        "draw_s": round(draw_s, 2),
        "wall_s": round(time.perf_counter() - t0, 2),
    }
    for q in QUANTITIES:
        if oracle:
            out[f"{q}_oracle_ratio_max"] = max(
                ratios["oracle_ratio"][lab][q]["max"] for lab in labels
                if ratios["oracle_ratio"][lab][q] is not None)
        out[f"{q}_kinematic_ratio_max"] = max(
            ratios["kinematic_ratio"][lab][q]["max"] for lab in labels
            if ratios["kinematic_ratio"][lab][q] is not None)
    if identified:
        if "oracle_ratio_identified_unrefined" in ratios:
            for q in QUANTITIES:
                v = [ratios["oracle_ratio_identified_unrefined"][lab][q]["max"]
                     for lab in labels
                     if ratios["oracle_ratio_identified_unrefined"][lab][q] is not None]
                out[f"{q}_oracle_ratio_max_identified_unrefined"] = max(v) if v else None
        for key in ("oracle_ratio", "kinematic_ratio", "identified_true_ratio"):
            src = key + "_identified" if key != "identified_true_ratio" else key
            if src not in ratios:
                continue
            for q in QUANTITIES:
                v = [ratios[src][lab][q]["max"] for lab in labels
                     if ratios[src][lab][q] is not None]
                name = (f"{q}_{key}_max_identified" if key != "identified_true_ratio"
                        else f"{q}_identified_true_ratio_max")
                out[name] = max(v) if v else None
        out["loops_identified"] = {m["member"]: m["flight_identification"].get(
            "loops_identified", 0) for m in members}
    low = _rate_label(min(rates))
    for q in ("vel", "pos"):
        v = ratios["kinematic_ratio"][low][q]
        out[f"{q}_kinematic_ratio_max_{low.replace(' ', '').lower()}"] = v["max"] if v else None
        if identified:
            v = ratios["kinematic_ratio_identified"][low][q]
            out[f"{q}_kinematic_ratio_max_{low.replace(' ', '').lower()}_identified"] = (
                v["max"] if v else None)
    return out


def format_family_report(result: dict[str, Any]) -> str:
    """The family table: per member and rate, RMSE of dynest / oracle / kinematic EKF."""
    lines = [f"family {result['family_seed']}, {result['family_n']} members; "
             f"{result['parameters']}; {result['hover_imu']}",
             "disturbances on (member 0): " + ", ".join(result["disturbances_on"])
             + f"; {result['disturbances_note']}"]
    units = {"acc": "m/s^2", "omega": "rad/s", "vel": "m/s", "pos": "mm"}
    scale = {"acc": 1.0, "omega": 1.0, "vel": 1.0, "pos": 1e3}
    head = "member  rate   " + "".join(f"{q + ' [' + units[q] + ']':>26}" for q in QUANTITIES)
    lines += ["RMSE dynest / oracle / kinematic", head]
    for m in result["members"]:
        for lab, row in m["rates"].items():
            cells = []
            for q in QUANTITIES:
                s = scale[q]
                o = row.get("oracle", {}).get(q)
                cells.append(f"{row['dynest'][q] * s:8.4g} /"
                             + (f"{o * s:7.4g}" if o is not None else "    n/a")
                             + f" /{row['kinematic'][q] * s:7.4g}")
            lines.append(f"{m['member']:>6}  {lab:<6}" + "".join(f"{c:>26}" for c in cells))
            if row.get("dynest_identified"):
                lines.append(f"{'ident.':>6}  {lab:<6}" + "".join(
                    f"{row['dynest_identified'][q] * scale[q]:>26.4g}" for q in QUANTITIES))
    for key in ("oracle_ratio", "kinematic_ratio", "oracle_ratio_identified",
                "oracle_ratio_identified_unrefined", "kinematic_ratio_identified",
                "identified_true_ratio"):
        agg = result["aggregate"].get(key)
        if not agg:
            continue
        lines.append(f"{key}: median (max) over members")
        for lab, by_q in agg.items():
            lines.append(f"  {lab:<6}" + "".join(
                f"  {q} {v['median']:.3f} ({v['max']:.3f})" for q, v in by_q.items() if v))
    lines.append(f"wall {result['wall_s']:.0f} s (drawing and checking the members "
                 f"{result['draw_s']:.0f} s)")
    return "\n".join(lines)
