"""The Mahony orientation source: level start, convergence to the true tilt, gyro bias."""

from __future__ import annotations

import math

import numpy as np

from dynest.filters.orientation import MahonyOrientation
from dynest.filters.quat import qexp_mul, rotmat

G = 9.80665


def _specific_force(q) -> tuple[float, float, float]:
    """FRD specific force of a vehicle at rest with attitude q: R^T (0, 0, -g)."""
    R = rotmat(q)
    return tuple(-G * R[2][j] for j in range(3))


def test_level_reads_roll_and_pitch_from_gravity():
    q = qexp_mul((1.0, 0.0, 0.0, 0.0), 0.2, -0.1, 0.0)
    m = MahonyOrientation()
    ql = m.level(_specific_force(q))
    R, Rl = rotmat(q), rotmat(ql)
    np.testing.assert_allclose(R[2], Rl[2], atol=1e-9)  # the down axis (tilt) matches
    assert m.initialised


def test_converges_from_a_wrong_tilt_and_learns_the_gyro_bias():
    q_true = qexp_mul((1.0, 0.0, 0.0, 0.0), 0.15, 0.1, 0.0)
    bias = (0.02, -0.015, 0.0)
    rng = np.random.default_rng(1)
    m = MahonyOrientation(kp=1.0, ki=0.1, q0=(1.0, 0.0, 0.0, 0.0))
    f = _specific_force(q_true)
    for _ in range(60000):  # 60 s at 1 kHz, at rest
        gyro = tuple(bias[j] + float(rng.normal(0, 0.01)) for j in range(3))
        acc = tuple(f[j] + float(rng.normal(0, 0.2)) for j in range(3))
        m.update(gyro, acc, 1e-3)
    R, Rm = rotmat(q_true), rotmat(m.q)
    tilt_err = math.acos(min(1.0, sum(R[2][j] * Rm[2][j] for j in range(3))))
    assert tilt_err < 0.005
    np.testing.assert_allclose(m.bias[:2], [-bias[0], -bias[1]], atol=0.004)


def test_known_acceleration_removes_the_tilt_bias_of_accelerated_flight():
    """Constant 2 m/s^2 north acceleration, vehicle pitched to produce it: with the
    acceleration passed in, the tilt stays right; without, it leans toward the apparent
    vertical."""
    a_n = 2.0
    pitch = -math.atan2(a_n, G)  # nose down accelerates north
    q_true = qexp_mul((1.0, 0.0, 0.0, 0.0), 0.0, pitch, 0.0)
    R = rotmat(q_true)
    f_ned = (a_n, 0.0, -G)
    f = tuple(sum(R[i][j] * f_ned[i] for i in range(3)) for j in range(3))
    out = {}
    for known in (True, False):
        m = MahonyOrientation(kp=1.0, ki=0.0, q0=q_true)
        for _ in range(20000):
            m.update((0.0, 0.0, 0.0), f, 1e-3, (a_n, 0.0, 0.0) if known else (0.0, 0.0, 0.0))
        Rm = rotmat(m.q)
        out[known] = math.acos(min(1.0, sum(R[2][j] * Rm[2][j] for j in range(3))))
    assert out[True] < 1e-6
    assert out[False] > 0.15  # atan(2 / 9.81) = 0.2 rad toward the apparent vertical
