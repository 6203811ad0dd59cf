"""The block measurement updates of the hot path equal the sequential scalar ones.

Given a filter with a random positive-definite covariance, when a gyro (2 axes) or an
accelerometer (3 axes) sample passing every gate is fused as one block, then state and
covariance equal those of the sequential scalar updates (diagonal R) to rounding; when one
axis fails its gate, only that axis is dropped (status rejected, the others fused). The
filters' views into their buffers survive ``copy.deepcopy``.
"""

from __future__ import annotations

import copy

import numpy as np

from dynest.filters import FilterConfig
from dynest.filters.layout import Rot, Trans
from dynest.filters.quat import qerror, qnormalize, rotmat
from dynest.filters.rotational import attitude, gyro
from dynest.filters.rotational.filter import RotationalFilter
from dynest.filters.translational import accel
from dynest.filters.translational.filter import TranslationalFilter
from test_filters_jacobians import MODEL

CFG = FilterConfig()
Q0 = qnormalize((0.95, 0.12, -0.2, 0.21))
R0 = rotmat(Q0)


def _random_pd(rng, n: int, scale: float) -> np.ndarray:
    A = rng.normal(size=(n, n))
    P = scale * (A @ A.T / n + 0.2 * np.eye(n))
    return 0.5 * (P + P.T)


def _rot(seed: int) -> RotationalFilter:
    rng = np.random.default_rng(seed)
    f = RotationalFilter(MODEL, CFG, Q0)
    f.P[:] = _random_pd(rng, Rot.N, 0.01)
    f.xk[:] = rng.normal(size=Rot.N_KIN)
    return f


def _trans(seed: int) -> TranslationalFilter:
    rng = np.random.default_rng(seed)
    f = TranslationalFilter(MODEL, CFG)
    f.P[:] = _random_pd(rng, Trans.N, 0.05)
    f.x[:] += rng.normal(size=Trans.N)
    f.predict(1000, R0, 0.5)
    return f


def test_gyro_block_equals_sequential_scalar_updates():
    for seed in range(3):
        a, b = _rot(seed), _rot(seed)
        gx = float(a.xk[Rot.OMEGA_X - Rot.KIN0]) + 0.05
        gy = float(a.xk[Rot.OMEGA_Y - Rot.KIN0]) - 0.08
        assert gyro.fuse_gyro(a, 1000, gx, gy)  # the block path (both gates pass)
        assert gyro._fuse_sequential(b, 1000, gx, gy)
        np.testing.assert_allclose(a.P, b.P, rtol=0, atol=1e-14)
        np.testing.assert_allclose(a.xk, b.xk, rtol=0, atol=1e-13)
        np.testing.assert_allclose(qerror(a.q, b.q), 0.0, atol=1e-13)
        assert a.status_gyro.innovation[0] == b.status_gyro.innovation[0]  # same prior
        assert a.status_gyro.fused and not a.status_gyro.rejected
        np.linalg.cholesky(a.P)


def test_attitude_block_equals_the_previous_sequential_scalar_updates():
    for seed in range(4):
        a, b = _rot(seed), _rot(seed)
        rng = np.random.default_rng(100 + seed)
        q_meas = qnormalize(tuple(np.array(a.q) + 0.02 * rng.normal(size=4)))
        z = qerror(a.q, q_meas)
        assert attitude.fuse_attitude(a, 1000, q_meas)  # the block
        attitude._fuse_sequential(b, z)  # the formulation before the block
        b.inject()
        np.testing.assert_allclose(a.P, b.P, rtol=0, atol=1e-14)
        np.testing.assert_allclose(a.xk, b.xk, rtol=0, atol=1e-13)
        np.testing.assert_allclose(qerror(a.q, b.q), 0.0, atol=1e-13)
        assert not np.array_equal(a.xk, _rot(seed).xk)  # it did correct the state
        assert a.status_attitude.fused and not np.any(a.dx)
        np.linalg.cholesky(a.P)


def test_gyro_spike_on_one_axis_drops_only_that_axis():
    f = _rot(4)
    wx0 = float(f.xk[Rot.OMEGA_X - Rot.KIN0])
    wy0 = float(f.xk[Rot.OMEGA_Y - Rot.KIN0])
    assert not f.fuse_gyro(1000, wx0 + 50.0, wy0 + 0.05)  # x: far outside its gate
    st = f.status_gyro
    assert st.rejected and st.fused and st.n_fused == 1 and st.n_rejected == 1
    assert st.test_ratio[0] > 1.0 >= st.test_ratio[1]
    assert float(f.xk[Rot.OMEGA_Y - Rot.KIN0]) != wy0  # y fused
    np.linalg.cholesky(f.P)


def test_accel_block_equals_sequential_scalar_updates():
    for seed in range(3):
        a, b = _trans(seed), _trans(seed)
        z = tuple((a.H @ a.x + np.array([0.3, -0.2, 0.4])).tolist())
        assert accel.fuse_accel(a, 1000, z) == 3 and a.ring_block[a.head]
        assert accel._fuse_sequential(b, 1000, z) == 3
        np.testing.assert_allclose(a.P, b.P, rtol=0, atol=1e-14)
        np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-13)
        # the stored gains reproduce the update: (I - K H) from both forms
        K = a.ring_Kt[a.head].T
        A_block = np.eye(Trans.N) - K @ a.ring_Hb[a.head]
        A_seq = np.eye(Trans.N)
        for j in range(b.ring_nk[b.head]):
            A_seq = (np.eye(Trans.N) - np.outer(b.ring_K[b.head, j], b.ring_H[b.head, j])) @ A_seq
        np.testing.assert_allclose(A_block, A_seq, rtol=0, atol=1e-12)


def test_filters_survive_deepcopy_with_their_views():
    t = _trans(5)
    c = copy.deepcopy(t)
    assert np.shares_memory(c.x, c.Px) and np.shares_memory(c.P, c.Px)
    assert np.shares_memory(c.F, c.Fa) and np.shares_memory(c.H, c.Ha)
    assert not np.shares_memory(c.Px, t.Px)
    x0 = t.x.copy()
    c.predict(1000, R0, 0.6)
    np.testing.assert_array_equal(t.x, x0)
    assert not np.array_equal(c.x, x0)
    r = _rot(6)
    rc = copy.deepcopy(r)
    assert np.shares_memory(rc.P_omega, rc.P) and np.shares_memory(rc.F_att, rc.F)
    gx = float(rc.xk[Rot.OMEGA_X - Rot.KIN0]) + 0.05
    gy = float(rc.xk[Rot.OMEGA_Y - Rot.KIN0])
    P0 = r.P.copy()
    rc.fuse_gyro(1000, gx, gy)
    np.testing.assert_array_equal(r.P, P0)


def test_npcall_dot_is_numpys_dot_bit_for_bit():
    """Given the shapes the filters multiply (plain, transposed views, matrix-vector), when
    the hot paths' dispatcher-free ``dot`` writes into ``out``, then it returns ``out`` holding
    exactly numpy's ``np.dot``."""
    from dynest.filters.npcall import dot

    rng = np.random.default_rng(3)
    for sa, sb in (((11, 11), (11, 11)), ((3, 2), (2, 11)), ((14, 13), (13, 13)),
                   ((8, 10), (10,)), ((4, 3), (3, 11))):
        a, b = rng.normal(size=sa), rng.normal(size=sb)
        for x, y in ((a, b), (np.ascontiguousarray(a.T).T, b)):
            out = np.empty(np.dot(x, y).shape)
            assert dot(x, y, out=out) is out
            assert np.array_equal(out, np.dot(x, y))
        if sa[0] == sb[0] == sa[1]:
            out = np.empty(sa)
            dot(a, b.T, out=out)  # the F P F^T shape: a transposed view as the right factor
            assert np.array_equal(out, np.dot(a, b.T))
