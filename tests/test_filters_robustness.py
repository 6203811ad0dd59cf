"""Bad input: NaN, inf, duplicated, backwards and gapped timestamps.

Given a running estimator, when a bad sample arrives, then it is rejected or handled with a
counter for its reason, the estimate stays finite and both covariances stay positive
definite.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from dynest.companion.samples import AttitudeSample, CommandSample, ImuSample, PositionSample
from dynest.filters import DynamicEstimator, FilterConfig
from test_filters_jacobians import MODEL

G = 9.80665


def _finite(e) -> bool:
    vals = [v for f in e.__slots__ if f != "t_us" for v in getattr(e, f)]
    return all(math.isfinite(v) for v in vals)


def _pd(est: DynamicEstimator) -> None:
    for P in est.covariances():
        assert np.array_equal(P, P.T)
        np.linalg.cholesky(P)


def _hover(est: DynamicEstimator, t0: int, n: int, dt: int = 1000):
    rng = np.random.default_rng(t0)
    e = None
    for k in range(n):
        t = t0 + k * dt
        est.push_command(CommandSample(t, 0.474, 0.0, 0.0, 0.0))
        e = est.push_imu(ImuSample(t, tuple(rng.normal(0, 0.2, 3) + (0, 0, -G)),
                                   tuple(rng.normal(0, 0.02, 3))))
        if k % 10 == 0:
            est.push_attitude(AttitudeSample(t, (1.0, 0.0, 0.0, 0.0)))
        if k % 100 == 0:
            est.push_position(PositionSample(t - 4000, (0.0, 0.0, -1.5)))
    return e, t0 + n * dt


@pytest.fixture
def est():
    e = DynamicEstimator(MODEL)
    _hover(e, 1000, 300)
    return e


NAN, INF = math.nan, math.inf


@pytest.mark.parametrize("bad", [NAN, INF, -INF])
def test_non_finite_samples_are_rejected(est, bad):
    t = est._t_us + 1000
    assert est.push_imu(ImuSample(t, (0.0, bad, -G), (0.0, 0.0, 0.0))) is None
    assert est.push_imu(ImuSample(t, (0.0, 0.0, -G), (bad, 0.0, 0.0))) is None
    est.push_command(CommandSample(t, bad, 0.0, 0.0, 0.0))
    est.push_attitude(AttitudeSample(t, (bad, 0.0, 0.0, 0.0)))
    est.push_position(PositionSample(t, (0.0, bad, 0.0)))
    r = est.rejections
    assert r["imu_non_finite"] == 2
    assert r["command_non_finite"] == 1
    assert r["attitude_non_finite"] == 1
    assert r["position_non_finite"] == 1
    e, _ = _hover(est, t, 50)
    assert _finite(e)
    _pd(est)


def test_duplicated_and_backwards_timestamps(est):
    t = est._t_us
    good = ImuSample(t, (0.0, 0.0, -G), (0.0, 0.0, 0.0))
    assert est.push_imu(good) is None  # duplicate of the last tick
    assert est.push_imu(ImuSample(t - 5000, (0.0, 0.0, -G), (0.0, 0.0, 0.0))) is None
    est.push_command(CommandSample(t - 1000, 0.5, 0.0, 0.0, 0.0))
    est.push_command(CommandSample(t - 1000, 0.5, 0.0, 0.0, 0.0))
    assert est.rejections["imu_duplicate"] == 1
    assert est.rejections["imu_backwards"] == 1
    assert est.rejections["command_backwards"] + est.rejections["command_duplicate"] == 2
    e, _ = _hover(est, t + 1000, 50)
    assert _finite(e)
    _pd(est)


@pytest.mark.parametrize("gap_us", [3_000, 40_000, 2_000_000])
def test_gapped_timestamps(est, gap_us):
    t = est._t_us + gap_us
    e, _ = _hover(est, t, 100)
    key = "imu_gap_reset" if gap_us > 100_000 else "imu_gap"
    assert est.rejections[key] == 1
    assert _finite(e)
    assert abs(e.pos_ned_m[2] + 1.5) < 0.2
    _pd(est)


def test_position_outlier_is_gated_and_recorded(est):
    t = est._t_us
    est.push_position(PositionSample(t - 2000, (5.0, 0.0, -1.5)))
    st = est.status["position"]
    assert st.rejected and not st.fused
    assert st.test_ratio[0] > 1.0
    assert est.rejections["position_gate"] == 1
    _pd(est)


def test_position_too_old_is_rejected(est):
    # a fix newer than the last one but older than the TDEKF's history
    t_last = est._t_pos_us
    rng = np.random.default_rng(11)
    for _ in range(int(est.config.history_s * 1e3) + 100):  # no fixes for longer than it
        t = est._t_us + 1000
        est.push_imu(ImuSample(t, tuple(rng.normal(0, 0.2, 3) + (0, 0, -G)), (0.0, 0.0, 0.0)))
    t_fix = est._t_us - int(est.config.history_s * 1e6) - 50_000
    assert t_fix > t_last
    est.push_position(PositionSample(t_fix, (0.0, 0.0, -1.5)))
    assert est.rejections["position_too_old"] == 1
    est.push_position(PositionSample(t_last - 10_000_000, (0.0, 0.0, -1.5)))
    assert est.rejections["position_backwards"] == 1  # older than the last fix


def test_status_records_are_filled(est):
    st = est.status
    assert set(st) == {"gyro", "attitude", "accel", "position"}
    for name, s in st.items():
        assert s.n_fused > 0, name
        assert s.time_last_fuse_us is not None
        assert len(s.innovation) == len(s.test_ratio) == len(s.innovation_variance)
        assert all(v > 0.0 for v in s.innovation_variance)
        assert all(0.0 <= r <= 1.0 for r in s.test_ratio)


def test_sustained_position_offset_resets_after_the_rejection_timeout(est):
    # given a running estimator, when the fixes jump by 2 m (a re-origined mocap frame) and
    # stay there, then they are gated until the timeout and the position is then reset to
    # them (counted), after which they fuse again; a single outlier never resets
    st = est.status["position"]
    timeout_us = int(est.config.position_reset_timeout_s * 1e6)
    rng = np.random.default_rng(5)
    t = est._t_us
    first_jump = t + 1000
    for k in range(1, 1201):
        t = est._t_us + 1000
        est.push_command(CommandSample(t, 0.474, 0.0, 0.0, 0.0))
        e = est.push_imu(ImuSample(t, tuple(rng.normal(0, 0.2, 3) + (0, 0, -G)),
                                   tuple(rng.normal(0, 0.02, 3))))
        if k % 10 == 0:
            est.push_attitude(AttitudeSample(t, (1.0, 0.0, 0.0, 0.0)))
        if k % 100 == 0:
            est.push_position(PositionSample(t - 4000, (2.0, 0.0, -1.5)))
            if st.reset_counter == 0:
                assert st.rejected and t - 4000 - first_jump < timeout_us + 200_000
    assert st.reset_counter == 1 == est.reset_counter
    assert est.rejections["position_reset"] == 1
    assert st.reset_reason == "gate_timeout"
    assert st.fused and not st.rejected  # fusing again in the new frame
    assert abs(e.pos_ned_m[0] - 2.0) < 0.05 and abs(e.pos_ned_m[2] + 1.5) < 0.05
    assert _finite(e)
    _pd(est)


def test_single_position_outlier_does_not_reset(est):
    est.push_position(PositionSample(est._t_us - 2000, (5.0, 0.0, -1.5)))
    _hover(est, est._t_us + 1000, 1500)
    st = est.status["position"]
    assert st.reset_counter == 0 and est.rejections["position_gate"] == 1
    assert st.fused and st.consecutive_rejected == 0


def test_late_attitude_sample_is_carried_to_the_filter_time():
    """Yawing at 1 rad/s: an attitude sample measured 20 ms before the filter's time agrees
    with the filter once carried forward with the estimated rate (else a 0.02 rad error)."""
    from dynest.filters.quat import qexp_mul

    e = DynamicEstimator(MODEL)
    e.push_attitude(AttitudeSample(0, (1.0, 0.0, 0.0, 0.0)))
    e.push_command(CommandSample(0, 0.474, 0.0, 0.0, 0.0))
    for k in range(101):
        e.push_imu(ImuSample(k * 1000, (0.0, 0.0, -9.80665), (0.0, 0.0, 1.0)))
    t_meas = 80_000  # filter at 100 ms
    q_meas = qexp_mul((1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 1.0 * t_meas * 1e-6)
    e.push_attitude(AttitudeSample(t_meas, q_meas))
    st = e.status["attitude"]
    assert st.fused
    assert abs(st.innovation[2]) < 2e-3


@pytest.mark.parametrize("latency_s", [0.0, 0.004])
@pytest.mark.parametrize("ahead_us", [0, 6_000], ids=["fused_at_once", "still_pending"])
def test_duplicate_and_backwards_position_fixes_are_rejected(latency_s, ahead_us):
    """Regression (issue 13, item 4): with ``position_latency_s`` set, the stamp check
    compared the raw stamp with the latency-shifted pending one, so a repeated or older fix
    was accepted (and fused twice). Given a running estimator, when a fix stamped ``t``
    (arrival stamps: shifted by the latency) is pushed again, or one stamped before it, then
    both are rejected by reason and the fix is fused once, whether the first one was already
    fused or is still waiting for the filter to reach its time."""
    e = DynamicEstimator(MODEL, FilterConfig(position_latency_s=latency_s))
    _hover(e, 1000, 300)
    st = e.status["position"]
    n0 = st.n_fused
    t_fix = e._t_us + ahead_us
    fix = PositionSample(t_fix, (0.0, 0.0, -1.5))
    e.push_position(fix)
    e.push_position(fix)  # the same fix again (a repeated datagram)
    e.push_position(PositionSample(t_fix - 1000, (0.0, 0.0, -1.5)))  # older than the last
    assert e.rejections["position_duplicate"] == 1
    assert e.rejections["position_backwards"] == 1
    rng = np.random.default_rng(7)
    for _ in range(10):  # the filter passes every stamp (no fixes of its own)
        t = e._t_us + 1000
        e.push_command(CommandSample(t, 0.474, 0.0, 0.0, 0.0))
        e.push_imu(ImuSample(t, tuple(rng.normal(0, 0.2, 3) + (0, 0, -G)),
                             tuple(rng.normal(0, 0.02, 3))))
    assert st.n_fused - n0 == 1  # fused once
    e.push_position(PositionSample(t_fix + 1000, (0.0, 0.0, -1.5)))  # a newer one is fine
    assert st.n_fused - n0 == 2
    assert e.rejections["position_duplicate"] == 1 and e.rejections["position_backwards"] == 1
    _pd(e)
