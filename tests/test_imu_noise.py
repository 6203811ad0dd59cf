"""IMU noise per axis from hover samples, and the filters' per-axis measurement variances."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from test_filters_airframe_mode import MODEL, _resonance

from dynest.companion.errors import ConfigError
from dynest.filters.config import FilterConfig
from dynest.filters.estimator import DynamicEstimator
from dynest.filters.noise import accel_variances, gyro_variances
from dynest.identification.airframe_mode import identify_airframe_mode
from dynest.identification.classifier import IdentificationError
from dynest.identification.imu_noise import measure_imu_noise
from dynest.identification.parameters import ImuNoise, load_parameters, save_parameters

ACC_STD = (0.5, 0.6, 0.9)
GYR_STD = (0.04, 0.06, 0.03)


def _hover(seed=0, n=8000, mode=True):
    """White noise of known std per axis, slow motion on top, optionally a 9 Hz mode."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 1000
    acc = rng.normal(0, 1, (n, 3)) * ACC_STD + np.array([0, 0, -9.81])
    gyr = rng.normal(0, 1, (n, 3)) * GYR_STD
    s = np.sin(2 * math.pi * 0.4 * t * 1e-6)
    acc[:, 0] += 0.4 * s  # the autopilot holding the hover: motion, not noise
    gyr[:, 1] += 0.2 * s
    if mode:
        for j, rms in ((0, 0.3), (1, 0.3), (2, 0.4)):
            acc[:, j] += _resonance(rng, n, 9.0, 0.05, rms)
        for j in (0, 1):
            gyr[:, j] += _resonance(rng, n, 9.0, 0.05, 0.08)
    return t, acc, gyr


def test_measures_the_noise_per_axis_without_the_motion():
    t, acc, gyr = _hover(mode=False)
    n = measure_imu_noise(t, acc, gyr)
    np.testing.assert_allclose(n.accel_std_m_s2, ACC_STD, rtol=0.05)
    np.testing.assert_allclose(n.gyro_std_rad_s, GYR_STD, rtol=0.05)
    # the raw standard deviation includes the motion and is well off on those axes
    assert np.std(acc[:, 0]) > 1.1 * ACC_STD[0]
    assert np.std(gyr[:, 1]) > 1.5 * GYR_STD[1]


def test_leaves_out_the_airframe_mode_it_is_given():
    t, acc, gyr = _hover(mode=True)
    mode = identify_airframe_mode(t, acc, gyr).mode
    with_mode = measure_imu_noise(t, acc, gyr, mode)
    np.testing.assert_allclose(with_mode.accel_std_m_s2, ACC_STD, rtol=0.1)
    np.testing.assert_allclose(with_mode.gyro_std_rad_s, GYR_STD, rtol=0.12)
    without = measure_imu_noise(t, acc, gyr)  # the mode's power then counts as noise
    assert without.accel_std_m_s2[0] > 1.1 * ACC_STD[0]


def test_refuses_bad_input():
    t, acc, gyr = _hover(mode=False)
    bad = gyr.copy()
    bad[10, 2] = math.inf
    with pytest.raises(IdentificationError, match="non-finite"):
        measure_imu_noise(t, acc, bad)
    with pytest.raises(IdentificationError, match="too short"):
        measure_imu_noise(t[:1000], acc[:1000], gyr[:1000])
    with pytest.raises(IdentificationError, match="increasing"):
        measure_imu_noise(t[::-1], acc, gyr)
    dead = acc.copy()
    dead[:, 1] = 0.0
    with pytest.raises(IdentificationError, match="accel y"):
        measure_imu_noise(t, dead, gyr)
    with pytest.raises(IdentificationError, match="need t"):
        measure_imu_noise(t, acc[:, :2], gyr)


def test_imu_noise_validation_and_parameters_round_trip(tmp_path):
    with pytest.raises(ValueError, match="3 entries"):
        ImuNoise((0.5, 0.5), (0.1, 0.1, 0.1))
    with pytest.raises(ValueError, match="> 0"):
        ImuNoise((0.5, 0.0, 0.5), (0.1, 0.1, 0.1))
    m = dataclasses.replace(MODEL, imu_noise=ImuNoise(ACC_STD, GYR_STD))
    path = tmp_path / "params.yaml"
    save_parameters(m, path)
    assert load_parameters(path) == m
    path.write_text(path.read_text().replace("- 0.9", "- -0.9"))
    with pytest.raises(ConfigError, match="accel_std_m_s2"):
        load_parameters(path)


def test_filters_weight_each_axis_by_its_measured_noise():
    cfg = FilterConfig()
    assert gyro_variances(MODEL, cfg) == (cfg.gyro_std_rad_s**2,) * 2
    assert accel_variances(MODEL, cfg) == (cfg.accel_std_m_s2**2,) * 3
    m = dataclasses.replace(MODEL, imu_noise=ImuNoise(ACC_STD, GYR_STD))
    assert gyro_variances(m, cfg) == pytest.approx((GYR_STD[0] ** 2, GYR_STD[1] ** 2))
    assert accel_variances(m, cfg) == pytest.approx(tuple(v * v for v in ACC_STD))
    off = FilterConfig(use_measured_imu_noise=False)
    assert accel_variances(m, off) == (off.accel_std_m_s2**2,) * 3
    # the updates use them: innovation variance = H P H^T + r_j per axis
    from dynest.companion.samples import ImuSample

    est = DynamicEstimator(m, cfg)
    for k in range(3):
        est.push_imu(ImuSample(1000 + 1000 * k, (0.0, 0.0, -9.80665), (0.0, 0.0, 0.0)))
    sa, sg = est.trans.status_accel, est.rot.status_gyro
    assert sa.observation_variance == pytest.approx(tuple(v * v for v in ACC_STD))
    assert sg.observation_variance == pytest.approx((GYR_STD[0] ** 2, GYR_STD[1] ** 2))
    # each axis' innovation variance is its prior H P H^T plus its own r
    assert all(s > r for s, r in zip(sa.innovation_variance, sa.observation_variance,
                                      strict=True))
    assert sa.innovation_variance[2] - sa.innovation_variance[0] > 0.5 * (
        ACC_STD[2] ** 2 - ACC_STD[0] ** 2)
