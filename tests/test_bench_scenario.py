"""Scenario recording (deterministic, product-side streams), inverse mixer, replay."""

from __future__ import annotations

import numpy as np
import pytest

from dynest.companion.samples import MotorOutputSample
from dynest.filters.baselines import RawSensors
from dynest.tools.bench.scenario import (
    ScenarioSpec,
    commands_from_pwm,
    product_inverse_mixer,
    record_scenario,
    replay,
    unit_inverse_mixer,
)
from dynest.tools.sim.vehicle.layout import mix, unmix


@pytest.fixture(scope="module")
def rec():
    return record_scenario(ScenarioSpec("figure_eight", 300.0, seed=4, duration_s=1.0))


def test_recording_is_deterministic_for_a_seed(rec):
    again = record_scenario(ScenarioSpec("figure_eight", 300.0, seed=4, duration_s=1.0))
    for name in ("imu_accel", "imu_gyro", "cmd", "att_q", "pos", "truth_pos", "truth_accel"):
        np.testing.assert_array_equal(getattr(rec, name), getattr(again, name))
    other = record_scenario(ScenarioSpec("figure_eight", 300.0, seed=5, duration_s=1.0))
    assert not np.array_equal(rec.imu_accel, other.imu_accel)


def test_streams_are_what_the_companion_decodes(rec):
    # 1 kHz; HIGHRES_IMU is stamped with the measurement time, 1 ms before delivery, so the
    # t = 0 measurement is the first and the one measured at 1 s has not arrived yet
    assert len(rec.truth_t_us) == 1001 and len(rec.imu_t_us) == 1000
    assert rec.imu_t_us[0] == 0 and np.all(np.diff(rec.imu_t_us) == 1000)
    assert np.all(np.diff(rec.att_t_us[1:]) == 4000) and np.all(rec.att_t_us % 1000 == 0)  # 250 Hz
    lat = rec.pos_arrival_us - rec.pos_t_us
    assert lat.min() >= 4000 and lat.max() < 5000  # measured time, delivered 4 ms later
    assert abs(len(rec.pos_t_us) - 300) <= 2
    np.testing.assert_array_equal(rec.imu_accel, rec.imu_accel.astype(np.float32))  # float32
    # commands are the inverse mixer of the PWM as received
    for pwm, c in zip(rec.cmd_pwm[::97], rec.cmd[::97], strict=True):
        np.testing.assert_allclose(c, unmix([(p - 1000.0) / 1000.0 for p in pwm]), atol=1e-12)
    assert 0.3 < rec.cmd[:, 0].mean() < 0.7
    assert rec.disturbances["wind"]["enabled"] and rec.disturbances["imu_vibration"]
    assert rec.lumped_model().source == "simulator_truth"


@pytest.mark.parametrize("mixer", [unit_inverse_mixer, product_inverse_mixer()])
def test_inverse_mixer_round_trips_the_simulator_mixer(mixer):
    rng = np.random.default_rng(0)
    for _ in range(20):
        u = (rng.uniform(0.3, 0.6), *rng.uniform(-0.1, 0.1, size=3))
        c = mixer(MotorOutputSample(7, tuple(mix(*u))))
        np.testing.assert_allclose((c.thrust, c.roll, c.pitch, c.yaw), u, atol=1e-12)
        assert c.t_us == 7
    pwm = [int(1000 + 1000 * m + 0.5) for m in mix(0.5, 0.01, -0.02, 0.005)]
    c = commands_from_pwm(9, pwm)
    np.testing.assert_allclose((c.thrust, c.roll, c.pitch, c.yaw), (0.5, 0.01, -0.02, 0.005),
                               atol=1e-3)  # PWM is whole microseconds


def test_replay_of_the_raw_baseline(rec):
    est = replay(rec, RawSensors)
    assert est.name == "raw" and est.imu_samples == 1000
    assert len(est.t_us) >= 990 and np.all(np.diff(est.t_us) == 1000)
    i = np.searchsorted(rec.imu_t_us, est.t_us)
    np.testing.assert_array_equal(est.omega_frd_rad_s, rec.imu_gyro[i])
    # the held position is always a fix that had arrived by then
    for k in range(0, len(est.t_us), 50):
        t = est.t_us[k]
        arrived = rec.pos_arrival_us <= t
        j = np.flatnonzero(arrived)[-1]
        np.testing.assert_array_equal(est.pos_ned_m[k], rec.pos[j])
    # rotated specific force plus gravity is the inertial acceleration, up to sensor noise
    err = est.accel_ned_m_s2 - np.array([np.interp(est.t_us, rec.truth_t_us, rec.truth_accel[:, j])
                                         for j in range(3)]).T
    assert np.all(np.abs(err.mean(axis=0)) < 0.15) and np.all(err.std(axis=0) < 1.5)
