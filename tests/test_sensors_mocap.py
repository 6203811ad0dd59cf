"""Motion capture: rate on the simulated clock, exact latency, sub-mm noise, dropouts."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from dynest.companion.config import from_mapping, to_mapping
from dynest.tools.sim.quat import quat_angle_between, quat_from_euler
from dynest.tools.sim.samples import VehicleTruth
from dynest.tools.sim.sensors import Mocap, MocapConfig

ZERO3 = (0.0, 0.0, 0.0)
NOISELESS = MocapConfig(noise_std_m=0.0, attitude_noise_std_rad=0.0)
VEL = (1.5, -0.5, 0.25)  # m/s
YAW_RATE = 0.8  # rad/s


def truth(t_us: int) -> VehicleTruth:
    t = t_us * 1e-6
    return VehicleTruth(
        t_us,
        (VEL[0] * t, VEL[1] * t, -1.0 + VEL[2] * t),
        VEL,
        ZERO3,
        quat_from_euler(0.1, -0.05, YAW_RATE * t),
        (0.0, 0.0, YAW_RATE),
        ZERO3,
        (0.0, 0.0, -9.81),
        (500.0,) * 4,
        (0.5,) * 4,
        16.0,
        8.0,
        ZERO3,
    )


def run(cfg: MocapConfig, seconds: float, seed: int = 0, tick_us: int = 1000, t0_us: int = 0):
    mocap = Mocap(cfg, np.random.default_rng(seed))
    out = []
    for k in range(int(seconds * 1e6 / tick_us) + 1):
        t = t0_us + k * tick_us
        s = mocap.update(truth(t))
        if s is not None:
            assert s.t_us <= t < s.t_us + tick_us  # delivered at the first tick after due
            out.append(s)
    return mocap, out


@pytest.mark.parametrize(("rate", "latency"), [(300.0, 0.004), (10.0, 0.004), (120.0, 0.0123)])
def test_rate_and_latency_are_exact(rate, latency):
    cfg = dataclasses.replace(MocapConfig(), rate_hz=rate, latency_s=latency)
    _, out = run(cfg, 2.0)
    tm = np.array([s.t_measured_us for s in out])
    # every instant k * 1e6 / rate (rounded to us) with a delivery time inside the run
    n_expected = int(math.floor((2e6 - round(latency * 1e6)) * rate / 1e6)) + 1
    assert len(out) == n_expected
    np.testing.assert_array_equal(tm, np.round(np.arange(len(out)) * 1e6 / rate).astype(int))
    assert {s.t_us - s.t_measured_us for s in out} == {round(latency * 1e6)}
    period = np.diff(tm)
    assert abs(period.mean() - 1e6 / rate) < 1.0 and np.ptp(period) <= 1


def test_pose_is_truth_at_the_measurement_instant():
    _, out = run(NOISELESS, 0.5)
    for s in out:
        want = truth(s.t_measured_us)
        assert s.pos_ned_m == pytest.approx(want.pos_ned_m, abs=1e-9)
        assert quat_angle_between(s.q_ned_from_body, want.q_ned_from_body) < 1e-6


def test_noise_is_sub_millimetre_with_configured_std():
    cfg = MocapConfig()
    _, out = run(cfg, 10.0, seed=4)
    err = np.array([np.subtract(s.pos_ned_m, truth(s.t_measured_us).pos_ned_m) for s in out])
    assert len(err) > 2900
    np.testing.assert_allclose(err.std(axis=0), cfg.noise_std_m, rtol=0.08)
    assert np.abs(err.mean(axis=0)).max() < 4 * cfg.noise_std_m / math.sqrt(len(err))
    assert err.std(axis=0).max() < 1e-3
    ang = np.array(
        [quat_angle_between(s.q_ned_from_body, truth(s.t_measured_us).q_ned_from_body) for s in out]
    )
    # |rotation vector| of 3 iid N(0, s^2) components: RMS = sqrt(3) s
    assert np.sqrt(np.mean(ang**2)) == pytest.approx(
        math.sqrt(3) * cfg.attitude_noise_std_rad, rel=0.08
    )


def test_down_sampling_to_10hz():
    cfg = dataclasses.replace(NOISELESS, rate_hz=10.0)
    _, out = run(cfg, 3.0)
    assert [s.t_measured_us for s in out] == [100_000 * k for k in range(30)]


def test_schedule_is_on_the_simulated_clock_not_the_first_tick():
    cfg = dataclasses.replace(NOISELESS, rate_hz=300.0, phase_s=0.001)
    _, out = run(cfg, 0.1, t0_us=5_000_000 + 500)
    tm = [s.t_measured_us for s in out]
    for t in tm:  # instants are 1 ms + round(k * 1e6 / 300) us since boot
        k = round((t - 1000) * 300 / 1e6)
        assert t == 1000 + round(k * 1e6 / 300)
    assert tm[0] >= 5_000_500 and len(tm) >= 29


def test_dropouts():
    cfg = dataclasses.replace(NOISELESS, dropout_probability=0.2)
    mocap, out = run(cfg, 10.0, seed=2)
    total = len(out) + mocap.dropped
    assert total == pytest.approx(3000, abs=2)
    assert mocap.dropped / total == pytest.approx(0.2, abs=0.03)


def test_disabled_returns_none():
    _, out = run(dataclasses.replace(MocapConfig(), enabled=False), 0.2)
    assert out == []


def test_coarse_ticks_return_newest_and_count_superseded():
    cfg = dataclasses.replace(NOISELESS, rate_hz=300.0)
    mocap, out = run(cfg, 0.5, tick_us=10_000)  # 100 Hz calls, 300 Hz mocap
    assert mocap.superseded > 0 and len(out) > 0
    for s in out:
        assert s.pos_ned_m == pytest.approx(truth(s.t_measured_us).pos_ned_m, abs=1e-9)


def test_seeded_determinism():
    _, a = run(MocapConfig(), 0.3, seed=9)
    _, b = run(MocapConfig(), 0.3, seed=9)
    assert a == b


def test_config_round_trip_and_validation():
    cfg = from_mapping(MocapConfig, {"rate_hz": 10, "latency_s": 0.02}, "sim.mocap")
    assert from_mapping(MocapConfig, to_mapping(cfg)) == cfg
    for kwargs, fragment in (
        ({"rate_hz": 0.0}, "mocap.rate_hz"),
        ({"latency_s": -1e-3}, "mocap.latency_s"),
        ({"noise_std_m": -1.0}, "mocap.noise_std_m"),
        ({"dropout_probability": 1.0}, "mocap.dropout_probability"),
        ({"phase_s": 0.5}, "mocap.phase_s"),
    ):
        with pytest.raises(ValueError, match=fragment.replace(".", r"\.")):
            MocapConfig(**kwargs)
