"""Butterworth baseline: per-sample filter equals scipy's offline sosfilt; cut-off matching."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import sosfilt, sosfilt_zi

from dynest.companion.samples import AttitudeSample, ImuSample, PositionSample
from dynest.filters.baselines import (
    LowPassBaseline,
    LowPassConfig,
    SosFilter,
    butter_sos,
    cutoff_for_noise,
    cutoff_for_white_noise,
    noise_gain,
)


@pytest.mark.parametrize("order", [2, 4])
def test_per_sample_filter_matches_sosfilt_sample_for_sample(order):
    rng = np.random.default_rng(3)
    x = 0.3 + np.cumsum(rng.normal(size=(2000, 3)), axis=0) * 0.01 + rng.normal(size=(2000, 3))
    cut = (5.0, 12.0, 40.0)
    f = SosFilter([butter_sos(c, 1000.0, order) for c in cut])
    got = np.array([f.step(tuple(row)) for row in x.tolist()])
    for j, c in enumerate(cut):
        sos = butter_sos(c, 1000.0, order)
        ref = sosfilt(sos, x[:, j], zi=sosfilt_zi(sos) * x[0, j])[0]
        np.testing.assert_allclose(got[:, j], ref, rtol=0, atol=1e-12)


def test_noise_gain_matches_monte_carlo():
    sos = butter_sos(20.0, 1000.0)
    rng = np.random.default_rng(0)
    y = sosfilt(sos, rng.normal(size=400_000))
    assert np.std(y[1000:]) == pytest.approx(noise_gain(sos), rel=0.01)


def test_cutoff_for_white_noise_gives_the_requested_level():
    fc = cutoff_for_white_noise(1.0, 0.1, 1000.0)
    assert noise_gain(butter_sos(fc, 1000.0)) == pytest.approx(0.1, rel=2e-3)
    rng = np.random.default_rng(1)
    y = sosfilt(butter_sos(fc, 1000.0), rng.normal(size=300_000))
    assert np.std(y[2000:]) == pytest.approx(0.1, rel=0.02)


def test_cutoff_for_noise_bisects_a_monotone_measure_and_clamps():
    assert cutoff_for_noise(lambda fc: fc / 100.0, 0.25, 1.0, 400.0) == pytest.approx(25.0,
                                                                                     rel=2e-3)
    assert cutoff_for_noise(lambda fc: fc, 1e-6, 1.0, 400.0) == 1.0
    assert cutoff_for_noise(lambda fc: fc, 1e6, 1.0, 400.0) == 400.0
    with pytest.raises(ValueError):
        cutoff_for_noise(lambda fc: fc, -1.0, 1.0, 400.0)


def test_baseline_filters_gyro_and_ned_accel_and_rejects_bad_samples():
    lp = LowPassBaseline(None, LowPassConfig(accel_cutoff_hz=10.0, gyro_cutoff_hz=20.0))
    lp.push_attitude(AttitudeSample(0, (1.0, 0.0, 0.0, 0.0)))
    lp.push_position(PositionSample(0, (1.0, 2.0, -3.0)))
    rng = np.random.default_rng(5)
    sos_g = butter_sos(20.0, 1000.0)
    gyro = 0.01 * rng.normal(size=(500, 3))
    acc = np.array([0.0, 0.0, -9.80665]) + 0.5 * rng.normal(size=(500, 3))
    out = []
    for i in range(500):
        e = lp.push_imu(ImuSample(1000 * (i + 1), tuple(acc[i]), tuple(gyro[i])))
        out.append(e)
    assert all(e is not None for e in out)
    w = np.array([e.omega_frd_rad_s for e in out])
    ref = sosfilt(sos_g, gyro[:, 0], zi=sosfilt_zi(sos_g) * gyro[0, 0])[0]
    np.testing.assert_allclose(w[:, 0], ref, atol=1e-12)
    a = np.array([e.accel_ned_m_s2 for e in out])
    assert np.std(a[100:], axis=0).max() < 0.5 * 0.5  # noise well reduced
    assert out[-1].pos_ned_m == (1.0, 2.0, -3.0)
    # backwards, duplicate and non-finite samples are rejected
    assert lp.push_imu(ImuSample(1000, (0.0, 0.0, -9.8), (0.0, 0.0, 0.0))) is None
    assert lp.push_imu(ImuSample(500_000, (math.nan, 0.0, -9.8), (0.0, 0.0, 0.0))) is None
    assert lp.imu_rejected == 2


def test_config_validates_cutoffs():
    with pytest.raises(ValueError):
        LowPassConfig(accel_cutoff_hz=600.0)
    with pytest.raises(ValueError):
        LowPassConfig(gyro_cutoff_hz=(1.0, 2.0))
