"""Lateral (x / y) DNN-MRFT identification on random processes of the lateral box.

The lateral loop is the FOIPTD behind the autopilot's closed attitude loop, modelled as
``K e^{-tau s} / ((T_i s + 1)(T s + 1) s)`` (:class:`~dynest.identification.keyset.LateralBox`).
:func:`bench_lateral` draws ``n`` processes uniformly from the shipped lateral classifier's
box as its manifest records it (*not* the key processes), ``|K|`` log-uniform in the
manifest's gain range, the relay amplitude ``h`` (tilt, rad) uniform in its ``h`` range,
half of them ``x`` loops (``K < 0``, the relay on ``-x``) and half ``y`` loops. Each runs
under the MRFT exactly as the manifest expects (its ``beta``, relay settings, sample rate, a
peak band of ``peak_noise_band_fraction_of_amplitude`` of the amplitude), with two-sided
white output noise (``2 sigma = noise`` of the amplitude) and a constant input bias uniform
in ``+/- bias_max_h h``; simulated in normalised units and scaled to physical ones (exact for
the linear loop, as in ``tools/bench/identification.py``), then identified by
:func:`~dynest.identification.lateral.identify_lateral_loop` with the position as measured.

Figures (the keys of ``dynest bench identification``, for the lead to fold in under
``lateral``): ``J(identified, true)`` computed directly between the identified and the true
cascade, each with its own optimal PD, its fraction ``<= 1.10`` over *all* processes
(refusals fail and are reported apart with their reasons), mean / max; relative errors of
``K`` (signed), ``T``, ``tau``, ``T_i``, ``K / T`` and ``|G(j W0)|``; cycles and seconds to
steady; inference per cycle; wall time per loop.

:func:`bench_lateral_vehicles` runs the relay on the simulator's vehicles instead
(:class:`~dynest.tools.sim.fc.harness.IdealLoop`: the emulated FC's attitude loop on the
nonlinear physics, truth position at 1 kHz): the relay's tilt setpoint goes to the FC as an
attitude target, the position comes back. The reference it is compared with is the
simulator's lumped ``K``, ``T`` (eq. siso_outer) behind the FC's closed attitude loop as
:func:`inner_loop_step` measures it (a 5 deg step of the attitude target, fitted as a
first-order lag plus delay).
"""

from __future__ import annotations

import math
import os
import platform
import sys
import time
from collections import Counter
from dataclasses import replace
from typing import Any

import numpy as np

from dynest.tools.bench.identification import TARGETS
from dynest.tools.bench.identification import _finite_or_none as _finite
from dynest.tools.bench.identification import _reason_key as _reason
from dynest.tools.bench.identification import (
    PERIODS,
    _f,
    _j_error_lines,
    j_both_vs_true,
    _simulate,
    _stats,
    j_summary,
)

__all__ = ["bench_lateral", "bench_lateral_vehicles", "inner_loop_step", "format_lateral"]



def bench_lateral(n: int = 500, seed: int = 0, noise: float = 0.02, *,
                  classifier=None, progress: bool = True) -> dict[str, Any]:
    """Run the lateral benchmark (module docstring); one JSON-able dict."""
    from dynest.companion.errors import InputError
    from dynest.identification.classifier import IdentificationError
    from dynest.identification.keyset import LateralBox
    from dynest.identification.lateral import identify_lateral_loop, lateral_classifier
    from dynest.identification.processes import SoiptdBatch

    if n < 1 or not 0.0 <= noise < 1.0:
        raise InputError(f"bench lateral: n >= 1 and 0 <= noise < 1 required, got n={n}, "
                         f"noise={noise}")

    def say(msg: str) -> None:
        if progress:
            print(msg, file=sys.stderr, flush=True)

    t_start = time.perf_counter()
    clf = classifier or lateral_classifier()
    tr = clf.manifest["training_ranges"]
    b = tr["box"]
    box = LateralBox(T1_s=tuple(b["T1_s"]), T2_s=tuple(b["T2_s"]), tau_s=tuple(b["tau_s"]))
    rng = np.random.default_rng(seed)
    unit = box.sample(n, rng)
    gain = np.exp(rng.uniform(*np.log(tr["gain"]), n))  # |K|
    h = rng.uniform(*tr["h"], n)
    bias_h = rng.uniform(-tr["bias_max_h"], tr["bias_max_h"], n)
    gain_sign = np.where(np.arange(n) % 2 == 0, -1, 1)  # x, y, x, ...
    records: dict[int, dict] = {}
    for i, y, u, sg, relay, dt, *_ in _simulate(clf, unit, gain, h, bias_h, noise,
                                                np.random.default_rng([seed, 1]), gain_sign):
        t0 = time.perf_counter()
        try:
            out = identify_lateral_loop(y, u, dt, relay, gain_sign=int(gain_sign[i]), sign=sg,
                                        classifier=clf)
        except IdentificationError as exc:
            records[i] = {"refused": str(exc), "wall_s": time.perf_counter() - t0}
        else:
            p = out.provenance
            records[i] = {"wall_s": time.perf_counter() - t0,
                          "model": (out.model.K, out.inner_lag_s, out.model.T_s,
                                    out.model.tau_s),
                          "class": p.class_index, "cycles_to_steady": p.cycles_to_steady,
                          "cycles_used": p.cycles_used, "seconds": p.seconds,
                          "period_s": p.period_s, "inference_ms": p.inference_ms_per_cycle}
        if len(records) % 25 == 0 or len(records) == n:
            say(f"lateral bench: {len(records)}/{n} loops, "
                f"{sum('refused' in r for r in records.values())} refused, "
                f"{time.perf_counter() - t_start:.0f} s")

    ok = [i for i in range(n) if "refused" not in records[i]]
    refused = [i for i in range(n) if "refused" in records[i]]
    k_true = gain_sign * gain
    true = SoiptdBatch.of(gain, unit.T1, unit.T2, unit.tau)
    j = np.full(n, np.inf)
    j_norm = np.full(n, np.inf)
    if ok:
        say(f"lateral bench: J(identified, true) for {len(ok)} loops ...")
        m = np.array([records[i]["model"] for i in ok])
        ident = SoiptdBatch.of(np.abs(m[:, 0]), m[:, 1], m[:, 2], m[:, 3])
        j[ok], j_norm[ok] = j_both_vs_true(ident, true.take(ok), clf.beta)
    j_ok = j[ok]

    def rel(col: int, truth: np.ndarray) -> np.ndarray:
        return np.array([records[i]["model"][col] / truth[i] - 1.0 for i in ok])

    g_err, accel = [], []
    for i in ok:
        k, ti, t, tau = records[i]["model"]
        w = 2 * np.pi / records[i]["period_s"]
        g_id = np.abs(SoiptdBatch.of(abs(k), ti, t, tau).frequency_response([w]))[0, 0]
        g_true = np.abs(true.take([i]).frequency_response([w]))[0, 0]
        g_err.append(g_id / g_true - 1.0)
        accel.append((k / t) / (k_true[i] / unit.T2[i]) - 1.0)
    cyc = np.array([records[i]["cycles_to_steady"] for i in ok], dtype=float)
    sec_steady = np.array([records[i]["cycles_to_steady"] * records[i]["period_s"] for i in ok])
    sec_used = np.array([records[i]["seconds"] for i in ok])
    inf_ms = np.array([records[i]["inference_ms"] for i in ok])
    wall = np.array([records[i]["wall_s"] for i in range(n)])
    sign_ok = [np.sign(records[i]["model"][0]) == gain_sign[i] for i in ok]

    def med(a):
        return float(np.median(a)) if a.size else None

    def mx(a):
        return float(np.max(a)) if a.size else None

    ks = clf.manifest["keyset"]
    result = {
        "n": n, "seed": seed, "noise": noise,
        "identified": len(ok), "refused": len(refused), "refused_fraction": len(refused) / n,
        "refusal_reasons": dict(Counter(_reason(records[i]["refused"])
                                        for i in refused).most_common()),
        "refusal_examples": [{"index": i, "reason": records[i]["refused"]}
                             for i in refused[:10]],
        **j_summary(j_ok, n, clf.j_max),
        "J_normalised": j_summary(j_norm[ok], n, clf.j_max),
        "gain_sign_correct_fraction": float(np.mean(sign_ok)) if ok else None,
        "errors": {
            "K": _stats(rel(0, k_true)),
            "T_i": _stats(rel(1, unit.T1)),
            "T": _stats(rel(2, unit.T2)),
            "tau": _stats(rel(3, unit.tau)),
            "K_over_T": _stats(np.array(accel)),
            "gain_at_w0": _stats(np.array(g_err)),
        },
        "cycles_to_steady_median": med(cyc),
        "cycles_to_steady_max": mx(cyc),
        "seconds_to_steady_median": med(sec_steady),
        "seconds_to_steady_max": mx(sec_steady),
        "seconds_identified_median": med(sec_used),
        "seconds_identified_max": mx(sec_used),
        "inference_ms": med(inf_ms),
        "inference_ms_max": mx(inf_ms),
        "identify_wall_s_median": float(np.median(wall)),
        "identify_wall_s_max": float(np.max(wall)),
        "classes_foiptd": int(clf.n_classes),  # the lateral (cascade) set
        "classes_per_identified": dict(sorted(Counter(str(records[i]["class"])
                                                      for i in ok).items())),
        "keyset": {"classes": int(ks["classes"]), "beta": clf.beta,
                   "coverage_within_fraction": ks["coverage"]["within_fraction"],
                   "coverage_samples": ks["coverage"]["samples"]},
        "targets": TARGETS,
        "setup": {
            "box": {"T_i_s": list(box.T1_s), "T_s": list(box.T2_s), "tau_s": list(box.tau_s)},
            "gain_abs": list(tr["gain"]), "h_rad": list(tr["h"]),
            "bias_max_h": tr["bias_max_h"], "axes": "alternating x (K < 0) and y (K > 0)",
            "noise_two_sigma_fraction_of_amplitude": noise, "beta": clf.beta,
            "sample_rate_hz": clf.sample_rate_hz,
            "peak_band_fraction_of_amplitude": clf.peak_band_fraction,
            "periods_simulated": PERIODS, "classifier": clf.source,
        },
        "wall_seconds": time.perf_counter() - t_start,
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
    }
    return _finite(result)


def inner_loop_step(preset: str, axis: str, step_rad: float = math.radians(5.0),
                    duration_s: float = 1.5) -> dict[str, float]:
    """The FC's closed attitude loop on ``preset`` (pitch for ``x``, roll for ``y``): the
    response to a step of the attitude target, least-squares fitted as ``e^{-d s}/(T_i s+1)``
    (``T_i``, ``delay_s``, ``rms``) and as a second-order loop with delay (``wn_rad_s``,
    ``zeta``, ``delay2_s``, ``rms2``); time from the loop's sample times."""
    from scipy.optimize import least_squares

    from dynest.tools.sim.fc.harness import IdealLoop
    from dynest.tools.sim.fc.modes import FlightMode
    from dynest.tools.sim.quat import quat_from_euler, quat_to_euler

    loop = IdealLoop(preset, start_pos_ned_m=(0.0, 0.0, -1.5))
    loop.run(4.0, log=False)
    if not loop.fc.set_mode(FlightMode.GUIDED):
        raise RuntimeError("the FC refused GUIDED")
    q = quat_from_euler(0.0, step_rad, 0.0) if axis == "x" else quat_from_euler(step_rad, 0, 0)
    loop.on_tick = lambda lp: lp.fc.set_attitude_target(lp.t_us, q, None, None)
    t0 = loop.t_s
    a = loop.run(duration_s).arrays()
    t = a["t_s"] - t0
    col = 1 if axis == "x" else 0
    y = np.array([quat_to_euler(tuple(r))[col] for r in a["q"]]) / step_rad

    def first(p):
        return np.where(t > p[1], 1.0 - np.exp(-(t - p[1]) / p[0]), 0.0) - y

    def second(p):
        wn, z, d = p
        tt = np.clip(t - d, 0.0, None)
        r = np.sqrt(complex(z * z - 1.0 + 1e-9))
        p1, p2 = wn * (-z + r), wn * (-z - r)
        resp = (1 - (p2 * np.exp(p1 * tt) - p1 * np.exp(p2 * tt)) / (p2 - p1)).real
        return np.where(t > d, resp, 0.0) - y

    f1 = least_squares(first, [0.1, 0.02], bounds=([1e-3, 0.0], [2.0, 0.3]))
    f2 = least_squares(second, [15.0, 0.8, 0.01], bounds=([1.0, 0.1, 0.0], [200.0, 3.0, 0.3]))
    return {"T_i_s": float(f1.x[0]), "delay_s": float(f1.x[1]),
            "rms": float(np.sqrt(np.mean(f1.fun ** 2))), "wn_rad_s": float(f2.x[0]),
            "zeta": float(f2.x[1]), "delay2_s": float(f2.x[2]),
            "rms2": float(np.sqrt(np.mean(f2.fun ** 2))), "overshoot": float(y.max() - 1.0)}


def _vehicle_run(preset: str, axis: str, clf, h: float, periods: float) -> dict[str, Any]:
    from dynest.identification.classifier import IdentificationError
    from dynest.identification.lateral import GAIN_SIGN, identify_lateral_loop
    from dynest.identification.processes import SoiptdBatch, mrft_point
    from dynest.identification.relay import Mrft
    from dynest.tools.sim.fc.harness import IdealLoop
    from dynest.tools.sim.fc.modes import FlightMode
    from dynest.tools.sim.quat import quat_from_euler
    from dynest.tools.sim.vehicle.lumped import true_lumped_parameters
    from dynest.tools.sim.vehicle.presets import get_preset

    inner = inner_loop_step(preset, axis)
    lump = getattr(true_lumped_parameters(get_preset(preset)), axis)
    gs = GAIN_SIGN[axis]
    t_i, d = inner["T_i_s"], inner["delay_s"]
    ref = SoiptdBatch.of(abs(lump.K), min(t_i, lump.T_s), max(t_i, lump.T_s),
                         d + lump.tau_s)
    w0, mag = mrft_point(ref, clf.beta)  # only to size the peak band and the run
    period = 2 * math.pi / float(w0[0])
    relay_cfg = replace(clf.relay, h=h, peak_noise_band=clf.peak_band_fraction * 4 * h
                        * float(mag[0]) / math.pi)
    loop = IdealLoop(preset, start_pos_ned_m=(0.0, 0.0, -1.5))
    loop.run(4.0, log=False)
    if not loop.fc.set_mode(FlightMode.GUIDED):
        raise RuntimeError("the FC refused GUIDED")
    relay = Mrft(relay_cfg, loop.dt_s)
    col = 0 if axis == "x" else 1
    start = loop.truth.pos_ned_m[col]
    ys: list[float] = []
    us: list[float] = []

    def tick(lp) -> None:
        pos = lp.truth.pos_ned_m[col]
        u = relay.step(-gs * (pos - start))  # the relay on gain_sign * position
        ys.append(pos)
        us.append(u)
        q = quat_from_euler(0.0, u, 0.0) if axis == "x" else quat_from_euler(u, 0.0, 0.0)
        lp.fc.set_attitude_target(lp.t_us, q, None, None)

    loop.on_tick = tick
    loop.run(periods * period, log=False)
    rec: dict[str, Any] = {
        "preset": preset, "axis": axis, "h_rad": h, "inner_loop_step": inner,
        "reference": {"K": lump.K, "T_s": lump.T_s, "T_i_s": t_i, "tau_s": d + lump.tau_s},
    }
    try:
        out = identify_lateral_loop(np.array(ys), np.array(us), loop.dt_s, relay_cfg,
                                    gain_sign=gs, classifier=clf)
    except IdentificationError as exc:
        return rec | {"refused": str(exc)}
    m, p = out.model, out.provenance
    ident = SoiptdBatch.of(out.cascade.K, out.cascade.T_prop_s, out.cascade.T_drag_s,
                           out.cascade.tau_s)
    j, j_norm = (float(v[0]) for v in j_both_vs_true(ident, ref, clf.beta))
    return rec | {
        "identified": {"K": m.K, "T_s": m.T_s, "T_i_s": out.inner_lag_s, "tau_s": m.tau_s},
        "class": p.class_index, "j_vs_reference": j, "j_vs_reference_normalised": j_norm,
        "errors": {"K": m.K / lump.K - 1, "T": m.T_s / lump.T_s - 1,
                   "T_i": out.inner_lag_s / t_i - 1,
                   "K_over_T": (m.K / m.T_s) / (lump.K / lump.T_s) - 1},
        "cycles_to_steady": p.cycles_to_steady, "seconds": p.seconds, "period_s": p.period_s,
        "amplitude_m": p.amplitude, "period_error": p.period_error, "shape_rms": p.shape_rms,
        "agreement": p.agreement,
    }


def bench_lateral_vehicles(presets: tuple[str, ...] = ("small_1kg", "heavy_4kg"),
                           axes: tuple[str, ...] = ("x", "y"), *, h: float = 0.1,
                           periods: float = 15.0, classifier=None) -> dict[str, Any]:
    """The relay on the simulated vehicles' x / y loops (module docstring), one record per
    ``(preset, axis)``; ``J`` against the reference lateral model."""
    from dynest.identification.lateral import lateral_classifier

    clf = classifier or lateral_classifier()
    t0 = time.perf_counter()
    runs = [_vehicle_run(p, a, clf, h, periods) for p in presets for a in axes]
    return _finite({"runs": runs, "wall_seconds": time.perf_counter() - t0,
                    "notes": ["reference: the simulator's lumped K, T behind the FC's closed "
                              "attitude loop fitted as a first-order lag + delay from a 5 deg "
                              "attitude-target step; truth position, no latency, no noise"]})


def format_lateral(r: dict[str, Any]) -> str:
    """Human-readable summary of :func:`bench_lateral`'s dict."""
    lines = [
        f"lateral processes    {r['n']} random from the cascade box (seed {r['seed']}, noise "
        f"2 sigma = {r['noise']:g}, bias up to {r['setup']['bias_max_h']:g} h, x and y)",
        f"classes              {r['classes_foiptd']} (beta {r['keyset']['beta']:+.2f})",
        f"identified / refused {r['identified']} / {r['refused']}",
        f"J <= {r['j_max_threshold']:.2f}            {100 * r['j_within_1_10_fraction']:.1f} % "
        "of all (refusals fail)",
        *_j_error_lines(r),
    ]
    lines += [
        f"cycles to steady     median {_f(r['cycles_to_steady_median'], 'g')}, max "
        f"{_f(r['cycles_to_steady_max'], 'g')}; seconds median "
        f"{_f(r['seconds_to_steady_median'])}, identified after median "
        f"{_f(r['seconds_identified_median'])} s",
        f"inference            median {_f(r['inference_ms'])} ms per cycle",
        f"identify wall time   median {r['identify_wall_s_median']:.2f} s per loop",
    ]
    for reason, count in r["refusal_reasons"].items():
        lines.append(f"  refused {count:>4}  {reason}")
    return "\n".join(lines)


if __name__ == "__main__":  # python -m dynest.tools.bench.identification_lateral [n] [--json]
    import json

    args = [a for a in sys.argv[1:] if a != "--json"]
    res = bench_lateral(int(args[0]) if args else 500)
    print(json.dumps(res) if "--json" in sys.argv else format_lateral(res))
