"""Process models: exact ZOH + fractional delay against scipy, harmonic-balance point."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from dynest.identification.parameters import SoiptdModel
from dynest.identification.processes import (
    CascadeBatch,
    FoiptdBatch,
    SoiptdBatch,
    mrft_point,
    simulate_open_loop,
)

DT = 0.001


def _reference(process, i: int, u: np.ndarray, sub: int = 10) -> np.ndarray:
    """lsim on a 10x finer grid, the delay applied as an exact shift of the held input."""
    a, b, c = (m[i] for m in process.state_space())
    sys = signal.StateSpace(a, b[:, None], c[None, :], np.zeros((1, 1)))
    t = np.arange(u.size * sub) * DT / sub
    fine = np.repeat(u, sub)
    shift = int(round(process.tau[i] / (DT / sub)))
    fine = np.concatenate([np.zeros(shift), fine])[: fine.size]
    _, y, _ = signal.lsim(sys, fine, t, interp=False)
    return y[::sub]


@pytest.mark.parametrize(
    "process",
    [
        SoiptdBatch.of([100.0, 50.0, 3.0], [0.03, 0.1, 0.2], [0.25, 1.0, 0.2],
                       [0.0037, 0.0123, 0.0]),
        FoiptdBatch.of([10.0, -4.0], [1.2, 0.3], [0.0046, 0.051]),
    ],
)
def test_discrete_simulation_matches_scipy_with_fractional_delay(process):
    rng = np.random.default_rng(0)
    u = rng.normal(size=500)
    y = simulate_open_loop(process, u, DT)
    for i in range(len(process)):
        ref = _reference(process, i, u)
        assert np.max(np.abs(y[i] - ref)) <= 1e-9 * np.max(np.abs(ref))


def test_rational_part_matches_cont2discrete():
    p = SoiptdBatch.of(80.0, 0.04, 0.6, 0.0)
    a, b, c = (m[0] for m in p.state_space())
    ad, bd, cd, _, _ = signal.cont2discrete((a, b[:, None], c[None, :], np.zeros((1, 1))), DT)
    u = np.sin(np.arange(300) * 0.05)
    _, y_ref, _ = signal.dlsim((ad, bd, cd, np.zeros((1, 1)), DT), u)
    np.testing.assert_allclose(simulate_open_loop(p, u, DT)[0], y_ref[:, 0], atol=1e-12)


def test_frequency_response_and_phase_agree():
    p = SoiptdBatch.of([1.0, 2.0], [0.03, 0.2], [0.3, 1.5], [0.01, 0.05])
    w = np.geomspace(0.1, 100, 50)
    g = p.frequency_response(w)
    assert g.shape == (2, 50)
    np.testing.assert_allclose(np.exp(1j * p.phase(w)), g / np.abs(g), atol=1e-12)


def test_mrft_point_phase_condition():
    p = SoiptdBatch.of(1.0, [0.015, 0.3], [2.0, 0.2], [0.0005, 0.1])
    w0, mag = mrft_point(p, -0.73)
    phase = np.diagonal(p.phase(w0))
    np.testing.assert_allclose(phase, -np.pi + np.arcsin(-0.73), atol=1e-9)
    np.testing.assert_allclose(mag, np.abs(np.diagonal(p.frequency_response(w0))), rtol=1e-9)
    assert np.degrees(phase[0]) == pytest.approx(-226.89, abs=0.01)


def test_foiptd_without_delay_never_reaches_negative_beta_phase():
    w0, mag = mrft_point(FoiptdBatch.of(1.0, 1.0, [0.0, 0.01]), -0.73)
    assert np.isnan(w0[0]) and np.isfinite(w0[1])


def test_scaled_process_is_normalised_at_its_mrft():
    p = SoiptdBatch.of([146.0, 22.8], [0.03, 0.028], [0.25, 0.58], [0.0035, 0.0065])
    w0, mag = mrft_point(p, -0.73)
    n = p.scaled(gain=1 / mag, time=w0)
    w1, mag1 = mrft_point(n, -0.73)
    np.testing.assert_allclose(w1, 1.0, rtol=1e-9)
    np.testing.assert_allclose(mag1, 1.0, rtol=1e-9)


def test_cascade_composition():
    inner = SoiptdBatch.of(146.0, 0.03, 0.25, 0.0035)
    outer = FoiptdBatch.of(9.81, 1.16, 0.004)
    casc = CascadeBatch(inner, np.array([0.4]), np.array([0.05]), outer)
    w = np.geomspace(0.1, 30, 200)
    gi = inner.frequency_response(w)
    t_in = 0.4 * gi / (1 + 0.4 * (1 + 0.05j * w) * gi)
    np.testing.assert_allclose(casc.frequency_response(w), outer.frequency_response(w) * t_in)
    w0, _ = mrft_point(casc, -0.73)
    ph = np.angle(casc.frequency_response(w0)[0, 0])
    assert ph == pytest.approx(-np.pi + np.arcsin(-0.73) + 2 * np.pi, abs=2e-3)
    w_outer, _ = mrft_point(outer, -0.73)
    assert w0[0] < w_outer[0]  # the inner loop's lag lowers the oscillation frequency


def test_model_round_trip():
    models = [SoiptdModel(146.0, 0.03, 0.25, 0.0035)]
    assert SoiptdBatch.from_models(models).models() == models
