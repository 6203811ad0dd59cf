"""Kinematic EKF baseline: convergence, delayed fusion, gating, bad input handling."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dynest.companion.samples import AttitudeSample, ImuSample, PositionSample
from dynest.filters.baselines import KinematicEkf, KinematicEkfConfig

G = 9.80665
A = np.array([0.5, -0.3, 0.2])  # constant NED acceleration
V0 = np.array([2.0, 1.0, 0.0])
BIAS = np.array([0.1, -0.05, 0.08])  # body accelerometer bias
# the synthetic flight starts at 2.2 m/s; its IMU is clean (0.05 m/s^2 white, no vibration or
# attitude error), so its q_a is lower than the default (tuned for the simulated vehicle)
MOVING = dict(init_vel_std_m_s=3.0, accel_noise_psd=1e-3)


def cfg(**kw) -> KinematicEkfConfig:
    return KinematicEkfConfig(**{**MOVING, **kw})


def truth(t_s: float) -> tuple[np.ndarray, np.ndarray]:
    return V0 * t_s + 0.5 * A * t_s * t_s, V0 + A * t_s


def fly(ekf, seconds=4.0, latency_us=10_000, fix_period_us=20_000, stamp_arrival=False,
        seed=0, pos_noise=0.001, outlier_at_us=None):
    """Level vehicle, 1 kHz IMU, fixes measured every ``fix_period_us`` and delivered
    ``latency_us`` later; returns the estimates."""
    rng = np.random.default_rng(seed)
    ekf.push_attitude(AttitudeSample(0, (1.0, 0.0, 0.0, 0.0)))
    pending = []
    out = []
    f_true = A - np.array([0.0, 0.0, G])
    for k in range(1, int(seconds * 1000) + 1):
        t_us = 1000 * k
        if t_us % fix_period_us == 0:
            p, _ = truth(t_us * 1e-6)
            z = p + pos_noise * rng.normal(size=3)
            if outlier_at_us is not None and t_us >= outlier_at_us:
                z = z + np.array([1.0, 0.0, 0.0])
            pending.append((t_us + latency_us, t_us, z))
        while pending and pending[0][0] <= t_us:
            arr, meas, z = pending.pop(0)
            ekf.push_position(PositionSample(arr if stamp_arrival else meas, tuple(z)))
        f = f_true + BIAS + 0.05 * rng.normal(size=3)
        e = ekf.push_imu(ImuSample(t_us, tuple(f), (0.0, 0.0, 0.0)))
        if e is not None:
            out.append(e)
    return out


def errors(out, t_from_s=2.0):
    rows = [(e, *truth(e.t_us * 1e-6)) for e in out if e.t_us >= t_from_s * 1e6]
    pe = np.array([np.subtract(e.pos_ned_m, p) for e, p, _ in rows])
    ve = np.array([np.subtract(e.vel_ned_m_s, v) for e, _, v in rows])
    return np.sqrt(np.mean(pe**2, axis=0)), np.sqrt(np.mean(ve**2, axis=0))


def test_converges_on_constant_acceleration_with_delayed_fixes():
    ekf = KinematicEkf(config=cfg())
    out = fly(ekf)
    pe, ve = errors(out)
    assert pe.max() < 0.002 and ve.max() < 0.02
    np.testing.assert_allclose(ekf.x[6:9], BIAS, atol=0.01)
    a = np.array(out[-1].accel_ned_m_s2)
    np.testing.assert_allclose(a, A, atol=0.1)
    assert ekf.status.fused > 150 and not ekf.status.rejected
    P = ekf.P
    assert np.allclose(P, P.T) and np.all(np.linalg.eigvalsh(P) > 0.0)


def test_latency_handling_beats_fusing_fixes_as_if_current():
    good = errors(fly(KinematicEkf(config=cfg())))[0].max()
    naive = errors(fly(KinematicEkf(config=cfg()), stamp_arrival=True))[0].max()
    assert good < 0.25 * naive  # 10 ms at ~3 m/s is ~3 cm if the latency is ignored


def test_position_latency_option_fuses_arrival_stamped_fixes_at_their_measurement_time():
    """Issue 13, item 4: the baseline had no ``position_latency_s`` (the dynest filters'
    option for a source that stamps arrival, not capture). Given fixes stamped with their
    arrival, 10 ms after the measurement, when the latency is configured, then the estimates
    are those of the same fixes stamped with their measurement time (the same filter), and a
    repeated arrival-stamped fix is rejected as out of order."""
    ref = fly(KinematicEkf(config=cfg()))
    ekf = KinematicEkf(config=cfg(position_latency_s=0.010))
    got = fly(ekf, stamp_arrival=True)
    assert len(got) == len(ref)
    for a, b in zip(got, ref, strict=True):
        assert a.pos_ned_m == b.pos_ned_m and a.vel_ned_m_s == b.vel_ned_m_s
    last = ekf._last_fix_t_us + 10_000  # the last fix as it was stamped (its arrival)
    ekf.push_position(PositionSample(last, (0.0, 0.0, 0.0)))
    assert ekf.status.reason == "out_of_order"
    with pytest.raises(ValueError, match="position_latency_s"):
        KinematicEkfConfig(position_latency_s=-0.001)


def test_nan_backwards_duplicate_and_too_old_inputs_are_rejected():
    ekf = KinematicEkf(config=cfg(buffer_s=0.05))
    fly(ekf, seconds=1.0)
    x0 = ekf.x.copy()
    t = ekf._t_us
    assert ekf.push_imu(ImuSample(t, (0.0, 0.0, -G), (0.0, 0.0, 0.0))) is None  # duplicate
    assert ekf.push_imu(ImuSample(t - 5000, (0.0, 0.0, -G), (0.0, 0.0, 0.0))) is None
    assert ekf.push_imu(ImuSample(t + 1000, (math.nan, 0.0, -G), (0.0, 0.0, 0.0))) is None
    assert ekf.imu_rejected == 3
    np.testing.assert_array_equal(ekf.x, x0)
    ekf.push_position(PositionSample(t - 1000, (math.nan, 0.0, 0.0)))
    assert ekf.status.reason == "non_finite"
    ekf.push_position(PositionSample(ekf._last_fix_t_us, (0.0, 0.0, 0.0)))
    assert ekf.status.reason == "out_of_order"
    ekf._last_fix_t_us = -1  # allow an old one through to the buffer check
    ekf.push_position(PositionSample(t - 200_000, (0.0, 0.0, 0.0)))
    assert ekf.status.reason == "too_old"
    assert np.all(np.isfinite(ekf.x)) and np.all(np.linalg.eigvalsh(ekf.P) > 0.0)
    assert ekf.status.rejections == {"non_finite": 1, "out_of_order": 1, "too_old": 1}


def test_a_fix_from_the_future_waits_for_the_imu():
    ekf = KinematicEkf(config=cfg())
    fly(ekf, seconds=0.5)
    t = ekf._t_us
    n = ekf.status.fused
    p, _ = truth((t + 3000) * 1e-6)
    ekf.push_position(PositionSample(t + 3000, tuple(p)))
    assert ekf.status.fused == n and len(ekf._pending) == 1
    f = A - np.array([0.0, 0.0, G]) + BIAS
    for k in range(1, 4):
        ekf.push_imu(ImuSample(t + 1000 * k, tuple(f), (0.0, 0.0, 0.0)))
    assert ekf.status.fused == n + 1 and not ekf._pending


def test_outliers_are_gated_then_the_position_resets():
    ekf = KinematicEkf(config=cfg(reset_after_s=0.5))
    out = fly(ekf, seconds=3.0, outlier_at_us=2_000_000)
    st = ekf.status
    assert st.rejections.get("gate", 0) >= 20 and st.resets == 1
    assert out[-1].pos_ned_m[0] - truth(out[-1].t_us * 1e-6)[0][0] == pytest.approx(1.0, abs=0.05)


def test_default_tuning_is_not_handicapped_on_the_simulated_vehicle():
    """The comparison baseline at its defaults on the simulated figure-eight with 10 Hz fixes
    (every disturbance on): it must fuse its fixes, not reject them and reset (as it did at
    q_a = 1e-3, which made it look 40x worse than it is)."""
    from dynest.filters.metrics import accuracy
    from dynest.tools.bench.scenario import ScenarioSpec, record_scenario, replay

    rec = record_scenario(ScenarioSpec("figure_eight", 10.0, seed=3, duration_s=4.0))
    holder = {}

    def make():
        holder["ekf"] = KinematicEkf()
        return holder["ekf"]

    est = replay(rec, make)
    st = holder["ekf"].status
    assert st.resets == 0 and st.rejections.get("gate", 0) == 0
    assert st.fused >= 35
    assert accuracy(est, rec, 0.5)["pos"]["mean"] < 0.003
