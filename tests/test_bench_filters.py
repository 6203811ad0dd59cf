"""``dynest bench filters``: the baselines run the TDEKF's model exactly; the bench's output.

No timing is asserted (machines differ); what is checked is that the comparison is fair:
filterpy's EKF and the plain-numpy dense EKF, given the TDEKF's transition, Q, accelerometer
model and R, compute the TDEKF's estimate (state and covariance) step for step.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from dynest.filters.config import FilterConfig
from dynest.filters.translational.filter import TranslationalFilter
from dynest.filters.translational.model import accel_h
from dynest.tools.bench.filters import (
    DenseEkf,
    TdekfModelFunctions,
    bench_filters,
    format_report,
    lumped_vehicle_model,
    make_filterpy_ekf,
)
from dynest.tools.cli import main

G = 9.80665


def _rotmat(roll: float, pitch: float, yaw: float) -> tuple[tuple[float, float, float], ...]:
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch),
                              math.sin(pitch), math.cos(yaw), math.sin(yaw))
    return ((cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
            (sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
            (-sp, cp * sr, cp * cr))


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(np.asarray(a) - b)) / np.max(np.abs(b)))


@pytest.fixture(scope="module")
def vehicle():
    return lumped_vehicle_model()


def test_filterpy_and_dense_ekf_compute_the_tdekf_estimate(vehicle):
    cfg = FilterConfig()
    hover = vehicle.hover_command or 0.5
    dyn = TranslationalFilter(vehicle, cfg, hover)
    mf = TdekfModelFunctions(vehicle, cfg, hover)
    kf = make_filterpy_ekf(mf, dyn.x, dyn.P)
    dense = DenseEkf(mf, dyn.x, dyn.P)
    rng = np.random.default_rng(3)
    dt_us = int(round(cfg.imu_dt_s * 1e6))
    n = 600
    for k in range(1, n + 1):
        t = k * dt_us
        s = k * cfg.imu_dt_s
        # a tilting, yawing vehicle (R changes every step), command and accelerometer noisy
        R = _rotmat(0.3 * math.sin(2.0 * s), 0.25 * math.sin(1.3 * s + 0.4), 0.5 * s)
        u_t = hover + 0.03 * math.sin(5.0 * s) + float(rng.normal(0.0, 0.005))
        z = (float(rng.normal(0.0, 0.4)), float(rng.normal(0.0, 0.4)),
             -G + float(rng.normal(0.0, 0.4)))
        dyn.predict(dt_us, R, u_t)
        dyn.fuse_accel(t, R, z)
        dyn.end_tick(t)
        mf.step(R, u_t, kf.x)
        if k % 50 == 1:  # the baselines' model is the TDEKF's, to rounding
            np.testing.assert_allclose(mf.F, dyn.F, rtol=0.0, atol=1e-13)
            np.testing.assert_allclose(mf.H, accel_h(vehicle, np.array(R)), rtol=0.0,
                                       atol=1e-15)
            np.testing.assert_array_equal(mf.Q, dyn.model.Q)
        zz = np.array(z)
        kf.predict(u=mf.u)
        kf.update(zz, mf.hjacobian, mf.hx)
        dense.tick(zz)
    assert dyn.status_accel.n_rejected == 0  # every update fused (no gate difference)
    assert dyn.status_accel.n_fused == n
    P = dyn.P
    assert _rel(kf.x, dyn.x) < 1e-9 and _rel(kf.P, P) < 1e-9
    assert _rel(dense.x, dyn.x) < 1e-9 and _rel(dense.P, P) < 1e-9
    scale = np.sqrt(np.outer(np.diag(P), np.diag(P)))  # elementwise, relative to the sigmas
    assert np.max(np.abs(kf.P - P) / scale) < 1e-9
    assert np.max(np.abs(dense.P - P) / scale) < 1e-9
    np.testing.assert_allclose(kf.x, dyn.x, rtol=1e-9, atol=1e-12)


KEYS = ("tick_us_median", "tick_us_p99", "rdekf_us_median", "rdekf_us_p99", "tdekf_us_median",
        "tdekf_us_p99", "filterpy_tdekf_us_median", "filterpy_ratio", "numpy_dense_us_median",
        "machine", "targets", "note", "agreement", "tick_us_mean_300hz", "tick_us_mean_10hz",
        "fix_cost_ratio", "fix_cost")


@pytest.fixture(scope="module")
def result():
    return bench_filters(ticks=300, warmup=100)


def test_bench_filters_returns_the_keys(result):
    for k in KEYS:
        assert k in result, k
    assert result["ticks"] == 300
    for k in KEYS[:9]:
        assert isinstance(result[k], float) and result[k] > 0.0, k
    m = result["machine"]
    for k in ("python", "numpy", "cpu_count", "blas_env", "filterpy"):
        assert k in m
    assert result["targets"] == {"tick_us_median_max": 40.0, "filterpy_ratio_min": 2.0,
                                 "fix_cost_ratio_max": 1.25}
    # the fix cost: the same flight with every fix and with every 30th, all pushes timed
    fc = result["fix_cost"]
    n300, n10 = fc["fixes_fused"]["300hz"], fc["fixes_fused"]["10hz"]
    assert n10 >= 2 and n300 >= 20 * n10  # 300 Hz against 10 Hz (short run: edge effects)
    for k in ("tick_us_mean_300hz", "tick_us_mean_10hz"):
        assert isinstance(result[k], float) and result[k] > 0.0, k
    by = fc["us_per_imu_sample_by_call"]
    assert by["300hz"]["position"] > by["10hz"]["position"] > 0.0
    assert result["tick_us_mean_300hz"] == pytest.approx(sum(by["300hz"].values()), abs=2e-3)
    ratios = [a / b for a, b in zip(fc["runs_us"]["300hz"], fc["runs_us"]["10hz"], strict=True)]
    assert result["fix_cost_ratio"] == pytest.approx(sorted(ratios)[1], rel=1e-3)
    assert fc["timed_imu_samples"] >= 300 and len(fc["runs_us"]["300hz"]) == 3
    ag = result["agreement"]  # same inputs, same model: the estimates agree in the run too
    assert ag["ticks_compared"] > 0
    assert ag["filterpy_x"] < 1e-9 and ag["filterpy_P"] < 1e-9
    assert ag["numpy_x"] < 1e-9 and ag["numpy_P"] < 1e-9
    json.dumps(result)
    text = format_report(result)
    assert "filterpy" in text and "1 kHz" in text


def test_cli_bench_filters_json(capsys):
    assert main(["bench", "filters", "--ticks", "300", "--json"]) == 0
    out = capsys.readouterr().out.strip()
    assert out.count("\n") == 0
    data = json.loads(out)
    assert data["ticks"] == 300
    assert data["filterpy_ratio"] > 0.0
