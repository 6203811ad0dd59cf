"""bench accuracy: runs on whatever estimators exist, never fakes dynest's numbers."""

from __future__ import annotations

import json
import sys

import pytest

from dynest.tools.bench import accuracy as A
from dynest.tools.cli import main


def test_baselines_only_run_reports_nulls_for_dynest():
    r = A.bench_accuracy(seed=2, scenarios=("figure_eight",), rates=(300, 10),
                         include_dynest=False, duration_s=1.5)
    for k in ("acc_rmse_300hz", "acc_rmse_10hz", "omega_rmse", "pos_rmse_300hz",
              "pos_rmse_10hz", "vel_rmse_10hz", "acc_lag_ms", "omega_lag_ms"):
        assert r[k] is None
    assert r["raw_acc_rmse_300hz"] > 0.1 and r["kinematic_pos_rmse_10hz"] > 0.0
    assert r["estimators"] == ["raw", "lowpass", "kinematic_ekf"]
    assert "wind gusts" in r["disturbances_on"] and "IMU vibration" in r["disturbances_on"]
    json.dumps(r)
    text = A.format_report(r)
    assert "pos x [m]" in text and "acc_rmse_300hz               n/a" in text


def test_missing_dynest_estimator_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "dynest.filters.estimator", None)
    with pytest.raises(A.EstimatorUnavailableError, match="baselines-only"):
        A.bench_accuracy(scenarios=("figure_eight",), rates=(300,), duration_s=0.5)
    assert main(["bench", "accuracy", "--quick"]) == 2


def test_scale_process_noise_touches_only_psd_fields():
    from dynest.filters.config import FilterConfig

    c = FilterConfig()
    s = A.scale_process_noise(c, 10.0)
    assert s.trans_vel_psd == pytest.approx(10.0 * c.trans_vel_psd)
    assert s.gyro_std_rad_s == c.gyro_std_rad_s


def test_combined_parameter_groups_keep_the_acceleration_per_command():
    from dynest.identification.parameters import VehicleModel
    from dynest.tools.sim.config import SimConfig
    from dynest.tools.sim.world import sim_lumped_parameters

    lumped, _ = sim_lumped_parameters(SimConfig())
    m = VehicleModel.from_simulator_truth(lumped.to_mapping())
    s = A._scaled_model(m, "attitude.K,T_drag_s", 0.8)
    for loop in ("roll", "pitch"):
        a, b = getattr(m, loop), getattr(s, loop)
        assert b.T_drag_s == pytest.approx(0.8 * a.T_drag_s)
        assert b.accel_per_command == pytest.approx(a.accel_per_command)
        assert b.T_prop_s == a.T_prop_s
    assert s.altitude == m.altitude
    t = A._scaled_model(m, "attitude.T_drag_s", 0.8)
    assert t.roll.accel_per_command == pytest.approx(m.roll.accel_per_command / 0.8)


def test_the_kinematic_baseline_gets_dynests_position_latency():
    from dynest.tools.bench.accuracy import _baseline_factories

    assert _baseline_factories()["kinematic_ekf"]().config.position_latency_s == 0.0
    kin = _baseline_factories(position_latency_s=0.004)["kinematic_ekf"]()
    assert kin.config.position_latency_s == 0.004
