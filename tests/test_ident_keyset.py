"""Key-process sets: coverage on fresh random processes, min-max beta, cache."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from dynest.identification.keyset import (
    FoiptdBox,
    KeySetConfig,
    LateralBox,
    SoiptdBox,
    build_keyset,
    cross_cost,
    distinguishing_beta,
    load_keyset,
    shape_optimal_pd,
    sorted_optimal_pd,
)
from dynest.identification.tuning import TuningConfig

# small box and a coarse optimal-PD search: the tests check the construction, not the
# shipped sets (those are built by `dynest train` with the default configuration)
SMALL = SoiptdBox(T1_s=(0.02, 0.08), T2_s=(0.3, 1.0), tau_s=(0.001, 0.01))
FAST = TuningConfig(samples_per_period=25, grid=5, refine_grid=3, refine_rounds=2,
                    horizon_factor=8.0, horizon_min_periods=8.0)
QUICK = KeySetConfig(dense_draws=400, grid_cells=5, verify_samples=30, verify_rounds=2,
                     beta_probe_samples=6, beta_candidates=(-0.8, -0.6), tuning=FAST)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    cache = tmp_path_factory.mktemp("keyset")
    return build_keyset(SMALL, QUICK, cache_dir=cache), cache


def test_every_fresh_process_is_within_j_of_a_key(small):
    """Given a key set of a small box, when fresh random processes are drawn (another seed
    than the build's), then each has a key within J <= 1.10."""
    ks, _ = small
    rng = np.random.default_rng(12345)
    fresh = SMALL.sample(30, rng)
    tuning = replace(FAST, beta_distinguishing=ks.beta)
    fpd = sorted_optimal_pd(fresh, tuning)
    best = np.min(cross_cost(fresh, fpd, ks.processes, ks.pd, tuning), axis=1)
    assert np.mean(best <= 1.10) >= 0.98
    assert ks.coverage["within_fraction"] >= 0.98 and ks.coverage["samples"] == 30


def test_key_set_structure(small):
    ks, _ = small
    assert 1 <= len(ks) < 20
    assert ks.j_keys.shape == (len(ks), len(ks))
    np.testing.assert_array_equal(np.diagonal(ks.j_keys), 1.0)
    assert np.all(ks.processes.T1 <= ks.processes.T2)
    assert ks.beta in QUICK.beta_candidates


def test_cache_round_trip(small):
    ks, cache = small
    files = list(cache.glob("keyset_soiptd_*.npz"))
    assert len(files) == 1 and files[0].with_suffix(".yaml").exists()
    again = load_keyset(files[0])
    np.testing.assert_array_equal(again.processes.T2, ks.processes.T2)
    np.testing.assert_array_equal(again.pd.kc_n, ks.pd.kc_n)
    assert again.beta == ks.beta and again.box == ks.box
    assert build_keyset(SMALL, QUICK, cache_dir=cache).build_s == ks.build_s  # read, not built


def test_min_max_beta_picks_the_smallest_worst_case():
    # the full optimal-PD search: with a coarse one a rule can beat the "optimum"
    p = SMALL.sample(3, np.random.default_rng(3), log=True)
    beta, worst = distinguishing_beta(p, (-0.8, -0.3))
    assert set(worst) == {-0.8, -0.3}
    assert worst[beta] == min(worst.values()) and worst[beta] >= 1.0 - 1e-9


def test_foiptd_box_is_nearly_degenerate():
    """The bare FOIPTD, normalised at its MRFT, needs very few classes."""
    cfg = KeySetConfig(dense_draws=200, grid_cells=8, verify_samples=20, verify_rounds=1,
                       beta_probe_samples=4, beta_candidates=(-0.73,), tuning=FAST)
    ks = build_keyset(FoiptdBox(), cfg)
    assert len(ks) <= 4 and ks.coverage["within_fraction"] >= 0.9


def test_config_validation():
    with pytest.raises(ValueError, match="build_j"):
        KeySetConfig(build_j=1.2)
    with pytest.raises(ValueError, match="T1_s"):
        SoiptdBox(T1_s=(0.3, 0.1))


def test_lateral_box_is_soiptd_shaped_with_inner_lag_first():
    """The lateral box (FOIPTD behind the closed inner loop) samples SOIPTD-shaped processes
    with T1 = T_i <= T2 = T, inside its ranges, and time-scale-free coordinates."""
    box = LateralBox()
    p = box.sample(500, np.random.default_rng(7))
    assert np.all(p.T1 <= p.T2)
    assert p.T1.min() >= box.T1_s[0] and p.T1.max() <= box.T1_s[1]
    assert p.T2.min() >= box.T2_s[0] and p.T2.max() <= box.T2_s[1]
    assert p.tau.min() >= box.tau_s[0] and p.tau.max() <= box.tau_s[1]
    c = box.coordinates(p)
    np.testing.assert_allclose(box.coordinates(p.scaled(time=3.7)), c, atol=1e-12)
    assert np.all(c[:, 0] <= 0)
    assert set(box.table(p.take([0, 1]))) == {"T_i_s", "T_s", "tau_s"}
    with pytest.raises(ValueError, match="tau_s"):
        LateralBox(tau_s=(0.2, 0.1))


def test_lateral_key_set_round_trips_through_the_cache(tmp_path):
    small = LateralBox(T1_s=(0.05, 0.1), T2_s=(0.5, 1.5), tau_s=(0.005, 0.02))
    cfg = KeySetConfig(dense_draws=100, grid_cells=4, verify_samples=10, verify_rounds=1,
                       beta_probe_samples=4, beta_candidates=(-0.8,), tuning=FAST)
    ks = build_keyset(small, cfg, cache_dir=tmp_path)
    files = list(tmp_path.glob("keyset_lateral_*.npz"))
    assert len(files) == 1
    again = load_keyset(files[0])
    assert again.kind == "lateral" and again.box == small and len(again) == len(ks)
    np.testing.assert_array_equal(again.processes.T1, ks.processes.T1)


def test_shape_optimal_pd_equals_the_full_search_for_repeated_shapes():
    from dynest.identification.processes import SoiptdBatch

    # three processes, two of one shape with different gains (identified classes)
    p = SoiptdBatch.of([2.0, 0.5, 1.0], [0.03, 0.03, 0.05], [0.5, 0.5, 0.9],
                       [0.004, 0.004, 0.008])
    full = sorted_optimal_pd(p, FAST)
    fast = shape_optimal_pd(p, FAST)
    for k, v in full.__dict__.items():
        np.testing.assert_allclose(getattr(fast, k), v, rtol=1e-12, err_msg=k)
    assert fast.kc[0] == pytest.approx(fast.kc[1] / 4.0)  # the gain scales kc only
