"""The lateral (x / y) loop: the FOIPTD behind the closed inner loop, its shipped key set and
classifier, and identify_lateral_loop."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

import dynest.identification as ident
from dynest.identification.classifier import Classifier, IdentificationError
from dynest.identification.keyset import LateralBox, cross_cost, load_keyset, sorted_optimal_pd
from dynest.identification.lateral import (
    GAIN_SIGN,
    identify_lateral_loop,
    lateral_classifier,
    load_lateral_classifier,
)
from dynest.identification.processes import SoiptdBatch, mrft_point
from dynest.identification.relay import simulate_mrft
from dynest.identification.tuning import TuningConfig

MODELS = Path(ident.__file__).parent / "models"
DT = 0.001


@pytest.fixture(scope="module")
def keys():
    return load_keyset(MODELS / "lateral_keyset.npz")


@pytest.fixture(scope="module")
def clf():
    return lateral_classifier()


def test_manifest_loads_and_matches_the_key_set(keys, clf):
    """Given the shipped lateral manifest, when loaded by the run-time Classifier, then its
    classes, beta, box and class models are those of the shipped key set."""
    manifest = yaml.safe_load((MODELS / "lateral.yaml").read_text())
    assert manifest["kind"] == "soiptd" and manifest["box_kind"] == "lateral"
    direct = Classifier.load(MODELS / "lateral.yaml")  # the plain run-time loader
    assert direct.n_classes == clf.n_classes == len(keys) == manifest["keyset"]["classes"]
    assert clf.beta == keys.beta == manifest["beta"]
    assert keys.kind == "lateral" and keys.box == LateralBox()
    assert (clf.box.T1_s, clf.box.T2_s, clf.box.tau_s) == (keys.box.T1_s, keys.box.T2_s,
                                                           keys.box.tau_s)
    for c in range(len(keys)):
        m = clf.class_model(c)
        assert m.T_prop_s == pytest.approx(keys.processes.T1[c], rel=1e-12)
        assert m.T_drag_s == pytest.approx(keys.processes.T2[c], rel=1e-12)
        assert m.tau_s == pytest.approx(keys.processes.tau[c], rel=1e-12)
        lat = manifest["classes"][c]["model_lateral"]
        assert lat["T_i_s"] <= lat["T_s"]
        assert clf.class_controller(c).kc_n == pytest.approx(keys.pd.kc_n[c], rel=1e-12)
    np.testing.assert_allclose(clf.j_keys, keys.j_keys)
    assert manifest["keyset"]["coverage"]["within_fraction"] >= 0.99


def test_shipped_model_classifies_its_held_out_sample(clf):
    """Held-out cycles (processes never trained on): the predicted class is near-optimal
    (J <= 1.10) for most; measured 0.958 per cycle on 4800, 63/64 on this sample; plain
    accuracy (the nearest key itself) 0.80 on 4800, 42/64 here."""
    held = np.load(MODELS / "lateral_heldout_sample.npz")
    prob = clf.classify(held["x"])
    pred = np.argmax(prob, axis=1)
    j = held["j"][np.arange(len(pred)), pred]
    assert np.mean(j <= clf.j_max) >= 0.9  # 64 cycles: standard error ~0.025
    assert np.mean(pred == held["label"]) >= 0.55
    assert clf.manifest["metrics"]["held_out"]["j_accuracy"] >= 0.95
    assert clf.manifest["metrics"]["held_out_per_run"]["j_accuracy"] >= 0.97


def test_cascade_box_coverage_on_fresh_processes(keys):
    """Fresh random processes of the cascade box (a seed the build never used) each have a
    key within J <= 1.10 (the build verified 600/600, nearest J at most 1.03)."""
    fresh = LateralBox().sample(8, np.random.default_rng(2024))
    tuning = TuningConfig(beta_distinguishing=keys.beta)
    fpd = sorted_optimal_pd(fresh, tuning)
    best = np.min(cross_cost(fresh, fpd, keys.processes, keys.pd, tuning), axis=1)
    assert np.all(best <= 1.10), best


def _x_run(clf, k_abs: float, t_i: float, t: float, tau: float, h: float = 0.1,
           bias_h: float = 0.2, periods: float = 12.0):
    """An x-axis MRFT run (K < 0, the relay on -x), noise-free; y is the position as
    measured."""
    proc = SoiptdBatch.of(k_abs, t_i, t, tau)
    w0, mag = mrft_point(proc, clf.beta)
    a0 = 4 * h * float(mag[0]) / math.pi
    relay = replace(clf.relay, h=h, peak_noise_band=clf.peak_band_fraction * a0)
    n = int(periods * 2 * math.pi / float(w0[0]) / DT)
    tr = simulate_mrft(proc, relay, DT, n, input_bias=bias_h * h)
    return GAIN_SIGN["x"] * tr.y[0], tr.u[0], relay


@pytest.fixture(scope="module")
def x_run(keys, clf):
    # key class 3 (fast inner loop, slow drag) at 1.1 times its time scale: in the box, the
    # class shape exact, so gain recovery is exact up to the sampled relay
    c = 3
    p = keys.processes
    t_i, t, tau = (float(v[c]) * 1.1 for v in (p.T1, p.T2, p.tau))
    k_x = -9.81 * t  # eq. siso_outer: K_x = -g T (nose up accelerates south)
    y, u, relay = _x_run(clf, abs(k_x), t_i, t, tau)
    return (k_x, t_i, t, tau), y, u, relay


def test_identify_lateral_loop_recovers_gain_and_lags(x_run):
    (k_x, t_i, t, tau), y, u, relay = x_run
    out = identify_lateral_loop(y, u, DT, relay, gain_sign=GAIN_SIGN["x"])
    assert out.model.K < 0 and out.gain_sign == -1
    assert out.model.K == pytest.approx(k_x, rel=0.05)
    assert out.inner_lag_s == pytest.approx(t_i, rel=0.05)
    assert out.model.T_s == pytest.approx(t, rel=0.05)
    assert out.cascade.K == pytest.approx(-out.model.K)
    assert out.cascade.T_prop_s == out.inner_lag_s <= out.model.T_s
    m = out.to_mapping()
    assert set(m["model"]) == {"K", "T_s", "tau_s"} and m["inner_lag_s"] == out.inner_lag_s
    assert m["provenance"]["cycles_used"] >= 2 and "lateral" in m["provenance"]["classifier"]


def test_identify_lateral_loop_refuses_bad_input(x_run, clf):
    _, y, u, relay = x_run
    bad = y.copy()
    bad[len(bad) // 2] = np.nan
    with pytest.raises(IdentificationError, match="non-finite"):
        identify_lateral_loop(bad, u, DT, relay, gain_sign=-1)
    with pytest.raises(IdentificationError):  # a second of data: no steady cycles yet
        identify_lateral_loop(y[:1000], u[:1000], DT, relay, gain_sign=-1)
    with pytest.raises(IdentificationError, match="gain_sign"):
        identify_lateral_loop(y, u, DT, relay, gain_sign=0)
    with pytest.raises(IdentificationError, match="opposite sign"):  # x run taken for y
        identify_lateral_loop(y, u, DT, relay, gain_sign=GAIN_SIGN["y"])
    with pytest.raises(IdentificationError, match="beta"):
        identify_lateral_loop(y, u, DT, replace(relay, beta=-0.5), gain_sign=-1)
    with pytest.raises(IdentificationError, match="not a lateral classifier"):
        identify_lateral_loop(y, u, DT, relay, gain_sign=-1, classifier=Classifier.load())
    with pytest.raises(IdentificationError, match="not a lateral classifier"):
        load_lateral_classifier(MODELS / "soiptd.yaml")
