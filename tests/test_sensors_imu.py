"""IMU model: noise densities, whiteness, bias random walk, latency, free fall, geometry."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.signal import welch

from dynest.companion.config import from_mapping, to_mapping
from dynest.tools.sim.samples import VehicleTruth
from dynest.tools.sim.sensors import GRAVITY_M_S2, Imu, ImuConfig, VibrationConfig

G = GRAVITY_M_S2
LEVEL = (1.0, 0.0, 0.0, 0.0)
ZERO3 = (0.0, 0.0, 0.0)
QUIET = ImuConfig(
    accel_bias_random_walk=0.0,
    gyro_bias_random_walk=0.0,
    accel_initial_bias_std=0.0,
    gyro_initial_bias_std=0.0,
    vibration=VibrationConfig(enabled=False),
)
IDEAL = dataclasses.replace(QUIET, accel_noise_density=0.0, gyro_noise_density=0.0)


def truth(
    t_us: int,
    sf=(0.0, 0.0, -G),
    omega=ZERO3,
    alpha=ZERO3,
    rotors=(0.0, 0.0, 0.0, 0.0),
) -> VehicleTruth:
    return VehicleTruth(
        t_us=t_us,
        pos_ned_m=ZERO3,
        vel_ned_m_s=ZERO3,
        accel_ned_m_s2=ZERO3,
        q_ned_from_body=LEVEL,
        omega_frd_rad_s=omega,
        alpha_frd_rad_s2=alpha,
        specific_force_frd_m_s2=sf,
        rotor_speed_rad_s=rotors,
        motor_command=(0.0, 0.0, 0.0, 0.0),
        battery_voltage_v=16.0,
        battery_current_a=0.0,
        wind_ned_m_s=ZERO3,
    )


def run(imu: Imu, n: int, **kw) -> tuple[np.ndarray, np.ndarray]:
    out = [imu.sample(truth(1000 * k, **kw)) for k in range(n)]
    return (np.array([s.accel_frd_m_s2 for s in out]), np.array([s.gyro_frd_rad_s for s in out]))


def overlapping_adev(x: np.ndarray, m: int) -> float:
    """Overlapping Allan deviation of rate samples ``x`` at cluster size ``m``."""
    c = np.concatenate([[0.0], np.cumsum(x)])
    avg = (c[m:] - c[:-m]) / m
    d = avg[m:] - avg[:-m]
    return float(np.sqrt(0.5 * np.mean(d * d)))


def test_default_densities_are_bmi160_class():
    c = ImuConfig()
    assert c.accel_noise_density == pytest.approx(180e-6 * G)
    assert c.gyro_noise_density == pytest.approx(math.radians(0.007))
    assert c.rate_hz == 1000.0
    assert 0.0005 <= c.latency_s <= 0.001


def test_white_noise_std_matches_density_times_sqrt_rate():
    c = QUIET
    a, g = run(Imu(c, np.random.default_rng(1)), 20_000)
    sa = c.accel_noise_density * math.sqrt(c.rate_hz)
    sg = c.gyro_noise_density * math.sqrt(c.rate_hz)
    np.testing.assert_allclose(a.std(axis=0), sa, rtol=0.03)
    np.testing.assert_allclose(g.std(axis=0), sg, rtol=0.03)
    np.testing.assert_allclose(a.mean(axis=0), (0.0, 0.0, -G), atol=4 * sa / math.sqrt(20_000))


def test_noise_is_white_psd_and_allan():
    c = QUIET
    a, g = run(Imu(c, np.random.default_rng(2)), 32_768)
    for x, dens in ((a[:, 0], c.accel_noise_density), (g[:, 2], c.gyro_noise_density)):
        x = x - x.mean()
        f, p = welch(x, fs=c.rate_hz, nperseg=1024)
        low = p[(f > 5) & (f < 100)].mean()
        high = p[(f > 350) & (f < 490)].mean()
        assert low == pytest.approx(2 * dens**2, rel=0.08)  # one-sided PSD 2 N^2
        assert high / low == pytest.approx(1.0, abs=0.12)  # flat: white
        lag1 = np.corrcoef(x[:-1], x[1:])[0, 1]
        assert abs(lag1) < 4 / math.sqrt(len(x))
        for m in (1, 10, 100):  # Allan deviation N / sqrt(tau)
            tau = m / c.rate_hz
            assert overlapping_adev(x, m) == pytest.approx(dens / math.sqrt(tau), rel=0.1)


def test_bias_random_walk_grows_like_sqrt_t():
    kw = dict(accel_noise_density=0.0, gyro_noise_density=0.0)
    c = dataclasses.replace(QUIET, accel_bias_random_walk=2e-3, gyro_bias_random_walk=1e-4, **kw)
    k_walk = np.array([c.accel_bias_random_walk] * 3 + [c.gyro_bias_random_walk] * 3)
    steps = (250, 500, 1000, 2000)
    paths = []
    for seed in range(100):
        imu = Imu(c, np.random.default_rng(seed))
        a, g = run(imu, steps[-1] + 1)
        x = np.hstack([a - (0.0, 0.0, -G), g])
        paths.append(x[list(steps)] / k_walk)  # normalised by K
        assert imu.gyro_bias_frd_rad_s == pytest.approx(
            tuple(g[-1]), abs=1e-12 + 2 * c.gyro_bias_random_walk * math.sqrt(1e-3) * 6
        )
    var = np.var(np.array(paths), axis=(0, 2))  # over seeds and channels
    t = np.array(steps) * 1e-3
    np.testing.assert_allclose(var, t, rtol=0.2)  # var = K^2 t
    slope = np.polyfit(np.log(t), np.log(var), 1)[0]
    assert slope == pytest.approx(1.0, abs=0.1)


def test_turn_on_bias_is_drawn_per_unit_and_constant_without_walk():
    c = dataclasses.replace(IDEAL, accel_initial_bias_std=0.05, gyro_initial_bias_std=0.01)
    biases = []
    for seed in range(300):
        imu = Imu(c, np.random.default_rng(seed))
        a, g = run(imu, 3)
        assert np.ptp(a, axis=0).max() == 0.0  # constant: no walk, no noise
        biases.append(np.hstack([a[0] - (0, 0, -G), g[0]]))
    std = np.array(biases).std(axis=0)
    np.testing.assert_allclose(std[:3], 0.05, rtol=0.15)
    np.testing.assert_allclose(std[3:], 0.01, rtol=0.15)


def test_free_fall_reads_zero_specific_force():
    imu = Imu(ImuConfig(), np.random.default_rng(3))  # defaults, rotors stopped
    a, g = run(imu, 5000, sf=ZERO3)
    sa = ImuConfig().accel_noise_density * math.sqrt(1000.0)
    bias = 4 * ImuConfig().accel_initial_bias_std + 0.01
    assert np.all(np.abs(a.mean(axis=0)) < bias)
    assert np.all(a.std(axis=0) < 1.5 * sa)
    np.testing.assert_allclose(a.mean(axis=0), imu.accel_bias_frd_m_s2, atol=4 * sa / 70 + 0.01)


def _ramp_truths(n: int, dt_us: int = 1000):
    # specific force / omega: distinct smooth signals; value = f(t)
    def sig(t_us):
        t = t_us * 1e-6
        return (math.sin(7 * t), t, -G + 0.1 * t), (0.2 * t, math.cos(3 * t), -t)

    out = []
    for k in range(n):
        sf, om = sig(k * dt_us)
        out.append(truth(k * dt_us, sf=sf, omega=om))
    return out


@pytest.mark.parametrize("latency_ms", [0, 1, 3])
def test_latency_whole_samples_is_exact(latency_ms):
    imu = Imu(dataclasses.replace(IDEAL, latency_s=latency_ms * 1e-3), np.random.default_rng(0))
    tr = _ramp_truths(50)
    for k, x in enumerate(tr):
        s = imu.sample(x)
        assert s.t_us == max(0, x.t_us - latency_ms * 1000)  # stamped with the measurement time
        src = tr[max(0, k - latency_ms)]
        assert s.accel_frd_m_s2 == src.specific_force_frd_m_s2
        assert s.gyro_frd_rad_s == src.omega_frd_rad_s


def test_latency_between_samples_interpolates():
    imu = Imu(dataclasses.replace(IDEAL, latency_s=0.0015), np.random.default_rng(0))
    tr = _ramp_truths(50)
    for k, x in enumerate(tr):
        s = imu.sample(x)
        if k >= 2:
            a, b = tr[k - 2], tr[k - 1]
            pairs = zip(a.omega_frd_rad_s, b.omega_frd_rad_s, strict=True)
            want = [0.5 * (u + v) for u, v in pairs]
            assert s.gyro_frd_rad_s == pytest.approx(want, abs=1e-12)


def test_lever_arm_centripetal_and_tangential():
    c = dataclasses.replace(IDEAL, latency_s=0.0, position_frd_m=(0.1, 0.0, 0.0))
    imu = Imu(c, np.random.default_rng(0))
    s = imu.sample(truth(0, sf=ZERO3, omega=(0.0, 0.0, 2.0), alpha=(0.0, 0.0, 3.0)))
    assert s.accel_frd_m_s2 == pytest.approx((-0.4, 0.3, 0.0))


def test_scale_and_misalignment():
    from scipy.spatial.transform import Rotation

    rv = (0.01, -0.02, 0.015)
    c = dataclasses.replace(
        IDEAL, latency_s=0.0, misalignment_rad=rv, accel_scale_error=(0.01, 0.0, -0.02)
    )
    imu = Imu(c, np.random.default_rng(0))
    f = (1.0, -2.0, -G)
    s = imu.sample(truth(0, sf=f, omega=(0.1, 0.2, 0.3)))
    want = np.diag([1.01, 1.0, 0.98]) @ Rotation.from_rotvec(rv).inv().apply(f)
    assert s.accel_frd_m_s2 == pytest.approx(tuple(want), abs=1e-12)
    assert s.gyro_frd_rad_s == pytest.approx(
        tuple(Rotation.from_rotvec(rv).inv().apply((0.1, 0.2, 0.3))), abs=1e-12
    )


def test_saturation_and_quantisation():
    c = dataclasses.replace(IDEAL, latency_s=0.0, accel_resolution_m_s2=0.01)
    s = Imu(c, np.random.default_rng(0)).sample(
        truth(0, sf=(500.0, -500.0, -9.80665), omega=(0.0, 100.0, 0.0))
    )
    assert s.accel_frd_m_s2[0] == pytest.approx(c.accel_range_m_s2, abs=0.01)
    assert s.accel_frd_m_s2[1] == pytest.approx(-c.accel_range_m_s2, abs=0.01)
    assert s.accel_frd_m_s2[2] == pytest.approx(-9.81)
    assert s.gyro_frd_rad_s[1] == pytest.approx(c.gyro_range_rad_s)


def test_seeded_determinism_and_independent_streams():
    a1, g1 = run(Imu(ImuConfig(), np.random.default_rng(7)), 300, rotors=(500.0,) * 4)
    a2, g2 = run(Imu(ImuConfig(), np.random.default_rng(7)), 300, rotors=(500.0,) * 4)
    assert np.array_equal(a1, a2) and np.array_equal(g1, g2)
    # vibration on (but rotors stopped) vs off: the noise stream is the same
    off = dataclasses.replace(ImuConfig(), vibration=VibrationConfig(enabled=False))
    a3, g3 = run(Imu(off, np.random.default_rng(7)), 300)
    a4, g4 = run(Imu(ImuConfig(), np.random.default_rng(7)), 300)
    assert np.array_equal(a3, a4) and np.array_equal(g3, g4)


def test_config_loads_from_mapping_and_round_trips():
    cfg = from_mapping(
        ImuConfig,
        {
            "rate_hz": 500,
            "latency_s": 0.0005,
            "vibration": {"body_mode_freq_hz": 8, "harmonic_weights": [1, 0.3, 0.1]},
        },
        "sim.imu",
    )
    assert cfg.rate_hz == 500.0 and cfg.vibration.harmonic_weights == (1.0, 0.3, 0.1)
    assert from_mapping(ImuConfig, to_mapping(cfg)) == cfg
    assert from_mapping(ImuConfig, to_mapping(ImuConfig())) == ImuConfig()


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        ({"rate_hz": 0.0}, "imu.rate_hz"),
        ({"latency_s": -0.001}, "imu.latency_s"),
        ({"gyro_noise_density": -1.0}, "imu.gyro_noise_density"),
        ({"accel_bias_random_walk": float("nan")}, "imu.accel_bias_random_walk"),
        ({"misalignment_rad": (0.0, 0.5, 0.0)}, "imu.misalignment_rad"),
        ({"accel_range_m_s2": 0.0}, "imu.accel_range_m_s2"),
    ],
)
def test_config_validation(kwargs, fragment):
    with pytest.raises(ValueError, match=fragment.replace(".", r"\.")):
        ImuConfig(**kwargs)
