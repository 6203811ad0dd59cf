"""MRFT relay: switching thresholds, no chatter, harmonic balance, bias, limits."""

from __future__ import annotations

import numpy as np
import pytest

from dynest.companion.config import from_mapping
from dynest.identification.cycles import up_switches
from dynest.identification.processes import SoiptdBatch, mrft_point
from dynest.identification.relay import Mrft, MrftConfig, simulate_mrft

DT = 0.001
BETA = -0.73


def test_switches_at_the_mrft_thresholds():
    """Given a sine error, the relay switches at e = |beta| e_max after the max, e = beta..."""
    relay = Mrft(MrftConfig(beta=BETA, h=0.1, holdoff_s=0.0), DT)
    t = np.arange(2000) * DT
    e = np.sin(2 * np.pi * t)
    u = np.array([relay.step(v) for v in e])
    first, second = relay.events[0], relay.events[1]
    # +h -> -h: first sample after the peak with e <= -beta * e_max = 0.73
    k1 = next(k for k in range(250, 2000) if e[k] <= -BETA * 1.0)
    assert (first.index, first.to_sign) == (k1, -1)
    assert first.extremum == pytest.approx(1.0)
    # -h -> +h: first sample after the minimum with e >= b1 = -beta * e_min = -0.73
    k2 = next(k for k in range(750, 2000) if e[k] >= -BETA * -1.0)
    assert (second.index, second.to_sign) == (k2, +1)
    assert u[0] == 0.1 and u[k1] == -0.1 and u[k2] == 0.1


def test_positive_beta_switches_after_the_zero_crossing():
    relay = Mrft(MrftConfig(beta=0.5, h=1.0), DT)
    e = np.sin(2 * np.pi * np.arange(1000) * DT)
    for v in e:
        relay.step(v)
    k = relay.events[0].index
    assert e[k] <= -0.5 < e[k - 1]


def test_noisy_error_chatters_without_guards_but_not_with_them():
    """Given beta < 0 and a noisy error, a relay that takes any 1-sample extremum chatters."""
    rng = np.random.default_rng(7)
    e = np.sin(2 * np.pi * np.arange(3000) * DT) + 0.01 * rng.standard_normal(3000)
    naive = Mrft(MrftConfig(beta=BETA, peak_confirm_samples=1, holdoff_s=0.0), DT)
    guarded = Mrft(MrftConfig(beta=BETA, peak_confirm_samples=5, peak_noise_band=0.05), DT)
    for v in e:
        naive.step(v)
        guarded.step(v)
    assert len(guarded.events) == 6  # two per period of the error, 3 periods
    assert len(naive.events) > 20


def _attitude():
    return SoiptdBatch.of(146.0, 0.03, 0.25, 0.0035)


def test_no_chatter_with_noisy_output():
    p = _attitude()
    quiet = simulate_mrft(p, MrftConfig(beta=BETA, h=0.05), DT, 4000)
    a = 0.5 * np.ptp(quiet.y[0, 2000:])
    sd = 0.02 * a
    cfg = MrftConfig(beta=BETA, h=0.05, peak_noise_band=4 * sd)
    tr = simulate_mrft(p, cfg, DT, 4000, noise_std=sd, rng=np.random.default_rng(3))
    s = tr.sign[0]
    switches = np.nonzero(np.diff(s) != 0)[0]
    halves = np.diff(switches) * DT
    assert halves.min() > 0.3 * np.median(halves)  # no short (chattering) half-cycles
    up_q, up_n = up_switches(quiet.sign[0]), up_switches(s)
    period_q = np.median(np.diff(up_q)) * DT
    # noise makes threshold crossings come early: a little phase lead, a shorter period
    assert np.median(np.diff(up_n)) * DT == pytest.approx(period_q, rel=0.10)


# T1, T2, tau, and how far the describing function may be off (rel.): well filtered ones
# agree closely, near-double-integrators (small T1, tau) carry strong harmonics.
CASES = [
    ((0.3, 0.2, 0.1), 0.03, 0.05),
    ((0.1, 1.0, 0.0123), 0.08, 0.2),
    ((0.03, 0.25, 0.0037), 0.10, 0.25),
    ((0.05, 0.5, 0.025), 0.06, 0.15),
]


def test_oscillation_matches_harmonic_balance():
    t1, t2, tau = np.array([c[0] for c in CASES]).T
    p = SoiptdBatch.of(10.0, t1, t2, tau)
    h = 0.1
    tr = simulate_mrft(p, MrftConfig(beta=BETA, h=h), DT, 10000)
    w0, mag = mrft_point(p, BETA)
    for i, (_, w_tol, a_tol) in enumerate(CASES):
        up = up_switches(tr.sign[i])
        w_sim = 2 * np.pi / (np.diff(up)[-1] * DT)
        seg = tr.y[i, up[-2]:up[-1]]
        a_sim = 0.5 * np.ptp(seg)
        a_df = 4 * h * mag[i] / np.pi  # |G(jW)| = pi a0 / (4 h)
        assert abs(w_sim / w0[i] - 1) < w_tol, (i, w_sim, w0[i])
        assert abs(a_sim / a_df - 1) < a_tol, (i, a_sim, a_df)


@pytest.mark.parametrize("compensate", [False, True])
def test_bias_estimated_from_duty_cycle(compensate):
    h = 0.1
    bias = 0.3 * h
    cfg = MrftConfig(beta=BETA, h=h, bias_compensation=compensate)
    tr = simulate_mrft(_attitude(), cfg, DT, 6000, input_bias=bias)
    assert tr.bias_estimate[0] == pytest.approx(bias, abs=0.02 * h)
    s = tr.sign[0, 3000:]
    duty = np.mean(s > 0)
    if compensate:
        assert duty == pytest.approx(0.5, abs=0.02)
        np.testing.assert_allclose(tr.u[0, -1] - h * s[-1], -bias, atol=0.02 * h)
    else:
        assert duty == pytest.approx(0.5 - bias / (2 * h), abs=0.02)


def test_output_clamp_and_envelope_abort():
    quiet = simulate_mrft(_attitude(), MrftConfig(beta=BETA, h=0.1), DT, 3000)
    envelope = 0.5 * np.max(np.abs(quiet.y))
    cfg = MrftConfig(beta=BETA, h=0.1, output_limit=0.08, error_envelope=envelope)
    tr = simulate_mrft(_attitude(), cfg, DT, 3000)
    assert np.max(np.abs(tr.u)) <= 0.08
    assert tr.abort_reasons == ["error_envelope"]
    relay = Mrft(MrftConfig(), DT)
    relay.step(0.1)
    assert relay.step(float("nan")) == 0.0 and relay.abort_reason == "non_finite_error"
    assert relay.step(0.0) == 0.0  # an abort is sticky


def test_config_is_buildable_from_a_mapping():
    cfg = from_mapping(MrftConfig, {"beta": -0.6, "h": 0.2, "peak_confirm_samples": 10})
    assert cfg.peak_confirm_samples == 10
    with pytest.raises(ValueError):
        MrftConfig(beta=1.2)


@pytest.mark.parametrize("rate", [None, 250.0])
def test_input_disturbance_adds_to_the_plant_input(rate):
    """A constant ``input_disturbance`` is the ``input_bias`` path exactly (grid-rate and
    held output streams); a time-varying one moves the cycles; a wrong shape is refused."""
    h, n = 0.1, 3000
    cfg = MrftConfig(beta=BETA, h=h, bias_compensation=True)
    p = SoiptdBatch.of([100.0, 120.0], 0.03, 0.3, 0.002)
    ref = simulate_mrft(p, cfg, DT, n, input_bias=0.2 * h, output_rate_hz=rate)
    const = simulate_mrft(p, cfg, DT, n, input_disturbance=np.full((2, n), 0.2 * h),
                          output_rate_hz=rate)
    np.testing.assert_array_equal(ref.y, const.y)
    np.testing.assert_array_equal(ref.u, const.u)
    wave = 0.3 * h * np.sin(np.arange(n) * DT * 2 * np.pi / 0.4)
    moved = simulate_mrft(p, cfg, DT, n, input_bias=0.2 * h,
                          input_disturbance=np.tile(wave, (2, 1)), output_rate_hz=rate)
    assert np.max(np.abs(moved.y - ref.y)) > 0.01 * np.ptp(ref.y)
    with pytest.raises(ValueError, match="input_disturbance must have shape"):
        simulate_mrft(p, cfg, DT, n, input_disturbance=np.zeros((1, n)))
