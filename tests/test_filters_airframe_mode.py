"""Airframe mode: identification from IMU spectra, the resonator, and the TDEKF tilt states."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.signal import lfilter

from dynest.filters.config import FilterConfig
from dynest.filters.layout import Trans
from dynest.filters.resonator import AirframeResonator
from dynest.filters.translational.filter import TranslationalFilter
from dynest.identification.airframe_mode import identify_airframe_mode
from dynest.identification.classifier import IdentificationError
from dynest.identification.parameters import AirframeMode, FoiptdModel, SoiptdModel, VehicleModel

RATE = 1000.0
ATT = SoiptdModel(K=146.0, T_prop_s=0.03, T_drag_s=0.25, tau_s=0.0035)
MODEL = VehicleModel(roll=ATT, pitch=ATT,
                     altitude=SoiptdModel(K=22.8, T_prop_s=0.0285, T_drag_s=0.58, tau_s=0.0065),
                     x=FoiptdModel(K=-11.4, T_s=1.16, tau_s=0.004),
                     y=FoiptdModel(K=11.4, T_s=1.16, tau_s=0.004), hover_command=0.474)


def _resonance(rng, n, f_hz, zeta, rms):
    """Rate output of a 2nd-order resonance driven by white noise (bilinear), scaled to rms."""
    w = 2 * math.pi * f_hz / RATE
    r = math.exp(-zeta * w)
    a = [1.0, -2 * r * math.cos(w * math.sqrt(1 - zeta * zeta)), r * r]
    y = lfilter([1.0, -1.0], a, rng.normal(size=n))
    return rms * y / np.std(y)


def _imu(seed=0, n=10000, f_hz=9.0, zeta=0.04, with_mode=True):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 1000
    acc = rng.normal(0, 0.3, (n, 3)) + np.array([0, 0, -9.81])
    gyr = rng.normal(0, 0.05, (n, 3))
    slow = 0.5 * np.sin(2 * math.pi * 0.3 * t * 1e-6)  # the vehicle's own motion
    acc[:, 0] += slow
    if with_mode:
        for j, rms in ((0, 0.2), (1, 0.2), (2, 0.3)):
            acc[:, j] += _resonance(rng, n, f_hz, zeta, rms)
        for j in (0, 1):
            gyr[:, j] += _resonance(rng, n, f_hz, zeta, 0.05)
    return t, acc, gyr


def test_identifies_frequency_damping_and_level():
    t, acc, gyr = _imu()
    fit = identify_airframe_mode(t, acc, gyr)
    m = fit.mode
    assert m.freq_hz == pytest.approx(9.0, rel=0.03)
    assert 0.02 < m.damping < 0.12
    assert fit.prominence > 10
    np.testing.assert_allclose(m.accel_rms_m_s2, (0.2, 0.2, 0.3), rtol=0.35)
    np.testing.assert_allclose(m.gyro_rms_rad_s, (0.05, 0.05), rtol=0.35)


def test_refuses_without_a_mode_and_on_bad_input():
    t, acc, gyr = _imu(with_mode=False)
    with pytest.raises(IdentificationError, match="no airframe mode"):
        identify_airframe_mode(t, acc, gyr)
    t, acc, gyr = _imu()
    bad = acc.copy()
    bad[100, 1] = math.nan
    with pytest.raises(IdentificationError, match="non-finite"):
        identify_airframe_mode(t, bad, gyr)
    with pytest.raises(IdentificationError, match="too short"):
        identify_airframe_mode(t[:2000], acc[:2000], gyr[:2000])
    with pytest.raises(IdentificationError, match="increasing"):
        identify_airframe_mode(t[::-1], acc, gyr)


def test_jittered_stamps_are_accepted_and_dropped_samples_refused():
    """A stream's stamps quantised to the autopilot's loop (here +-0.45 ms of jitter) give the
    same mode; a run of dropped samples (a 6 ms hole) is refused, not mis-timed."""
    from dynest.identification.imu_noise import measure_imu_noise

    t, acc, gyr = _imu()
    ref = identify_airframe_mode(t, acc, gyr).mode
    jitter = np.random.default_rng(9).uniform(-450, 450, t.size)
    tj = t + jitter
    got = identify_airframe_mode(tj, acc, gyr).mode
    assert got.freq_hz == pytest.approx(ref.freq_hz, rel=1e-3)
    np.testing.assert_allclose(got.accel_rms_m_s2, ref.accel_rms_m_s2, rtol=1e-3)
    np.testing.assert_allclose(measure_imu_noise(tj, acc, gyr, got).accel_std_m_s2,
                               measure_imu_noise(t, acc, gyr, ref).accel_std_m_s2, rtol=1e-3)
    keep = np.ones(t.size, dtype=bool)
    keep[5000:5006] = False
    with pytest.raises(IdentificationError, match="uniform grid"):
        identify_airframe_mode(t[keep], acc[keep], gyr[keep])
    with pytest.raises(IdentificationError, match="uniform grid"):
        measure_imu_noise(t[keep], acc[keep], gyr[keep])


def test_resonator_tracks_the_mode_and_passes_slow_motion():
    rng = np.random.default_rng(3)
    n = 8000
    mode = AirframeMode(9.0, 0.04, (0.3, 0.3, 0.3), (0.05, 0.05))
    vib = _resonance(rng, n, 9.0, 0.04, 0.3)
    slow = 0.5 * np.sin(2 * math.pi * 0.3 * np.arange(n) / RATE)
    z = slow + vib + rng.normal(0, 0.3, n)
    res = AirframeResonator(mode, 0.01, 0.09)
    est = np.zeros(n)
    for k in range(n):
        y = res.predict(1000)
        est[k] = y[2]
        nu = z[k] - slow[k] - y[2]  # a perfect main filter: its innovation is the rest
        res.correct(None, (nu, 0.0, 0.0))
    err = est[2000:] - vib[2000:]
    assert np.sqrt(np.mean(err**2)) < 0.4 * np.std(vib[2000:])
    # no DC: a constant residual is not absorbed
    res.reset()
    for _ in range(3000):
        res.predict(1000)
        res.correct(None, (1.0, 0.0, 0.0))
    assert abs(res.predict(1000)[2]) < 0.05


def test_tdekf_learns_the_tilt_error_of_its_attitude_from_position_fixes():
    """Level hover; the attitude given to the TDEKF is tilted by 0.01 rad about north."""
    cfg = FilterConfig()
    f = TranslationalFilter(MODEL, cfg, MODEL.hover_command)
    e = 0.01
    c, s = math.cos(e), math.sin(e)
    R_given = ((1.0, 0.0, 0.0), (0.0, c, s), (0.0, -s, c))  # exp(-e [n x]): R_true = I
    rng = np.random.default_rng(0)
    f.reset_position((0.0, 0.0, -1.5), 1e-6)
    f.end_tick(0)
    for k in range(1, 8001):
        t = k * 1000
        f.predict(1000, R_given, MODEL.hover_command)
        z = (float(rng.normal(0, 0.3)), float(rng.normal(0, 0.3)),
             -9.80665 + float(rng.normal(0, 0.3)))
        f.fuse_accel(t, R_given, z)
        f.end_tick(t)
        if k % 10 == 0:
            p = tuple(float(v) for v in rng.normal(0, 0.001, 3) + np.array([0, 0, -1.5]))
            assert f.fuse_position(t, p, 1e-6) is None
    assert f.x[Trans.TILT_N] == pytest.approx(e, abs=0.002)
    assert abs(f.x[Trans.TILT_E]) < 0.002
    np.linalg.cholesky(f.P)


def test_estimator_uses_the_mode_only_when_enabled():
    from dynest.filters.estimator import DynamicEstimator

    mode = AirframeMode(7.0, 0.05, (0.2, 0.2, 0.3), (0.05, 0.05))
    with_mode = dataclasses.replace(MODEL, airframe_mode=mode)
    assert DynamicEstimator(with_mode)._resonator is not None
    assert DynamicEstimator(MODEL)._resonator is None
    off = FilterConfig(airframe_mode_gyro=False, airframe_mode_accel=False)
    assert DynamicEstimator(with_mode, off)._resonator is None
    gyro_only = DynamicEstimator(with_mode, FilterConfig(airframe_mode_accel=False))
    assert gyro_only._resonator.mode.accel_rms_m_s2 == (0.0, 0.0, 0.0)


def test_modal_form_is_the_real_two_state_recursion():
    """The complex one-state-per-channel form equals the 2x2 Kalman recursion it replaces."""
    mode = AirframeMode(7.3, 0.06, (0.2, 0.25, 0.3), (0.05, 0.04))
    res = AirframeResonator(mode, 0.01, 0.64)
    res.predict(1000)
    res.reset()
    rng = np.random.default_rng(5)
    x = np.zeros((5, 2))
    for _ in range(500):
        y = res.predict(1000)
        for c, (p00, p01, p10, p11, _, _) in enumerate(res.coef):
            x[c] = (p00 * x[c, 0] + p01 * x[c, 1], p10 * x[c, 0] + p11 * x[c, 1])
        np.testing.assert_allclose(y, x[:, 1], atol=1e-12)
        nu = rng.normal(size=5)
        res.correct(tuple(nu[:2]), tuple(nu[2:]))
        for c, (*_, k0, k1) in enumerate(res.coef):
            x[c] += (k0 * nu[c], k1 * nu[c])
