"""``dynest bench accuracy``: dynest against raw, low-pass and kinematic-EKF baselines.

For each scenario (trajectory x motion-capture rate, one seed, every disturbance on) the
simulator is flown once (:func:`~dynest.tools.bench.scenario.record_scenario`) and the same
recorded streams are replayed into every estimator:

- ``dynest``: :class:`dynest.filters.estimator.DynamicEstimator` with the simulator's true
  lumped parameters (``VehicleModel.from_simulator_truth(sim_lumped_parameters(cfg))``);
- ``raw``, ``lowpass``, ``kinematic_ekf``: :mod:`dynest.filters.baselines` (the kinematic
  EKF with dynest's ``position_latency_s`` when ``filter_config`` sets one).

The low-pass cut-offs (acceleration and rate) are matched to dynest's noise: on the
reference scenario (figure-eight, 300 Hz) the cut-off is bisected until the raw sensor error
passed through the low-pass has the noise (:func:`~dynest.filters.metrics.noise_rms`,
high-passed at 2 Hz, mean over axes) of dynest's error; the same cut-offs are then used
everywhere. Without dynest (``include_dynest=False``) the cut-offs are the given ones or
:class:`LowPassConfig`'s defaults, and every dynest figure is ``None``: nothing is made up.
With
``include_dynest=True`` and no importable estimator, :class:`EstimatorUnavailableError`.

Metrics (:mod:`~dynest.filters.metrics`): per-axis RMSE against the truth at each
estimate's output time, after ``warmup_s``; lag by cross-correlation. Headline keys (RMSE
as the mean over axes, SI) are taken on the figure-eight: ``acc_rmse_300hz``,
``acc_rmse_10hz``, ``omega_rmse`` (300 Hz), ``pos_rmse_300hz``, ``pos_rmse_10hz``,
``vel_rmse_10hz``, ``acc_lag_ms`` / ``omega_lag_ms`` (300 Hz, mean over the axes that move),
``raw_acc_rmse_300hz``, ``lowpass_acc_lag_ms``, ``kinematic_pos_rmse_10hz``.

:func:`sensitivity_sweep` re-runs dynest with each lumped parameter group scaled by
0.8 / 1.2 (each parameter alone, and K with T_drag: the acceleration per command kept, the
direction identification leaves open) and with every process-noise PSD of
:class:`FilterConfig` scaled 0.1x..10x.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from dynest.companion.errors import DynestError
from dynest.filters import metrics as M
from dynest.tools.bench.scenario import (
    EstimateArrays,
    ScenarioRecord,
    ScenarioSpec,
    hover_position_noise,
    identified_hover_imu,
    record_scenario,
    replay,
)

__all__ = [
    "EstimatorUnavailableError",
    "bench_accuracy",
    "sensitivity_sweep",
    "match_lowpass_cutoffs",
    "format_report",
    "TARGETS",
]

ESTIMATORS = ("dynest", "raw", "lowpass", "kinematic_ekf")
TARGETS = {  # issue 3
    "acc_rmse_300hz": 0.06,
    "acc_rmse_10hz": 0.12,
    "omega_rmse": 0.025,
    "acc_lag_ms": 2.0,
    "omega_lag_ms": 2.0,
}
PARAMETER_GROUPS: dict[str, tuple[tuple[str, str], ...]] = {
    "attitude.K": (("roll", "K"), ("pitch", "K")),
    "attitude.T_prop_s": (("roll", "T_prop_s"), ("pitch", "T_prop_s")),
    "attitude.T_drag_s": (("roll", "T_drag_s"), ("pitch", "T_drag_s")),
    "altitude.K": (("altitude", "K"),),
    "altitude.T_prop_s": (("altitude", "T_prop_s"),),
    "altitude.T_drag_s": (("altitude", "T_drag_s"),),
    "lateral.K": (("x", "K"), ("y", "K")),
    "lateral.T_s": (("x", "T_s"), ("y", "T_s")),
    # K and T_drag together (K / T_drag, the acceleration per command, kept): the direction
    # a J-equivalent key-process class leaves open (DNN-MRFT pins K / T_drag far better than
    # K and T_drag apart; `dynest bench identification`)
    "attitude.K,T_drag_s": (("roll", "K"), ("pitch", "K"), ("roll", "T_drag_s"),
                            ("pitch", "T_drag_s")),
    "altitude.K,T_drag_s": (("altitude", "K"), ("altitude", "T_drag_s")),
}


class EstimatorUnavailableError(DynestError, ImportError):
    """The product's DynamicEstimator cannot be imported (the bench will not fake it)."""


def _rate_label(rate_hz: float) -> str:
    return f"{rate_hz:g} Hz"


def _estimator_class():
    """dynest's ``DynamicEstimator``, or :class:`EstimatorUnavailableError`."""
    try:
        from dynest.filters.estimator import DynamicEstimator
    except ImportError as exc:
        raise EstimatorUnavailableError(
            f"dynest's DynamicEstimator is not available ({exc}); run with "
            f"--baselines-only to measure the baselines alone"
        ) from exc
    return DynamicEstimator


def dynest_factory(model, config=None) -> Callable[[], Any]:
    """A zero-argument factory of ``DynamicEstimator(model, config)``."""
    DynamicEstimator = _estimator_class()  # noqa: N806 - a class

    def make():
        return DynamicEstimator(model, config)

    make.__name__ = "dynest"
    return make


def _baseline_factories(lowpass_config=None,
                        position_latency_s: float = 0.0) -> dict[str, Callable[[], Any]]:
    """``position_latency_s``: dynest's ``FilterConfig.position_latency_s``, given to the
    kinematic EKF too (the same fixes, the same stamps: the same latency compensation)."""
    from dynest.filters.baselines import (
        KinematicEkf,
        KinematicEkfConfig,
        LowPassBaseline,
        RawSensors,
    )

    kin_cfg = KinematicEkfConfig(position_latency_s=position_latency_s)
    return {
        "raw": RawSensors,
        "lowpass": lambda: LowPassBaseline(None, lowpass_config),
        "kinematic_ekf": lambda: KinematicEkf(None, kin_cfg),
    }


def _noise(est: EstimateArrays, rec: ScenarioRecord, warmup_s: float) -> dict[str, float]:
    _, _, _, d = M.errors(est, rec, warmup_s)
    rate = rec.cfg.imu.rate_hz
    return {q: float(np.mean(M.noise_rms(d[q], rate))) for q in ("acc", "omega")}


def match_lowpass_cutoffs(
    raw: EstimateArrays, rec: ScenarioRecord, target_noise: dict[str, float], warmup_s: float,
    order: int = 2,
) -> dict[str, float]:
    """Cut-offs (Hz) at which the raw acceleration / rate error, low-passed, has
    ``target_noise`` (mean over axes of :func:`~dynest.filters.metrics.noise_rms`)."""
    from scipy.signal import sosfilt, sosfilt_zi

    from dynest.filters.baselines import butter_sos, cutoff_for_noise

    rate = rec.cfg.imu.rate_hz
    # the sensor error alone: raw minus the truth it measured (``imu.latency_s`` earlier), so
    # the measure is the noise the filter lets through, not the motion it attenuates
    lat_us = int(round(rec.cfg.imu.latency_s * 1e6))
    truth = M.truth_at(rec, raw.t_us - lat_us)
    m = raw.t_us >= int(warmup_s * 1e6)
    errs = {"acc": raw.accel_ned_m_s2 - truth["acc"],
            "omega": raw.omega_frd_rad_s[:, :2] - truth["omega"]}
    out = {}
    for q, x in errs.items():
        def noise_of(fc: float, x=x) -> float:
            sos = butter_sos(fc, rate, order)
            zi = sosfilt_zi(sos)[:, :, None] * x[0][None, None, :]
            y, _ = sosfilt(sos, x, axis=0, zi=zi)
            return float(np.mean(M.noise_rms(y[m], rate)))

        out[q] = cutoff_for_noise(noise_of, target_noise[q], 0.5, 0.45 * rate, rel_tol=2e-3)
    return out


def _run(rec, factories: dict[str, Callable[[], Any]], warmup_s: float,
         raw: EstimateArrays | None = None) -> dict[str, Any]:
    out = {}
    for name, make in factories.items():
        est = replay(rec, make, name)
        if name == "raw":
            raw = est
        out[name] = {
            "estimate": est,
            "rmse": M.accuracy(est, rec, warmup_s),
            "lag": M.lags(est, rec, warmup_s),
            "lag_vs_raw": None if raw is None else M.relative_lags(est, raw, warmup_s),
            "noise": _noise(est, rec, warmup_s),
            "us_per_imu_sample": round(est.us_per_imu_sample, 2),
        }
    return out


def _get(results, scenario, rate, est, *path):
    try:
        v = results[scenario][_rate_label(rate)][est]
    except KeyError:
        return None
    for p in path:
        v = v[p]
    return None if v is None or (isinstance(v, float) and not math.isfinite(v)) else v


def bench_accuracy(
    seed: int = 1,
    scenarios: Sequence[str] = ("figure_eight", "ramp_z"),
    rates: Sequence[float] = (300, 10),
    *,
    include_dynest: bool = True,
    sensitivity: bool = False,
    warmup_s: float = 0.25,
    lowpass_cutoff_hz: dict[str, float] | None = None,
    filter_config=None,
    base_config=None,
    duration_s: float | None = None,
    airframe_mode: bool = True,
    imu_noise: bool = True,
) -> dict[str, Any]:
    """Run the accuracy benchmark (see the module docstring); a JSON-ready dict.

    ``airframe_mode``, ``imu_noise``: identify the airframe mode and measure the IMU's
    per-axis noise from a separate hover flight first
    (:func:`~dynest.tools.bench.scenario.identified_hover_imu`) and give them to dynest's
    model, as the product learns them; False runs dynest without (the configured noise).

    ``duration_s`` None flies each trajectory to its end (plus the spec's tail)."""
    from dynest.filters.baselines import LowPassConfig

    if include_dynest:
        _estimator_class()  # refuse before flying anything
    specs = [ScenarioSpec(trajectory=s, mocap_rate_hz=float(r), seed=seed,  # type: ignore[arg-type]
                          duration_s=duration_s)
             for s in scenarios for r in rates]
    records = {(sp.trajectory, sp.mocap_rate_hz): record_scenario(sp, base_config=base_config)
               for sp in specs}
    first = records[(specs[0].trajectory, specs[0].mocap_rate_hz)]
    ref_key = ("figure_eight", 300.0) if ("figure_eight", 300.0) in records else next(
        iter(records))

    mode, noise, mode_info, pos_noise = None, None, None, None
    if include_dynest and (airframe_mode or imu_noise):
        fit, noise, mode_info = identified_hover_imu(seed, base_config=base_config)
        mode = fit.mode if airframe_mode else None
        pos_noise = hover_position_noise(mode_info) if imu_noise else None
        noise = noise if imu_noise else None
        mode_info = {**mode_info, "used": {"airframe_mode": airframe_mode,
                                           "imu_noise": imu_noise}}

    runs: dict[tuple[str, float], dict[str, Any]] = {}
    base = _baseline_factories(
        position_latency_s=getattr(filter_config, "position_latency_s", 0.0) or 0.0)
    for key, rec in records.items():
        fac: dict[str, Callable[[], Any]] = {"raw": base["raw"]}
        if include_dynest:
            model = dataclasses.replace(rec.lumped_model(), airframe_mode=mode,
                                        imu_noise=noise, position_noise=pos_noise)
            fac["dynest"] = dynest_factory(model, filter_config)
        fac["kinematic_ekf"] = base["kinematic_ekf"]
        runs[key] = _run(rec, fac, warmup_s)

    # low-pass cut-offs
    ref = runs[ref_key]
    if lowpass_cutoff_hz is not None:
        cut = dict(lowpass_cutoff_hz)
        source = "given"
    elif include_dynest:
        target = ref["dynest"]["noise"]
        cut = match_lowpass_cutoffs(ref["raw"]["estimate"], records[ref_key], target, warmup_s)
        source = (f"matched to dynest's noise on {ref_key[0]} {_rate_label(ref_key[1])} "
                  f"(acc {target['acc']:.4g} m/s^2, omega {target['omega']:.4g} rad/s)")
    else:
        d = LowPassConfig()
        cut = {"acc": float(d.accel_cutoff_hz), "omega": float(d.gyro_cutoff_hz)}  # type: ignore[arg-type]
        source = "LowPassConfig defaults (dynest not run, nothing to match)"
    lp_cfg = LowPassConfig(accel_cutoff_hz=cut["acc"], gyro_cutoff_hz=cut["omega"],
                           rate_hz=first.cfg.imu.rate_hz)
    lp = _baseline_factories(lp_cfg)["lowpass"]
    for key, rec in records.items():
        runs[key].update(_run(rec, {"lowpass": lp}, warmup_s, runs[key]["raw"]["estimate"]))

    names = [n for n in ESTIMATORS if n in runs[ref_key]]
    results: dict[str, dict[str, dict[str, Any]]] = {}
    for (scn, rate), by_est in runs.items():
        results.setdefault(scn, {})[_rate_label(rate)] = {
            n: {k: v for k, v in by_est[n].items() if k != "estimate"} for n in names
        }

    g = lambda *a: _get(results, "figure_eight", *a)  # noqa: E731
    out: dict[str, Any] = {
        "acc_rmse_300hz": g(300, "dynest", "rmse", "acc", "mean"),
        "acc_rmse_10hz": g(10, "dynest", "rmse", "acc", "mean"),
        "omega_rmse": g(300, "dynest", "rmse", "omega", "mean"),
        "pos_rmse_300hz": g(300, "dynest", "rmse", "pos", "mean"),
        "pos_rmse_10hz": g(10, "dynest", "rmse", "pos", "mean"),
        "vel_rmse_10hz": g(10, "dynest", "rmse", "vel", "mean"),
        "acc_lag_ms": g(300, "dynest", "lag", "acc", "mean"),
        "omega_lag_ms": g(300, "dynest", "lag", "omega", "mean"),
        "acc_lag_vs_raw_ms": g(300, "dynest", "lag_vs_raw", "acc", "mean"),
        "omega_lag_vs_raw_ms": g(300, "dynest", "lag_vs_raw", "omega", "mean"),
        "raw_acc_rmse_300hz": g(300, "raw", "rmse", "acc", "mean"),
        "raw_omega_rmse": g(300, "raw", "rmse", "omega", "mean"),
        "raw_acc_lag_ms": g(300, "raw", "lag", "acc", "mean"),
        "raw_omega_lag_ms": g(300, "raw", "lag", "omega", "mean"),
        "lowpass_acc_rmse_300hz": g(300, "lowpass", "rmse", "acc", "mean"),
        "lowpass_acc_lag_ms": g(300, "lowpass", "lag", "acc", "mean"),
        "lowpass_omega_lag_ms": g(300, "lowpass", "lag", "omega", "mean"),
        "lowpass_acc_lag_vs_raw_ms": g(300, "lowpass", "lag_vs_raw", "acc", "mean"),
        "lowpass_omega_lag_vs_raw_ms": g(300, "lowpass", "lag_vs_raw", "omega", "mean"),
        "lag_note": ("lag_ms: cross-correlation against truth (band 0.1-5 Hz); in this "
                     "simulator the IMU vibration error is partly coherent with the motion, "
                     "so even the raw sensors (a 1 ms transport delay) read several ms off; "
                     "*_lag_vs_raw_ms: against the raw sensors on the same samples (common "
                     "sensor error cancels), add the IMU latency for the lag behind truth"),
        "kinematic_pos_rmse_300hz": g(300, "kinematic_ekf", "rmse", "pos", "mean"),
        "kinematic_pos_rmse_10hz": g(10, "kinematic_ekf", "rmse", "pos", "mean"),
        "kinematic_vel_rmse_10hz": g(10, "kinematic_ekf", "rmse", "vel", "mean"),
        "lowpass_cutoff_hz": {k: round(v, 3) for k, v in cut.items()},
        "lowpass_cutoff_source": source,
        "estimators": names,
        "dynest_included": include_dynest,
        "airframe_mode": mode_info,
        "seed": seed,
        "scenarios": list(scenarios),
        "rates_hz": [float(r) for r in rates],
        "warmup_s": warmup_s,
        "durations_s": {f"{s} {_rate_label(r)}": rec.duration_s
                        for (s, r), rec in records.items()},
        "truth_alignment": "truth at each estimate's output time (IMU latency counts as error)",
        "disturbances": first.disturbances,
        "disturbances_on": _disturbances_on(first.disturbances),
        "tables": results,
    }
    out["targets"] = _targets(out) if include_dynest else None
    if sensitivity:
        if not include_dynest:
            raise EstimatorUnavailableError("the sensitivity sweep needs dynest's estimator")
        out["sensitivity"] = {
            _rate_label(r): sensitivity_sweep(records[("figure_eight", float(r))],
                                              config=filter_config, warmup_s=warmup_s,
                                              airframe_mode=mode, imu_noise=noise)
            for r in rates if ("figure_eight", float(r)) in records
        }
    return out


def _disturbances_on(d: dict[str, Any]) -> list[str]:
    on = []
    if d.get("wind", {}).get("enabled"):
        on.append("wind gusts")
    if d.get("battery_sag"):
        on.append("battery sag")
    if d.get("motor_mismatch_std"):
        on.append(f"motor mismatch {d['motor_mismatch_std']:g}")
    for k, label in (("blade_flapping", "blade flapping"), ("gyroscopic", "rotor gyroscopic"),
                     ("imu_vibration", "IMU vibration")):
        if d.get(k):
            on.append(label)
    on.append(f"IMU latency {d['imu_noise']['latency_s'] * 1e3:g} ms")
    on.append(f"mocap latency {d['mocap']['latency_s'] * 1e3:g} ms")
    on.append(f"actuator delay {d['actuator_delay_s'] * 1e3:g} ms")
    return on


def _targets(out: dict[str, Any]) -> dict[str, Any]:
    t: dict[str, Any] = {}
    for k, lim in TARGETS.items():
        v = out.get(k)
        t[k] = {"value": v, "target": lim,
                "met": None if v is None else bool(abs(v) <= lim)}
    a, r = out.get("acc_rmse_300hz"), out.get("raw_acc_rmse_300hz")
    t["acc_3x_better_than_raw"] = {
        "value": None if not (a and r) else r / a, "target": 3.0,
        "met": None if not (a and r) else bool(r / a >= 3.0)}
    p, k = out.get("pos_rmse_10hz"), out.get("kinematic_pos_rmse_10hz")
    t["pos_10hz_below_kinematic"] = {
        "value": p, "target": k, "met": None if p is None or k is None else bool(p < k)}
    return t


# -- sensitivity ----------------------------------------------------------------------


def _scaled_model(model, group: str, factor: float):
    by_loop: dict[str, dict[str, float]] = {}
    for loop, fld in PARAMETER_GROUPS[group]:
        sub = getattr(model, loop)
        by_loop.setdefault(loop, {})[fld] = getattr(sub, fld) * factor
    return dataclasses.replace(
        model, **{loop: dataclasses.replace(getattr(model, loop), **kw)
                  for loop, kw in by_loop.items()})


def scale_process_noise(config, factor: float):
    """``config`` with every ``*_psd`` field (the process-noise PSDs) times ``factor``."""
    names = [f.name for f in dataclasses.fields(config) if f.name.endswith("_psd")]
    if not names:
        raise EstimatorUnavailableError("FilterConfig has no *_psd fields to scale")
    return dataclasses.replace(config, **{n: getattr(config, n) * factor for n in names})


def sensitivity_sweep(
    rec: ScenarioRecord,
    *,
    param_scales: Sequence[float] = (0.8, 1.2),
    q_scales: Sequence[float] = (0.1, 0.3, 3.0, 10.0),
    groups: Sequence[str] | None = None,
    config=None,
    warmup_s: float = 0.25,
    airframe_mode=None,
    imu_noise=None,
) -> dict[str, Any]:
    """dynest's RMSE (mean over axes) with mis-scaled parameters and process noise, and the
    change in percent against the nominal run (``airframe_mode``, ``imu_noise``: the
    identified hover IMU characteristics given to every run's model)."""
    try:
        from dynest.filters.config import FilterConfig
    except ImportError as exc:
        raise EstimatorUnavailableError(f"dynest's FilterConfig is not available ({exc})") from exc
    cfg = config or FilterConfig()
    model = dataclasses.replace(rec.lumped_model(), airframe_mode=airframe_mode,
                                imu_noise=imu_noise)
    keys = ("acc", "omega", "pos", "vel", "angle")

    def measure(m, c) -> dict[str, float]:
        est = replay(rec, dynest_factory(m, c), "dynest")
        acc = M.accuracy(est, rec, warmup_s)
        return {k: acc[k]["mean"] for k in keys}

    nominal = measure(model, cfg)

    def delta(r: dict[str, float]) -> dict[str, float]:
        return {k: round(100.0 * (r[k] / nominal[k] - 1.0), 2) if nominal[k] else math.nan
                for k in keys}

    rows = []
    for grp in groups or PARAMETER_GROUPS:
        for f in param_scales:
            r = measure(_scaled_model(model, grp, f), cfg)
            rows.append({"what": f"{grp} x{f:g}", "rmse": r, "change_percent": delta(r)})
    for f in q_scales:
        r = measure(model, scale_process_noise(cfg, f))
        rows.append({"what": f"Q x{f:g}", "rmse": r, "change_percent": delta(r)})
    worst = {k: max(abs(row["change_percent"][k]) for row in rows) for k in keys}
    return {"scenario": f"{rec.spec.trajectory} {_rate_label(rec.spec.mocap_rate_hz)}",
            "nominal_rmse": nominal, "runs": rows, "worst_change_percent": worst}


# -- report ---------------------------------------------------------------------------


def format_report(result: dict[str, Any]) -> str:
    """Human-readable tables of :func:`bench_accuracy`'s dict."""
    lines = []
    names = result["estimators"]
    for scn, by_rate in result["tables"].items():
        rm = {n: {r: by_rate[r][n]["rmse"] for r in by_rate} for n in names}
        lg = {n: {r: by_rate[r][n]["lag"] for r in by_rate} for n in names}
        rel = [n for n in names if n != "raw"]
        lr = {n: {r: by_rate[r][n]["lag_vs_raw"] for r in by_rate} for n in rel}
        lines.append(M.format_rmse_table(rm, names, title=f"== {scn}: RMSE"))
        lines.append(M.format_lag_table(lg, names))
        lines.append(M.format_lag_table(lr, rel, title="lag vs raw sensors [ms]"))
        lines.append("")
    lines.append(f"low-pass cut-off: acc {result['lowpass_cutoff_hz']['acc']:.3g} Hz, "
                 f"omega {result['lowpass_cutoff_hz']['omega']:.3g} Hz "
                 f"({result['lowpass_cutoff_source']})")
    headline = [k for k in ("acc_rmse_300hz", "acc_rmse_10hz", "omega_rmse", "pos_rmse_300hz",
                            "pos_rmse_10hz", "vel_rmse_10hz", "acc_lag_ms", "omega_lag_ms",
                            "acc_lag_vs_raw_ms", "omega_lag_vs_raw_ms",
                            "raw_acc_rmse_300hz", "raw_acc_lag_ms", "raw_omega_lag_ms",
                            "lowpass_acc_lag_ms", "lowpass_acc_lag_vs_raw_ms",
                            "lowpass_omega_lag_vs_raw_ms", "kinematic_pos_rmse_10hz")]
    for k in headline:
        v = result.get(k)
        lines.append(f"  {k:<28} {'n/a' if v is None else f'{v:.4g}'}")
    if result.get("targets"):
        for k, t in result["targets"].items():
            mark = {True: "met", False: "MISSED", None: "n/a"}[t["met"]]
            lines.append(f"  target {k:<26} {mark}")
    for sw in (result.get("sensitivity") or {}).values():
        lines.append(f"sensitivity ({sw['scenario']}): change of RMSE in % vs nominal")
        lines.append("  " + "what".ljust(24) + "".join(k.rjust(9) for k in sw["nominal_rmse"]))
        lines.extend(
            "  " + row["what"].ljust(24)
            + "".join(f"{row['change_percent'][k]:9.1f}" for k in sw["nominal_rmse"])
            for row in sw["runs"]
        )
    lines.append("disturbances: " + ", ".join(result["disturbances_on"]))
    lines.append(f"seed {result['seed']}, warm-up {result['warmup_s']} s excluded; "
                 f"{result['truth_alignment']}")
    return "\n".join(lines)
