"""Refined SOIPTD parameters from the recorded MRFT cycles (identification/refine.py)."""

from __future__ import annotations

import numpy as np
import pytest

from dynest.identification.parameters import SoiptdModel
from dynest.identification.processes import SoiptdBatch
from dynest.identification.refine import (
    RefineConfig,
    RefineError,
    cycle_bounds_s,
    harmonic_response,
    refine_series,
)
from dynest.identification.relay import MrftConfig, simulate_mrft

DT = 1e-3
TRUE = SoiptdModel(146.2, 0.03, 0.25, 0.0035)  # the small_1kg roll loop


def _run(model: SoiptdModel, n: int = 3000, noise: float = 0.0, seed: int = 0):
    p = SoiptdBatch.from_models([model])
    tr = simulate_mrft(p, MrftConfig(h=0.1), DT, n, noise_std=noise,
                       rng=np.random.default_rng(seed))
    t = np.arange(n) * DT
    sign = tr.sign[0]
    ups = np.nonzero((sign[:-1] < 0) & (sign[1:] > 0))[0] + 1
    return p, t, tr.u[0], tr.y[0], t[ups]


def test_harmonics_on_slow_non_uniform_streams_match_the_model():
    """Output at ~250 Hz with jittered stamps, input as 100 Hz point samples quantised to a
    1 us PWM step of a 1000 us range: the fundamental within 1 % and 0.01 rad, the third
    harmonic (aliasing of the sampled square wave) within 3 % and 0.03 rad."""
    p, t, u, y, ups = _run(TRUE)
    bounds = cycle_bounds_s(ups, RefineConfig(skip_cycles=4))
    rng = np.random.default_rng(1)
    t_out = np.sort(np.arange(0, t[-1], 0.004) + rng.uniform(0, 0.001, t[::4].size))
    y_out = np.interp(t_out, t, y)  # y[k] is the output at t[k]: the exact samples
    t_cmd = np.arange(0, t[-1], 0.01) + 0.0003
    # the staircase's value at the stamp, PWM-quantised
    u_cmd = np.round(u[np.minimum((t_cmd / DT).astype(int), u.size - 1)] * 1000) / 1000
    resp = harmonic_response(t_cmd, u_cmd, t_out, y_out, bounds, input_hold="samples")
    assert resp.harmonics[:2] == (1, 3)
    w = resp.w0_rad_s * np.array(resp.harmonics[:2])
    err = resp.response[:2] / p.frequency_response(w)[0]  # samples of the staircase itself
    assert np.all(np.abs(np.abs(err) - 1) < [0.01, 0.03])
    assert np.all(np.abs(np.angle(err)) < [0.01, 0.03])


def test_refine_recovers_every_parameter_from_clean_cycles():
    _, t, u, y, ups = _run(TRUE)
    cfg = RefineConfig(skip_cycles=3, max_cycles=6)
    start = SoiptdModel(TRUE.K * 0.7, TRUE.T_prop_s * 1.2, TRUE.T_drag_s * 0.6, 0.002)
    r = refine_series(t, u, t[::4], y[::4], cycle_bounds_s(ups, cfg), start,
                      input_hold="zoh", config=cfg)
    assert all(r.observed.values()) and r.follows == {}
    m = r.model
    assert m.K == pytest.approx(TRUE.K, rel=1e-3)
    assert m.T_prop_s == pytest.approx(TRUE.T_prop_s, rel=1e-3)
    assert m.T_drag_s == pytest.approx(TRUE.T_drag_s, rel=1e-3)
    assert m.tau_s == pytest.approx(TRUE.tau_s, abs=1e-5)
    assert r.class_model == start and r.harmonics[0] == 1 and r.cycles == 6


def test_an_unseen_drag_pole_is_reported_and_keeps_the_class_value():
    """A drag pole 100 x slower than the oscillation, output noise of 1 % of the amplitude:
    the fit cannot separate K and T_drag (only K / T_drag), says so, keeps the class's."""
    slow = SoiptdModel(146.2 * 40, 0.03, 10.0, 0.0035)
    _, t, u, y, ups = _run(slow, n=3000, noise=0.0007, seed=3)
    cfg = RefineConfig(skip_cycles=3, max_cycles=6)
    start = SoiptdModel(slow.K * 0.8, 0.03, 8.0, 0.0035)
    r = refine_series(t, u, t[::4], y[::4], cycle_bounds_s(ups, cfg), start,
                      input_hold="zoh", config=cfg)
    assert r.observed["T_drag_s"] is False
    assert r.observed["K"] is False and r.follows.get("K") == "T_drag_s"
    assert r.model.T_drag_s == pytest.approx(start.T_drag_s, rel=1e-9)
    assert r.model.accel_per_command == pytest.approx(slow.accel_per_command, rel=0.03)
    assert r.observed["T_prop_s"]
    assert r.model.T_prop_s == pytest.approx(slow.T_prop_s, rel=0.1)


def test_too_few_cycles_is_refused():
    with pytest.raises(RefineError, match="too few"):
        cycle_bounds_s([0.0, 0.2, 0.4], RefineConfig(skip_cycles=1))


def test_without_a_class_a_drag_pole_at_the_fit_bound_is_not_observed():
    """Behind a closed rate loop there is no open-loop class: a drag pole 1000 x slower than
    the oscillation ends on the fit's bound, which is not a measurement (its standard error
    there says nothing): T_drag and K are reported unobserved, K / T_drag is right."""
    slow = SoiptdModel(146.2 * 4000, 0.03, 1000.0, 0.0035)
    _, t, u, y, ups = _run(slow, n=3000, noise=0.0007, seed=4)
    cfg = RefineConfig(skip_cycles=3, max_cycles=6)
    r = refine_series(t, u, t[::4], y[::4], cycle_bounds_s(ups, cfg), None,
                      input_hold="zoh", config=cfg)
    assert r.observed["T_drag_s"] is False and r.observed["K"] is False
    assert r.model.accel_per_command == pytest.approx(slow.accel_per_command, rel=0.03)


def test_a_drag_prior_far_from_the_fit_keeps_the_fitted_gain_per_drag():
    """A prior T_drag 50 x off the free fit's: the start keeps K / T_drag, so the refit
    (K, T_prop, tau free) lands on the data, not on the gain bounds of the old start."""
    slow = SoiptdModel(146.2 * 40, 0.03, 10.0, 0.0035)
    _, t, u, y, ups = _run(slow, n=3000, noise=0.0007, seed=3)
    cfg = RefineConfig(skip_cycles=3, max_cycles=6)
    r = refine_series(t, u, t[::4], y[::4], cycle_bounds_s(ups, cfg), None,
                      input_hold="zoh", priors={"T_drag_s": 2.0}, config=cfg)
    assert r.observed["T_drag_s"] is False and r.model.T_drag_s == 2.0
    # K comes from the held T_drag (5x off here) times the K / T_drag the cycles pin: it
    # follows the prior, not the data, so it is not reported as observed
    assert r.observed["K"] is False and r.follows == {"K": "T_drag_s"}
    assert r.to_mapping()["follows"] == {"K": "T_drag_s"}
    assert r.model.accel_per_command == pytest.approx(slow.accel_per_command, rel=0.05)
    assert r.model.T_prop_s == pytest.approx(slow.T_prop_s, rel=0.15)


def test_a_bad_prior_is_refused():
    _, t, u, y, ups = _run(TRUE)
    cfg = RefineConfig(skip_cycles=3, max_cycles=4)
    with pytest.raises(ValueError, match="prior"):
        refine_series(t, u, t[::4], y[::4], cycle_bounds_s(ups, cfg), None,
                      input_hold="zoh", priors={"T_drag_s": -1.0}, config=cfg)


def _point(model: SoiptdModel, w0: float, sigma: float = 0.01):
    from dynest.identification.refine import HarmonicResponse

    s = 1j * w0
    g = model.K * np.exp(-model.tau_s * s) / ((model.T_prop_s * s + 1)
                                               * (model.T_drag_s * s + 1) * s)
    return HarmonicResponse(w0_rad_s=w0, harmonics=(1,), response=np.array([g]),
                            sigma_log_mag=np.array([sigma]), sigma_phase_rad=np.array([sigma]),
                            input_amplitude=np.array([1.0]), cycles=6, rate_hz=(200.0, 200.0))


def test_two_fundamentals_pin_gain_lag_and_delay_where_one_cannot():
    """Behind a rate loop only the fundamentals are clean (the probe segment's reason): one
    fundamental cannot determine K / T_drag, T_prop and tau; the classified segment's and the
    probe's together do, with T_drag held."""
    from dynest.identification.refine import combine_responses, fit_soiptd, refine_response

    true = SoiptdModel(146.18, 0.03, 0.25, 0.0035)
    one = _point(true, 60.3)
    with pytest.raises(RefineError, match="cannot determine"):
        fit_soiptd(one, fixed={"T_drag_s": 0.25})
    both = combine_responses([one, _point(true, 42.7)])
    assert both.w_rad_s.tolist() == pytest.approx([60.3, 42.7])
    assert both.w0_rad_s == pytest.approx(60.3) and both.cycles == 12
    ref = refine_response(both, fixed={"T_drag_s": 0.25})
    m = ref.model
    assert m.T_drag_s == 0.25 and ref.observed["T_drag_s"] is False
    assert m.K == pytest.approx(true.K, rel=1e-3)
    assert m.T_prop_s == pytest.approx(true.T_prop_s, rel=1e-3)
    assert m.tau_s == pytest.approx(true.tau_s, abs=2e-5)
    assert ref.to_mapping()["frequencies_rad_s"] == pytest.approx([60.3, 42.7])
