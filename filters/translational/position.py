"""TDEKF position update (paper's H_pos), fused at the measurement's own time.

A fix measured at ``t_m`` arrives after the filter has moved on to ``t_now``. Rather than
re-running the filter from ``t_m`` (a re-propagation per fix), we use the delayed-state
correction of Larsen et al. ("Incorporation of time delayed measurements in a
discrete-time Kalman filter", CDC 1998): with the history of posteriors ``(x_k, P_k)`` and of
the steps ``A_k = prod_j (I - K_j h_j) F_k`` taken since (transition and accelerometer
updates, kept in the ring), the cross-covariance of every later state with the delayed
measurement is ``C_k = A_k C_{k-1}``, ``C_m = P_m H^T``, and each stored state (including the
current one) gets the update it would have had::

    x_k += C_k S^-1 nu,   P_k -= C_k S^-1 C_k^T,   S = H P_m H^T + R,  nu = z - H x_m

so later delayed fixes see corrected history too. ``H = [I, (t_m - t_k) I, 0]`` also covers
a measurement time between two filter ticks (first-order in the sub-tick offset). ``S`` is
3x3: it is factored once (Cholesky) and the three axes are gated together.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from dynest.filters.layout import Trans
from dynest.filters.status import fill_status, mark_fused

if TYPE_CHECKING:
    from dynest.filters.translational.filter import TranslationalFilter

__all__ = ["fuse_position"]

_P, _V = Trans.POS, Trans.VEL


def fuse_position(
    f: TranslationalFilter, t_meas_us: int, z: tuple[float, float, float], r: float
) -> str | None:
    """Fuse a fix measured at ``t_meas_us`` (not after the filter's time).

    Returns None when fused, else the reason (``"too_old"``, ``"gate"``).
    """
    m = f.history_index(t_meas_us)
    if m is None:
        return "too_old"
    xm, Pm = f.ring_x[m], f.ring_P[m]
    tau = (t_meas_us - int(f.ring_t[m])) * 1e-6
    Ht = np.zeros((Trans.N, 3))
    Ht[_P, :] = np.eye(3)
    Ht[_V, :] = tau * np.eye(3)
    zhat = xm[_P] + tau * xm[_V]
    nu = np.asarray(z) - zhat
    C = Pm @ Ht
    S = Ht.T @ C + r * np.eye(3)
    st = f.status_position
    innov = tuple(nu.tolist())
    if not fill_status(st, t_meas_us, tuple(z), (r, r, r), innov, tuple(np.diag(S).tolist()),
                       f.gate_pos):
        return "gate"
    L = np.linalg.cholesky(S)
    Linv = np.linalg.solve(L, np.eye(3))
    e = Linv @ nu
    k = m
    n = f.ring_len
    while True:
        live = k == f.head
        x = f.x if live else f.ring_x[k]
        P = f.P if live else f.ring_P[k]
        Y = Linv @ C.T  # 3 x N
        x += Y.T @ e
        P -= Y.T @ Y
        P += P.T
        P *= 0.5
        if live:
            f.ring_x[k] = x
            f.ring_P[k] = P
            break
        k = (k + 1) % n
        C = f.ring_F[k] @ C
        if f.ring_block[k]:
            C -= f.ring_Kb[k] @ (f.ring_Hb[k] @ C)
        else:
            for j in range(int(f.ring_nk[k])):
                C -= np.outer(f.ring_K[k, j], f.ring_H[k, j] @ C)
    mark_fused(st, t_meas_us)
    return None
