"""Raw-sensor baseline, the shared Estimate record and the attitude tracker."""

from __future__ import annotations

import dataclasses
import math

import pytest

from dynest.companion.samples import AttitudeSample, ImuSample, PositionSample
from dynest.filters.baselines import Estimate, RawSensors
from dynest.filters.baselines._common import AttitudeTracker

G = 9.80665


def test_estimate_record_has_the_agreed_fields():
    assert [f.name for f in dataclasses.fields(Estimate)] == [
        "t_us", "q_ned_from_body", "omega_frd_rad_s", "alpha_frd_rad_s2", "pos_ned_m",
        "vel_ned_m_s", "accel_ned_m_s2", "specific_force_frd_m_s2", "pos_var_ned_m2",
        "vel_var_ned_m2_s2",
    ]


def test_raw_outputs_rotated_accel_held_fix_and_differenced_velocity():
    raw = RawSensors()
    assert raw.push_imu(ImuSample(1000, (0.0, 0.0, -G), (0.0, 0.0, 0.0))) is None  # no inputs
    c, s = math.cos(0.1), math.sin(0.1)  # rolled 0.2 rad right
    raw.push_attitude(AttitudeSample(1000, (c, s, 0.0, 0.0)))
    raw.push_position(PositionSample(1000, (0.0, 0.0, -1.0), std_m=0.002))
    raw.push_position(PositionSample(11_000, (0.1, 0.0, -1.0), std_m=0.002))
    # hover thrust along body -z while rolled: NED accel = R f + g
    f = (0.0, 0.0, -G)
    e = raw.push_imu(ImuSample(12_000, f, (0.0, 0.0, 0.0)))
    assert e is not None
    assert e.accel_ned_m_s2[1] == pytest.approx(G * math.sin(0.2), rel=1e-9)
    assert e.accel_ned_m_s2[2] == pytest.approx(G * (1.0 - math.cos(0.2)), rel=1e-9)
    assert e.pos_ned_m == (0.1, 0.0, -1.0)
    assert e.vel_ned_m_s[0] == pytest.approx(10.0)
    assert e.pos_var_ned_m2[0] == pytest.approx(4e-6)
    e2 = raw.push_imu(ImuSample(13_000, f, (0.1, 0.0, 0.0)))
    assert e2.alpha_frd_rad_s2[0] == pytest.approx(100.0)
    assert e2.omega_frd_rad_s == (0.1, 0.0, 0.0)


def test_raw_rejects_nan_backwards_and_stale_fixes():
    raw = RawSensors()
    raw.push_attitude(AttitudeSample(0, (1.0, 0.0, 0.0, 0.0)))
    raw.push_position(PositionSample(0, (0.0, 0.0, 0.0)))
    raw.push_position(PositionSample(0, (5.0, 0.0, 0.0)))  # duplicate time
    raw.push_position(PositionSample(1000, (math.nan, 0.0, 0.0)))
    assert raw.position.rejected == 2
    assert raw.push_imu(ImuSample(2000, (0.0, 0.0, -G), (0.0, 0.0, 0.0))).pos_ned_m == (
        0.0, 0.0, 0.0)
    assert raw.push_imu(ImuSample(2000, (0.0, 0.0, -G), (0.0, 0.0, 0.0))) is None
    assert raw.push_imu(ImuSample(3000, (0.0, math.inf, -G), (0.0, 0.0, 0.0))) is None


def test_attitude_tracker_propagates_with_the_gyro_between_samples():
    at = AttitudeTracker()
    at.push(AttitudeSample(0, (1.0, 0.0, 0.0, 0.0)))
    q = None
    for k in range(1, 11):  # 10 ms at 1 rad/s about x
        q = at.advance(1000 * k, (1.0, 0.0, 0.0))
    assert 2.0 * math.atan2(q[1], q[0]) == pytest.approx(0.01, rel=1e-9)
    # a late sample (stamped 5 ms) is brought forward to the newest IMU time
    c, s = math.cos(0.0025), math.sin(0.0025)
    at.push(AttitudeSample(5000, (c, s, 0.0, 0.0)))
    assert 2.0 * math.atan2(at.q[1], at.q[0]) == pytest.approx(0.005 + 0.005, rel=1e-9)
    assert not at.push(AttitudeSample(4000, (1.0, 0.0, 0.0, 0.0)))  # older than the last
    assert not at.push(AttitudeSample(6000, (0.0, 0.0, 0.0, 0.0)))  # not a rotation
