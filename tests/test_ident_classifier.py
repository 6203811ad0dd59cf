"""Run-time classifier (ONNX) and loop identification: exact gain, time scale, J, refusals."""

from __future__ import annotations

import math
import time
from importlib import resources

import numpy as np
import pytest
import yaml

from dynest.companion.errors import InputError
from dynest.identification.classifier import Classifier, IdentificationError
from dynest.identification.identify import IdentifyConfig, identify_loop, identify_trace
from dynest.identification.keyset import SoiptdBox, cross_cost, sorted_optimal_pd
from dynest.identification.parameters import SoiptdModel, VehicleModel
from dynest.identification.processes import SoiptdBatch, mrft_point
from dynest.identification.relay import MrftConfig, simulate_mrft
from dynest.identification.tuning import TuningConfig

DT = 0.001
BETA = -0.8
BAND = 0.1  # the relay's peak band, fraction of the oscillation amplitude (as in training)


@pytest.fixture(scope="module")
def clf(soiptd_classifier) -> Classifier:
    return soiptd_classifier


def _runs(unit: SoiptdBatch, gain, h, bias_h, noise, seed: int, periods: float = 14.0):
    """MRFT runs of ``gain * unit`` with relay amplitude ``h``: simulated in one batch in
    normalised units (describing-function amplitude 1, h = 1, peak band BAND), then scaled
    to physical units, which is exact for the linear loop (the relay's thresholds, band and
    bias compensation all scale). Returns ``(y, u, sign, relay configs)``."""
    w0, mag = mrft_point(unit, BETA)
    k_n = np.pi / (4.0 * mag)  # unit relay -> DF amplitude 1
    proc = SoiptdBatch.of(k_n, unit.T1, unit.T2, unit.tau)
    n = int(math.ceil(periods * np.max(2 * np.pi / w0) / DT))
    tr = simulate_mrft(proc, MrftConfig(beta=BETA, h=1.0, bias_compensation=True,
                                        peak_noise_band=BAND), DT, n,
                       input_bias=bias_h, noise_std=np.asarray(noise) / 2.0,
                       rng=np.random.default_rng(seed))
    scale = np.asarray(gain) * np.asarray(h) / k_n  # output units of the physical loop
    y = tr.y * scale[:, None]
    u = tr.u * np.asarray(h)[:, None]
    relays = [MrftConfig(beta=BETA, h=float(h[i]), bias_compensation=True,
                         peak_noise_band=float(BAND * scale[i])) for i in range(len(unit))]
    return y, u, tr.sign, relays


def _gain_at(model: SoiptdModel | SoiptdBatch, w: float) -> float:
    b = model if isinstance(model, SoiptdBatch) else SoiptdBatch.from_models([model])
    return float(np.abs(b.frequency_response([w]))[0, 0])


# --------------------------------------------------------------------------- the model
def test_shipped_model_loads_and_matches_its_manifest(clf):
    manifest = yaml.safe_load(resources.files("dynest.identification").joinpath(
        "models", "soiptd.yaml").read_text(encoding="utf-8"))
    assert clf.n_classes == manifest["output"]["classes"] == 6
    assert clf.input_shape == (2, 200) and clf.beta == BETA
    assert clf.feature_config.per_cycle and clf.feature_config.length == 200
    assert clf.j_keys.shape == (6, 6) and np.all(np.diag(clf.j_keys) == 1.0)
    assert np.isinf(clf.j_keys).any()  # unstable pairs stored as 1e9 come back as inf
    # the same model loads from the directory or the manifest path
    root = resources.files("dynest.identification").joinpath("models")
    with resources.as_file(root) as d:
        for path in (d, d / "soiptd.yaml", d / "soiptd.onnx"):
            assert Classifier.load(path).n_classes == 6


def test_held_out_cycles_are_classified_near_optimally(clf):
    root = resources.files("dynest.identification").joinpath("models")
    with resources.as_file(root / "soiptd_heldout_sample.npz") as f, np.load(f) as held:
        x, j = held["x"], held["j"]
    prob = clf.classify(x)
    assert prob.shape == (len(x), 6)
    np.testing.assert_allclose(prob.sum(axis=1), 1.0, atol=1e-5)
    jp = j[np.arange(len(x)), np.argmax(prob, axis=1)]
    assert np.mean(jp <= clf.j_max) >= 0.85


def test_inference_time_per_cycle(clf):
    root = resources.files("dynest.identification").joinpath("models")
    with resources.as_file(root / "soiptd_heldout_sample.npz") as f, np.load(f) as held:
        one = held["x"][:1]
    for _ in range(20):
        clf.classify(one)
    reps = 200
    t0 = time.perf_counter()
    for _ in range(reps):
        clf.classify(one)
    ms = 1e3 * (time.perf_counter() - t0) / reps
    print(f"\ninference incl. validation: {ms:.3f} ms per cycle")


@pytest.mark.parametrize(("change", "message"), [
    (lambda x: x[:, :, :150], "shape"),
    (lambda x: np.where(np.arange(200) == 7, np.nan, x), "non-finite"),
    (lambda x: x * np.array([[2.0], [1.0]]), "not normalised"),
    (lambda x: x * np.array([[1.0], [0.1]]), "relay output / h"),
    (lambda x: np.roll(x, 100, axis=-1), "start on the -h -> \\+h switch"),
])
def test_malformed_network_input_is_refused(clf, change, message):
    root = resources.files("dynest.identification").joinpath("models")
    with resources.as_file(root / "soiptd_heldout_sample.npz") as f, np.load(f) as held:
        x = held["x"][:2].astype(float)
    with pytest.raises(IdentificationError, match=message) as err:
        clf.classify(change(x))
    assert isinstance(err.value, InputError)


# --------------------------------------------------------------------------- exact gain
@pytest.fixture(scope="module")
def class_shaped(clf):
    """Processes of the class shapes (the model structure is then exact): random class,
    time scale, K in [10, 500], h, input bias; noise-free."""
    rng = np.random.default_rng(11)
    n = 4
    cls = rng.permutation(clf.n_classes)[:n]
    scale = np.exp(rng.uniform(math.log(0.5), 0.0, n))
    gain = np.exp(rng.uniform(math.log(10.0), math.log(500.0), n))
    h = rng.uniform(0.04, 0.1, n)
    models = [clf.class_model(int(c), float(s), 1.0) for c, s in zip(cls, scale, strict=True)]
    unit = SoiptdBatch.from_models(models)
    y, u, sign, relays = _runs(unit, gain, h, rng.uniform(-0.3, 0.3, n), np.zeros(n), 1)
    out = [identify_loop(y[i], u[i], DT, relays[i], sign=sign[i], classifier=clf)
           for i in range(n)]
    return cls, scale, gain, out


def test_exact_gain_recovery_within_5_percent(class_shaped):
    """Given noise-free cycles of a process of a class shape with K in [10, 500], when the
    loop is identified, then K is recovered within 5 % (the describing function is off by
    10-20 % on these plants)."""
    cls, _, gain, out = class_shaped
    k_err = np.array([o.model.K / k - 1 for o, k in zip(out, gain, strict=True)])
    df_err = np.array([o.provenance.gain_describing_function / k - 1
                       for o, k in zip(out, gain, strict=True)])
    print(f"\nK error exact {np.round(k_err, 4)}, describing function {np.round(df_err, 3)}")
    assert [o.provenance.class_index for o in out] == cls.tolist()
    assert np.all(np.abs(k_err) <= 0.05)
    assert np.mean(np.abs(k_err)) < 0.5 * np.mean(np.abs(df_err))


def test_time_scale_recovery(class_shaped):
    _, scale, _, out = class_shaped
    s_err = np.array([o.provenance.time_scale / s - 1 for o, s in zip(out, scale, strict=True)])
    print(f"\ntime-scale error {np.round(s_err, 4)}")
    assert np.all(np.abs(s_err) <= 0.04)
    for o in out:
        assert abs(o.provenance.period_error) <= 0.01
        assert o.model.T_prop_s < o.model.T_drag_s


# --------------------------------------------------------------------------- random box
@pytest.fixture(scope="module")
def box_runs(clf):
    """Random processes of the box (not key processes), K in [10, 500], input bias up to
    0.5 h; half noise-free, half with 2 sigma = 2 % of the amplitude output noise."""
    rng = np.random.default_rng(5)
    n = 6
    unit = SoiptdBox().sample(n, rng)
    gain = np.exp(rng.uniform(math.log(10.0), math.log(500.0), n))
    h = rng.uniform(0.04, 0.1, n)
    noise = np.array([0.0, 0.0, 0.0, 0.02, 0.02, 0.02])
    y, u, sign, relays = _runs(unit, gain, h, rng.uniform(-0.5, 0.5, n), noise, 2)
    out = [identify_loop(y[i], u[i], DT, relays[i], sign=sign[i], classifier=clf)
           for i in range(n)]
    tun = TuningConfig(beta_distinguishing=clf.beta)
    keys = SoiptdBatch.from_models([clf.class_model(c) for c in range(clf.n_classes)])
    j = cross_cost(unit, sorted_optimal_pd(unit, tun), keys, sorted_optimal_pd(keys, tun), tun)
    # J is time-scale and gain invariant: J(identified, true) = J(its class key, true)
    j_id = np.array([j[i, o.provenance.class_index] for i, o in enumerate(out)])
    return unit, gain, out, j_id


def test_identified_models_are_near_optimal_for_the_true_process(box_runs):
    _, _, out, j_id = box_runs
    print(f"\nJ(identified, true) {np.round(j_id, 3)}; agreement "
          f"{[round(o.provenance.agreement, 2) for o in out]}")
    assert np.mean(j_id <= 1.10) >= 5 / 6
    assert np.all(np.isfinite(j_id))


def test_gain_at_the_oscillation_frequency_is_exact_on_random_processes(box_runs):
    """On random box processes the class shape is only J-equivalent, so K and T_drag
    separately are not pinned (K / T_drag is, roughly); the gain the exact recovery makes
    right is the model's at the oscillation frequency."""
    unit, gain, out, _ = box_runs
    g_err, k_err, a_err = [], [], []
    for i, o in enumerate(out):
        w = 2 * np.pi / o.provenance.period_s
        true = _gain_at(unit.take([i]), w) * gain[i]
        g_err.append(_gain_at(o.model, w) / true - 1)
        k_err.append(o.model.K / gain[i] - 1)
        a_err.append(o.model.accel_per_command / (gain[i] / unit.T2[i]) - 1)
    print(f"\n|G(jW0)| error {np.round(g_err, 4)}\nK error {np.round(k_err, 3)}\n"
          f"K/T_drag error {np.round(a_err, 3)}")
    assert np.all(np.abs(g_err[:3]) <= 0.05)  # noise-free
    assert np.all(np.abs(g_err) <= 0.05)


def test_output_is_yaml_for_the_parameters_file(box_runs):
    out = box_runs[2][0]
    text = yaml.safe_dump(out.to_mapping(), sort_keys=False)
    back = yaml.safe_load(text)
    assert back["model"] == pytest.approx({"K": out.model.K, "T_prop_s": out.model.T_prop_s,
                                           "T_drag_s": out.model.T_drag_s,
                                           "tau_s": out.model.tau_s})
    prov = back["provenance"]
    for key in ("cycles_used", "seconds", "probabilities", "agreement", "period_error",
                "class_index", "shape_rms"):
        assert key in prov
    assert len(prov["probabilities"]) == 6 and abs(sum(prov["probabilities"]) - 1) < 1e-6
    assert back["controller"]["kc"] > 0 and back["controller"]["td_s"] > 0
    lateral = {"K": -9.81, "T_s": 0.5, "tau_s": 0.05}
    vm = VehicleModel.from_mapping({"roll": back["model"], "pitch": back["model"],
                                    "altitude": back["model"], "x": lateral, "y": lateral,
                                    "source": "identified"})
    assert vm.roll == out.model


def test_controller_is_the_class_pd_on_the_identified_model(box_runs):
    o = box_runs[2][0]
    w, mag = mrft_point(SoiptdBatch.from_models([o.model]), BETA)
    assert o.controller.kc == pytest.approx(o.controller.kc_n / mag[0])
    assert o.controller.td_s == pytest.approx(o.controller.td_n / w[0])


# --------------------------------------------------------------------------- refusals
@pytest.fixture(scope="module")
def one_run():
    unit = SoiptdBatch.of(1.0, 0.03, 0.4, 0.004)
    y, u, sign, relays = _runs(unit, np.array([120.0]), np.array([0.08]), 0.0, np.zeros(1),
                               3, periods=10.0)
    return y[0], u[0], sign[0], relays[0]


def _refused(match, *args, **kw):
    with pytest.raises(IdentificationError, match=match) as err:
        identify_loop(*args, **kw)
    assert isinstance(err.value, InputError)
    print(f"\nrefused: {err.value}")


def test_refuses_nan(one_run, clf):
    y, u, sign, relay = one_run
    y = y.copy()
    y[500] = np.nan
    _refused("non-finite", y, u, DT, relay, sign=sign, classifier=clf)


def test_refuses_too_short(one_run, clf):
    y, u, sign, relay = one_run
    _refused("too short", y[:1200], u[:1200], DT, relay, sign=sign[:1200], classifier=clf)


def test_refuses_non_periodic(clf):
    rng = np.random.default_rng(0)
    n = 8000
    sign = np.where(np.cumsum(rng.random(n) < 0.01) % 2 == 0, 1, -1).astype(np.int8)
    u = 0.1 * sign
    y = np.cumsum(rng.normal(0.0, 0.01, n))
    _refused("not periodic", y, u, DT, MrftConfig(beta=BETA, h=0.1), sign=sign,
             classifier=clf)


def test_refuses_a_process_outside_the_box(clf):
    """A loop several times faster than the box: no class reproduces its period."""
    unit = SoiptdBatch.of(1.0, 0.004, 0.05, 0.0002)
    y, u, sign, relays = _runs(unit, np.array([50.0]), np.array([0.1]), 0.0, np.zeros(1), 4,
                               periods=40.0)  # the relay's hold-off bounds its period
    _refused("outside the classifier's box", y[0], u[0], DT, relays[0], sign=sign[0],
             classifier=clf)


def test_refuses_a_cycle_shape_no_class_reproduces(one_run, clf):
    """A periodic oscillation whose output carries a 2nd harmonic of 10 % of the amplitude
    (added to the measurement: a shape no SOIPTD under this relay produces)."""
    y, u, sign, relay = one_run
    up = np.nonzero((sign[1:] > 0) & (sign[:-1] < 0))[0]
    period = float(np.mean(np.diff(up[3:]))) * DT
    a = 0.5 * np.ptp(y[up[-2]:up[-1]])
    bent = y + 0.1 * a * np.sin(4 * np.pi * np.arange(y.size) * DT / period)
    _refused("cycle shape", bent, u, DT, relay, sign=sign, classifier=clf)


def test_refuses_another_relay_or_sample_rate(one_run, clf):
    y, u, sign, relay = one_run
    other = MrftConfig(beta=-0.73, h=relay.h, peak_noise_band=relay.peak_noise_band)
    _refused("distinguishing beta", y, u, DT, other, sign=sign, classifier=clf)
    _refused("sample rate", y, u, 0.002, relay, sign=sign, classifier=clf)


def _alternating(clf, monkeypatch, classes=(0, 1), split=False):
    """The network made to call successive inputs alternately ``classes`` (certain), or,
    with ``split``, to give every input the same probability for each of them."""
    real = clf.classify

    def fake(x):
        p = np.zeros((len(x), clf.n_classes))
        if split:
            p[:, list(classes)] = 1.0 / len(classes)
        else:
            p[np.arange(len(x)), np.asarray(classes)[np.arange(len(x)) % len(classes)]] = 1.0
        real(x)  # still validated
        return p

    monkeypatch.setattr(clf, "classify", fake)


def test_refuses_ambiguous_cycles(one_run, clf, monkeypatch):
    """The network undecided between classes that are not near-equivalent (J = inf between
    keys 1 and 0), on every cycle and on their average: the run is refused."""
    y, u, sign, relay = one_run
    _alternating(clf, monkeypatch, (0, 1), split=True)
    _refused("ambiguous classification", y, u, DT, relay, sign=sign, classifier=clf)
    _refused("ambiguous classification", y, u, DT, relay, sign=sign, classifier=clf,
             config=IdentifyConfig(decision="product"))


def test_disagreement_between_near_equivalent_classes_is_not_a_refusal(one_run, clf,
                                                                       monkeypatch):
    """Classes 1 and 4 are near-equivalent (J 1.03 between keys): cycles alternating
    between them agree, and the loop is identified as one of them."""
    y, u, sign, relay = one_run
    assert clf.agree(1, 4)
    _alternating(clf, monkeypatch, (1, 4))
    out = identify_loop(y, u, DT, relay, sign=sign, classifier=clf)
    assert out.provenance.class_index in (1, 4)
    assert out.provenance.agreement == 1.0 and out.provenance.conflict < 1e-3


def test_agreement_rule_on_request(one_run, clf, monkeypatch):
    """``min_agreement`` still refuses on disagreeing successive cycles when asked to."""
    y, u, sign, relay = one_run
    _alternating(clf, monkeypatch, (0, 3))  # J(0, 3) = 1.41 between the keys: disagree
    _refused("successive cycles disagree", y, u, DT, relay, sign=sign, classifier=clf,
             config=IdentifyConfig(min_agreement=0.9))


def test_sign_derived_from_the_relay_output(one_run, clf):
    y, u, sign, relay = one_run
    a = identify_loop(y, u, DT, relay, sign=sign, classifier=clf)
    b = identify_loop(y, u, DT, relay, classifier=clf, config=IdentifyConfig())
    assert b.model == a.model


def test_least_squares_gain_agrees_on_a_clean_run(one_run, clf):
    y, u, sign, relay = one_run
    a = identify_loop(y, u, DT, relay, sign=sign, classifier=clf)
    b = identify_loop(y, u, DT, relay, sign=sign, classifier=clf,
                      config=IdentifyConfig(gain="fit"))
    assert b.provenance.gain_method == "fit"
    assert b.model.K == pytest.approx(a.model.K, rel=0.03)


def test_identify_trace_uses_the_recorded_sign(clf):
    unit = SoiptdBatch.of(80.0, 0.03, 0.4, 0.004)
    relay = MrftConfig(beta=BETA, h=0.1, bias_compensation=True)
    tr = simulate_mrft(unit, relay, DT, 3500, input_bias=0.02)
    out = identify_trace(tr, relay, classifier=clf)
    assert out.provenance.cycles_used >= 2 and out.model.K > 0
