"""The delayed position fusion against a straightforward reference (Larsen's correction).

Given a TDEKF run with block and sequential (one axis gated) accelerometer updates, a history
ring that wraps, and fixes measured 0 .. 40 ticks back (also between two ticks), when each fix
is fused by :func:`~dynest.filters.translational.position.fuse_position` and by the reference
below (the textbook formulation: explicit ``A_k = prod (I - K_j h_j) F_k``, ``S^-1`` by
``np.linalg.inv``, one slot at a time), then the live state and every stored slot agree to
rounding.
"""

from __future__ import annotations

import copy

import numpy as np

from dynest.filters import FilterConfig
from dynest.filters.layout import Trans
from dynest.filters.quat import qnormalize, rotmat
from dynest.filters.translational.filter import TranslationalFilter
from dynest.filters.translational.position import fuse_position
from test_filters_jacobians import MODEL

N = Trans.N


def _reference_fuse(f: TranslationalFilter, t_meas_us: int, z, r: float) -> None:
    """Larsen's delayed-state correction, written out (gate assumed passed)."""
    m = f.history_index(t_meas_us)
    tau = (t_meas_us - f.ring_t[m]) * 1e-6
    H = np.zeros((3, N))
    H[:, Trans.POS] = np.eye(3)
    H[:, Trans.VEL] = tau * np.eye(3)
    Pm, xm = f.ring_P[m].copy(), f.ring_x[m].copy()
    Sinv = np.linalg.inv(H @ Pm @ H.T + r * np.eye(3))
    nu = np.asarray(z) - H @ xm
    slots, Cs = [m], [Pm @ H.T]
    k = m
    while k != f.head:
        k = (k + 1) % f.ring_len
        A = f.ring_F[k].copy()
        if f.ring_block[k]:
            A = (np.eye(N) - f.ring_Kt[k].T @ f.ring_Hb[k]) @ A
        else:
            for j in range(f.ring_nk[k]):
                A = (np.eye(N) - np.outer(f.ring_K[k, j], f.ring_H[k, j])) @ A
        slots.append(k)
        Cs.append(A @ Cs[-1])
    for k, C in zip(slots, Cs, strict=True):
        live = k == f.head
        P = f.P if live else f.ring_P[k]
        x = f.x if live else f.ring_x[k]
        x += C @ Sinv @ nu
        Pn = P - C @ Sinv @ C.T
        P[:] = 0.5 * (Pn + Pn.T)
    f.ring_Px[f.head] = f.Px


def _run(seed: int, ticks: int) -> tuple[TranslationalFilter, list[np.ndarray]]:
    rng = np.random.default_rng(seed)
    cfg = FilterConfig(history_s=0.05)  # a short ring (51 slots) so it wraps
    f = TranslationalFilter(MODEL, cfg)
    R = rotmat(qnormalize((0.97, 0.1, -0.15, 0.12)))
    f.end_tick(0)
    for k in range(ticks):
        f.predict(1000, R, 0.47 + 0.05 * rng.normal())
        z = f.H @ f.x + 0.3 * rng.normal(size=3)
        if k % 7 == 3:
            z[k % 3] += 50.0  # one axis fails its gate: the sequential path (2 updates)
        f.fuse_accel((k + 1) * 1000, R, tuple(z.tolist()))
        f.end_tick((k + 1) * 1000)
    return f, rng


def test_fuse_position_matches_the_reference_on_every_slot():
    for seed, ticks in ((1, 30), (2, 75), (3, 130)):  # (3): the ring wrapped twice
        f, rng = _run(seed, ticks)
        assert any(not b and n for b, n in zip(f.ring_block, f.ring_nk, strict=True))
        for back in (0, 1, 2, 5, 17, 40):
            if back >= f.count - 1:
                continue
            t_meas = f.t_us - back * 1000 - int(rng.integers(0, 1000)) * (back > 0)
            z = tuple((f.ring_x[f.history_index(t_meas)][Trans.POS]
                       + 0.01 * rng.normal(size=3)).tolist())
            a, b = copy.deepcopy(f), copy.deepcopy(f)
            assert fuse_position(a, t_meas, z, 1e-4) is None
            _reference_fuse(b, t_meas, z, 1e-4)
            np.testing.assert_allclose(a.Px, b.Px, rtol=1e-11, atol=1e-14)
            np.testing.assert_allclose(a.ring_Px, b.ring_Px, rtol=1e-11, atol=1e-14)
            assert not np.array_equal(a.ring_Px, f.ring_Px)  # it did move the state
            f = a  # fuse the next fix onto the corrected history
