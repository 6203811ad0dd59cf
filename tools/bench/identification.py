"""``dynest bench identification``: DNN-MRFT loop identification on random box processes.

``n`` random SOIPTD processes ``K e^{-tau s} / ((T_prop s + 1)(T_drag s + 1) s)`` drawn
uniformly from the shipped classifier's box (:class:`~dynest.identification.keyset.SoiptdBox`
as its manifest records it; these are *not* the key processes), ``K`` log-uniform in the
manifest's gain range (10-500), relay amplitude ``h`` uniform in its ``h`` range. Each is run
under the MRFT exactly as the manifest expects: its ``beta``, relay settings (peak
confirmation, hold-off, bias compensation), sample rate, and a peak band of
``peak_noise_band_fraction_of_amplitude`` of the oscillation amplitude; with two-sided white
output noise (``2 sigma = noise`` of the amplitude) and a constant relay input bias uniform in
``+/- 0.5 h``. The runs are simulated in normalised units (describing-function amplitude 1,
``h = 1``) and scaled to physical units, which is exact for the linear loop (as the training
data and ``tests/test_ident_classifier.py`` do); then each loop goes through
:func:`~dynest.identification.identify.identify_loop` on its own.

Figures: ``J(identified, true)`` computed directly (:func:`~dynest.identification.cost.joint_cost`
between the identified model and the true process, each with its own optimal PD), its
fraction ``<= 1.10`` over *all* processes (a refusal counts as a failure, and refusals are
reported apart with their reasons), mean and max over the identified ones; relative errors of
``K``, ``T_prop``, ``T_drag``, ``tau`` (median and p90 of ``|error|``, plus the signed median),
of ``K / T_drag`` and of ``|G(j W0)|`` at the measured oscillation frequency; cycles and
seconds to steady state; network inference per cycle; identification wall time per loop;
the identified loops' confidence figures (provenance): agreement of successive cycles'
classes, ``conflict`` (probability of the classes not near-equivalent to the identified
one), how often a fallback class was fitted, the estimated output noise, and the runs with
``J > 1.10`` split by whether their cycles all agreed.

The class shape pins the process only up to ``J <= 1.10``: the gain at the oscillation
frequency is what the exact gain recovery makes right, ``K`` and ``T_drag`` separately are
not pinned (their errors are reported as they come out, not filtered).
"""

from __future__ import annotations

import math
import os
import platform
import re
import sys
import time
from collections import Counter
from dataclasses import replace
from typing import Any

import numpy as np

__all__ = ["TARGETS", "bench_identification", "format_report", "j_both_vs_true",
           "j_identified_vs_true"]

TARGETS = {  # issue 4, "Benchmark"
    "j_within_1_10_fraction_min": 0.95,
    "cycles_to_steady_median_max": 10,
    "inference_ms_max": 1.0,
}
FOIPTD_NOTE = (
    "FOIPTD (lateral x / y): the bare FOIPTD box normalised at its MRFT is degenerate (1 class), "
    "so the lateral key set and network are built on the FOIPTD in cascade with the closed "
    "inner (attitude) loop (identification/models/README.md, 'lateral'); classes_foiptd counts "
    "that set, and its figures are in the 'lateral' section of dynest bench identification."
)


def _classes_foiptd() -> int:
    from dynest.identification.lateral import lateral_classifier

    return int(lateral_classifier().n_classes)


PERIODS = 14.0  # oscillation periods simulated per run (skip + steady cycles + margin)
CHUNK = 50  # processes simulated per batch (sorted by period)

_clf_cache: dict[str, Any] = {}


def _classifier(path: str | None = None):
    key = f"clf:{path}"
    if key not in _clf_cache:
        from dynest.identification.classifier import Classifier

        _clf_cache[key] = Classifier.load(path)
    return _clf_cache[key]


def _reason_key(message: str) -> str:
    """A refusal's message with its numbers blanked, to group refusals by reason."""
    return re.sub(r"[-+]?\d+(\.\d+)?(e[-+]?\d+)?", "#", message)[:160]


def _identify_one(task: tuple) -> dict:
    from dynest.identification.classifier import IdentificationError
    from dynest.identification.identify import identify_loop

    i, y, u, sign, relay, dt, *rest = task
    rate = rest[0] if rest else None
    clf = _classifier(rest[1] if len(rest) > 1 else None)
    t0 = time.perf_counter()
    try:
        out = identify_loop(y, u, dt, relay, sign=sign, classifier=clf, output_rate_hz=rate)
    except IdentificationError as exc:
        return {"i": i, "refused": str(exc), "wall_s": time.perf_counter() - t0}
    p = out.provenance
    m = out.model
    return {"i": i, "wall_s": time.perf_counter() - t0,
            "model": (m.K, m.T_prop_s, m.T_drag_s, m.tau_s), "class": p.class_index,
            "cycles_to_steady": p.cycles_to_steady, "cycles_used": p.cycles_used,
            "seconds": p.seconds, "period_s": p.period_s,
            "inference_ms": p.inference_ms_per_cycle, "agreement": p.agreement,
            "conflict": p.conflict, "candidates": len(p.candidates), "noise": p.noise}


def _simulate(clf, unit, gain, h, bias_h, noise: float, rng: np.random.Generator,
              gain_sign: np.ndarray | None = None, output_rate_hz: float | None = None):
    """MRFT runs, as in training: yields ``(index, y, u, sign, relay, dt, output_rate_hz)``
    per process; ``output_rate_hz``: the output measured at that rate and held onto the
    relay's grid (``None``: every grid tick), the rate passed on to the identification.

    ``gain_sign`` (per process, +/-1): the relay ran on ``gain_sign * y`` (a loop with a
    negative gain, run with the relay sign flipped), so the measured output is that times
    the sign (the lateral bench's x loops)."""
    from dynest.identification.processes import SoiptdBatch, mrft_point
    from dynest.identification.relay import simulate_mrft

    dt = 1.0 / clf.sample_rate_hz
    band = clf.peak_band_fraction
    w0, mag = mrft_point(unit, clf.beta)
    period = 2 * np.pi / w0
    order = np.argsort(period, kind="stable")
    unit_relay = replace(clf.relay, beta=clf.beta, h=1.0, bias_compensation=True,
                         peak_noise_band=band)
    for s in range(0, len(order), CHUNK):
        idx = order[s:s + CHUNK]
        k_n = np.pi / (4.0 * mag[idx])  # unit relay -> describing-function amplitude 1
        proc = SoiptdBatch.of(k_n, unit.T1[idx], unit.T2[idx], unit.tau[idx])
        hold_s = 0.0 if output_rate_hz is None else 2.0 / output_rate_hz
        n_samples = int(math.ceil(PERIODS * (period[idx].max() + hold_s) / dt))
        tr = simulate_mrft(proc, unit_relay, dt, n_samples, input_bias=bias_h[idx],
                           noise_std=np.full(idx.size, noise / 2.0), rng=rng,
                           output_rate_hz=output_rate_hz)
        scale = gain[idx] * h[idx] / k_n  # output units of the physical loop
        for r, i in enumerate(idx):
            relay = replace(unit_relay, h=float(h[i]), peak_noise_band=float(band * scale[r]))
            y = tr.y[r] * scale[r]
            if gain_sign is not None:
                y = gain_sign[i] * y
            yield (int(i), y, tr.u[r] * h[i], tr.sign[r].copy(), relay, dt, output_rate_hz,
                   getattr(clf, "path", None))


def j_identified_vs_true(ident, true, beta: float) -> np.ndarray:
    """``J(ident[k], true[k])`` elementwise (SOIPTD batches), each process with its own
    optimal PD: the identified ones' once per class shape (``keyset.shape_optimal_pd``)."""
    from dynest.identification.cost import joint_cost
    from dynest.identification.keyset import shape_optimal_pd, sorted_optimal_pd
    from dynest.identification.tuning import TuningConfig

    tun = TuningConfig(beta_distinguishing=beta)
    return joint_cost(ident, shape_optimal_pd(ident, tun), true, sorted_optimal_pd(true, tun),
                      tun)


def j_both_vs_true(ident, true, beta: float) -> tuple[np.ndarray, np.ndarray]:
    """``(J honest, J normalised)`` of ``ident[k]`` against ``true[k]`` (SOIPTD batches):
    the honest one applies the identified model's optimal PD *in physical units* (its own
    gain and time scale) to the true process (:func:`~dynest.identification.cost.honest_cost`;
    ``J(2K, K) > 1``), the normalised one compares shapes only
    (:func:`~dynest.identification.cost.joint_cost`; ``J(2K, K) = 1``)."""
    from dynest.identification.cost import honest_cost, joint_cost
    from dynest.identification.keyset import shape_optimal_pd, sorted_optimal_pd
    from dynest.identification.tuning import TuningConfig

    tun = TuningConfig(beta_distinguishing=beta)
    pd_i, pd_t = shape_optimal_pd(ident, tun), sorted_optimal_pd(true, tun)
    return honest_cost(pd_i, true, pd_t, tun), joint_cost(ident, pd_i, true, pd_t, tun)


def j_summary(j_identified: np.ndarray, n: int, j_max: float) -> dict[str, Any]:
    """The J figures of a bench: ``j_identified`` over the identified runs of ``n`` (a
    refusal counts as a failure); mean / max over the finite J, an infinite J (the identified
    model's optimal controller destabilises the true process) is counted apart."""
    j = np.asarray(j_identified, dtype=float)
    fin = j[np.isfinite(j)]
    within = int(np.sum(j <= j_max))
    return {
        "j_max_threshold": j_max,
        "j_within_1_10_fraction": within / n,
        "j_within_1_10_fraction_of_identified": within / j.size if j.size else None,
        "j_mean": float(np.mean(fin)) if fin.size else None,
        "j_median": float(np.median(j)) if j.size else None,
        "j_p90": float(np.percentile(j, 90)) if j.size else None,
        "j_max": float(np.max(fin)) if fin.size else None,
        "j_infinite": int(np.sum(~np.isfinite(j))),
    }


def _stats(err: np.ndarray) -> dict[str, float | None]:
    if err.size == 0:
        return {"median_abs": None, "p90_abs": None, "max_abs": None, "median_signed": None}
    a = np.abs(err)
    return {"median_abs": float(np.median(a)), "p90_abs": float(np.percentile(a, 90)),
            "max_abs": float(np.max(a)), "median_signed": float(np.median(err))}


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def bench_identification(n: int = 500, seed: int = 0, noise: float = 0.02, workers: int = 1,
                         progress: bool = True, output_rate_hz: float | None = None,
                         classifier: str | None = None, box=None) -> dict[str, Any]:
    """Run the benchmark (see the module docstring); one JSON-able dict. ``output_rate_hz``:
    the process output streamed at that rate and held onto the relay's grid (as the
    product's fixed-rate relay holds a 250 Hz attitude stream); ``None``: every grid tick."""
    from dynest.identification.keyset import SoiptdBox
    from dynest.identification.processes import SoiptdBatch

    if (n < 1 or workers < 1 or not 0.0 <= noise < 1.0
            or not (output_rate_hz is None or 0 < output_rate_hz <= 1000.0)):
        from dynest.companion.errors import InputError

        raise InputError("bench identification: n >= 1, workers >= 1, 0 <= noise < 1 and "
                         "0 < output rate <= 1000 Hz required, got "
                         f"n={n}, workers={workers}, noise={noise}, output rate={output_rate_hz}")
    say = _say if progress else (lambda _m: None)
    t_start = time.perf_counter()
    clf = _classifier(classifier)
    clf.path = classifier
    tr = clf.manifest["training_ranges"]
    rng = np.random.default_rng(seed)
    if box is None:
        box = clf.box if isinstance(clf.box, SoiptdBox) else SoiptdBox()
    unit = box.sample(n, rng)
    gain = np.exp(rng.uniform(*np.log(tr["gain"]), n))
    h = rng.uniform(*tr["h"], n)
    bias_h = rng.uniform(-tr["bias_max_h"], tr["bias_max_h"], n)
    sim_rng = np.random.default_rng([seed, 1])

    records: dict[int, dict] = {}
    tasks = _simulate(clf, unit, gain, h, bias_h, noise, sim_rng, output_rate_hz=output_rate_hz)

    def note(rec: dict) -> None:
        records[rec["i"]] = rec
        k = len(records)
        if k % 10 == 0 or k == n:
            refused = sum("refused" in r for r in records.values())
            say(f"identification bench: {k}/{n} loops, {refused} refused, "
                f"{time.perf_counter() - t_start:.0f} s")

    if workers == 1:
        for task in tasks:
            note(_identify_one(task))
    else:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=workers) as pool:
            for rec in pool.map(_identify_one, tasks, chunksize=4):
                note(rec)
    t_ident = time.perf_counter() - t_start

    ok = [i for i in range(n) if "refused" not in records[i]]
    refused = [i for i in range(n) if "refused" in records[i]]
    true = SoiptdBatch.of(gain, unit.T1, unit.T2, unit.tau)
    j = np.full(n, np.inf)
    j_norm = np.full(n, np.inf)
    if ok:
        say(f"identification bench: J(identified, true) for {len(ok)} loops ...")
        ident = SoiptdBatch.of(*(np.array([records[i]["model"][k] for i in ok])
                                 for k in range(4)))
        j[ok], j_norm[ok] = j_both_vs_true(ident, true.take(ok), clf.beta)
    j_ok = j[ok]

    def rel(col: int, truth: np.ndarray) -> np.ndarray:
        return np.array([records[i]["model"][col] / truth[i] - 1.0 for i in ok])

    g_err = []
    for i in ok:
        w = 2 * np.pi / records[i]["period_s"]
        K, t1, t2, tau = records[i]["model"]
        g_id = np.abs(SoiptdBatch.of(K, t1, t2, tau).frequency_response([w]))[0, 0]
        g_true = np.abs(true.take([i]).frequency_response([w]))[0, 0]
        g_err.append(g_id / g_true - 1.0)
    accel = np.array([(records[i]["model"][0] / records[i]["model"][2])
                      / (gain[i] / unit.T2[i]) - 1.0 for i in ok])

    cyc = np.array([records[i]["cycles_to_steady"] for i in ok], dtype=float)
    sec_steady = np.array([records[i]["cycles_to_steady"] * records[i]["period_s"] for i in ok])
    sec_used = np.array([records[i]["seconds"] for i in ok])
    inf_ms = np.array([records[i]["inference_ms"] for i in ok])
    wall = np.array([records[i]["wall_s"] for i in range(n)])
    reasons = Counter(_reason_key(records[i]["refused"]) for i in refused)
    agreement = np.array([records[i]["agreement"] for i in ok])
    conflict = np.array([records[i]["conflict"] for i in ok])
    fallback = np.array([records[i]["candidates"] > 1 for i in ok], dtype=bool)

    def med(a):
        return float(np.median(a)) if a.size else None

    def mx(a):
        return float(np.max(a)) if a.size else None

    result: dict[str, Any] = {
        "n": n, "seed": seed, "noise": noise, "workers": workers,
        "output_rate_hz": output_rate_hz or clf.sample_rate_hz,
        "identified": len(ok),
        "refused": len(refused),
        "refused_fraction": len(refused) / n,
        "refusal_reasons": dict(reasons.most_common()),
        "refusal_examples": [{"index": i, "reason": records[i]["refused"]}
                             for i in refused[:10]],
        **j_summary(j_ok, n, clf.j_max),
        "J_normalised": j_summary(j_norm[ok], n, clf.j_max),
        "j_finite_fraction_of_identified": float(np.mean(np.isfinite(j_ok))) if ok else None,
        "errors": {
            "K": _stats(rel(0, gain)),
            "T_prop": _stats(rel(1, unit.T1)),
            "T_drag": _stats(rel(2, unit.T2)),
            "tau": _stats(rel(3, unit.tau)),
            "K_over_T_drag": _stats(accel),
            "gain_at_w0": _stats(np.array(g_err)),
        },
        "cycles_to_steady_median": med(cyc),
        "cycles_to_steady_max": mx(cyc),
        "seconds_to_steady_median": med(sec_steady),
        "seconds_to_steady_max": mx(sec_steady),
        "seconds_identified_median": med(sec_used),
        "seconds_identified_max": mx(sec_used),
        "cycles_used_median": med(np.array([records[i]["cycles_used"] for i in ok], float)),
        "cycles_used_min": (min(records[i]["cycles_used"] for i in ok) if ok else None),
        # confidence figures of the identified loops (provenance): agreement of successive
        # cycles, conflicting probability; J > 1.10 split by whether the cycles all agreed
        "agreement_median": med(agreement),
        "agreement_below_1_fraction": float(np.mean(agreement < 1)) if ok else None,
        "conflict_median": med(conflict),
        "conflict_p90": float(np.percentile(conflict, 90)) if ok else None,
        "fallback_class_used": int(np.sum(fallback)),
        "noise_estimate_median": med(np.array([records[i]["noise"] for i in ok])),
        "j_above_1_10_with_full_agreement": int(np.sum((j_ok > clf.j_max) & (agreement == 1))),
        "j_above_1_10_with_partial_agreement": int(np.sum((j_ok > clf.j_max) & (agreement < 1))),
        "inference_ms": med(inf_ms),
        "inference_ms_max": mx(inf_ms),
        "identify_wall_s_median": float(np.median(wall)),
        "identify_wall_s_max": float(np.max(wall)),
        "classes_soiptd": int(clf.n_classes),
        "classes_foiptd": _classes_foiptd(),
        "classes_per_identified": dict(sorted(Counter(
            str(records[i]["class"]) for i in ok).items())),
        "foiptd_note": FOIPTD_NOTE,
        "targets": TARGETS,
        "setup": {
            "box": {"T_prop_s": list(box.T1_s), "T_drag_s": list(box.T2_s),
                    "tau_s": list(box.tau_s)},
            "gain": list(tr["gain"]), "h": list(tr["h"]), "bias_max_h": tr["bias_max_h"],
            "noise_two_sigma_fraction_of_amplitude": noise,
            "beta": clf.beta, "sample_rate_hz": clf.sample_rate_hz,
            "peak_band_fraction_of_amplitude": clf.peak_band_fraction,
            "bias_compensation": True, "periods_simulated": PERIODS,
            "classifier": clf.source,
        },
        "notes": [
            "J(identified, true) is honest: the identified model's optimal PD in physical "
            "units (its own gain and time scale) applied to the true process, over the true "
            "process's own optimal PD (cost.honest_cost); J_normalised: the key-set cost "
            "on processes normalised to unit gain and frequency (joint_cost, blind to gain "
            "and time scale)",
            "seconds_to_steady = cycles_to_steady x measured period; seconds_identified = "
            "first sample to the end of the last cycle used",
            "inference_ms: the run's network inference per cycle (incl. validation), median"
            + (" (measured with parallel workers, so contended)" if workers > 1 else ""),
            "K and T_drag separately are not pinned by a J-equivalent class shape; "
            "|G(jW0)| and K/T_drag are",
        ],
        "wall_seconds": time.perf_counter() - t_start,
        "identify_seconds_total": t_ident,
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
    }
    return _finite_or_none(result)


def _finite_or_none(obj: Any) -> Any:
    """Strict JSON: a non-finite float (e.g. a percentile that lands on an infinite J)
    becomes None; numpy scalars become Python numbers."""
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        obj = float(obj)
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite_or_none(v) for v in obj]
    return obj


def _f(x, fmt: str = ".3f") -> str:
    return "n/a" if x is None else format(x, fmt)


def _j_error_lines(r: dict[str, Any]) -> list[str]:
    """The J statistics and the relative-error table of a bench result (shared by the
    SOIPTD and lateral reports)."""
    lines = [
        f"J identified         mean {_f(r['j_mean'], '.4f')}, median {_f(r['j_median'], '.4f')}, "
        f"p90 {_f(r['j_p90'], '.4f')}, max {_f(r['j_max'], '.4f')}",
    ]
    jn = r.get("J_normalised")
    if jn:
        lines.append(f"J normalised         mean {_f(jn['j_mean'], '.4f')}, median "
                     f"{_f(jn['j_median'], '.4f')}, max {_f(jn['j_max'], '.4f')} (shape only, "
                     "blind to gain and time scale)")
    lines.append("relative errors      |median|   |p90|    |max|    signed median")
    for name, s in r["errors"].items():
        lines.append(f"  {name:<18} {_f(s['median_abs'], '8.4f')} {_f(s['p90_abs'], '8.4f')} "
                     f"{_f(s['max_abs'], '8.4f')} {_f(s['median_signed'], '+8.4f')}")
    return lines


def format_report(result: dict[str, Any]) -> str:
    """Human-readable summary of :func:`bench_identification`'s dict."""
    r = result
    lines = [
        f"processes            {r['n']} random SOIPTD from the box (seed {r['seed']}, noise "
        f"2 sigma = {r['noise']:g} of the amplitude, input bias up to "
        f"{r['setup']['bias_max_h']:g} h)",
        f"identified / refused {r['identified']} / {r['refused']}",
        f"J <= {r['j_max_threshold']:.2f}            {100 * r['j_within_1_10_fraction']:.1f} % "
        f"of all (refusals fail; target >= "
        f"{100 * r['targets']['j_within_1_10_fraction_min']:.0f} %), "
        f"{_f(r['j_within_1_10_fraction_of_identified'] and 100 * r['j_within_1_10_fraction_of_identified'], '.1f')} "  # noqa: E501
        "% of identified",
        *_j_error_lines(r),
    ]
    lines += [
        f"cycles to steady     median {_f(r['cycles_to_steady_median'], 'g')}, max "
        f"{_f(r['cycles_to_steady_max'], 'g')} (target <= "
        f"{r['targets']['cycles_to_steady_median_max']})",
        f"seconds to steady    median {_f(r['seconds_to_steady_median'])}, max "
        f"{_f(r['seconds_to_steady_max'])}; identified after median "
        f"{_f(r['seconds_identified_median'])} s, max {_f(r['seconds_identified_max'])} s",
        f"inference            median {_f(r['inference_ms'], '.3f')} ms per cycle, max "
        f"{_f(r['inference_ms_max'], '.3f')} (target <= {r['targets']['inference_ms_max']:g})",
        f"identify wall time   median {r['identify_wall_s_median']:.2f} s per loop, max "
        f"{r['identify_wall_s_max']:.2f} s",
        f"confidence           agreement median {_f(r['agreement_median'], '.2f')} (below 1 "
        f"in {_f(r['agreement_below_1_fraction'] and 100 * r['agreement_below_1_fraction'], '.0f')} "  # noqa: E501
        f"%), conflict median {_f(r['conflict_median'], '.3f')}, p90 "
        f"{_f(r['conflict_p90'], '.3f')}; fallback class used {r['fallback_class_used']}; "
        f"J > 1.10 with full / partial agreement {r['j_above_1_10_with_full_agreement']} / "
        f"{r['j_above_1_10_with_partial_agreement']}",
        f"classes              soiptd {r['classes_soiptd']}, foiptd {r['classes_foiptd']} "
        "(the lateral cascade)",
    ]
    if r["refusal_reasons"]:
        lines.append("refusals by reason:")
        for reason, count in r["refusal_reasons"].items():
            lines.append(f"  {count:>4}  {reason}")
    lines.append(r["foiptd_note"])
    lines.append(f"{r['wall_seconds']:.0f} s wall, Python {r['python']}, {r['cpus']} CPUs, "
                 f"{r['workers']} worker(s)")
    return "\n".join(lines)
