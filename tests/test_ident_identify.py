"""The decision rule of :func:`identify_loop`: most probable class over every steady cycle,
refusal only on truly ambiguous evidence, fit checks with a fallback candidate, refusals of
runs no class of the box can explain."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dynest.companion.errors import InputError
from dynest.identification import identify as ident
from dynest.identification.classifier import Classifier, IdentificationError
from dynest.identification.cost import joint_cost
from dynest.identification.cycles import coherent_average
from dynest.identification.identify import IdentifyConfig, identify_loop
from dynest.identification.keyset import sorted_optimal_pd
from dynest.identification.processes import SoiptdBatch, mrft_point
from dynest.identification.relay import MrftConfig, simulate_mrft
from dynest.identification.tuning import TuningConfig

DT = 0.001
BETA = -0.8
BAND = 0.1  # relay peak band, fraction of the amplitude (as in training and the bench)


@pytest.fixture(scope="module")
def clf(soiptd_classifier) -> Classifier:
    return soiptd_classifier


def _run(t1, t2, tau, gain, h, bias_h, noise, seed, periods=14.0):
    """One MRFT run as the bench makes it: normalised units (describing-function amplitude
    1, h = 1), scaled to physical units; noise 2 sigma = ``noise`` of the amplitude."""
    unit = SoiptdBatch.of(1.0, t1, t2, tau)
    w0, mag = mrft_point(unit, BETA)
    k_n = float(np.pi / (4.0 * mag[0]))
    n = int(math.ceil(periods * 2 * np.pi / float(w0[0]) / DT))
    tr = simulate_mrft(SoiptdBatch.of(k_n, t1, t2, tau),
                       MrftConfig(beta=BETA, h=1.0, bias_compensation=True,
                                  peak_noise_band=BAND), DT, n, input_bias=bias_h,
                       noise_std=noise / 2.0, rng=np.random.default_rng(seed))
    scale = gain * h / k_n
    relay = MrftConfig(beta=BETA, h=h, bias_compensation=True, peak_noise_band=BAND * scale)
    return tr.y[0] * scale, tr.u[0] * h, tr.sign[0], relay


def _j(model, t1, t2, tau, gain) -> float:
    tun = TuningConfig(beta_distinguishing=BETA)
    a = SoiptdBatch.from_models([model])
    b = SoiptdBatch.of(gain, t1, t2, tau)
    return float(joint_cost(a, sorted_optimal_pd(a, tun), b, sorted_optimal_pd(b, tun), tun)[0])


def _refused(match, *args, **kw) -> str:
    with pytest.raises(IdentificationError, match=match) as err:
        identify_loop(*args, **kw)
    assert isinstance(err.value, InputError)
    return str(err.value)


# ------------------------------------------------------------------ in-box runs identified
# A box process (bench seed 0, index 109) whose noisy cycles the network calls 3, 3, 0, 3, 5,
# ... one by one: the former rule (product of 6 cycles, half of the successive pairs agreeing)
# refused it; class 0 (J 1.01) is the only key within J <= 1.10 of it.
PROCESS = (0.2236, 0.5291, 0.001794)  # T_prop, T_drag, tau (s)
OLD_RULE = IdentifyConfig(min_agreement=0.5, max_cycles=6, decision="product")


def test_run_with_disagreeing_cycles_is_identified_near_optimally(clf):
    t1, t2, tau = PROCESS
    y, u, sign, relay = _run(t1, t2, tau, gain=60.0, h=0.07, bias_h=0.3, noise=0.02, seed=1)
    _refused("successive cycles disagree", y, u, DT, relay, sign=sign, classifier=clf,
             config=OLD_RULE)
    out = identify_loop(y, u, DT, relay, sign=sign, classifier=clf)
    p = out.provenance
    j = _j(out.model, t1, t2, tau, 60.0)
    print(f"\nclasses per cycle {p.cycle_classes}, agreement {p.agreement:.2f}, conflict "
          f"{p.conflict:.3f}, class {p.class_index}, J {j:.4f}, wall {p.wall_s:.2f} s")
    assert p.agreement < 0.5 and p.cycles_used >= 6
    assert p.class_index == 0 and p.conflict < IdentifyConfig().max_conflict
    assert j <= 1.10


# ------------------------------------------------------------------ drift (a gust)
def test_a_slow_drift_is_taken_out_of_the_cycles(clf):
    """A slow output drift (a gust moving the vehicle: two amplitudes over twenty cycles)
    reads as cycle shape: without the drift removal the fit check refuses the run (or the
    shape misfit grows), with it the run is identified as the clean one is."""
    t1, t2, tau = 0.03, 0.25, 0.0035
    y, u, sign, relay = _run(t1, t2, tau, gain=146.0, h=0.1, bias_h=0.2, noise=0.02, seed=2)
    clean = identify_loop(y, u, DT, relay, sign=sign, classifier=clf)
    amp = clean.provenance.amplitude
    period = clean.provenance.period_s
    t = np.arange(y.size) * DT
    drifted = y + 2.0 * amp * np.sin(2 * np.pi * t / (20 * period))
    off = IdentifyConfig(remove_drift=False)
    try:
        raw = identify_loop(drifted, u, DT, relay, sign=sign, classifier=clf, config=off)
    except IdentificationError as exc:
        assert "shape" in str(exc)
    else:
        assert raw.provenance.shape_rms > clean.provenance.shape_rms + 0.03
    out = identify_loop(drifted, u, DT, relay, sign=sign, classifier=clf)
    assert out.provenance.class_index == clean.provenance.class_index
    assert out.provenance.shape_rms < clean.provenance.shape_rms + 0.01
    assert _j(out.model, t1, t2, tau, 146.0) <= 1.10
    assert out.model.K / out.model.T_drag_s == pytest.approx(
        clean.model.K / clean.model.T_drag_s, rel=0.05)


def test_drift_settings_are_checked():
    with pytest.raises(ValueError, match="drift_samples"):
        IdentifyConfig(drift_samples=-1)


# ------------------------------------------------------------------ fallback candidates
def test_next_candidate_is_fitted_when_the_first_fails_the_checks(clf, monkeypatch):
    """The most probable class failing the period / shape checks: the next candidate is
    fitted, identified, and both appear in the provenance."""
    t1, t2, tau = 0.03, 0.4, 0.004
    y, u, sign, relay = _run(t1, t2, tau, gain=120.0, h=0.08, bias_h=0.0, noise=0.0, seed=1)
    first = identify_loop(y, u, DT, relay, sign=sign, classifier=clf).provenance.class_index
    real = ident._fit_class

    def failing_first(clf_, c, *args):
        if c == first:
            raise IdentificationError(f"class {c} does not reproduce the measured cycle shape")
        return real(clf_, c, *args)

    monkeypatch.setattr(ident, "_fit_class", failing_first)
    cfg = IdentifyConfig(fallback_probability=0.0)  # a clean run: the others are improbable
    out = identify_loop(y, u, DT, relay, sign=sign, classifier=clf, config=cfg)
    assert out.provenance.class_index != first
    assert out.provenance.candidates == (first, out.provenance.class_index)
    # without a fallback the refusal is the first candidate's reason
    _refused(f"class {first} does not reproduce", y, u, DT, relay, sign=sign, classifier=clf,
             config=IdentifyConfig(fallback_classes=0))


def test_refusal_names_every_candidate_when_none_fits(clf, monkeypatch):
    t1, t2, tau = 0.03, 0.4, 0.004
    y, u, sign, relay = _run(t1, t2, tau, gain=120.0, h=0.08, bias_h=0.0, noise=0.0, seed=1)

    def never(clf_, c, *args):
        raise IdentificationError(f"class {c} cannot reproduce the measured period")

    monkeypatch.setattr(ident, "_fit_class", never)
    msg = _refused("no candidate class reproduces the measured cycles", y, u, DT, relay,
                   sign=sign, classifier=clf, config=IdentifyConfig(fallback_probability=0.0))
    assert msg.count("cannot reproduce the measured period") == 3  # first + 2 fallbacks


# ------------------------------------------------------------------ genuinely bad runs
def test_a_loop_far_slower_than_the_box_is_refused(clf):
    """Time constants 3x the box's largest: no class reproduces its period."""
    y, u, sign, relay = _run(0.9, 6.0, 0.075, gain=50.0, h=0.1, bias_h=0.0, noise=0.0, seed=2,
                             periods=9.0)
    msg = _refused("outside the classifier's box|cannot reproduce the measured period", y, u,
                   DT, relay, sign=sign, classifier=clf)
    assert "slower" in msg or "box" in msg


def test_pure_noise_is_refused(clf):
    """White noise as the process output, the relay's output derived from it: whatever the
    switching, it is not a steady oscillation."""
    rng = np.random.default_rng(7)
    n = 12000
    y = rng.normal(0.0, 1.0, n)
    relay = MrftConfig(beta=BETA, h=0.1)
    u = np.where(np.sign(-y) >= 0, relay.h, -relay.h)
    _refused("not periodic|too short|saturated|cycle", y, u, DT, relay, classifier=clf)


def test_output_noise_far_above_training_is_refused(clf):
    """2 sigma = 30 % of the amplitude (training: up to 2 %): the cycles are not steady or
    their shape is not reproduced; never identified."""
    t1, t2, tau = 0.05, 0.6, 0.005
    y, u, sign, relay = _run(t1, t2, tau, gain=100.0, h=0.08, bias_h=0.0, noise=0.0, seed=4)
    a = 0.5 * np.ptp(y[len(y) // 2:])
    noisy = y + np.random.default_rng(5).normal(0.0, 0.15 * a, y.size)
    _refused("output noise too high", noisy, u, DT, relay,
             sign=sign, classifier=clf)


def test_bad_settings_are_rejected():
    for kw in ({"max_conflict": 0.0}, {"fallback_classes": -1}, {"noise_factor": 0.0},
               {"fallback_probability": 1.5}):
        with pytest.raises(ValueError):
            IdentifyConfig(**kw)


def test_coherent_average_cuts_noise_and_keeps_the_relay_two_level():
    rng = np.random.default_rng(0)
    n, length = 9, 200
    t = np.arange(length) / length
    clean = -np.cos(2 * np.pi * t)  # spans [-1, 1]
    x = np.empty((n, 2, length))
    x[:, 0] = clean + rng.normal(0.0, 0.05, (n, length))
    switch = 100 + rng.integers(-2, 3, n)  # the mid-cycle switch jitters by a few samples
    x[:, 1] = np.where(np.arange(length)[None] < switch[:, None], 1.1, -0.9)
    avg = coherent_average(x)
    assert avg[0].max() == pytest.approx(1.0) and avg[0].min() == pytest.approx(-1.0)
    one = float(np.sqrt(np.mean((x[0, 0] - clean) ** 2)))
    mean = float(np.sqrt(np.mean((avg[0] - clean) ** 2)))
    assert mean < 0.6 * one  # ~ 1/3 but for the renormalisation by the noisy extremes
    assert set(np.round(avg[1], 9)) == {1.1, -0.9}
    assert 97 <= int(np.sum(avg[1] > 0)) <= 103
    with pytest.raises(InputError, match="shape"):
        coherent_average(x[:, :1])


def test_a_disturbance_that_varies_from_cycle_to_cycle_is_judged_on_the_mean_cycle(clf):
    """The shape check is on the cycles' mean (what the class was chosen on): a distortion
    that changes from cycle to cycle (here a second harmonic of each cycle, of alternating
    sign, which leaves the peaks and the switches where they were) is off the class in
    every cycle alone but averages out of their mean: the run is identified as the clean
    one is. The median of the single cycles' misfit refused it."""
    t1, t2, tau = 0.03, 0.25, 0.0035
    y, u, sign, relay = _run(t1, t2, tau, gain=146.0, h=0.1, bias_h=0.2, noise=0.02, seed=2,
                             periods=24.0)
    clean = identify_loop(y, u, DT, relay, sign=sign, classifier=clf)
    amp = clean.provenance.amplitude
    ups = np.nonzero((sign[:-1] < 0) & (sign[1:] > 0))[0] + 1
    bent = y.copy()
    for c, (a, b) in enumerate(zip(ups[:-1], ups[1:], strict=True)):
        theta = 2 * np.pi * np.arange(b - a) / (b - a)
        bent[a:b] += (-1) ** c * 0.1 * amp * np.sin(2 * theta)  # 0.117 RMS per cycle
    out = identify_loop(bent, u, DT, relay, sign=sign, classifier=clf)
    p = out.provenance
    assert p.shape_rms <= IdentifyConfig().shape_tolerance
    assert p.class_index == clean.provenance.class_index
    assert _j(out.model, t1, t2, tau, 146.0) <= 1.10

