"""TDEKF accelerometer update (paper's accelerometer model and H_acc).

The accelerometer measures the body specific acceleration ``a_bs_B`` (calibrated, aligned,
bias removed, as the paper assumes). With our slot (``a_bs = model + d``) the measurement
is linear in the state for the current ``R``::

    a_bs_j = -(1/T_Lambda_j) (R^T v_W)_j + d_j - delta_jz a_T,   h_j = d a_bs_j / dx

Three scalar sequential updates, each gated on its own innovation (a vibration spike on one
axis does not discard the others); the status record holds all three, ``rejected`` if any
axis was. The gains and rows are kept for the delayed position fusion (Larsen's
correction needs the updates that happened since the measurement time).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from dynest.filters.layout import Trans
from dynest.filters.npcall import dot as _dot
from dynest.filters.status import fill_status, mark_fused

if TYPE_CHECKING:
    from dynest.filters.translational.filter import TranslationalFilter

__all__ = ["fuse_accel", "set_accel_rows"]

_V0, _V1 = Trans.VEL.start, Trans.VEL.stop


def set_accel_rows(f: TranslationalFilter, R: tuple[tuple[float, float, float], ...]) -> None:
    """Write the ``R``-dependent entries of the three rows ``h_j`` into ``f.H``.

    (:func:`.predict.step_model` writes the same values for the step's ``R``.)
    """
    dx, dy, dz = f.model.drag
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    a0, a1, a2 = -dx * r00, -dx * r10, -dx * r20
    b0, b1, b2 = -dy * r01, -dy * r11, -dy * r21
    c0, c1, c2 = -dz * r02, -dz * r12, -dz * r22
    f.Hv[:] = ((a0, a1, a2), (b0, b1, b2), (c0, c1, c2))
    f.hv = (a0, a1, a2, b0, b1, b2, c0, c1, c2)
    f.rows_R = R


def _fuse_sequential(f: TranslationalFilter, t_us: int, z: tuple[float, float, float]) -> int:
    """Scalar sequential fusion, each axis gated on its own innovation.

    Hot path: the scalar update of :mod:`dynest.filters.update` inlined on preallocated
    buffers (``P - c c^T / S``, the Joseph form for the optimal gain), the gain written
    straight into the history ring.
    """
    P, x, H, r3, gate = f.P, f.x, f.H, f.r3_acc, f.gate_acc
    fu = f.fuser
    c, o, cc, cr, tmp = fu.c, fu.outer, fu._cc, fu._cr, f.xtmp
    slot = f.head
    ring_k, ring_h = f.ring_K[slot], f.ring_H[slot]
    dot, mul = _dot, np.multiply
    g2 = gate * gate
    innovs, svars = [], []
    n = 0
    for j in range(3):
        h = H[j]
        dot(P, h, out=c)
        s = float(dot(h, c)) + r3[j]
        v = z[j] - float(dot(h, x))
        innovs.append(v)
        svars.append(s)
        if v * v <= g2 * s:
            k = ring_k[n]
            inv = 1.0 / s
            mul(c, inv, out=k)
            mul(k, v, out=tmp)
            x += tmp
            mul(cc, cr, out=o)
            o *= inv
            P -= o
            ring_h[n] = h
            n += 1
    f.ring_nk[slot] = n
    f.ring_block[slot] = False
    f.n_acc_updates = n
    st = f.status_accel
    fill_status(st, t_us, z, r3, tuple(innovs), tuple(svars), gate)
    if n:
        mark_fused(st, t_us)
    return n


def fuse_accel(f: TranslationalFilter, t_us: int, z: tuple[float, float, float]) -> int:
    """Fuse one accelerometer sample (rows must be set); returns the number of axes fused.

    When all three prior innovations pass their gates, the three axes are fused as one
    block: for the diagonal R this is the same update as three sequential scalar ones
    (``P - C S^-1 C^T``, the Joseph form for the optimal gain) in a few large products,
    which matters in CPython where each numpy call costs about as much as an 11x11 product.
    With ``Px = [P; x^T]``, ``C = P H^T``::

        [C; (H x)^T] = Px H^T,   [S - R; (H x)^T] = [[H, 0], [0, 1]] [C; (H x)^T],
        K^T = S^-1 C^T,          Px -= [C; -nu^T] K^T    (P -= C S^-1 C^T, x += K nu)

    If any axis fails its gate, the passing axes are fused sequentially
    (:func:`_fuse_sequential`).
    """
    (r0, r1, r2), gate = f.r3_acc, f.gate_acc
    Cx = f.Cx
    _dot(f.Px, f.H_T, out=Cx)  # [P H^T; (H x)^T]
    (s00, s01, s02), (_, s11, s12), (_, _, s22), (h0, h1, h2) = (
        _dot(f.Ha, Cx, out=f.S4).tolist())
    s00 += r0
    s11 += r1
    s22 += r2
    z0, z1, z2 = z
    v0, v1, v2 = z0 - h0, z1 - h1, z2 - h2
    g2 = gate * gate
    if not (v0 * v0 <= g2 * s00 and v1 * v1 <= g2 * s11 and v2 * v2 <= g2 * s22):
        return _fuse_sequential(f, t_us, z)
    slot = f.head
    Kt = f.ring_Kt[slot]
    # S^-1 (symmetric; _inv3_sym inlined), written flat
    i00 = s11 * s22 - s12 * s12
    i01 = s02 * s12 - s01 * s22
    i02 = s01 * s12 - s02 * s11
    det = 1.0 / (s00 * i00 + s01 * i01 + s02 * i02)
    i00 *= det
    i01 *= det
    i02 *= det
    i11 = (s00 * s22 - s02 * s02) * det
    i12 = (s01 * s02 - s00 * s12) * det
    i22 = (s00 * s11 - s01 * s01) * det
    f.sinv_flat[:] = (i00, i01, i02, i01, i11, i12, i02, i12, i22)
    _dot(f.sinv, f.C_T, out=Kt)  # K^T = S^-1 C^T
    Cx[Trans.N] = (-v0, -v1, -v2)
    O12 = f.O12
    _dot(Cx, Kt, out=O12)
    f.Px -= O12
    f.ring_Hb[slot] = f.H
    f.ring_block[slot] = True
    f.ring_nk[slot] = 3
    f.n_acc_updates = 3
    # status (the passing case of status.fill_status, inlined)
    st = f.status_accel
    st.timestamp_us = t_us
    st.observation = z
    st.observation_variance = f.r3_acc
    st.innovation = (v0, v1, v2)
    st.innovation_variance = (s00, s11, s22)
    st.test_ratio = (v0 * v0 / (g2 * s00), v1 * v1 / (g2 * s11), v2 * v2 / (g2 * s22))
    st.rejected = False
    st.fused = True
    st.consecutive_rejected = 0
    st.time_last_fuse_us = t_us
    st.n_fused += 1
    return 3
