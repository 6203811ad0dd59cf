"""The altitude loop's own box, key set and classifier (beta -0.3), and the plan pairing it."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

import dynest.identification as ident
from dynest.identification.identify import identify_loop
from dynest.identification.keyset import AltitudeBox, SoiptdBox, load_keyset
from dynest.identification.plan import LoopPlan, classifier_for, experiment_config
from dynest.identification.processes import SoiptdBatch, mrft_point
from dynest.identification.relay import simulate_mrft
from dynest.tools.bench.identification import j_both_vs_true

MODELS = Path(ident.__file__).parent / "models"
DT = 0.001
# the simulator's true altitude loops as the relay on the delivered height sees them (dynest
# sim lumped's plant tau + the 4 ms motion-capture latency, relay_altitude_delay_s): K,
# T_prop, T_drag, tau
SMALL_1KG = (22.766, 0.02848, 0.58, 0.0065)
HEAVY_4KG = (31.680, 0.08476, 0.90, 0.0075)


@pytest.fixture(scope="module")
def clf():
    return classifier_for("altitude")


def test_plan_pairs_altitude_with_its_classifier_on_both_injections(clf):
    for inj in ("actuator", "thrust"):
        plan = LoopPlan("altitude", inj, 0.1)
        assert plan.classifier_kind == "altitude"
        cfg = experiment_config(plan)
        assert cfg.relay.beta == clf.beta == pytest.approx(-0.3)
        assert cfg.cycles == clf.feature_config and cfg.injection == inj
    assert LoopPlan("roll", "actuator", 0.1).classifier_kind == "soiptd"


def test_shipped_manifest_matches_its_key_set_and_box(clf):
    manifest = yaml.safe_load((MODELS / "altitude.yaml").read_text())
    keys = load_keyset(MODELS / "altitude_keyset.npz")
    assert manifest["box_kind"] == "altitude" and manifest["kind"] == "soiptd"
    assert keys.kind == "altitude" and keys.box == AltitudeBox()
    assert clf.n_classes == len(keys) == manifest["keyset"]["classes"]
    assert clf.beta == keys.beta == manifest["beta"]
    box = AltitudeBox()
    assert (clf.box.T1_s, clf.box.T2_s, clf.box.tau_s) == (box.T1_s, box.T2_s, box.tau_s)
    # wider than the attitude box: small quads' fast propulsion, heavy quads' slow drag
    assert box.T1_s[0] <= SoiptdBox().T1_s[0] and box.T2_s[1] > SoiptdBox().T2_s[1]
    for c in range(len(keys)):
        m = clf.class_model(c)
        assert m.T_prop_s == pytest.approx(keys.processes.T1[c], rel=1e-12)
        assert m.T_drag_s == pytest.approx(keys.processes.T2[c], rel=1e-12)
    assert manifest["keyset"]["coverage"]["within_fraction"] >= 0.99


def test_shipped_model_classifies_its_held_out_sample(clf):
    held = np.load(MODELS / "altitude_heldout_sample.npz")
    pred = np.argmax(clf.classify(held["x"]), axis=1)
    j = held["j"][np.arange(len(pred)), pred]
    # the shipped model (8000 training processes, gusty runs): 0.73 per cycle on its 1600
    # held-out processes, 49/64 on this sample (spread over the held-out cycles); a random
    # class is within J <= 1.10 for 0.16 of these cycles
    assert np.mean(j <= clf.j_max) >= 0.7


def test_beta_puts_the_vehicles_oscillation_well_above_the_attitude_betas(clf):
    """Harmonic balance on the true loops: at the altitude classifier's beta the oscillation
    is several times larger than at the attitude's (-0.8), where it is a few mm."""
    for k, t1, t2, tau in (SMALL_1KG, HEAVY_4KG):
        p = SoiptdBatch.of(k, t1, t2, tau)
        amp = {}
        for beta in (clf.beta, -0.8):
            _, mag = mrft_point(p, beta)
            amp[beta] = 4 * 0.1 / math.pi * float(mag[0])
        assert amp[clf.beta] > 6 * amp[-0.8]
        assert amp[clf.beta] > 0.02  # m, with h = 0.1: 60x the motion-capture noise


@pytest.mark.parametrize("truth", [SMALL_1KG, HEAVY_4KG], ids=["small_1kg", "heavy_4kg"])
def test_identifies_the_vehicles_altitude_loops_with_honest_j(clf, truth):
    """The simulator's true altitude SOIPTDs under the classifier's relay (input bias 0.2 h,
    white output noise 2 sigma = 1 % of the amplitude, seeded): J with the identified gain
    and time scale <= 1.10."""
    k, t1, t2, tau = truth
    proc = SoiptdBatch.of(k, t1, t2, tau)
    w0, mag = mrft_point(proc, clf.beta)
    h = 0.1
    a0 = 4 * h / math.pi * float(mag[0])
    relay = replace(clf.relay, h=h, peak_noise_band=clf.peak_band_fraction * a0)
    n = int(16 * 2 * math.pi / float(w0[0]) / DT)
    tr = simulate_mrft(proc, relay, DT, n, input_bias=0.2 * h, noise_std=0.005 * a0,
                       rng=np.random.default_rng(0))
    out = identify_loop(tr.y[0], tr.u[0], DT, relay, classifier=clf)
    m = out.model
    got = SoiptdBatch.of(m.K, m.T_prop_s, m.T_drag_s, m.tau_s)
    j, _ = j_both_vs_true(got, proc, clf.beta)
    assert float(j[0]) <= 1.10
    assert m.K / m.T_drag_s == pytest.approx(k / t2, rel=0.3)


def test_identifies_the_small_vehicles_altitude_loop_in_gusts(clf):
    """As above with a vertical gust: a first-order random input disturbance of 0.1 h,
    time constant 3 MRFT periods (the default world's cycle-to-cycle spread: period CV
    4-5 %, amplitude CV 6-9 %), eight runs in one seeded batch on small_1kg's loop (the one
    the trial model destabilised): at least five within J <= 1.10 (a refusal, ambiguous
    cycles, counts as a miss). Measured: 5 / 8 (2 unstable, 1 refused); the 500-process
    trial model 3 / 8 (3 unstable). heavy_4kg (6 / 8, trial 5 / 8) is left out for time
    (the class-model fits take ~4 s a run). Not yet robust: see models/README.md."""
    from dynest.identification.classifier import IdentificationError
    from dynest.tools.train.data import _gusts

    k, t1, t2, tau = SMALL_1KG
    proc = SoiptdBatch.of(k, t1, t2, tau)
    w0, mag = mrft_point(proc, clf.beta)
    h = 0.1
    a0 = 4 * h / math.pi * float(mag[0])
    period = 2 * math.pi / float(w0[0])
    relay = replace(clf.relay, h=h, peak_noise_band=clf.peak_band_fraction * a0)
    n = int(16 * period / DT)
    runs = 8  # one batch, one seed
    rng = np.random.default_rng(0)
    gust = _gusts(np.full(runs, 0.1 * h), np.full(runs, 3.0 * period), DT, n, rng)
    tr = simulate_mrft(proc.take(np.zeros(runs, dtype=int)), relay, DT, n,
                       input_bias=0.2 * h, noise_std=0.005 * a0, rng=rng,
                       input_disturbance=gust)
    models = []
    for r in range(runs):
        try:
            models.append(identify_loop(tr.y[r], tr.u[r], DT, relay, classifier=clf).model)
        except IdentificationError:
            continue
    got = SoiptdBatch.from_models(models)
    js = j_both_vs_true(got, proc.take(np.zeros(len(models), dtype=int)), clf.beta)[0]
    assert np.sum(js <= 1.10) >= 5, js
