"""The FC's Mahony attitude estimator, fed by the simulated IMU (and mocap heading)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from dynest.tools.sim.samples import ImuSample, VehicleTruth
from dynest.tools.sim.sensors import (
    GRAVITY_M_S2,
    AttitudeEstimator,
    AttitudeEstimatorConfig,
    Imu,
    ImuConfig,
    Mocap,
    MocapConfig,
)
from dynest.tools.sim.quat import (
    quat_angle_between,
    quat_from_euler,
    quat_from_rotvec,
    quat_mul,
    quat_normalize,
    quat_to_euler,
    rotate_ned_to_body,
)

G = GRAVITY_M_S2
ZERO3 = (0.0, 0.0, 0.0)
HOVER = (490.0, 505.0, 495.0, 510.0)


def truth(t_us, q, omega=ZERO3, accel_ned=ZERO3, pos=ZERO3, vel=ZERO3, rotors=HOVER):
    a = accel_ned
    sf = rotate_ned_to_body(q, (a[0], a[1], a[2] - G))  # f = R^T (a - g)
    return VehicleTruth(
        t_us, pos, vel, accel_ned, q, omega, ZERO3, sf, rotors, (0.5,) * 4, 16.0, 8.0, ZERO3
    )


def tilt_error(qa, qb) -> float:
    """Angle between the body-frame gravity directions of two attitudes (yaw ignored)."""
    da = rotate_ned_to_body(qa, (0.0, 0.0, 1.0))
    db = rotate_ned_to_body(qb, (0.0, 0.0, 1.0))
    return math.acos(min(1.0, sum(x * y for x, y in zip(da, db, strict=True))))


def test_converges_from_wrong_initial_tilt_static():
    q_true = quat_from_euler(0.05, -0.03, 0.7)
    imu = Imu(ImuConfig(), np.random.default_rng(1))  # noise, biases, hover vibration
    est = AttitudeEstimator()
    est.reset(quat_from_euler(0.35, 0.25, 0.7))  # ~25 deg off
    errs = []
    for k in range(60_000):
        e = est.update(imu.sample(truth(1000 * k, q_true)))
        errs.append(tilt_error(e.q_ned_from_body, q_true))
    assert errs[0] > 0.3
    assert errs[10_000] < errs[0] / 3
    assert max(errs[-10_000:]) < 0.01  # < 0.6 deg after a minute
    # roll/pitch gyro bias observed through the tilt correction
    b_est, b_true = est.gyro_bias_rad_s, imu.gyro_bias_frd_rad_s
    assert b_est[0] == pytest.approx(b_true[0], abs=3e-3)
    assert b_est[1] == pytest.approx(b_true[1], abs=3e-3)


def test_initialises_tilt_from_accel_without_reset():
    q_true = quat_from_euler(-0.3, 0.2, 1.0)
    imu = Imu(ImuConfig(), np.random.default_rng(2))
    est = AttitudeEstimator()
    e = est.update(imu.sample(truth(0, q_true, rotors=(0.0,) * 4)))
    roll, pitch, yaw = quat_to_euler(e.q_ned_from_body)
    assert roll == pytest.approx(-0.3, abs=0.02) and pitch == pytest.approx(0.2, abs=0.02)
    assert yaw == pytest.approx(0.0, abs=1e-12)  # unknown without mocap


def _rotating(n_s: float, omega, use_mocap: bool, seed: int = 3):
    q0 = quat_from_euler(0.1, -0.1, 0.3)
    imu = Imu(ImuConfig(), np.random.default_rng(seed))
    mocap = Mocap(MocapConfig(), np.random.default_rng(seed + 100))
    est = AttitudeEstimator()
    est.reset(q0)
    rows = []
    for k in range(int(n_s * 1000)):
        t = k * 1e-3
        q = quat_normalize(quat_mul(q0, quat_from_rotvec(*(w * t for w in omega))))
        tr = truth(1000 * k, q, omega=omega)
        m = mocap.update(tr) if use_mocap else None
        e = est.update(imu.sample(tr), m)
        rows.append(
            (
                tilt_error(e.q_ned_from_body, q),
                quat_angle_between(e.q_ned_from_body, q),
                *np.subtract(e.omega_frd_rad_s, omega),
            )
        )
    return est, imu, np.array(rows)


def test_tracks_constant_rate_rotation_without_mocap():
    omega = (0.3, -0.2, 0.8)
    _, _, r = _rotating(20.0, omega, use_mocap=False)
    assert r[:, 0].max() < 0.02  # tilt within ~1.1 deg throughout
    assert np.sqrt(np.mean(r[5000:, 0] ** 2)) < 0.01
    assert np.abs(r[5000:, 2:].mean(axis=0)).max() < 0.01  # reported rate unbiased


def test_tracks_constant_rate_rotation_with_mocap_heading():
    omega = (0.3, -0.2, 0.8)
    _, _, r = _rotating(30.0, omega, use_mocap=True)
    assert r[:, 1].max() < 0.02  # full attitude (incl. yaw) error
    assert np.sqrt(np.mean(r[10_000:, 1] ** 2)) < 0.01


def test_static_with_mocap_heading_learns_all_three_gyro_biases():
    cfg = dataclasses.replace(ImuConfig(), gyro_initial_bias_std=0.01)
    q_true = quat_from_euler(0.02, 0.01, -2.5)
    imu = Imu(cfg, np.random.default_rng(9))
    mocap = Mocap(MocapConfig(), np.random.default_rng(10))
    est = AttitudeEstimator()
    est.reset(q_true)
    for k in range(60_000):
        tr = truth(1000 * k, q_true)
        e = est.update(imu.sample(tr), mocap.update(tr))
    np.testing.assert_allclose(est.gyro_bias_rad_s, imu.gyro_bias_frd_rad_s, atol=1e-3)
    assert quat_angle_between(e.q_ned_from_body, q_true) < 0.01


def test_mocap_aligns_yaw_on_first_sample():
    q_true = quat_from_euler(0.0, 0.0, 2.0)
    imu = Imu(ImuConfig(), np.random.default_rng(5))
    mocap = Mocap(MocapConfig(), np.random.default_rng(6))
    est = AttitudeEstimator()
    est.reset(quat_from_euler(0.0, 0.0, -1.0))  # 3 rad heading error
    for k in range(200):
        tr = truth(1000 * k, q_true)
        e = est.update(imu.sample(tr), mocap.update(tr))
    assert quat_angle_between(e.q_ned_from_body, q_true) < 0.02


def test_mocap_accel_compensation_reduces_tilt_error_in_accelerated_flight():
    amp, w = 3.0, 2 * math.pi * 0.25  # 3 m/s^2 lateral acceleration at 0.25 Hz

    def run(compensate: bool) -> float:
        cfg = AttitudeEstimatorConfig(mocap_accel_compensation=compensate)
        imu = Imu(ImuConfig(), np.random.default_rng(7))
        mocap = Mocap(MocapConfig(), np.random.default_rng(8))
        est = AttitudeEstimator(cfg)
        q = quat_from_euler(0.0, 0.0, 0.0)  # held level (e.g. on a sled)
        est.reset(q)
        errs = []
        for k in range(16_000):
            t = k * 1e-3
            s = math.sin(w * t)
            tr = truth(
                1000 * k,
                q,
                accel_ned=(amp * s, 0.0, 0.0),
                pos=(-amp / w**2 * s, 0.0, 0.0),
                vel=(-amp / w * math.cos(w * t), 0.0, 0.0),
            )
            e = est.update(imu.sample(tr), mocap.update(tr))
            errs.append(tilt_error(e.q_ned_from_body, q))
        return float(np.sqrt(np.mean(np.square(errs[4000:]))))

    plain, compensated = run(False), run(True)
    assert plain > 0.02  # accel-only tilt correction is biased by manoeuvres
    assert compensated < 0.4 * plain


def test_accel_gate_skips_correction_under_large_specific_force_error():
    est = AttitudeEstimator()
    est.reset()
    est.update(ImuSample(0, (0.0, 0.0, -G), ZERO3))
    est.update(ImuSample(1000, (0.0, 0.0, -G), ZERO3))
    assert est.accel_correction_active
    for k in range(2, 200):  # 1.5 g climb: |f| far from g -> gated
        est.update(ImuSample(1000 * k, (0.0, 0.0, -1.5 * G), ZERO3))
    assert not est.accel_correction_active


def test_bad_timestamps_are_skipped():
    est = AttitudeEstimator()
    est.reset(quat_from_euler(0.1, 0.0, 0.0))
    gyro = (0.0, 0.0, 0.5)
    e1 = est.update(ImuSample(1_000_000, (0.0, 0.0, -G), gyro))
    e2 = est.update(ImuSample(1_001_000, (0.0, 0.0, -G), gyro))
    assert e2.t_us == 1_001_000 and e2.q_ned_from_body != e1.q_ned_from_body
    assert est.update(ImuSample(1_001_000, (0.0, 0.0, -G), gyro)) is e2  # duplicate
    assert est.update(ImuSample(900_000, (0.0, 0.0, -G), gyro)) is e2  # backwards
    e3 = est.update(ImuSample(9_000_000, (0.0, 0.0, -G), gyro))  # 8 s gap: resync only
    assert e3.t_us == 9_000_000 and e3.q_ned_from_body == e2.q_ned_from_body
    assert est.skipped_samples == 3
    e4 = est.update(ImuSample(9_001_000, (0.0, 0.0, -G), gyro))
    yaw_step = quat_to_euler(e4.q_ned_from_body)[2] - quat_to_euler(e3.q_ned_from_body)[2]
    assert yaw_step == pytest.approx(0.5e-3, rel=0.05)  # integrates normally again
    # free fall (zero specific force) and NaN-free output
    for k in range(100):
        e = est.update(ImuSample(9_002_000 + 1000 * k, ZERO3, ZERO3))
    assert all(math.isfinite(v) for v in e.q_ned_from_body + e.omega_frd_rad_s)


def test_reported_rate_is_low_passed_and_bias_corrected():
    est = AttitudeEstimator(AttitudeEstimatorConfig(gyro_lpf_hz=50.0))
    est.reset(gyro_bias_rad_s=(0.01, 0.0, 0.0))
    out = []
    for k in range(2000):
        g = 0.2 * math.sin(2 * math.pi * 300.0 * k * 1e-3) + 0.05
        out.append(est.update(ImuSample(1000 * k, (0.0, 0.0, -G), (g, 0.0, 0.0))).omega_frd_rad_s)
    x = np.array(out)[500:, 0]
    assert x.mean() == pytest.approx(0.04, abs=2e-3)  # 0.05 - bias estimate
    assert x.std() < 0.02 * 0.2  # 300 Hz line attenuated > 30 dB


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        ({"kp": -1.0}, "attitude.kp"),
        ({"gyro_lpf_hz": 600.0}, "attitude.gyro_lpf_hz"),
        ({"accel_gate_m_s2": 0.0}, "attitude.accel_gate_m_s2"),
        ({"max_dt_s": 0.0}, "attitude.max_dt_s"),
        ({"sample_rate_hz": 1.0}, "attitude.sample_rate_hz"),
    ],
)
def test_config_validation(kwargs, fragment):
    with pytest.raises(ValueError, match=fragment.replace(".", r"\.")):
        AttitudeEstimatorConfig(**kwargs)


def test_config_round_trip():
    from dynest.companion.config import from_mapping, to_mapping

    cfg = from_mapping(AttitudeEstimatorConfig, {"kp": 0.5, "gyro_lpf_hz": 0}, "sim.attitude")
    assert cfg.gyro_lpf_hz == 0.0
    assert from_mapping(AttitudeEstimatorConfig, to_mapping(cfg)) == cfg
    assert dataclasses.asdict(AttitudeEstimatorConfig())  # plain, serialisable
