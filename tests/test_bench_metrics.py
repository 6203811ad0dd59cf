"""Bench metrics: exact RMSE on synthetic data, lag recovery, noise measure, tables."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from dynest.filters import metrics as M
from dynest.tools.bench.scenario import EstimateArrays


def test_rmse_is_exact_per_column():
    ref = np.zeros((1000, 3))
    x = ref.copy()
    x[:, 0] = 0.25
    x[:, 1] = np.where(np.arange(1000) % 2, 1.0, -1.0)
    x[:, 2] = np.r_[np.full(500, 3.0), np.zeros(500)]
    np.testing.assert_allclose(M.rmse(x, ref), [0.25, 1.0, math.sqrt(4.5)], rtol=1e-12)
    x[3, 1] = np.nan
    assert math.isnan(M.rmse(x, ref)[1])  # never skipped silently


def _fake(n=2001, pos_off=(0.01, -0.02, 0.0), omega_off=0.003, roll=0.1):
    t = np.arange(n, dtype=np.int64) * 1000
    half = 0.5 * roll
    q = np.tile([math.cos(half), math.sin(half), 0.0, 0.0], (n, 1))
    z3 = np.zeros((n, 3))
    rec = SimpleNamespace(truth_t_us=t, truth_pos=z3, truth_vel=z3, truth_accel=z3,
                          truth_q=q, truth_omega=z3)
    qe = np.tile([math.cos(half + 0.01), math.sin(half + 0.01), 0.0, 0.0], (n, 1))
    est = EstimateArrays(
        name="fake", t_us=t, q_ned_from_body=qe, omega_frd_rad_s=z3 + omega_off,
        alpha_frd_rad_s2=z3, pos_ned_m=z3 + np.array(pos_off), vel_ned_m_s=z3,
        accel_ned_m_s2=z3, specific_force_frd_m_s2=z3, pos_var_ned_m2=z3, vel_var_ned_m2_s2=z3,
    )
    return est, rec


def test_accuracy_against_interpolated_truth_and_window():
    est, rec = _fake()
    acc = M.accuracy(est, rec, t_start_s=0.5, t_end_s=1.5)
    assert acc["samples"] == 1001
    np.testing.assert_allclose(acc["pos"]["per_axis"], [0.01, 0.02, 0.0], atol=1e-15)
    assert acc["pos"]["mean"] == pytest.approx(0.01)
    np.testing.assert_allclose(acc["omega"]["per_axis"], [0.003, 0.003])
    np.testing.assert_allclose(acc["angle"]["per_axis"], [0.02, 0.0], atol=1e-12)
    # estimates between truth samples use the interpolated truth
    rec.truth_pos = np.stack([np.arange(len(rec.truth_t_us)) * 1e-3] * 3, axis=1)
    est.t_us = est.t_us + 500
    est.pos_ned_m = rec.truth_pos + 0.5e-3
    assert M.accuracy(est, rec, 0.1, 1.5)["pos"]["mean"] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("delay_ms", [3.4, -2.7, 0.0, 12.25])
def test_lag_of_a_delayed_sine_is_recovered(delay_ms):
    rate = 1000.0
    t = np.arange(10_000) / rate

    def sig(tt):
        return np.sin(2 * math.pi * 0.7 * tt) + 0.5 * np.sin(2 * math.pi * 2.3 * tt + 1.0)

    truth = sig(t)
    est = sig(t - delay_ms * 1e-3)
    assert M.lag_ms(est, truth, rate) == pytest.approx(delay_ms, abs=0.2)
    # white noise: 0.05 per sample (SNR ~25 dB); the 0.1-5 Hz band keeps ~1 % of it
    noisy = est + np.random.default_rng(0).normal(0.0, 0.05, size=t.size)
    assert M.lag_ms(noisy, truth, rate) == pytest.approx(delay_ms, abs=0.2)


def test_lag_beyond_the_search_range_is_nan():
    t = np.arange(5000) / 1000.0
    x = np.sin(2 * math.pi * 1.0 * t)
    assert math.isnan(M.lag_ms(np.sin(2 * math.pi * (t - 0.2)), x, 1000.0, max_lag_s=0.05))
    assert math.isnan(M.lag_ms(np.zeros_like(x), x, 1000.0))


def test_noise_rms_ignores_slow_error():
    t = np.arange(20_000) / 1000.0
    rng = np.random.default_rng(2)
    white = rng.normal(0.0, 0.1, t.size)
    slow = 0.5 * np.sin(2 * math.pi * 0.2 * t)
    n = M.noise_rms(np.stack([white + slow, slow], axis=1), 1000.0, highpass_hz=2.0)
    assert n[0] == pytest.approx(0.1, rel=0.03) and n[1] < 0.002


def test_tables_have_the_paper_rows_and_one_column_per_estimator_and_rate():
    est, rec = _fake()
    acc = M.accuracy(est, rec)
    text = M.format_rmse_table({"a": {"300 Hz": acc, "10 Hz": acc}, "b": {"300 Hz": acc}})
    lines = text.splitlines()
    assert "a 300 Hz" in lines[1] and "a 10 Hz" in lines[1] and "b 300 Hz" in lines[1]
    labels = [r[2] for r in M.ROWS]
    assert labels == ["pos x", "pos y", "pos z", "vel x", "vel y", "vel z", "acc x", "acc y",
                      "acc z", "angle roll", "angle pitch", "omega x", "omega y"]
    assert lines[2].split()[3:] == ["0.0100", "0.0100", "0.0100", "-"]  # b has no 10 Hz run
