"""Tick-cost measurement of the dynamic filters (the basis of ``dynest bench filters``).

:func:`time_ticks` feeds a synthetic hover (seeded noise) sample by sample and times, per
tick, the RDEKF alone (predict, which leaves the ``R`` handed to the TDEKF, + gyro), the
TDEKF alone (predict + accel + history) and the whole :meth:`DynamicEstimator.push_imu`
(both filters, delayed commands, the Estimate).
Wall-clock timing lives here, outside the filters, which never read a clock.
"""

from __future__ import annotations

import time

import numpy as np

from dynest.companion.samples import CommandSample, ImuSample
from dynest.filters.config import FilterConfig
from dynest.filters.estimator import DynamicEstimator
from dynest.identification.parameters import VehicleModel

__all__ = ["time_ticks"]


def _stats(ns: list[int]) -> dict[str, float]:
    a = np.asarray(ns, dtype=float) * 1e-3
    return {
        "median_us": float(np.median(a)),
        "p99_us": float(np.percentile(a, 99)),
        "mean_us": float(a.mean()),
    }


def time_ticks(
    n: int, model: VehicleModel, config: FilterConfig | None = None, seed: int = 0
) -> dict[str, dict[str, float]]:
    """Median / p99 / mean microseconds per tick: ``{"rdekf", "tdekf", "both"}``."""
    rng = np.random.default_rng(seed)
    est = DynamicEstimator(model, config)
    dt_us = int(round(est.config.imu_dt_s * 1e6))
    hover = model.hover_command or 0.5
    # plain Python floats, as the product's samples carry (decoded MAVLink): numpy scalars
    # would make every float operation of the hot path several times slower
    acc = (rng.normal(0.0, 0.3, (n + 1, 3)) + (0.0, 0.0, -9.80665)).tolist()
    gyr = rng.normal(0.0, 0.05, (n + 1, 3)).tolist()
    both: list[int] = []
    perf = time.perf_counter_ns
    for k in range(n + 1):
        t = 1_000 + k * dt_us
        est.push_command(CommandSample(t, hover, 0.01 * gyr[k][0], 0.01 * gyr[k][1], 0.0))
        s = ImuSample(t, tuple(acc[k]), tuple(gyr[k]))
        t0 = perf()
        est.push_imu(s)
        both.append(perf() - t0)
    rot, trans = est.rot, est.trans
    r_ns: list[int] = []
    t_ns: list[int] = []
    t = 1_000 + (n + 1) * dt_us
    for k in range(n):
        t += dt_us
        g0, g1, g2 = gyr[k]
        a_ = tuple(acc[k])
        t0 = perf()
        rot.predict(dt_us, 0.0, 0.0, g2)
        R = rot.R_pred
        rot.fuse_gyro(t, g0, g1)
        t1 = perf()
        trans.predict(dt_us, R, hover)
        trans.fuse_accel(t, R, a_)
        trans.end_tick(t)
        t2 = perf()
        r_ns.append(t1 - t0)
        t_ns.append(t2 - t1)
    return {"rdekf": _stats(r_ns), "tdekf": _stats(t_ns), "both": _stats(both[1:])}


if __name__ == "__main__":  # pragma: no cover - manual use: python -m dynest.filters.timing
    import json

    from dynest.identification.parameters import FoiptdModel, SoiptdModel

    att = SoiptdModel(K=146.0, T_prop_s=0.03, T_drag_s=0.25, tau_s=0.0035)
    vm = VehicleModel(roll=att, pitch=att,
                      altitude=SoiptdModel(K=22.8, T_prop_s=0.0285, T_drag_s=0.58, tau_s=0.0065),
                      x=FoiptdModel(K=-11.4, T_s=1.16, tau_s=0.004),
                      y=FoiptdModel(K=11.4, T_s=1.16, tau_s=0.004), hover_command=0.474)
    print(json.dumps(time_ticks(20000, vm), indent=1))
