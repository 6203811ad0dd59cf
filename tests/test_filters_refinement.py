"""In-flight model refinement (filters.refinement): moves an unobserved drag toward the truth
on a seeded simulated flight when excited, stays put without excitation, does not learn a
sensor fault, and stays within its bounds."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from dynest.filters import DynamicEstimator, FilterConfig
from dynest.identification.parameters import (
    FoiptdLoopProvenance,
    FoiptdObserved,
    LoopsProvenance,
    Provenance,
)
from test_filters_adaptation import NOISY, _fly

UNSEEN = FoiptdLoopProvenance(model="class", cycles=10, observed=FoiptdObserved(T_s=False))


def _unseen_lateral(model, factor: float):
    """``model`` with its lateral drag time constants x ``factor`` (K / T kept) and flagged
    as not observed by the relay (a stand-in)."""
    r = dataclasses.replace
    x, y = model.x, model.y
    return r(model, x=r(x, K=x.K * factor, T_s=x.T_s * factor),
             y=r(y, K=y.K * factor, T_s=y.T_s * factor),
             provenance=Provenance.at(0.0, loops=LoopsProvenance(x=UNSEEN, y=UNSEEN)))


@pytest.fixture(scope="module")
def flight():
    """The 1:3 member of the family (1000 Hz IMU), figure-eight with 300 Hz fixes, every
    disturbance on; the model with the hover-identified noise as the family bench uses."""
    from dynest.tools.bench.scenario import ScenarioSpec, record_scenario
    from dynest.tools.sim.family import family_member

    cfg = family_member(1, 3).config
    rec = record_scenario(ScenarioSpec("figure_eight", 300.0, seed=cfg.seed), base_config=cfg)
    fcfg = FilterConfig(imu_rate_hz=cfg.imu.rate_hz)
    return rec, fcfg, _run(rec, _unseen_lateral(rec.lumped_model(), 3.0), fcfg)


def _run(rec, model, fcfg):
    from dynest.tools.bench.scenario import replay

    made = []

    def make():
        made.append(DynamicEstimator(model, fcfg))
        return made[-1]

    replay(rec, make, "dynest")
    return made[-1]


def test_lateral_drag_moves_toward_the_truth_when_excited(flight):
    rec, fcfg, est = flight
    true = rec.lumped_model()
    st = est.refinement
    assert st.updates >= 1 and st.windows >= 4
    for t_now, t_id, t_true in zip(st.lateral_T_s, st.lateral_T_s_identified,
                                   (true.x.T_s, true.y.T_s), strict=True):
        assert t_id == pytest.approx(3.0 * t_true)
        # at least half of the (log) error removed, and within the bounds
        assert abs(math.log(t_now / t_true)) < 0.5 * math.log(3.0)
        lo, hi = fcfg.refine_bounds_unobserved
        assert lo * t_id <= t_now <= hi * t_id
    assert est.model.x.T_s == pytest.approx(st.lateral_T_s[0])
    # K / T (= g, what the relay observed) kept
    assert est.model.x.K / est.model.x.T_s == pytest.approx(true.x.K / true.x.T_s)


def test_an_accelerometer_bias_is_not_learned_as_drag(flight):
    """A constant 0.3 m/s^2 bias on x from the start: the fit's intercept takes it (or the
    gate refuses it and the window is discarded); the drag it finds is the same as without."""
    rec, fcfg, est = flight
    acc = np.array(rec.imu_accel, dtype=float)
    acc[:, 0] += 0.3
    biased = dataclasses.replace(rec, imu_accel=acc)
    clean = est.refinement
    bad = _run(biased, _unseen_lateral(rec.lumped_model(), 3.0), fcfg).refinement
    assert bad.updates >= 1  # it did refine, on the biased data
    assert bad.lateral_T_s[0] == pytest.approx(clean.lateral_T_s[0], rel=0.25)
    assert bad.lateral_T_s[1] == pytest.approx(clean.lateral_T_s[1], rel=0.25)


def test_stays_put_without_excitation():
    """A hover: nothing excites the drag or the delay; nothing moves, however long."""
    model = _unseen_lateral(NOISY, 3.0)
    est = DynamicEstimator(model, FilterConfig())
    _fly(est, 0, 20_000, np.random.default_rng(3))
    st = est.refinement
    assert st.windows >= 9
    assert st.updates == 0
    assert st.lateral_T_s == st.lateral_T_s_identified
    assert st.attitude_T_drag_s == st.attitude_T_drag_s_identified
    assert est.attitude_delay_s == pytest.approx(0.5 * (model.roll.tau_s + model.pitch.tau_s),
                                                 abs=1e-6)
    for P in est.covariances():
        np.linalg.cholesky(P)


def test_a_stuck_accelerometer_freezes_the_windows():
    est = DynamicEstimator(_unseen_lateral(NOISY, 3.0), FilterConfig())
    rng = np.random.default_rng(4)
    t = _fly(est, 0, 3000, rng)
    stuck = (0.1, 0.0, -9.8)
    _fly(est, t, 6000, rng, accel=lambda k, a: stuck)
    st = est.refinement
    assert st.n_frozen >= 2
    assert st.updates == 0
    assert st.lateral_T_s == st.lateral_T_s_identified


def test_bounds_and_step_limit():
    from dynest.filters.refinement import ModelRefiner

    cfg = FilterConfig()
    ref = ModelRefiner(_unseen_lateral(NOISY, 3.0), cfg)
    # a wild fit is cut to x2 per window and to the unobserved bounds around the identified
    assert ref._bound("x.T_s", 1e3, 1.0, 1.0) == pytest.approx(2.0)
    assert ref._bound("x.T_s", 1e-3, 1.0, 1.0) == pytest.approx(0.5)
    assert ref._bound("x.T_s", 50.0, 30.0, 1.0) == pytest.approx(cfg.refine_bounds_unobserved[1])
    # an observed parameter (no provenance: the truth) keeps the tight bounds
    assert ref._bound("roll.T_drag_s", 1.9, 1.0, 1.0) == pytest.approx(
        cfg.refine_bounds_observed[1])
    with pytest.raises(ValueError, match="refine_bounds"):
        FilterConfig(refine_bounds_observed=(1.2, 2.0))


def test_off_is_the_filter_without_it():
    est = DynamicEstimator(NOISY, FilterConfig(refine_translational=False,
                                               refine_attitude=False))
    assert est.refinement is None
