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
from dynest.filters.status import fill_status, mark_fused

if TYPE_CHECKING:
    from dynest.filters.translational.filter import TranslationalFilter

__all__ = ["fuse_accel", "set_accel_rows"]

_V0, _V1 = Trans.VEL.start, Trans.VEL.stop


def set_accel_rows(f: TranslationalFilter, R: tuple[tuple[float, float, float], ...]) -> None:
    """Write the ``R``-dependent entries of the three rows ``h_j`` into ``f.H``."""
    dx, dy, dz = f.model.drag
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    f.H[:, _V0:_V1] = (
        (-dx * r00, -dx * r10, -dx * r20),
        (-dy * r01, -dy * r11, -dy * r21),
        (-dz * r02, -dz * r12, -dz * r22),
    )


def _fuse_sequential(f: TranslationalFilter, t_us: int, z: tuple[float, float, float]) -> int:
    """Scalar sequential fusion, each axis gated on its own innovation.

    Hot path: the scalar update of :mod:`dynest.filters.update` inlined on preallocated
    buffers (``P - c c^T / S``, the Joseph form for the optimal gain), the gain written
    straight into the history ring.
    """
    P, x, H, r, gate = f.P, f.x, f.H, f.r_acc, f.gate_acc
    fu = f.fuser
    c, o, cc, cr, tmp = fu.c, fu.outer, fu._cc, fu._cr, f.xtmp
    slot = f.head
    ring_k, ring_h = f.ring_K[slot], f.ring_H[slot]
    dot, mul = np.dot, np.multiply
    g2 = gate * gate
    innovs, svars = [], []
    n = 0
    for j in range(3):
        h = H[j]
        dot(P, h, out=c)
        s = float(dot(h, c)) + r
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
    fill_status(st, t_us, z, (r, r, r), tuple(innovs), tuple(svars), gate)
    if n:
        mark_fused(st, t_us)
    return n


def _inv3_sym(a: float, b: float, c: float, d: float, e: float, g: float):
    """Inverse of the symmetric [[a, b, c], [b, d, e], [c, e, g]] (row-major tuple)."""
    A = d * g - e * e
    B = c * e - b * g
    C = b * e - c * d
    det = a * A + b * B + c * C
    i = 1.0 / det
    D = (a * g - c * c) * i
    E = (b * c - a * e) * i
    G = (a * d - b * b) * i
    A, B, C = A * i, B * i, C * i
    return ((A, B, C), (B, D, E), (C, E, G))


def fuse_accel(f: TranslationalFilter, t_us: int, z: tuple[float, float, float]) -> int:
    """Fuse one accelerometer sample (rows must be set); returns the number of axes fused.

    When all three prior innovations pass their gates, the three axes are fused as one
    block: for the diagonal R this is the same update as three sequential scalar ones
    (``P - C S^-1 C^T``, the Joseph form for the optimal gain) at a third of the numpy
    calls, which dominate the cost in CPython. If any axis fails its gate, the passing
    axes are fused sequentially (:func:`_fuse_sequential`).
    """
    P, x, H, r, gate = f.P, f.x, f.H, f.r_acc, f.gate_acc
    C = f.acc_C
    np.dot(P, f.H_T, out=C)  # P H^T, 11 x 3
    (s00, s01, s02), (_, s11, s12), (_, _, s22) = (H @ C).tolist()
    s00 += r
    s11 += r
    s22 += r
    h0, h1, h2 = (H @ x).tolist()
    v0, v1, v2 = z[0] - h0, z[1] - h1, z[2] - h2
    g2 = gate * gate
    if not (v0 * v0 <= g2 * s00 and v1 * v1 <= g2 * s11 and v2 * v2 <= g2 * s22):
        return _fuse_sequential(f, t_us, z)
    slot = f.head
    K = f.ring_Kb[slot]
    np.dot(C, f.acc_Sinv_buf(_inv3_sym(s00, s01, s02, s11, s12, s22)), out=K)
    x += K @ (v0, v1, v2)
    P -= K @ C.T
    f.ring_Hb[slot] = H
    f.ring_block[slot] = True
    f.ring_nk[slot] = 3
    f.n_acc_updates = 3
    st = f.status_accel
    fill_status(st, t_us, z, (r, r, r), (v0, v1, v2), (s00, s11, s22), gate)
    mark_fused(st, t_us)
    return 3
