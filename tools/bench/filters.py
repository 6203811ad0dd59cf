"""``dynest bench filters``: the cost of one filter tick, against filterpy and plain numpy.

One run, one recorded simulator flight (:func:`~dynest.tools.bench.scenario.record_scenario`,
figure-eight then hover, every disturbance on, 1 kHz IMU), the simulator's true lumped
parameters (``VehicleModel.from_simulator_truth(sim_lumped_parameters(SimConfig()))``) and
the default :class:`~dynest.filters.config.FilterConfig`. Per IMU sample, in this order and
each timed on its own with ``time.perf_counter_ns``:

``both``
    :meth:`DynamicEstimator.push_imu` (validation, delayed commands, RDEKF predict + gyro,
    TDEKF predict + accel + history, the Estimate) of an estimator fed the whole replay:
    commands, the autopilot's attitude and the motion-capture positions are pushed, untimed,
    as they arrive (position fixes are fused by ``push_position`` when they come in).
``rdekf``
    ``RotationalFilter.predict`` (which also leaves the rotation matrix ``R`` of the
    predicted attitude, ``R_pred``, handed to the TDEKF as the estimator does) +
    ``fuse_gyro``, on a second pair of filters (attitude fused untimed as it arrives).
``tdekf``
    ``TranslationalFilter.predict`` + ``fuse_accel`` + ``end_tick`` (the history the delayed
    position fusion needs) on that pair, no position (so the baselines below see the same).
``filterpy``
    :class:`filterpy.kalman.ExtendedKalmanFilter` running the same TDEKF: 13 states, the
    TDEKF's own discrete transition ``F`` and input (written by
    :func:`dynest.filters.translational.predict.step_model`, exactly what the TDEKF
    multiplies by), the same ``Q``, the same 3-row accelerometer model and Jacobian (the
    rows ``step_model`` writes, equal to :func:`~dynest.filters.translational.model.accel_h`
    and to :func:`~dynest.filters.translational.accel.set_accel_rows`), the same ``R``,
    through the standard API: ``F``, ``Q``, ``B`` set, ``predict(u)``,
    ``update(z, HJacobian, Hx)``. Its tick is the model preparation (``model_prep``: the
    TDEKF's ``step_model`` writing ``F``, the input and ``H`` in preallocated arrays) plus the
    two calls. Same inputs as ``tdekf``
    every tick (the RDEKF's ``R``, the delayed collective command, the accelerometer).
``numpy_dense``
    The textbook dense EKF in plain numpy on the same model (``F P F^T + Q``, ``S^-1``,
    Joseph form), plus the same ``model_prep``: orientation only.

``tick_us_mean_300hz``, ``tick_us_mean_10hz``, ``fix_cost_ratio`` (issue 13, item 3)
    The mean CPU time per IMU sample of a :class:`DynamicEstimator` fed the whole replay,
    every ``push_*`` call counted (IMU, commands, attitude, and the position fixes with their
    delayed fusion), over the timed IMU samples after the warm-up: once with the 300 Hz
    motion capture of the recording, once with every 30th fix of it (the same flight at
    10 Hz, the same latency). Thread CPU time (``time.thread_time_ns``) around each call,
    so a loaded machine's preemption does not count. ``fix_cost_repeats`` passes, each with
    two fresh estimators (one per rate) run through the flight in lockstep, 100 IMU samples
    at a time in alternating order, so that both see the same machine load; the medians
    over the passes are reported. ``fix_cost_ratio``: the median of the passes' 300 Hz /
    10 Hz, what 300 Hz fixes add to the tick (target 1.25).

The TDEKF, filterpy and the dense EKF compute the same estimate (``tests/test_bench_filters``
checks state and covariance to 1e-9; the TDEKF's block/sequential scalar updates equal the
batch update for the diagonal accelerometer R); ``agreement`` reports how far they ended
apart in this run. Numbers are microseconds per tick of a 1 kHz IMU stream in CPython (one
thread, garbage collector on, after ``warmup`` untimed ticks); ``synthetic_hover`` repeats
the rdekf / tdekf / both figures with :func:`dynest.filters.timing.time_ticks` (seeded
hover + noise) as a cross-check.
"""

from __future__ import annotations

import dataclasses

import gc
import math
import os
import platform
import time
from importlib.metadata import PackageNotFoundError, version
from typing import Any

import numpy as np

__all__ = ["TARGETS", "TdekfModelFunctions", "bench_filters", "format_report",
           "lumped_vehicle_model"]

TARGETS = {  # issue 3, "Benchmarks"; issue 13, item 3
    "tick_us_median_max": 40.0,  # both filters, median per tick, CI machine class
    "filterpy_ratio_min": 2.0,  # filterpy EKF median / dynest TDEKF median
    "fix_cost_ratio_max": 1.25,  # mean CPU per IMU sample, 300 Hz fixes / 10 Hz fixes
}
FIX_DECIMATION = 30  # every 30th fix of the 300 Hz recording: the 10 Hz run
NOTE = ("microseconds per tick of a 1 kHz IMU stream, CPython, one thread, "
        "time.perf_counter_ns around each tick's calls; median / p99 over the timed ticks "
        "after the warm-up")

_ENV_PREFIXES = ("OPENBLAS", "OMP_", "MKL_", "BLIS_", "VECLIB_", "NUMEXPR_")


def lumped_vehicle_model(sim_config=None):
    """The simulator's true lumped parameters as the product's :class:`VehicleModel`."""
    from dynest.identification.parameters import VehicleModel
    from dynest.tools.sim.config import SimConfig
    from dynest.tools.sim.world import sim_lumped_parameters

    lumped, _ = sim_lumped_parameters(sim_config if sim_config is not None else SimConfig())
    return VehicleModel.from_simulator_truth(lumped.to_mapping())


class TdekfModelFunctions:
    """The TDEKF's model as a generic EKF takes it: ``F``, input ``u``, ``Q``, ``H(x)``, ``h(x)``.

    Everything comes from the TDEKF's own code, run on a private
    :class:`TranslationalFilter` used only as the holder of the discretisation (its
    ``model``, thrust integrals, ``dt_dist``) and of the model buffers:
    :func:`~dynest.filters.translational.predict.step_model` writes, exactly as in the
    TDEKF's predict, the rotation- and command-dependent entries of ``[F | u]`` (velocity
    rows from ``R``, position rows ``dt/2 (F_v + [I 0])``, the thrust chain's input) and the
    accelerometer rows ``H`` into that filter's preallocated arrays; ``F``, ``u`` and ``H``
    here are views of them (so ``kf.F`` is the TDEKF's ``F`` for the step). :meth:`step`
    is the same model preparation the TDEKF's predict does.
    """

    def __init__(self, vehicle, cfg, hover_command: float) -> None:
        from dynest.filters.layout import Trans
        from dynest.filters.translational.filter import TranslationalFilter
        from dynest.filters.translational.predict import step_model

        self._step_model = step_model
        self._probe = p = TranslationalFilter(vehicle, cfg, hover_command)
        m = p.model
        self.n = Trans.N
        self.dt_s = m.dt_s
        self.Q = np.array(m.Q, dtype=float)
        self.R_acc = np.diag(p.r3_acc)  # the TDEKF's per-axis variances (filters.noise)
        self.F = p.F  # views of the probe's [F | u] and H buffers, rewritten by step()
        self.u = p.gu
        self.H = p.H

    def step(self, R: tuple[tuple[float, float, float], ...], u_t: float,
             x: np.ndarray) -> None:
        """Write ``F``, ``u`` and ``H`` for one step with rotation ``R``, command ``u_t``
        and the filter's current state ``x`` (the tilt columns of ``F`` use the world
        specific force ``R a_bs(x)``)."""
        self._probe.x[:] = x
        self._step_model(self._probe, R, u_t)

    def hjacobian(self, x: np.ndarray) -> np.ndarray:
        """``dh/dx``: the accelerometer model is linear in ``x`` for the step's ``R``."""
        return self.H

    def hx(self, x: np.ndarray) -> np.ndarray:
        return self.H @ x


def make_filterpy_ekf(mf: TdekfModelFunctions, x0: np.ndarray, P0: np.ndarray):
    """filterpy's EKF set up with the TDEKF model (``F`` shared with ``mf``, ``B = I``)."""
    from filterpy.kalman import ExtendedKalmanFilter

    kf = ExtendedKalmanFilter(dim_x=mf.n, dim_z=3)
    kf.x = np.array(x0, dtype=float)
    kf.P = np.array(P0, dtype=float)
    kf.F = mf.F
    kf.B = np.eye(mf.n)
    kf.Q = mf.Q
    kf.R = mf.R_acc
    return kf


class DenseEkf:
    """A plain-numpy dense EKF (predict + batch update, Joseph form): the textbook cost."""

    def __init__(self, mf: TdekfModelFunctions, x0: np.ndarray, P0: np.ndarray) -> None:
        self.mf = mf
        self.x = np.array(x0, dtype=float)
        self.P = np.array(P0, dtype=float)
        self._I = np.eye(mf.n)

    def tick(self, z: np.ndarray) -> None:
        mf = self.mf
        F, H, Rm = mf.F, mf.H, mf.R_acc
        x = F @ self.x + mf.u
        P = F @ self.P @ F.T + mf.Q
        PHt = P @ H.T
        K = PHt @ np.linalg.inv(H @ PHt + Rm)
        x = x + K @ (z - H @ x)
        IKH = self._I - K @ H
        self.P = IKH @ P @ IKH.T + K @ Rm @ K.T
        self.x = x


def _stats(ns) -> dict[str, float]:
    a = np.asarray(ns, dtype=float) * 1e-3
    return {"median_us": round(float(np.median(a)), 3),
            "p99_us": round(float(np.percentile(a, 99)), 3),
            "mean_us": round(float(a.mean()), 3)}


def _pkg_version(name: str) -> str | None:
    try:
        return version(name)
    except PackageNotFoundError:
        return None


def machine_info() -> dict[str, Any]:
    return {
        "python": platform.python_version(),
        "python_implementation": platform.python_implementation(),
        "numpy": np.__version__,
        "scipy": _pkg_version("scipy"),
        "filterpy": _pkg_version("filterpy"),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor() or None,
        "cpu_count": os.cpu_count(),
        "cpu_affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "load_avg_1min": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
        "blas_env": {k: v for k, v in sorted(os.environ.items()) if k.startswith(_ENV_PREFIXES)},
    }


def _event_order(rec) -> tuple[list[int], list[int]]:
    """Arrival order of the streams (ties: IMU, command, attitude, position)."""
    n = (len(rec.imu_t_us), len(rec.cmd_t_us), len(rec.att_t_us), len(rec.pos_t_us))
    arrival = np.concatenate([rec.imu_t_us, rec.cmd_t_us, rec.att_arrival_us,
                              rec.pos_arrival_us])
    kind = np.concatenate([np.full(k, i, dtype=np.int64) for i, k in enumerate(n)])
    index = np.concatenate([np.arange(k, dtype=np.int64) for k in n])
    order = np.lexsort((index, kind, arrival))
    return kind[order].tolist(), index[order].tolist()


def _delayed(cmd_t: np.ndarray, t: np.ndarray, tau_s: float) -> np.ndarray:
    """Index of the command in force at ``t - tau`` (-1: none yet)."""
    return np.searchsorted(cmd_t, t - int(round(tau_s * 1e6)), side="right") - 1


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(np.asarray(a, dtype=float) - b)) / max(np.max(np.abs(b)), 1e-300))


def _agreement(kf, dense: DenseEkf, trans) -> dict[str, float]:
    return {"filterpy_x": _rel(kf.x, trans.x), "filterpy_P": _rel(kf.P, trans.P),
            "numpy_x": _rel(dense.x, trans.x), "numpy_P": _rel(dense.P, trans.P)}


def fix_cost(streams, kinds, idx, model, cfg, *, warmup: int, repeats: int = 3,
             decimation: int = FIX_DECIMATION, chunk: int = 100) -> dict[str, Any]:
    """Mean CPU per IMU sample with every fix and with every ``decimation``-th one (see the
    module docstring); ``streams`` = (imu, command, attitude, position) sample lists,
    ``kinds``/``idx`` their arrival order. Each pass runs two fresh estimators through the
    flight in lockstep, ``chunk`` IMU samples at a time, alternating which goes first, so
    that both see the same machine load."""
    from dynest.filters.estimator import DynamicEstimator

    n_imu = len(streams[0])
    timed = n_imu - warmup - 1
    if timed < 1:
        raise ValueError(f"no IMU sample to time after {warmup} warm-up samples")
    rates = (1, decimation)
    events = {d: [(k, streams[k][i], i) for k, i in zip(kinds, idx, strict=True)
                  if k != 3 or i % d == 0] for d in rates}
    # chunk boundaries: the event index of every chunk-th IMU sample, per rate
    bounds = {}
    for d in rates:
        b = [0]
        for j, (k, _, i) in enumerate(events[d]):
            if k == 0 and i > 0 and i % chunk == 0:
                b.append(j)
        b.append(len(events[d]))
        bounds[d] = b
    n_chunks = len(bounds[1]) - 1
    on = {d: next(j for j, (k, _, i) in enumerate(events[d]) if k == 0 and i == warmup + 1)
          for d in rates}
    clock = time.thread_time_ns

    def one_pass(order: int) -> dict[int, tuple[float, dict[str, float], int]]:
        ests = {d: DynamicEstimator(model, cfg) for d in rates}
        push = {d: (e.push_imu, e.push_command, e.push_attitude, e.push_position)
                for d, e in ests.items()}
        spent = {d: [0, 0, 0, 0] for d in rates}
        gc.collect()
        for c in range(n_chunks):
            for d in (rates if (c + order) % 2 == 0 else rates[::-1]):
                ev, pu, sp = events[d], push[d], spent[d]
                for j in range(bounds[d][c], bounds[d][c + 1]):
                    k, smp, i = ev[j]
                    t0 = clock()
                    pu[k](smp)
                    t1 = clock()
                    if j >= on[d]:  # from the first IMU sample after the warm-up on
                        sp[k] += t1 - t0
        out = {}
        for d in rates:
            per = {name: spent[d][i] * 1e-3 / timed
                   for i, name in enumerate(("imu", "command", "attitude", "position"))}
            out[d] = (sum(per.values()), per, ests[d].status["position"].n_fused)
        return out

    passes = [one_pass(r % 2) for r in range(repeats)]
    ratios = sorted(p[1][0] / p[decimation][0] for p in passes)

    def summary(d: int) -> tuple[float, dict[str, float], int]:
        rs = sorted((p[d] for p in passes), key=lambda r: r[0])
        return rs[len(rs) // 2]

    (m300, per300, n300), (m10, per10, n10) = summary(1), summary(decimation)
    return {
        "tick_us_mean_300hz": round(m300, 3),
        "tick_us_mean_10hz": round(m10, 3),
        "fix_cost_ratio": round(ratios[len(ratios) // 2], 4),
        "fix_cost": {
            "what": "mean thread CPU per IMU sample of DynamicEstimator over the whole replay "
                    "(push_imu, push_command, push_attitude, push_position), after the warm-up;"
                    f" 300 Hz: the recording's fixes, 10 Hz: every {decimation}th of them; "
                    f"{repeats} passes, each running both estimators in lockstep, {chunk} IMU "
                    "samples at a time in alternating order (the same machine load for both);"
                    " medians over the passes, the ratio the median of the passes' ratios",
            "timed_imu_samples": timed,
            "fixes_fused": {"300hz": n300, "10hz": n10},
            "us_per_imu_sample_by_call": {
                "300hz": {k: round(v, 3) for k, v in per300.items()},
                "10hz": {k: round(v, 3) for k, v in per10.items()}},
            "us_per_fix": (round((m300 - m10) * timed / (n300 - n10), 2)
                           if n300 > n10 else None),
            "runs_us": {"300hz": [round(p[1][0], 3) for p in passes],
                        "10hz": [round(p[decimation][0], 3) for p in passes]},
            "pass_ratios": [round(r, 4) for r in ratios],
        },
    }


def bench_filters(ticks: int = 20000, seed: int = 0, *, warmup: int = 1000,
                  synthetic_check: bool = True, fix_cost_repeats: int = 3) -> dict[str, Any]:
    """Run the benchmark (see the module docstring); returns a JSON-ready dict."""
    from dynest.companion.samples import AttitudeSample, CommandSample, ImuSample, PositionSample
    from dynest.filters.config import FilterConfig
    from dynest.filters.estimator import DynamicEstimator
    from dynest.filters.rotational.filter import RotationalFilter
    from dynest.filters.translational.filter import TranslationalFilter
    from dynest.tools.bench.scenario import ScenarioSpec, record_scenario

    if ticks < 1 or warmup < 0:
        raise ValueError(f"ticks must be >= 1 and warmup >= 0, got {ticks!r}, {warmup!r}")
    model = lumped_vehicle_model()
    cfg = FilterConfig()
    spec = ScenarioSpec("figure_eight", 300.0, seed=seed,
                        duration_s=(ticks + warmup + 3) * cfg.imu_dt_s)
    rec = record_scenario(spec)
    # the airframe mode and the IMU noise as the product learns them, from this flight's IMU
    # samples: the estimator's tick then includes the resonator (filters.resonator)
    from dynest.identification.airframe_mode import AirframeModeConfig, identify_airframe_mode
    from dynest.identification.classifier import IdentificationError
    from dynest.identification.imu_noise import measure_imu_noise

    try:
        mode = identify_airframe_mode(rec.imu_t_us, rec.imu_accel, rec.imu_gyro,
                                      AirframeModeConfig(segment_s=4.0)).mode
        noise = measure_imu_noise(rec.imu_t_us, rec.imu_accel, rec.imu_gyro, mode)
        model = dataclasses.replace(model, airframe_mode=mode, imu_noise=noise)
        mode_info: Any = {"freq_hz": round(mode.freq_hz, 3), "damping": round(mode.damping, 4),
                          "source": "identified from the timed flight's IMU samples"}
    except IdentificationError as exc:  # a short run: timed without the resonator
        mode_info = {"none": str(exc)}
    n_imu = len(rec.imu_t_us)
    n_run = min(n_imu - 1, ticks + warmup)
    nominal_us = int(round(cfg.imu_dt_s * 1e6))
    if not np.all(np.diff(rec.imu_t_us[: n_run + 1]) == nominal_us):
        raise RuntimeError("the recorded IMU stream is not at the nominal rate; the baselines "
                           "are set up for the nominal step only")
    hover = model.hover_command if model.hover_command is not None else 0.5

    # -- samples, built before any clock runs -------------------------------------------------
    imu_t = rec.imu_t_us
    acc = rec.imu_accel
    gyr = rec.imu_gyro
    imu = [ImuSample(int(t), tuple(a), tuple(g)) for t, a, g in
           zip(imu_t.tolist(), acc.tolist(), gyr.tolist(), strict=True)]
    streams = (
        imu,
        [CommandSample(int(t), *c) for t, c in zip(rec.cmd_t_us.tolist(), rec.cmd.tolist(),
                                                   strict=True)],
        [AttitudeSample(int(t), tuple(q)) for t, q in zip(rec.att_t_us.tolist(),
                                                         rec.att_q.tolist(), strict=True)],
        [PositionSample(int(t), tuple(p)) for t, p in zip(rec.pos_t_us.tolist(),
                                                         rec.pos.tolist(), strict=True)],
    )
    kinds, idx = _event_order(rec)
    # delayed commands for the bare filters (as the estimator: held over the step, at its middle)
    tau_rp = cfg.attitude_input_delay_s
    if tau_rp is None:
        tau_rp = 0.5 * (model.roll.tau_s + model.pitch.tau_s)
    tau_t = cfg.thrust_input_delay_s if cfg.thrust_input_delay_s is not None \
        else model.altitude.tau_s
    mid = np.empty(n_imu, dtype=np.int64)
    mid[0] = imu_t[0]
    mid[1:] = imu_t[:-1] + (np.diff(imu_t) >> 1)
    k_rp = _delayed(rec.cmd_t_us, mid, tau_rp).tolist()
    k_t = _delayed(rec.cmd_t_us, mid, tau_t).tolist()
    cmd_l = rec.cmd.tolist()
    acc_t = [tuple(a) for a in acc.tolist()]
    acc_rows = [np.array(a) for a in acc.tolist()]
    gyr_l = gyr.tolist()
    t_l = imu_t.tolist()
    att_arr, att_t = rec.att_arrival_us.tolist(), rec.att_t_us.tolist()
    att_q = [tuple(float(v) / math.sqrt(sum(w * w for w in q)) for v in q)
             for q in rec.att_q.tolist()]

    # -- the filters --------------------------------------------------------------------------
    est = DynamicEstimator(model, cfg)
    rot = RotationalFilter(model, cfg)
    trans = TranslationalFilter(model, cfg, hover)
    if att_q:
        rot.q = att_q[0]
    mf = TdekfModelFunctions(model, cfg, hover)
    kf = make_filterpy_ekf(mf, trans.x, trans.P)
    dense = DenseEkf(mf, trans.x, trans.P)

    names = ("both", "rdekf", "tdekf", "model_prep", "filterpy_calls", "numpy_calls")
    ns: dict[str, list[int]] = {k: [] for k in names}
    perf = time.perf_counter_ns
    push = (est.push_imu, est.push_command, est.push_attitude, est.push_position)
    ev = 0
    n_ev = len(kinds)
    ia = 1  # attitude sample 0 initialised rot.q
    agree_tick, agree = 0, _agreement(kf, dense, trans)
    gc.collect()
    for k in range(n_run + 1):
        t = t_l[k]
        # the estimator: everything that arrived before this IMU sample, untimed
        while ev < n_ev and not (kinds[ev] == 0 and idx[ev] == k):
            kk = kinds[ev]
            if kk == 0:
                raise AssertionError("IMU samples out of order")  # pragma: no cover
            push[kk](streams[kk][idx[ev]])
            ev += 1
        ev += 1
        t0 = perf()
        push[0](imu[k])
        t1 = perf()
        if k == 0:
            continue
        # the bare filters and the baselines, same inputs
        while ia < len(att_arr) and att_arr[ia] <= t:
            rot.fuse_attitude(att_t[ia], att_q[ia])
            ia += 1
        dt_us = t - t_l[k - 1]
        j = k_rp[k]
        u_r, u_p = (cmd_l[j][1], cmd_l[j][2]) if j >= 0 else (0.0, 0.0)
        j = k_t[k]
        u_t = cmd_l[j][0] if j >= 0 else hover
        g = gyr_l[k]
        a = acc_t[k]
        z = acc_rows[k]
        t2 = perf()
        rot.predict(dt_us, u_r, u_p, g[2])
        R = rot.R_pred
        rot.fuse_gyro(t, g[0], g[1])
        t3 = perf()
        trans.predict(dt_us, R, u_t)
        trans.fuse_accel(t, R, a)
        trans.end_tick(t)
        t4 = perf()
        mf.step(R, u_t, kf.x)
        t5 = perf()
        kf.predict(u=mf.u)
        kf.update(z, mf.hjacobian, mf.hx)
        t6 = perf()
        dense.tick(z)
        t7 = perf()
        if agree_tick == k - 1 and trans.status_accel.n_rejected == 0:
            agree_tick = k  # untimed: how far apart while every accel sample was fused
            agree = _agreement(kf, dense, trans)
        if k > warmup:
            ns["both"].append(t1 - t0)
            ns["rdekf"].append(t3 - t2)
            ns["tdekf"].append(t4 - t3)
            ns["model_prep"].append(t5 - t4)
            ns["filterpy_calls"].append(t6 - t5)
            ns["numpy_calls"].append(t7 - t6)
    fc = fix_cost(streams, kinds, idx, model, cfg, warmup=warmup, repeats=fix_cost_repeats)
    prep = np.asarray(ns["model_prep"])
    ns["filterpy_tdekf"] = (prep + np.asarray(ns["filterpy_calls"])).tolist()
    ns["numpy_dense"] = (prep + np.asarray(ns["numpy_calls"])).tolist()
    st = {k: _stats(v) for k, v in ns.items()}

    tdekf_med = st["tdekf"]["median_us"]
    fp_med = st["filterpy_tdekf"]["median_us"]
    out: dict[str, Any] = {
        "note": NOTE,
        "ticks": len(ns["both"]),
        "warmup_ticks": warmup,
        "seed": seed,
        "imu_rate_hz": cfg.imu_rate_hz,
        "inputs": {
            "source": "record_scenario (simulator, every disturbance on)",
            "airframe_mode": mode_info,
            "trajectory": spec.trajectory,
            "trajectory_duration_s": rec.trajectory_duration_s,
            "recorded_s": rec.duration_s,
            "mocap_rate_hz": spec.mocap_rate_hz,
            "what_follows_the_trajectory": "hover at the end point",
        },
        "tick_us_median": st["both"]["median_us"],
        "tick_us_p99": st["both"]["p99_us"],
        "tick_us_mean": st["both"]["mean_us"],
        "rdekf_us_median": st["rdekf"]["median_us"],
        "rdekf_us_p99": st["rdekf"]["p99_us"],
        "tdekf_us_median": tdekf_med,
        "tdekf_us_p99": st["tdekf"]["p99_us"],
        "filterpy_tdekf_us_median": fp_med,
        "filterpy_tdekf_us_p99": st["filterpy_tdekf"]["p99_us"],
        "filterpy_ratio": round(fp_med / tdekf_med, 3) if tdekf_med > 0 else None,
        "filterpy_calls_us_median": st["filterpy_calls"]["median_us"],
        "filterpy_ratio_calls_only": (round(st["filterpy_calls"]["median_us"] / tdekf_med, 3)
                                      if tdekf_med > 0 else None),
        "model_prep_us_median": st["model_prep"]["median_us"],
        "numpy_dense_us_median": st["numpy_dense"]["median_us"],
        "numpy_dense_us_p99": st["numpy_dense"]["p99_us"],
        "numpy_ratio": (round(st["numpy_dense"]["median_us"] / tdekf_med, 3)
                        if tdekf_med > 0 else None),
        **{k: fc[k] for k in ("tick_us_mean_300hz", "tick_us_mean_10hz", "fix_cost_ratio")},
        "fix_cost": fc["fix_cost"],
        "stats_us": st,
        "agreement": {
            "what": "max |a - b| / max |b|, b = dynest TDEKF, after the last tick (warm-up "
                    "included) before the TDEKF's accelerometer gate first rejected a sample "
                    "(the baselines have no gate; from there on the estimates differ)",
            "ticks_compared": agree_tick,
            **agree,
            "filterpy_vs_numpy_x_end": _rel(kf.x, dense.x),
            "filterpy_vs_numpy_P_end": _rel(kf.P, dense.P),
            "tdekf_accel_rejected_ticks": trans.status_accel.n_rejected,
            "tdekf_end_x_rel_diff_filterpy": _rel(kf.x, trans.x),
        },
        "targets": dict(TARGETS),
        "meets": {
            "tick_us_median": st["both"]["median_us"] <= TARGETS["tick_us_median_max"],
            "filterpy_ratio": (fp_med / tdekf_med >= TARGETS["filterpy_ratio_min"]
                               if tdekf_med > 0 else False),
            "fix_cost_ratio": (fc["fix_cost_ratio"] is not None
                               and fc["fix_cost_ratio"] <= TARGETS["fix_cost_ratio_max"]),
        },
        "machine": machine_info(),
    }
    if synthetic_check:
        from dynest.filters.timing import time_ticks

        out["synthetic_hover"] = {
            "what": "dynest.filters.timing.time_ticks (seeded hover + noise), same run",
            **{k: {kk: round(vv, 3) for kk, vv in v.items()}
               for k, v in time_ticks(ticks, model, cfg, seed=seed).items()},
        }
    return out


def format_report(result: dict[str, Any]) -> str:
    """Human-readable summary of :func:`bench_filters`'s dict."""
    s = result["stats_us"]
    tg = result["targets"]
    me = result["meets"]

    def row(label: str, key: str) -> str:
        v = s[key]
        return (f"  {label:<28} median {v['median_us']:7.1f}   p99 {v['p99_us']:7.1f}   "
                f"mean {v['mean_us']:7.1f}")

    inp = result["inputs"]
    lines = [
        f"filter tick cost: {result['ticks']} ticks after {result['warmup_ticks']} warm-up, "
        f"{inp['trajectory']} ({inp['trajectory_duration_s']:g} s) then hover, seed "
        f"{result['seed']}",
        f"  ({result['note']})",
        row("both (push_imu)", "both"),
        row("RDEKF (predict+gyro)", "rdekf"),
        row("TDEKF (predict+accel+hist)", "tdekf"),
        row("filterpy EKF, same TDEKF", "filterpy_tdekf"),
        row("  of which model prep", "model_prep"),
        row("numpy dense EKF, same", "numpy_dense"),
        f"filterpy / TDEKF          {result['filterpy_ratio']:.2f}x "
        f"(calls only, model prep excluded: {result['filterpy_ratio_calls_only']:.2f}x); "
        f"numpy dense / TDEKF {result['numpy_ratio']:.2f}x",
        f"with fixes (mean CPU per IMU sample, all pushes): 300 Hz "
        f"{result['tick_us_mean_300hz']:.1f} us, 10 Hz {result['tick_us_mean_10hz']:.1f} us, "
        f"ratio {result['fix_cost_ratio']:.3f}; {result['fix_cost']['us_per_fix']} us per fix",
        f"targets                   both <= {tg['tick_us_median_max']:g} us median: "
        f"{'met' if me['tick_us_median'] else 'MISSED'}; filterpy ratio >= "
        f"{tg['filterpy_ratio_min']:g}: {'met' if me['filterpy_ratio'] else 'MISSED'}; "
        f"fix cost ratio <= {tg['fix_cost_ratio_max']:g}: "
        f"{'met' if me['fix_cost_ratio'] else 'MISSED'}",
    ]
    ag = result["agreement"]
    lines.append(f"agreement with the TDEKF   filterpy x {ag['filterpy_x']:.1e}, "
                 f"P {ag['filterpy_P']:.1e}; numpy x {ag['numpy_x']:.1e}, "
                 f"P {ag['numpy_P']:.1e} after {ag['ticks_compared']} ticks"
                 + (f" (the TDEKF's accel gate rejected {ag['tdekf_accel_rejected_ticks']} "
                    "samples later; the baselines have no gate)"
                    if ag["tdekf_accel_rejected_ticks"] else ", no sample gated"))
    sh = result.get("synthetic_hover")
    if sh:
        lines.append("synthetic hover (filters.timing.time_ticks): "
                     + ", ".join(f"{k} {sh[k]['median_us']:.1f} / {sh[k]['p99_us']:.1f}"
                                 for k in ("rdekf", "tdekf", "both")) + " us median / p99")
    m = result["machine"]
    blas = ", ".join(f"{k}={v}" for k, v in m["blas_env"].items()) or "no BLAS env vars set"
    lines.append(f"Python {m['python']} ({m['python_implementation']}), numpy {m['numpy']}, "
                 f"filterpy {m['filterpy']}, {m['cpu_count']} CPUs (load {m['load_avg_1min']}), "
                 f"{blas}")
    return "\n".join(lines)
