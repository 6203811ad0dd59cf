"""The rate-loop form and classifier: roll / pitch through body-rate setpoints (the closed
rate loop times the integrator), ``identification.rate_loop``."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from dynest.identification.classifier import IdentificationError
from dynest.identification.cost import joint_cost
from dynest.identification.keyset import RateBox, load_keyset, sorted_optimal_pd
from dynest.identification.processes import (
    RateLoopBatch,
    RateLoopModel,
    SoiptdBatch,
    mrft_point,
    simulate_open_loop,
)
from dynest.identification.rate_loop import identify_rate_loop, load_rate_classifier
from dynest.identification.relay import simulate_mrft
from dynest.identification.tuning import TuningConfig
from dynest.tools.train.run import PACKAGE_MODELS

DT = 0.001


@pytest.fixture(scope="module")
def clf():
    """The shipped rate-loop classifier; skipped until it is trained and shipped
    (``dynest train --kind rate --into-package``)."""
    if not (PACKAGE_MODELS / "rate.yaml").exists():
        pytest.skip("no shipped rate-loop classifier yet")
    return load_rate_classifier()


def test_critically_damped_rate_loop_is_the_double_pole_soiptd():
    w = np.geomspace(0.5, 500, 40)
    r = RateLoopBatch.of(1.3, 25.0, 1.0, 0.006)
    s = SoiptdBatch.of(1.3, 0.04, 0.04, 0.006)
    np.testing.assert_allclose(r.frequency_response(w), s.frequency_response(w), rtol=1e-12)
    np.testing.assert_allclose(r.phase(w), s.phase(w), rtol=1e-12)


def test_state_space_and_harmonic_balance_agree_with_the_transfer_function():
    r = RateLoopBatch.of(1.0, [20.0, 40.0], [0.35, 1.2], [0.004, 0.01])
    # angle response to a unit rate step: ramp minus the loop's lag, overshoot for zeta < 1
    y = simulate_open_loop(r, np.ones(2000), DT)
    rate = np.gradient(y, DT, axis=1)
    over = RateLoopModel(1.0, 20.0, 0.35, 0.004).overshoot
    assert rate[0].max() == pytest.approx(1 + over, rel=0.02)
    assert rate[1].max() == pytest.approx(1.0, abs=0.01)
    w0, mag = mrft_point(r, -0.8)
    g = r.frequency_response(w0)[np.arange(2), np.arange(2)]
    np.testing.assert_allclose(np.angle(g) % (2 * np.pi), (-np.pi + math.asin(-0.8)) % (2 * np.pi),
                               atol=1e-6)
    np.testing.assert_allclose(np.abs(g), mag, rtol=1e-9)
    # scaling time: wn divides, tau multiplies, the normalised process is unchanged
    s = r.scaled(time=2.0)
    np.testing.assert_allclose(s.wn, r.wn / 2) and np.testing.assert_allclose(s.tau, r.tau * 2)


def test_shipped_rate_classifier_matches_its_key_set(clf):
    assert clf.form == "rate_loop" and isinstance(clf.box, RateBox)
    keys = load_keyset(PACKAGE_MODELS / "rate_keyset.npz")
    assert len(keys) == clf.n_classes
    assert keys.coverage["within_fraction"] >= 0.99
    for c in range(clf.n_classes):
        m = clf.class_model(c)
        assert (m.wn_rad_s, m.zeta, m.tau_s) == pytest.approx(
            (keys.processes.wn[c], keys.processes.zeta[c], keys.processes.tau[c]))
    held = np.load(PACKAGE_MODELS / "rate_heldout_sample.npz")
    prob = clf.classify(held["x"])
    jp = held["j"][np.arange(len(prob)), np.argmax(prob, axis=1)]
    assert np.mean(jp <= clf.j_max) >= 0.85


@pytest.mark.parametrize(("wn", "zeta", "tau", "rate"), [
    (40.0, 0.5, 0.008, 250.0),  # an underdamped loop (16 % overshoot), attitude at 250 Hz
    (20.0, 1.1, 0.015, None),  # a slow, well-damped one at 1 kHz
])
def test_rate_loop_is_identified_within_j(clf, wn, zeta, tau, rate):
    proc = RateLoopBatch.of(1.0, wn, zeta, tau)
    w0, mag = mrft_point(proc, clf.beta)
    h = 0.5
    a0 = 4 * h * float(mag[0]) / math.pi
    relay = replace(clf.relay, beta=clf.beta, h=h, peak_noise_band=clf.peak_band_fraction * a0)
    n = int(20 * 2 * math.pi / float(w0[0]) / DT)
    tr = simulate_mrft(proc, relay, DT, n, input_bias=0.1 * h, noise_std=0.005 * a0,
                       rng=np.random.default_rng(7), output_rate_hz=rate)
    out = identify_rate_loop(tr.y[0], tr.u[0], DT, relay, sign=tr.sign[0], classifier=clf,
                             output_rate_hz=rate)
    tun = TuningConfig(beta_distinguishing=clf.beta)
    ident = RateLoopBatch.from_models([out.model])
    j = float(joint_cost(ident, sorted_optimal_pd(ident, tun), proc,
                         sorted_optimal_pd(proc, tun), tun)[0])
    print(f"\n{out.model}, J {j:.4f}, class {out.provenance.class_index}")
    assert j <= 1.10
    assert out.to_mapping()["model"]["K"] == pytest.approx(out.model.K)
    assert out.bandwidth_rad_s > 0


def test_a_soiptd_classifier_is_not_a_rate_loop_classifier(soiptd_classifier):
    """Refused by its box, before any data are looked at."""
    with pytest.raises(IdentificationError, match="not a rate-loop classifier"):
        identify_rate_loop(np.zeros(100), np.zeros(100), DT, soiptd_classifier.relay,
                           classifier=soiptd_classifier)
