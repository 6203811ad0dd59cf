"""Steady-cycle detection, features, and clear errors on bad input."""

from __future__ import annotations

import numpy as np
import pytest

from dynest.companion.errors import InputError
from dynest.identification.cycles import (
    CycleConfig,
    CycleError,
    detect_steady_cycle,
    network_input,
    remove_drift,
    up_switches,
)
from dynest.identification.processes import SoiptdBatch
from dynest.identification.relay import MrftConfig, simulate_mrft

DT = 0.001
H = 0.1


@pytest.fixture(scope="module")
def run():
    p = SoiptdBatch.of(146.0, 0.03, 0.25, 0.0035)
    return simulate_mrft(p, MrftConfig(beta=-0.73, h=H), DT, 3000)


def test_steady_cycle_found_quickly(run):
    y, s = run.y[0], run.sign[0]
    c = detect_steady_cycle(y, s, DT)
    up = up_switches(s)
    assert (c.start, c.stop) == (up[c.cycles_to_steady - 1], up[c.cycles_to_steady])
    assert c.cycles_to_steady <= 6
    assert c.seconds_to_steady == pytest.approx(c.stop * DT)
    assert c.period_s == pytest.approx(np.diff(up)[-1] * DT, rel=0.01)
    assert c.amplitude == pytest.approx(0.5 * np.ptp(y[up[-2]:up[-1]]), rel=0.02)


def test_features_normalised_resampled_and_front_padded(run):
    y, s, u = run.y[0], run.sign[0], run.u[0]
    c = detect_steady_cycle(y, s, DT)
    cfg = CycleConfig(rate_hz=500.0, length=300)
    x = network_input(y, u, DT, c, H, cfg)
    n = int(round(c.period_s * 500.0))
    assert x.shape == (2, 300)
    assert np.all(x[:, : 300 - n] == 0.0)
    assert x[0, -n:].max() <= 1.0 + 1e-12 and x[0, -n:].min() >= -1.0 - 1e-12
    assert x[0, -n:].max() > 0.95 and x[0, -n:].min() < -0.95
    assert set(np.unique(x[1, -n:])) == {-1.0, 1.0} and x[1, -n] == 1.0


def test_too_long_a_cycle_for_the_network(run):
    c = detect_steady_cycle(run.y[0], run.sign[0], DT)
    with pytest.raises(CycleError, match="more than the network input"):
        network_input(run.y[0], run.u[0], DT, c, H, CycleConfig(length=50))


def test_too_short(run):
    with pytest.raises(CycleError, match="too short") as err:
        detect_steady_cycle(run.y[0, :400], run.sign[0, :400], DT)
    assert isinstance(err.value, InputError)


def test_nan(run):
    y = run.y[0].copy()
    y[1234] = np.nan
    with pytest.raises(CycleError, match="non-finite"):
        detect_steady_cycle(y, run.sign[0], DT)


def test_non_periodic():
    rng = np.random.default_rng(0)
    half = rng.integers(20, 200, size=60)  # random switching: no steady period
    sign = np.concatenate([np.full(n, 1 if i % 2 == 0 else -1) for i, n in enumerate(half)])
    y = np.cumsum(sign) * DT
    with pytest.raises(CycleError, match="not periodic"):
        detect_steady_cycle(y, sign, DT)


def test_saturated(run):
    y = run.y[0]
    clipped = np.clip(y, None, 0.6 * y[1000:].max())
    with pytest.raises(CycleError, match="saturated"):
        detect_steady_cycle(clipped, run.sign[0], DT)


def test_tolerances_change_the_verdict(run):
    loose = detect_steady_cycle(run.y[0], run.sign[0], DT, CycleConfig(steady_cycles=1))
    strict = detect_steady_cycle(run.y[0], run.sign[0], DT, CycleConfig(steady_cycles=5))
    assert strict.cycles_to_steady >= loose.cycles_to_steady + 4


def test_remove_drift_takes_a_ramp_out_of_the_cycle(run):
    """A slow disturbance adds a ramp over the cycle; the corrected cycle's amplitude, centre
    and features are the clean ones, a clean cycle is left (nearly) as it was."""
    y, s, u = run.y[0], run.sign[0], run.u[0]
    c = detect_steady_cycle(y, s, DT)
    drifted = y + 0.5 * c.amplitude * np.arange(y.size) / (c.stop - c.start)
    raw = 0.5 * np.ptp(drifted[c.start:c.stop])
    assert raw > 1.1 * c.amplitude  # the ramp reads as amplitude (and shape)
    yd, cd = remove_drift(drifted, c)
    assert yd.shape == y.shape and (cd.start, cd.stop) == (c.start, c.stop)
    assert cd.amplitude == pytest.approx(c.amplitude, rel=0.02)
    cfg = CycleConfig(per_cycle=True, length=200)
    clean = network_input(y, u, DT, c, H, cfg)
    fixed = network_input(yd, u, DT, cd, H, cfg)
    assert np.sqrt(np.mean((fixed[0] - clean[0]) ** 2)) < 0.02
    assert np.sqrt(np.mean((network_input(drifted, u, DT, c, H, cfg)[0] - clean[0]) ** 2)) > 0.1
    y0, c0 = remove_drift(y, c)
    assert c0.amplitude == pytest.approx(c.amplitude, rel=0.02)
    assert np.array_equal(y0[:c.start], y[:c.start]) and np.array_equal(y0[c.stop:], y[c.stop:])


def test_a_held_stream_widens_the_steadiness_by_its_switch_jitter():
    """An output streamed at 250 Hz and held on the 1 kHz grid: the relay switches up to
    4 ms late, so the cycles' periods sit on the stream's grid and their amplitudes spread
    with them. The manifest's tolerances alone refuse runs the widened ones accept; at the
    grid's rate nothing changes."""
    from dynest.identification.cycles import held_stream_config, stream_rate_hz

    cfg = CycleConfig(steady_cycles=2, period_tolerance=0.08, amplitude_tolerance=0.15,
                      skip_cycles=4)
    assert held_stream_config(cfg, None, 0.17) == cfg
    assert held_stream_config(cfg, 1000.0, 0.17) == cfg
    w = held_stream_config(cfg, 250.0, 0.172)
    q = 2.0 / (250.0 * 0.172)
    assert w.period_tolerance == pytest.approx(0.08 + q)
    assert w.amplitude_tolerance == pytest.approx(0.15 + 2 * q)
    assert stream_rate_hz(np.arange(20) * 4000.0) == pytest.approx(250.0)
    assert stream_rate_hz([0.0, 1.0]) is None
    # cycles as small_1kg's loopback pitch relay made them on its 250 Hz attitude: periods
    # on the stream's 4 ms grid, amplitudes with the square of the period (near a double
    # integrator), measured 168-184 ms
    rng = np.random.default_rng(5)
    periods_ms = rng.choice([168, 172, 176, 180], size=30)
    y, sign = [], []
    for p_ms in periods_ms:
        n = int(p_ms)
        ph = np.arange(n) / n
        y.append((p_ms / 176.0) ** 2 * np.sin(2 * np.pi * ph))
        sign.append(np.where(ph < 0.5, 1.0, -1.0))
    y, sign = np.concatenate(y), np.concatenate(sign)
    y, sign = np.r_[np.zeros(5), y], np.r_[-np.ones(5), sign]
    amp = (periods_ms / 176.0) ** 2
    assert np.max(np.abs(amp[1:] / amp[:-1] - 1)) > cfg.amplitude_tolerance / 2
    with pytest.raises(CycleError):  # the manifest's tolerances: never steady
        detect_steady_cycle(y, sign, 1e-3, CycleConfig(
            steady_cycles=6, period_tolerance=0.02, amplitude_tolerance=0.04, skip_cycles=4))
    wide = held_stream_config(CycleConfig(steady_cycles=6, period_tolerance=0.02,
                                          amplitude_tolerance=0.04, skip_cycles=4),
                              250.0, 0.176)
    st = detect_steady_cycle(y, sign, 1e-3, wide)  # steady within the stream's jitter
    assert st.cycles_to_steady < periods_ms.size
