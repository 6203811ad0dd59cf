"""Tuning rules, optimal PD, the closed-loop ISE and the joint cost J."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dynest.companion.config import from_mapping
from dynest.identification.closed_loop import simulate_step, step_ise
from dynest.identification.cost import joint_cost, joint_cost_matrix, take
from dynest.identification.processes import FoiptdBatch, SoiptdBatch, mrft_point
from dynest.identification.tuning import (
    TuningConfig,
    normalise,
    optimal_pd,
    pd_from_mrft,
    rule_gains,
    rule_ise,
    tuning_constants,
)


def test_tuning_constants_of_the_notes():
    """The notes' c1 = 0.3849, c3 = 0.3817 belong together at phi_m = 20.47 deg (~20.5)."""
    psi = math.asin(-0.73)
    pm = math.atan(2 * math.pi * 0.3817) + psi
    assert math.degrees(pm) == pytest.approx(20.5, abs=0.05)
    c1, c3 = tuning_constants(-0.73, pm)
    assert float(c1) == pytest.approx(0.3849, abs=1e-4)
    assert float(c3) == pytest.approx(0.3817, abs=1e-9)
    c1, c3 = tuning_constants(-0.73, math.radians(20.5))  # the rounded margin: 1e-3 off
    assert float(c1) == pytest.approx(0.3849, abs=1e-3)
    assert float(c3) == pytest.approx(0.3817, abs=1e-3)


def test_rule_gives_the_phase_margin_at_the_mrft_frequency():
    """By harmonic balance the PD loop crosses over at W0 with margin phi_m."""
    p = SoiptdBatch.of(146.0, 0.03, 0.25, 0.0035)
    pm = math.radians(20.5)
    w0, mag = mrft_point(p, -0.73)
    c1, c3 = tuning_constants(-0.73, pm)
    a0 = 4 * 0.1 * mag / np.pi  # describing-function amplitude for h = 0.1
    kc, td = pd_from_mrft(0.1, a0, 2 * np.pi / w0, c1, c3)
    loop = kc * (1 + 1j * w0 * td) * p.frequency_response(w0)[0, 0]
    assert abs(loop[0]) == pytest.approx(1.0, rel=1e-9)
    assert np.angle(loop[0]) + np.pi == pytest.approx(pm, abs=1e-9)
    np.testing.assert_allclose(rule_gains(p, -0.73, pm), (kc, td), rtol=1e-9)


def test_ise_by_doubling_matches_plain_simulation():
    p = SoiptdBatch.of([100.0, 20.0], [0.03, 0.015], [0.25, 2.0], [0.0037, 0.0005])
    kc, td = rule_gains(p, -0.73, math.radians(20.5))
    q = step_ise(p, kc, td, 0.001, 20.0)  # 2^15 samples >= 20 s
    y = simulate_step(p, kc, td, 0.001, 2**15)
    np.testing.assert_allclose(q, 0.001 * np.sum((1 - y) ** 2, axis=1), rtol=1e-9)
    assert np.all(np.abs(1 - y[:, -1]) < 1e-6)


def test_unstable_loop_costs_infinity():
    p = SoiptdBatch.of(100.0, 0.03, 0.25, 0.01)
    kc, td = rule_gains(p, -0.73, math.radians(20.5))
    assert np.isinf(step_ise(p, 20 * kc, td, 0.001, 5.0)[0])


@pytest.fixture(scope="module")
def soiptd():
    rng = np.random.default_rng(1)
    n = 6
    return SoiptdBatch.of(rng.uniform(10, 500, n), rng.uniform(0.015, 0.3, n),
                          rng.uniform(0.2, 2.0, n), rng.uniform(0.0005, 0.1, n))


def test_optimal_pd_beats_the_published_rule(soiptd):
    cfg = TuningConfig()
    opt = optimal_pd(soiptd, cfg)
    norm, _, _ = normalise(soiptd, cfg.beta_distinguishing)
    q_rule = rule_ise(norm, -0.73, math.radians(20.5), cfg)
    assert np.all(opt.ise_n <= q_rule * (1 + 1e-9))
    assert np.all(np.isfinite(opt.ise_n))
    # physical gains are the normalised ones mapped back through W_d and |G(jW_d)|
    np.testing.assert_allclose(opt.kc * opt.mag_d, opt.kc_n)
    np.testing.assert_allclose(opt.td_s * opt.w_d_rad_s, opt.td_n)


def test_optimal_pd_is_time_and_gain_scale_invariant(soiptd):
    a = optimal_pd(soiptd)
    b = optimal_pd(soiptd.scaled(gain=3.0, time=0.5))
    np.testing.assert_allclose(a.kc_n, b.kc_n, rtol=1e-6)
    np.testing.assert_allclose(a.td_n, b.td_n, rtol=1e-6)


def test_optimal_pd_cache(tmp_path, soiptd):
    first = optimal_pd(soiptd, cache_dir=tmp_path)
    files = list(tmp_path.glob("optimal_pd_*.npz"))
    assert len(files) == 1
    again = optimal_pd(soiptd, cache_dir=tmp_path)
    np.testing.assert_array_equal(first.kc_n, again.kc_n)
    other = optimal_pd(soiptd, TuningConfig(grid=7), cache_dir=tmp_path)
    assert len(list(tmp_path.glob("optimal_pd_*.npz"))) == 2
    assert other.kc_n.shape == first.kc_n.shape


def test_joint_cost_properties(soiptd):
    opt = optimal_pd(soiptd)
    j = joint_cost_matrix(soiptd, opt)
    assert j.shape == (6, 6)
    assert np.all(j >= 1.0)
    np.testing.assert_array_equal(j, j.T)
    np.testing.assert_array_equal(np.diagonal(j), 1.0)
    assert np.any(j > 1.05)  # distinct processes are distinguishable
    pairs = joint_cost(soiptd.take([0, 1]), _sub(opt, [0, 1]), soiptd.take([1, 0]),
                       _sub(opt, [1, 0]))
    np.testing.assert_allclose(pairs, [j[0, 1], j[1, 0]])


def test_time_scaled_copies_have_unit_cost(soiptd):
    both = SoiptdBatch(*(np.concatenate([a[:1], b[:1]]) for a, b in zip(
        (soiptd.K, soiptd.T1, soiptd.T2, soiptd.tau),
        (lambda s: (s.K, s.T1, s.T2, s.tau))(soiptd.scaled(gain=2.0, time=1.7)), strict=True)))
    j = joint_cost_matrix(both, optimal_pd(both))
    assert j[0, 1] == pytest.approx(1.0, abs=1e-6)


def test_foiptd_cost():
    f = FoiptdBatch.of(1.0, [0.2, 6.0, 0.5], [0.1, 0.0005, 0.05])
    j = joint_cost_matrix(f, optimal_pd(f))
    assert np.all(j >= 1.0) and np.all(np.isfinite(j))


def test_config_buildable():
    cfg = from_mapping(TuningConfig, {"beta_distinguishing": -0.6, "grid": 9})
    assert cfg.grid == 9 and cfg.dt == pytest.approx(2 * math.pi / 100)


def _sub(pd, idx):
    return take(pd, idx)
