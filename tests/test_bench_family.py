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
