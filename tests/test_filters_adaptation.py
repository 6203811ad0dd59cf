"""In-flight noise adaptation (filters.adaptation): exact Q scaling, bounded, stable on a long
seeded flight, and a stuck or biased accelerometer is rejected and reported, not learned."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from dynest.companion.samples import AttitudeSample, CommandSample, ImuSample, PositionSample
from dynest.filters import DynamicEstimator, FilterConfig
from dynest.filters.layout import Trans
from dynest.filters.translational.filter import TranslationalFilter
from dynest.filters.translational.model import TranslationalModel
from dynest.identification.parameters import ImuNoise
from test_filters_jacobians import MODEL

G = 9.80665
NOISY = dataclasses.replace(MODEL, imu_noise=ImuNoise((0.3, 0.3, 0.4), (0.02, 0.02, 0.02)))


def _fly(est, t0, n, rng, *, accel=None, pos_every=100, pos_noise=0.001, acc_h=0.0):
    """Hover (or, with ``acc_h``, a horizontal circle of that acceleration seen by the
    position fixes only) at 1 kHz; ``accel(k, a)`` may replace the accelerometer sample."""
    p = None
    for k in range(n):
        t = t0 + k * 1000
        est.push_command(CommandSample(t, 0.474, 0.0, 0.0, 0.0))
        a = tuple(float(v) for v in rng.normal(0, 0.3, 3) + (0, 0, -G))
        if accel is not None:
            a = accel(k, a)
        est.push_imu(ImuSample(t, a, tuple(float(v) for v in rng.normal(0, 0.02, 3))))
        if k % 10 == 0:
            est.push_attitude(AttitudeSample(t, (1.0, 0.0, 0.0, 0.0)))
        if k % pos_every == 0:
            ts = t * 1e-6
            w = 2.0
            r = acc_h / (w * w)
            p = (r * math.cos(w * ts), r * math.sin(w * ts), -1.5)
            est.push_position(PositionSample(
                t, tuple(float(v) for v in np.asarray(p) + rng.normal(0, pos_noise, 3))))
    return t0 + n * 1000


def _pd(est) -> None:
    for P in est.covariances():
        np.linalg.cholesky(P)


def test_q_scaling_is_exact_van_loan_of_the_scaled_psd():
    cfg = FilterConfig()
    f = TranslationalFilter(MODEL, cfg, MODEL.hover_command)
    ad = f.tilt_adapter
    ad._s = 7.0
    Q = ad.q_matrix(2000, TranslationalModel.build(MODEL, cfg, 2e-3).Q)
    ref = TranslationalModel.build(
        MODEL, dataclasses.replace(cfg, trans_tilt_psd=7.0 * cfg.trans_tilt_psd), 2e-3).Q
    np.testing.assert_allclose(Q, ref, rtol=1e-9, atol=1e-18)


def test_config_bounds_are_validated():
    with pytest.raises(ValueError, match="adapt_q_scale_min"):
        FilterConfig(adapt_q_scale_min=2.0)
    with pytest.raises(ValueError, match="adapt_r_scale_min"):
        FilterConfig(adapt_r_scale_max=0.5)
    with pytest.raises(ValueError, match="accel_stuck_samples"):
        FilterConfig(accel_stuck_samples=1)


def test_stable_on_a_long_seeded_flight():
    """60 s: covariance positive definite throughout, scales within their bounds, no reset."""
    cfg = FilterConfig()
    est = DynamicEstimator(NOISY, cfg)
    rng = np.random.default_rng(11)
    t = 1000
    for _ in range(12):
        t = _fly(est, t, 5000, rng, acc_h=0.5)
        _pd(est)
        e = est.estimate
        assert all(math.isfinite(v) for v in e.pos_ned_m + e.vel_ned_m_s + e.accel_ned_m_s2)
        assert abs(e.pos_ned_m[2] + 1.5) < 0.05  # no divergence (fixes: 1 mm)
    a = est.trans.adaptation
    assert a.accel_windows >= 50 and a.tilt_windows >= 50
    assert cfg.adapt_q_scale_min <= a.tilt_psd_scale <= cfg.adapt_q_scale_max
    assert all(cfg.adapt_r_scale_min <= s <= cfg.adapt_r_scale_max for s in a.accel_r_scale)
    assert est.reset_counter == 0 and a.fault is None


def test_tilt_noise_grows_when_fixes_see_unmodelled_acceleration():
    """Fixes on a 0.5 m/s^2 circle the accelerometer does not see: the NIS leaves its band
    and the tilt PSD's scale grows (bounded); in hover it stays consistent."""
    still = DynamicEstimator(NOISY)
    _fly(still, 1000, 20000, np.random.default_rng(3))
    moving = DynamicEstimator(NOISY)
    _fly(moving, 1000, 20000, np.random.default_rng(3), acc_h=0.5)
    assert moving.trans.adaptation.tilt_updates >= 1
    assert moving.trans.adaptation.tilt_psd_scale > 2.0 * still.trans.adaptation.tilt_psd_scale
    assert moving.trans.adaptation.tilt_psd_scale <= FilterConfig().adapt_q_scale_max
    _pd(moving)


def test_stuck_accelerometer_is_rejected_and_reported_not_learned():
    est = DynamicEstimator(NOISY)
    rng = np.random.default_rng(5)
    t = _fly(est, 1000, 3000, rng)
    a = est.trans.adaptation
    r_before = est.trans.r3_acc
    stuck = (0.1, -0.2, -G)
    t = _fly(est, t, 500, rng, accel=lambda k, z: stuck)
    assert a.fault == "accel_stuck" and a.n_faults == 1
    assert a.accel_not_fused > 400
    assert est.trans.status_accel.rejected
    assert est.trans.r3_acc == r_before  # nothing learned while stuck
    _pd(est)
    _fly(est, t, 50, rng)
    assert a.fault is None  # it moves again: fused again


def test_biased_accelerometer_is_rejected_and_reported_not_learned_as_noise():
    est = DynamicEstimator(NOISY)
    rng = np.random.default_rng(6)
    t = _fly(est, 1000, 3000, rng)
    a = est.trans.adaptation
    r_before = est.trans.r3_acc[0]
    _fly(est, t, 2000, rng, accel=lambda k, z: (z[0] + 5.0, z[1], z[2]))
    assert a.fault == "accel_rejected" and a.n_faults >= 1
    assert est.trans.r3_acc[0] <= r_before  # the bias did not read as noise
    assert a.frozen in ("accel_gate", "accel_rejected")
    _pd(est)
    assert abs(est.estimate.accel_ned_m_s2[0]) < 0.5  # the model carried the axis


def test_adaptation_off_leaves_the_filter_as_configured():
    cfg = FilterConfig(adapt_tilt_noise=False, adapt_accel_noise=False)
    est = DynamicEstimator(NOISY, cfg)
    _fly(est, 1000, 3000, np.random.default_rng(2), acc_h=3.0)
    assert est.trans.tilt_adapter is None and est.trans.accel_adapter is None
    assert est.trans.adaptation.tilt_windows == 0
    assert est.trans.r3_acc == (0.09, 0.09, 0.16000000000000003)
    assert Trans.TILT_N == 11


def test_stuck_position_source_is_refused_and_reported_not_reset_onto():
    """A tracker that resends its last pose while the vehicle moves: refused after
    ``position_stuck_fixes`` repeats, no lock-out reset onto the frozen position."""
    est = DynamicEstimator(NOISY)
    rng = np.random.default_rng(8)
    t = _fly(est, 1000, 2000, rng)
    for k in range(30):  # 3 s of the same fix at 10 Hz while the accelerometer says 1 m/s^2
        tk = t + k * 100_000
        for j in range(100):
            ti = tk + j * 1000
            est.push_command(CommandSample(ti, 0.474, 0.0, 0.0, 0.0))
            est.push_imu(ImuSample(ti, tuple(float(v) for v in rng.normal(0, 0.3, 3)
                                             + (1.0, 0.0, -G)), (0.0, 0.0, 0.0)))
        est.push_position(PositionSample(tk, (0.0, 0.0, -1.5)))
    a = est.adaptation
    assert a.fault == "position_stuck" and a.n_faults == 1
    assert est.rejections["position_stuck"] >= 25
    assert est.reset_counter == 0
    assert est.estimate.pos_ned_m[0] > 1.0  # the model carried on, not snapped back
    _pd(est)
    est.push_position(PositionSample(t + 2_950_000, (4.0, 0.0, -1.5)))  # due: fused now
    assert a.fault is None
