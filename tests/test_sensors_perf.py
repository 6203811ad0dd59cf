"""Per-tick cost guard: the sensor models run 1000 times per simulated second.

The bound is loose (a regression to per-tick numpy or allocation-heavy code costs ~10x);
typical figures are ~7 us for Imu.sample with vibration and ~3.5 us for the estimator.
The cost is this process's CPU time (``time.process_time``), not wall time, so other jobs
on a loaded machine do not count against it.
"""

from __future__ import annotations

import time

import numpy as np

from dynest.tools.sim.samples import VehicleTruth
from dynest.tools.sim.sensors import AttitudeEstimator, Imu, ImuConfig, Mocap, MocapConfig

Z = (0.0, 0.0, 0.0)


def test_imu_and_estimator_cost_per_tick():
    truths = [
        VehicleTruth(
            1000 * k,
            Z,
            Z,
            Z,
            (1.0, 0.0, 0.0, 0.0),
            Z,
            Z,
            (0.0, 0.0, -9.81),
            (490.0, 505.0, 495.0, 510.0),
            (0.5,) * 4,
            16.0,
            8.0,
            Z,
        )
        for k in range(5000)
    ]
    best = float("inf")
    for _ in range(3):
        imu = Imu(ImuConfig(), np.random.default_rng(0))
        mocap = Mocap(MocapConfig(), np.random.default_rng(1))
        est = AttitudeEstimator()
        est.reset()
        t0 = time.process_time()
        for tr in truths:
            est.update(imu.sample(tr), mocap.update(tr))
        best = min(best, (time.process_time() - t0) / len(truths) * 1e6)
    assert best < 100.0, f"{best:.1f} us per tick"
