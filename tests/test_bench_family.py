"""``dynest bench accuracy --family``: dynest vs kinematic EKF vs the Q / R oracle on the
seeded vehicle family (tools/bench/family.py), on a shortened figure-eight."""

from __future__ import annotations

import math

import pytest

from dynest.tools.bench.family import (
    ORACLE_Q_SCALES,
    ORACLE_R_SCALES,
    QUANTITIES,
    _grid_point,
    _rmse,
    bench_family,
)


@pytest.fixture(scope="module")
def result():
    return bench_family(1, seed=1, rates=(300.0,), duration_s=4.0, hover_imu=False,
                        identify=False)


def test_keys_and_finite_figures(result):
    for q in QUANTITIES:
        assert result[f"{q}_oracle_ratio_max"] >= 1.0 - 1e-12
        assert math.isfinite(result[f"{q}_kinematic_ratio_max"])
    m = result["members"][0]
    assert m["member"] == "1:0"
    row = m["rates"]["300 Hz"]
    for who in ("dynest", "kinematic", "oracle"):
        assert all(math.isfinite(row[who][q]) and row[who][q] > 0.0 for q in QUANTITIES)
    assert "TRUE lumped parameters" in result["parameters"]
    assert "wind gusts" in result["disturbances_on"]  # the simulator's default: on


def test_ratios_are_the_ratios_of_the_rmse(result):
    row = result["members"][0]["rates"]["300 Hz"]
    for q in QUANTITIES:
        assert row["kinematic_ratio"][q] == pytest.approx(row["dynest"][q] / row["kinematic"][q])
        assert row["oracle_ratio"][q] == pytest.approx(row["dynest"][q] / row["oracle"][q])
        assert row["oracle"][q] <= row["dynest"][q]  # the grid holds dynest's own tuning
    agg = result["aggregate"]["oracle_ratio"]["300 Hz"]
    assert agg["acc"]["max"] == pytest.approx(row["oracle_ratio"]["acc"])


def test_oracle_is_reproduced_at_its_grid_point(result):
    """The oracle's figure is a real replay: the same filters at the reported grid point
    give the same RMSE again."""
    from dynest.filters.config import FilterConfig
    from dynest.tools.bench.accuracy import dynest_factory
    from dynest.tools.bench.scenario import ScenarioSpec, record_scenario, replay
    from dynest.tools.sim.family import family_member

    row = result["members"][0]["rates"]["300 Hz"]
    q = "omega"
    at = row["oracle_at"][q]
    assert at["q_scale"] in ORACLE_Q_SCALES and at["r_scale"] in ORACLE_R_SCALES
    cfg = family_member(1, 0).config
    rec = record_scenario(ScenarioSpec(trajectory="figure_eight", mocap_rate_hz=300.0,
                                       seed=cfg.seed, duration_s=4.0), base_config=cfg)
    model, fcfg = _grid_point(rec.lumped_model(), FilterConfig(imu_rate_hz=cfg.imu.rate_hz),
                              at["q_scale"], at["r_scale"])
    r = _rmse(replay(rec, dynest_factory(model, fcfg), "dynest"), rec, 0.25)
    assert r[q] == pytest.approx(row["oracle"][q], rel=1e-12)


def test_identified_model_takes_the_truth_only_for_the_loops_not_identified():
    """The family bench's model with identified parameters (tools/bench/family_identify.py):
    what a first flight writes for the identified loops (the lateral stand-in included, its
    T_s flagged as not observed), the true model for the others, said so per loop."""
    from dynest.identification.parameters import FoiptdModel, SoiptdModel, VehicleModel
    from dynest.identification.plan import LoopOutcome
    from dynest.tools.bench.family_identify import compose_identified_model
    from dynest.tools.sim.family import family_member

    m = family_member(1, 0, check=False)
    true = VehicleModel.from_simulator_truth(m.lumped.to_mapping())
    roll = SoiptdModel(K=300.0, T_prop_s=0.012, T_drag_s=0.5, tau_s=0.008)
    x = FoiptdModel(K=-58.8, T_s=6.0, tau_s=0.03)
    outs = [LoopOutcome("roll", "actuator", True, model=roll),
            LoopOutcome("pitch", "actuator", False, reason="no candidate class"),
            LoopOutcome("x", "attitude", True, model=x)]
    model, report = compose_identified_model(outs, true)
    assert model.roll == roll and model.x == x
    assert model.pitch == true.pitch and model.altitude == true.altitude and model.y == true.y
    assert model.hover_command is None and model.source == "identified"
    assert report["roll"]["source"] == "identified"
    assert report["pitch"]["source"].startswith("true") and "class" in report["pitch"]["reason"]
    assert report["altitude"]["reason"] == "not run"
    assert "T_s" in report["x"]["unobserved"]
    loops = model.provenance.loops
    assert loops.x.observed.T_s is False and loops.pitch is None
