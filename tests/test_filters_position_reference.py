"""The delayed position fusion against a straightforward reference (Larsen's correction).

Given a TDEKF run with block and sequential (one axis gated) accelerometer updates, a history
ring that wraps, and fixes measured 0 .. 40 ticks back (also between two ticks), when a
sequence of fixes in stamp order is fused by
:func:`~dynest.filters.translational.position.fuse_position` on one copy and by the
reference below on another (the textbook formulation: explicit
``A_k = prod (I - K_j h_j) F_k``, ``S^-1`` by ``np.linalg.inv``, every slot fully updated,
one at a time), each onto its own corrected history, then the live states agree to rounding,
and so do the stored slots a later fix can read (from the fix's own on: ``fuse_position``
corrects a past slot only when a later fix reads it; :func:`settle_history` applies what is
pending).
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from dynest.filters import FilterConfig
from dynest.filters.layout import Trans
from dynest.filters.quat import qnormalize, rotmat
from dynest.filters.translational.filter import TranslationalFilter
from dynest.filters.translational.position import fuse_position, settle_history
from test_filters_jacobians import MODEL

N = Trans.N


def _reference_fuse(f: TranslationalFilter, t_meas_us: int, z, r: float,
                    steps: dict[int, tuple]) -> None:
    """Larsen's delayed-state correction, written out (gate assumed passed); ``steps``: per
    ring slot the step's ``F`` and accelerometer updates as the run recorded them (not the
    filter's ring)."""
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
        F, updates = steps[k]
        A = F.copy()
        for K, H_acc in updates:
            A = (np.eye(N) - K @ H_acc) @ A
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


def _run(seed: int, ticks: int):
    """A run, its generator, and per ring slot the step's ``F`` and its accelerometer
    updates ``(K, H)`` (the block one, or each scalar one), recorded from the filter."""
    rng = np.random.default_rng(seed)
    cfg = FilterConfig(history_s=0.05)  # a short ring (51 slots) so it wraps
    f = TranslationalFilter(MODEL, cfg)
    R = rotmat(qnormalize((0.97, 0.1, -0.15, 0.12)))
    f.end_tick(0)
    steps: dict[int, tuple] = {}
    for k in range(ticks):
        f.predict(1000, R, 0.47 + 0.05 * rng.normal())
        F = f.F.copy()
        z = f.H @ f.x + 0.3 * rng.normal(size=3)
        if k % 7 == 3:
            z[k % 3] += 50.0  # one axis fails its gate: the sequential path (2 updates)
        f.fuse_accel((k + 1) * 1000, R, tuple(z.tolist()))
        h = f.head
        if f.ring_block[h]:
            updates = [(f.ring_Kt[h].T.copy(), f.H.copy())]
        else:
            updates = [(f.ring_K[h, j][:, None].copy(), f.ring_H[h, j][None, :].copy())
                       for j in range(f.ring_nk[h])]
        steps[h] = (F, updates)
        f.end_tick((k + 1) * 1000)
    return f, rng, steps


# fixes as (ticks back, microseconds before that tick), in stamp order: (1) lags 40 .. 0;
# (2) six fixes pending at once (more than the correction buffers: the oldest is applied
# whole), two in one tick interval (the slot's correction applied once), then a jump ahead
SEQUENCES = (
    ((40, 0), (17, 400), (5, 700), (2, 100), (1, 900), (0, 0)),
    ((40, 600), (39, 0), (38, 300), (37, 0), (36, 800), (35, 900), (35, 200), (20, 0),
     (3, 500), (0, 0)),
)


@pytest.mark.parametrize("sequence", SEQUENCES, ids=["lags", "many_pending"])
def test_fuse_position_matches_the_reference_on_every_slot(sequence):
    for seed, ticks in ((1, 30), (2, 75), (3, 130)):  # (3): the ring wrapped twice
        f, rng, steps = _run(seed, ticks)
        assert any(not b and n for b, n in zip(f.ring_block, f.ring_nk, strict=True))
        a, b = copy.deepcopy(f), copy.deepcopy(f)  # fast path, reference path
        t_last = -1
        for back, sub_us in sequence:
            if back >= f.count - 1:
                continue
            t_meas = f.t_us - back * 1000 - sub_us
            assert t_meas > t_last
            t_last = t_meas
            z = tuple((f.ring_x[f.history_index(t_meas)][Trans.POS]
                       + 0.01 * rng.normal(size=3)).tolist())
            before = a.ring_Px.copy()
            assert fuse_position(a, t_meas, z, 1e-4) is None
            _reference_fuse(b, t_meas, z, 1e-4, steps)
            np.testing.assert_allclose(a.Px, b.Px, rtol=1e-11, atol=1e-14)
            settled = copy.deepcopy(a)  # the past slots' corrections, applied now
            settle_history(settled)
            m = f.history_index(t_meas)  # slots a later fix may read: m .. head
            live = [k % f.ring_len for k in range(m, m + (f.head - m) % f.ring_len + 1)]
            np.testing.assert_allclose(settled.ring_Px[live], b.ring_Px[live],
                                       rtol=1e-11, atol=1e-14)
            np.testing.assert_array_equal(a.ring_Px[a.head], a.Px)  # the head slot: all
            assert not np.array_equal(settled.ring_Px, before)  # it did move the state


def test_a_fix_older_than_the_previous_one_is_refused_untouched():
    """The lazy correction of past slots relies on fixes in stamp order (the estimator
    rejects the others before): called directly out of order, the filter refuses."""
    f, rng, _ = _run(4, 60)
    t = f.t_us - 10_000
    z = tuple(f.ring_x[f.history_index(t)][Trans.POS].tolist())
    assert fuse_position(f, t, z, 1e-4) is None
    before = f.ring_Px.copy(), f.Px.copy()
    assert fuse_position(f, t - 2_000, z, 1e-4) == "backwards"
    np.testing.assert_array_equal(f.ring_Px, before[0])
    np.testing.assert_array_equal(f.Px, before[1])
    assert fuse_position(f, t, z, 1e-4) is None  # the same time again: a second fix, fused
