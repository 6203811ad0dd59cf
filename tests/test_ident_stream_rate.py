"""Output streams slower than the relay's grid (sample-and-hold) and fast propulsion.

The product's relay runs on a 1 kHz grid and holds the newest measurement when the attitude
streams at 250 Hz (``identification.experiment``, "Fixed-rate relay");
:func:`simulate_mrft` with ``output_rate_hz`` does the same, the training data cover 100-1000
Hz and :func:`identify_loop` simulates the class model with the stream's hold.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from dynest.identification.classifier import Classifier, IdentificationError
from dynest.identification.cost import joint_cost
from dynest.identification.identify import identify_loop
from dynest.identification.keyset import sorted_optimal_pd
from dynest.identification.processes import SoiptdBatch, mrft_point
from dynest.identification.relay import MrftConfig, output_sample_ticks, simulate_mrft
from dynest.identification.tuning import TuningConfig

DT = 0.001
# a small quad's attitude loop with a 5 ms propulsion lag (below the authors' 15 ms box)
FAST = {"K": 150.0, "T1": 0.005, "T2": 0.25, "tau": 0.003}


@pytest.fixture(scope="module")
def clf(soiptd_classifier) -> Classifier:
    """The shipped SOIPTD classifier; skipped until it is the one retrained for this box and
    these streams (``dynest train --kind soiptd --into-package``)."""
    c = soiptd_classifier
    if c.box.T1_s[0] > 0.005 or c.output_rate_range_hz[0] > 200.0:
        pytest.skip("the shipped soiptd classifier predates the 3 ms box / held streams")
    return c


def _run(clf: Classifier, p: dict, rate: float | None, seed: int, h: float = 0.05,
         noise: float = 0.01, bias_h: float = 0.2, periods: float = 16.0):
    """One MRFT run on ``p`` with the classifier's relay, the output at ``rate`` (Hz) held
    onto the grid; noise 2 sigma = ``noise`` of the describing-function amplitude."""
    proc = SoiptdBatch.of(p["K"], p["T1"], p["T2"], p["tau"])
    w0, mag = mrft_point(proc, clf.beta)
    a0 = 4 * h * float(mag[0]) / math.pi
    relay = replace(clf.relay, beta=clf.beta, h=h, peak_noise_band=clf.peak_band_fraction * a0)
    n = int(math.ceil(periods * (2 * math.pi / float(w0[0]) + 0.01) / DT))
    tr = simulate_mrft(proc, relay, DT, n, input_bias=bias_h * h, noise_std=noise / 2 * a0,
                       rng=np.random.default_rng(seed), output_rate_hz=rate)
    return tr, relay


def _j(model, p: dict, beta: float) -> float:
    tun = TuningConfig(beta_distinguishing=beta)
    a = SoiptdBatch.from_models([model])
    b = SoiptdBatch.of(p["K"], p["T1"], p["T2"], p["tau"])
    return float(joint_cost(a, sorted_optimal_pd(a, tun), b, sorted_optimal_pd(b, tun), tun)[0])


def _gain_error(model, p: dict, period_s: float) -> float:
    w = 2 * math.pi / period_s
    g_id = abs(SoiptdBatch.from_models([model]).frequency_response([w])[0, 0])
    g = abs(SoiptdBatch.of(p["K"], p["T1"], p["T2"], p["tau"]).frequency_response([w])[0, 0])
    return g_id / g - 1


def test_sample_ticks_cover_the_record():
    assert output_sample_ticks(20, DT, 250.0).tolist() == [0, 4, 8, 12, 16, 20]
    assert output_sample_ticks(5, DT, 1000.0).tolist() == [0, 1, 2, 3, 4]
    t = output_sample_ticks(1000, DT, 120.0, phase=0.5)
    assert t[0] == 4 and t[-1] >= 999 and np.all(np.diff(t) >= 8) and np.all(np.diff(t) <= 9)
    with pytest.raises(ValueError):
        output_sample_ticks(10, DT, 2000.0)


def test_grid_rate_stream_is_the_plain_simulation_and_a_slow_one_is_held():
    proc = SoiptdBatch.of([150.0, 60.0], [0.005, 0.05], [0.25, 0.8], [0.003, 0.008])
    relay = MrftConfig(beta=-0.8, h=0.1, holdoff_s=0.01, peak_confirm_samples=3,
                       bias_compensation=True, peak_noise_band=5e-4)
    a = simulate_mrft(proc, relay, DT, 1500, input_bias=0.02)
    b = simulate_mrft(proc, relay, DT, 1500, input_bias=0.02, output_rate_hz=1000.0 - 1e-7)
    np.testing.assert_array_equal(a.y, b.y)  # the held path at the grid rate is exact
    np.testing.assert_array_equal(a.u, b.u)
    c = simulate_mrft(proc, relay, DT, 1500, input_bias=0.02, output_rate_hz=250.0)
    # ticks 4m+1 .. 4m+4 all carry the measurement taken at tick 4m+4
    y = c.y[0, 1:1497].reshape(-1, 4)
    assert np.all(y == y[:, :1])
    assert not np.all(a.y[0, 1:1497].reshape(-1, 4) == a.y[0, 1:1497].reshape(-1, 4)[:, :1])
    # the hold is lag: the relay oscillates slower and wider than at 1 kHz
    from dynest.identification.cycles import up_switches

    def period(tr, i):
        return float(np.mean(np.diff(up_switches(tr.sign[i]))[-4:])) * DT

    assert period(c, 0) > 1.1 * period(a, 0)


def test_five_ms_propulsion_is_identified_at_1khz(clf):
    assert clf.box.T1_s[0] <= 0.005
    tr, relay = _run(clf, FAST, None, seed=3)
    out = identify_loop(tr.y[0], tr.u[0], DT, relay, sign=tr.sign[0], classifier=clf)
    j = _j(out.model, FAST, clf.beta)
    err = _gain_error(out.model, FAST, out.provenance.period_s)
    print(f"\n1 kHz: class {out.provenance.class_index}, J {j:.4f}, |G(jW0)| {err:+.2%}, "
          f"model {out.model}")
    assert j <= 1.10
    assert abs(err) < 0.05


@pytest.mark.parametrize("rate", [250.0, 200.0])
def test_held_attitude_stream_identifies_as_well_as_1khz(clf, rate):
    tr, relay = _run(clf, FAST, rate, seed=4)
    out = identify_loop(tr.y[0], tr.u[0], DT, relay, sign=tr.sign[0], classifier=clf,
                        output_rate_hz=rate)
    j = _j(out.model, FAST, clf.beta)
    err = _gain_error(out.model, FAST, out.provenance.period_s)
    # the same record identified as if every tick had a fresh sample (provenance only: the
    # time scale then absorbs the hold's lag, or the shape check refuses it)
    try:
        naive = identify_loop(tr.y[0], tr.u[0], DT, relay, sign=tr.sign[0], classifier=clf)
        naive_j = f"J {_j(naive.model, FAST, clf.beta):.4f}"
    except IdentificationError as exc:
        naive_j = f"refused ({exc})"
    print(f"\n{rate:g} Hz: class {out.provenance.class_index}, J {j:.4f}, |G(jW0)| {err:+.2%}, "
          f"noise {out.provenance.noise:.3f}; no hold simulated: {naive_j}")
    assert j <= 1.10
    assert abs(err) < 0.05
    assert out.provenance.noise < 0.03  # 2 sigma = 1 % of the amplitude, as simulated


def test_stream_rates_outside_the_training_are_refused(clf):
    tr, relay = _run(clf, FAST, 250.0, seed=5, periods=12.0)
    lo = clf.output_rate_range_hz[0]
    with pytest.raises(IdentificationError, match="below the classifier's trained"):
        identify_loop(tr.y[0], tr.u[0], DT, relay, sign=tr.sign[0], classifier=clf,
                      output_rate_hz=0.5 * lo)
    with pytest.raises(IdentificationError, match="faster than the relay's grid"):
        identify_loop(tr.y[0], tr.u[0], DT, relay, sign=tr.sign[0], classifier=clf,
                      output_rate_hz=2000.0)
    with pytest.raises(IdentificationError, match="finite"):
        identify_loop(tr.y[0], tr.u[0], DT, relay, sign=tr.sign[0], classifier=clf,
                      output_rate_hz=float("nan"))


def test_training_relay_oscillates_fast_propulsion_near_its_mrft_period():
    """A 3 ms propulsion lag (T_drag 0.5 s, tau 2 ms; harmonic-balance period 31.5 ms): the
    training relay (10 ms hold-off, 3-sample peak confirmation) oscillates within 25 % of the
    MRFT period (measured 1.22); flight code's 20 ms / 5 samples lengthen it more (1.36)."""
    from dynest.identification.cycles import up_switches
    from dynest.tools.train.data import DataConfig

    unit = SoiptdBatch.of(1.0, 0.003, 0.5, 0.002)
    w0, mag = mrft_point(unit, -0.8)
    proc = SoiptdBatch.of(math.pi / (4 * float(mag[0])), 0.003, 0.5, 0.002)  # amplitude ~1
    ratios = []
    for relay in (DataConfig().relay, MrftConfig(bias_compensation=True)):
        cfg = replace(relay, beta=-0.8, h=1.0, peak_noise_band=0.1)
        tr = simulate_mrft(proc, cfg, DT, 3000, noise_std=0.005, rng=np.random.default_rng(0))
        ratios.append(float(np.mean(np.diff(up_switches(tr.sign[0]))[-6:])) * DT
                      * float(w0[0]) / (2 * math.pi))
    print(f"\nperiod / harmonic balance: training relay {ratios[0]:.2f}, 20 ms / 5: "
          f"{ratios[1]:.2f}")
    assert ratios[0] < 1.25 and ratios[1] > 1.3 and ratios[1] - ratios[0] > 0.1


def test_held_stream_noise_estimate_reads_the_noise_not_the_oscillation(soiptd_classifier):
    """At 250 Hz a 150 ms cycle has 37 measurements: the held-stream estimate (local cubic
    fit of the distinct measurements) reads the simulated noise, second differences of the
    record would read the oscillation."""
    from dynest.identification import identify as ident

    clf = soiptd_classifier
    p = {"K": 150.0, "T1": 0.02, "T2": 0.3, "tau": 0.004}  # inside every shipped box
    for noise in (0.0, 0.02):
        tr, _ = _run(clf, p, 250.0, seed=1, noise=noise, periods=20.0)
        cyc = ident.steady_cycle_run(tr.y[0], tr.sign[0], DT, clf, 12)
        amp = float(np.mean([c.amplitude for c in cyc]))
        seg = tr.y[0][cyc[0].start:cyc[-1].stop]
        proc = SoiptdBatch.of(p["K"], p["T1"], p["T2"], p["tau"])
        a0 = 4 * 0.05 * float(mrft_point(proc, clf.beta)[1][0]) / math.pi
        truth = noise * a0 / amp
        est = ident._noise_held(seg, amp)
        print(f"\n2 sigma / amplitude: simulated {truth:.4f}, estimated {est:.4f}")
        assert est == pytest.approx(truth, abs=0.004)
