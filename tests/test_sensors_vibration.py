"""Vibration: realistic total raw error at hover, rotor lines, ~7 Hz body mode, aliasing."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.signal import welch

from dynest.tools.sim.samples import VehicleTruth
from dynest.tools.sim.sensors import GRAVITY_M_S2, Imu, ImuConfig, VibrationConfig, VibrationModel

G = GRAVITY_M_S2
ZERO3 = (0.0, 0.0, 0.0)
HOVER = (490.0, 505.0, 495.0, 510.0)  # rad/s, ~1 kg quad; slightly mismatched motors


def truth(t_us: int, rotors) -> VehicleTruth:
    return VehicleTruth(
        t_us,
        ZERO3,
        ZERO3,
        ZERO3,
        (1.0, 0.0, 0.0, 0.0),
        ZERO3,
        ZERO3,
        (0.0, 0.0, -G),
        rotors,
        (0.5,) * 4,
        16.0,
        8.0,
        ZERO3,
    )


def raw_errors(cfg: ImuConfig, seed: int, n: int, rotors=HOVER):
    imu = Imu(cfg, np.random.default_rng(seed))
    out = [imu.sample(truth(1000 * k, rotors)) for k in range(n)]
    a = np.array([s.accel_frd_m_s2 for s in out]) - (0.0, 0.0, -G)
    g = np.array([s.gyro_frd_rad_s for s in out])
    a -= a.mean(axis=0)  # bias excluded
    g -= g.mean(axis=0)
    return a, g


@pytest.fixture(scope="module")
def hover_errors():
    return raw_errors(ImuConfig(), seed=11, n=20_000)


def test_total_raw_rms_is_realistic_at_hover(hover_errors):
    a, g = hover_errors
    rms_a = np.sqrt(np.mean(a**2, axis=0))
    rms_g = np.sqrt(np.mean(g**2, axis=0))
    assert np.all((rms_a > 0.5) & (rms_a < 1.5)), rms_a
    assert np.all((rms_g > 0.05) & (rms_g < 0.15)), rms_g
    # and close to the configured levels (rotor + body mode + white noise, in quadrature)
    v = ImuConfig().vibration
    sa = ImuConfig().accel_noise_density * np.sqrt(1000.0)
    sg = ImuConfig().gyro_noise_density * np.sqrt(1000.0)
    want_a = np.sqrt(
        np.square(v.rotor_accel_rms_m_s2) + np.square(v.body_mode_accel_rms_m_s2) + sa**2
    )
    want_g = np.sqrt(
        np.square(v.rotor_gyro_rms_rad_s) + np.square(v.body_mode_gyro_rms_rad_s) + sg**2
    )
    np.testing.assert_allclose(rms_a, want_a, rtol=0.15)
    np.testing.assert_allclose(rms_g, want_g, rtol=0.15)


def test_spectral_peaks_at_rotor_frequency_and_body_mode(hover_errors):
    a, g = hover_errors
    f_rot = np.array(HOVER) / (2 * np.pi)  # 78..81 Hz
    for x in (a[:, 2], g[:, 0]):
        f, p = welch(x, fs=1000.0, nperseg=4096)
        hi = f > 30
        f_peak = f[hi][np.argmax(p[hi])]
        assert f_rot.min() - 1 <= f_peak <= f_rot.max() + 1 or (
            2 * f_rot.min() - 2 <= f_peak <= 2 * f_rot.max() + 2
        )
        # a line at 1x and at 2x the rotor frequency, far above the broadband floor
        floor = np.median(p[(f > 200) & (f < 480)])
        band1 = (f > f_rot.min() - 1) & (f < f_rot.max() + 1)
        band2 = (f > 2 * f_rot.min() - 2) & (f < 2 * f_rot.max() + 2)
        assert p[band1].max() > 100 * floor
        assert p[band2].max() > 30 * floor
        lo = (f > 1) & (f < 30)
        assert 6.0 <= f[lo][np.argmax(p[lo])] <= 8.0  # the ~7 Hz structural mode
        assert p[lo].max() > 30 * floor


def test_no_vibration_with_rotors_stopped_and_switch():
    a_off, g_off = raw_errors(ImuConfig(), seed=3, n=4000, rotors=(0.0,) * 4)
    sa = ImuConfig().accel_noise_density * np.sqrt(1000.0)
    np.testing.assert_allclose(a_off.std(axis=0), sa, rtol=0.1)  # noise only
    cfg = dataclasses.replace(ImuConfig(), vibration=VibrationConfig(enabled=False))
    a, g = raw_errors(cfg, seed=3, n=4000)
    np.testing.assert_allclose(a.std(axis=0), sa, rtol=0.1)


def test_rotor_amplitude_scales_with_speed_squared():
    cfg = VibrationConfig(body_mode_accel_rms_m_s2=ZERO3, body_mode_gyro_rms_rad_s=ZERO3)

    def rms(speed):
        m = VibrationModel(cfg, 1000.0, np.random.default_rng(5))
        x = np.array(
            [
                m.step((speed, 1.013 * speed, 0.987 * speed, 1.021 * speed), 1e-3)
                for _ in range(20_000)
            ]
        )
        return np.sqrt(np.mean(x**2, axis=0))

    r1, r2 = rms(400.0), rms(800.0)
    np.testing.assert_allclose(r2 / r1, 4.0, rtol=0.05)


def test_lines_above_nyquist_alias():
    # 1x suppressed, 2x at 600 Hz -> sampled at 1 kHz it appears at 400 Hz
    cfg = VibrationConfig(
        harmonic_weights=(0.0, 1.0), body_mode_accel_rms_m_s2=ZERO3, body_mode_gyro_rms_rad_s=ZERO3
    )
    m = VibrationModel(cfg, 1000.0, np.random.default_rng(1))
    w = 2 * np.pi * 300.0
    x = np.array([m.step((w, w, w, w), 1e-3)[2] for _ in range(8192)])
    f, p = welch(x, fs=1000.0, nperseg=1024)
    assert f[np.argmax(p)] == pytest.approx(400.0, abs=2.0)


def test_body_mode_is_a_7hz_resonance_with_configured_rms():
    cfg = VibrationConfig(rotor_accel_rms_m_s2=ZERO3, rotor_gyro_rms_rad_s=ZERO3)
    m = VibrationModel(cfg, 1000.0, np.random.default_rng(2))
    x = np.array([m.step((500.0,) * 4, 1e-3) for _ in range(40_000)])
    rms = np.sqrt(np.mean(x**2, axis=0))
    want = np.array(cfg.body_mode_accel_rms_m_s2 + cfg.body_mode_gyro_rms_rad_s)
    np.testing.assert_allclose(rms, want, rtol=0.2)
    f, p = welch(x[:, 3], fs=1000.0, nperseg=8192)
    assert f[np.argmax(p)] == pytest.approx(7.0, abs=0.5)


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        ({"reference_rotor_speed_rad_s": 0.0}, "reference_rotor_speed_rad_s"),
        ({"rotor_accel_rms_m_s2": (0.1, -0.1, 0.1)}, "rotor_accel_rms_m_s2"),
        ({"harmonic_weights": ()}, "harmonic_weights"),
        ({"harmonic_weights": (0.0, 0.0)}, "harmonic_weights"),
        ({"body_mode_damping": 1.0}, "body_mode_damping"),
        ({"body_mode_freq_hz": 0.0}, "body_mode_freq_hz"),
    ],
)
def test_config_validation(kwargs, fragment):
    with pytest.raises(ValueError, match=fragment):
        VibrationConfig(**kwargs)


@pytest.mark.parametrize("seed", range(4))
def test_identical_rotor_speeds_still_give_realistic_levels(seed):
    """Perfectly symmetric physics (equal speeds): rotor phase diffusion makes them beat."""
    a, g = raw_errors(ImuConfig(), seed=seed, n=10_000, rotors=(500.0,) * 4)
    rms_a = np.sqrt(np.mean(a**2, axis=0))
    rms_g = np.sqrt(np.mean(g**2, axis=0))
    assert np.all((rms_a > 0.5) & (rms_a < 1.5)), rms_a
    assert np.all((rms_g > 0.05) & (rms_g < 0.15)), rms_g
