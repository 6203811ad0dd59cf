"""The rate-loop classifier on the simulated vehicles: roll / pitch through body-rate setpoints.

:func:`measure_rate_loop` measures the simulated FC's closed rate loop as the relay sees it: a
fresh :class:`~dynest.tools.sim.world.World` (seeded, the world's defaults; ``calm`` switches
the wind off) hovers, is switched to GUIDED, and a body-rate setpoint doublet on one axis goes
to ``set_attitude_target(None, rates, None)`` (the FC holds the altitude); the FC's Euler
angle estimate (``world.attitude``) is least-squares fitted by the rate form
``K wn^2 e^{-tau s} / ((s^2 + 2 zeta wn s + wn^2) s)`` (``tau`` on a 1 ms grid), and by the
real-pole SOIPTD ``K e^{-tau s} / ((T1 s + 1)(T2 s + 1) s)`` for comparison.

:func:`rate_vehicle_run` runs the MRFT on the FC's body-rate target (relay settings from the
rate classifier's manifest, ``h`` in rad/s within its range) on the 1 kHz grid, the FC's angle
estimate streamed at ``output_rate_hz`` and held as the product's fixed-rate relay holds it,
then :func:`~dynest.identification.rate_loop.identify_rate_loop` and
``J(identified, reference)`` with the reference the measured closed rate loop.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

__all__ = ["measure_rate_loop", "rate_vehicle_run", "bench_rate_vehicles"]

AXES = {"roll": 0, "pitch": 1}
HOVER_S = 3.0


def _world(preset: str, seed: int, calm: bool):
    from dynest.tools.sim.config import SimConfig
    from dynest.tools.sim.fc.modes import FlightMode
    from dynest.tools.sim.world import World

    cfg = SimConfig(seed=seed, time_scale=0.0)
    v = dataclasses.replace(cfg.vehicle, preset=preset)
    if calm:
        v = dataclasses.replace(v, wind=dataclasses.replace(v.wind, enabled=False))
    world = World(dataclasses.replace(cfg, vehicle=v,
                                      truth=dataclasses.replace(cfg.truth, enabled=False)))
    for _ in range(int(round(HOVER_S / world.dt_s))):
        world.step()
    if not world.set_mode(FlightMode.GUIDED):
        raise RuntimeError("the FC refused GUIDED")
    return world


def _angle(world, axis: int) -> float:
    from dynest.tools.sim.quat import quat_to_euler

    return float(quat_to_euler(tuple(world.attitude.q_ned_from_body))[axis])


def _rates(axis: int, value: float) -> tuple[float, float, float]:
    r = [0.0, 0.0, 0.0]
    r[axis] = value
    return (r[0], r[1], r[2])


def _fit(u: np.ndarray, y: np.ndarray, dt: float, form: str) -> dict[str, float]:
    """Least squares of the angle response to the held rate setpoint ``u``."""
    from scipy.optimize import least_squares

    from dynest.identification.processes import (
        RateLoopBatch,
        SoiptdBatch,
        simulate_open_loop,
    )

    def model(p, tau):
        if form == "rate":
            return RateLoopBatch.of(p[0], p[1], p[2], tau)
        return SoiptdBatch.of(p[0], min(p[1], p[2]), max(p[1], p[2]), tau)

    x0 = [1.0, 30.0, 0.7] if form == "rate" else [1.0, 0.02, 0.05]
    lo = [0.2, 2.0, 0.05] if form == "rate" else [0.2, 1e-3, 1e-3]
    hi = [5.0, 300.0, 3.0] if form == "rate" else [5.0, 1.0, 2.0]
    best = None
    for tau in np.arange(0.0, 0.041, 0.001):
        f = least_squares(lambda p, t=tau: simulate_open_loop(model(p, t), u, dt)[0] - y,
                          x0, bounds=(lo, hi))
        if best is None or f.cost < best[0].cost:
            best = (f, tau)
    f, tau = best
    rms = float(np.sqrt(np.mean(f.fun ** 2)) / max(np.ptp(y) / 2, 1e-12))
    if form == "rate":
        return {"K": float(f.x[0]), "wn_rad_s": float(f.x[1]), "zeta": float(f.x[2]),
                "tau_s": float(tau), "rms": rms}
    return {"K": float(f.x[0]), "T1_s": float(min(f.x[1:])), "T2_s": float(max(f.x[1:])),
            "tau_s": float(tau), "rms": rms}


def measure_rate_loop(preset: str, axis: str, rate_rad_s: float = 0.5, seed: int = 0,
                      calm: bool = True) -> dict[str, Any]:
    """The FC's closed rate loop of ``axis`` (``roll`` | ``pitch``) on ``preset``: a body-rate
    doublet, the angle estimate fitted by the rate form and by a real-pole SOIPTD."""
    a = AXES[axis]
    world = _world(preset, seed, calm)
    seq = [(0.15, rate_rad_s), (0.3, -rate_rad_s), (0.15, rate_rad_s), (0.4, 0.0)]
    y0 = _angle(world, a)
    us, ys = [], []
    for dur, val in seq:
        for _ in range(int(round(dur / world.dt_s))):
            world.set_attitude_target(None, _rates(a, val), None)
            ys.append(_angle(world, a) - y0)
            us.append(val)
            world.step()
    u, y = np.array(us), np.array(ys)
    rate_fit = _fit(u, y, world.dt_s, "rate")
    z = rate_fit["zeta"]
    rate_fit["overshoot"] = 0.0 if z >= 1 else float(math.exp(-math.pi * z / math.sqrt(1 - z * z)))
    return {"preset": preset, "axis": axis, "doublet_rad_s": rate_rad_s, "calm": calm,
            "rate_form": rate_fit, "soiptd": _fit(u, y, world.dt_s, "soiptd")}


def rate_vehicle_run(preset: str, axis: str, reference: dict[str, float] | None = None,
                     h: float = 0.5, output_rate_hz: float | None = None, seed: int = 0,
                     calm: bool = False, periods: float = 25.0, classifier=None
                     ) -> dict[str, Any]:
    """MRFT on the FC's body-rate target of ``axis``, identified with the rate classifier;
    ``J`` against ``reference`` (a :func:`measure_rate_loop` ``rate_form`` fit)."""
    from dynest.identification.classifier import IdentificationError
    from dynest.identification.processes import RateLoopBatch, mrft_point
    from dynest.identification.rate_loop import identify_rate_loop, rate_classifier
    from dynest.identification.relay import MrftBatch
    from dynest.tools.bench.identification import j_identified_vs_true

    clf = classifier or rate_classifier()
    a = AXES[axis]
    ref = reference or measure_rate_loop(preset, axis, seed=seed)["rate_form"]
    ref_b = RateLoopBatch.of(ref["K"], ref["wn_rad_s"], ref["zeta"], ref["tau_s"])
    w0, mag = mrft_point(ref_b, clf.beta)  # only to size the peak band and the run
    relay_cfg = dataclasses.replace(clf.relay, beta=clf.beta, h=h,
                                    peak_noise_band=clf.peak_band_fraction * 4 * h
                                    * float(mag[0]) / math.pi)
    world = _world(preset, seed, calm)
    relay = MrftBatch(relay_cfg, 1, world.dt_s)
    every = 1 if output_rate_hz is None else int(round(1.0 / (output_rate_hz * world.dt_s)))
    y0 = _angle(world, a)
    n = int(math.ceil(periods * 2 * math.pi / float(w0[0]) / world.dt_s))
    ys, us, sg = np.zeros(n), np.zeros(n), np.zeros(n, dtype=np.int8)
    first = 0
    u = 0.0
    for k in range(n):
        if k % every == 0 or k == n - 1:  # a new attitude sample: the ticks up to it
            yk = _angle(world, a) - y0
            for j in range(first, k + 1):
                u = float(relay.step(-yk)[0])
                ys[j], us[j], sg[j] = yk, u, relay.sign[0]
            first = k + 1
            world.set_attitude_target(None, _rates(a, u), None)
        world.step()
    rec: dict[str, Any] = {"preset": preset, "axis": axis, "h_rad_s": h, "calm": calm,
                           "output_rate_hz": output_rate_hz or 1.0 / world.dt_s,
                           "reference": ref}
    try:
        out = identify_rate_loop(ys, us, world.dt_s, relay_cfg, sign=sg, classifier=clf,
                                 output_rate_hz=output_rate_hz)
    except IdentificationError as exc:
        return rec | {"refused": str(exc)}
    m, p = out.model, out.provenance
    ident = RateLoopBatch.of(m.K, m.wn_rad_s, m.zeta, m.tau_s)
    j = float(j_identified_vs_true(ident, ref_b, clf.beta)[0])
    return rec | {"identified": {"K": m.K, "wn_rad_s": m.wn_rad_s, "zeta": m.zeta,
                                 "tau_s": m.tau_s},
                  "class": p.class_index, "j_vs_reference": j, "period_s": p.period_s,
                  "amplitude_rad": p.amplitude, "cycles_to_steady": p.cycles_to_steady,
                  "cycles_used": p.cycles_used, "seconds": p.seconds, "noise": p.noise}


def bench_rate_vehicles(presets=("small_1kg", "heavy_4kg"), axes=("roll", "pitch"),
                        output_rates=(None, 250.0), seed: int = 0, calm: bool = False
                        ) -> dict[str, Any]:
    """Every preset x axis x attitude stream rate: reference loop, identification, J."""
    from dynest.tools.bench.identification import _finite_or_none

    rows = []
    for preset in presets:
        for axis in axes:
            meas = measure_rate_loop(preset, axis, seed=seed)
            rows.extend(rate_vehicle_run(preset, axis, meas["rate_form"], output_rate_hz=rate,
                                         seed=seed, calm=calm) | {"measured": meas}
                        for rate in output_rates)
    js = [r["j_vs_reference"] for r in rows if "j_vs_reference" in r]
    return _finite_or_none({"rows": rows, "identified": len(js), "runs": len(rows),
                            "j_max": max(js) if js else None,
                            "j_within_1_10": sum(j <= 1.10 for j in js)})
