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

so later delayed fixes see corrected history too. The chain ``C_k`` is sequential; the
updates of all the stored states are then applied at once (stacked matrix products).
``H = [I, (t_m - t_k) I, 0]`` also covers a measurement time between two filter ticks
(first-order in the sub-tick offset). ``S`` is 3x3: it is factored once (Cholesky, in
plain floats) and the three axes are gated together.

Gate lock-out (EKF2's reset on a fusion timeout, ``resetHorizontalPositionTo``): a filter
that became overconfident (low process noise, slow fixes) rejects every fix and, with
nothing fused, never recovers. When the fixes have been rejected continuously for
``cfg.position_reset_timeout_s`` (measurement times, at least
``cfg.position_reset_min_rejections`` fixes), the rejected fix resets the position instead:
the current position moves by the fix's innovation ``nu`` (so the motion since ``t_m`` is
kept), its variance becomes ``r`` with the cross-covariances zeroed, the velocity variance is
inflated by ``init_vel_std_m_s**2`` and the history restarts there
(:meth:`TranslationalFilter.reset_position_by`). The status records it: ``reset_counter``,
``time_last_reset_us``, ``reset_reason = "gate_timeout"``; the call returns ``"reset"``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from dynest.filters.layout import Trans
from dynest.filters.status import AidSourceStatus, fill_status, mark_fused

if TYPE_CHECKING:
    from dynest.filters.translational.filter import TranslationalFilter

__all__ = ["fuse_position"]

_P, _V = Trans.POS, Trans.VEL
_PV = slice(Trans.POS.start, Trans.VEL.stop)


def _locked_out(f: TranslationalFilter, st: AidSourceStatus, t_meas_us: int) -> bool:
    """The gate has rejected every fix for the configured timeout (and count)."""
    t0 = st.time_first_rejected_us
    return (t0 is not None and st.consecutive_rejected >= f.reset_min_rejections
            and t_meas_us - t0 >= f.reset_timeout_us)


def fuse_position(
    f: TranslationalFilter, t_meas_us: int, z: tuple[float, float, float], r: float
) -> str | None:
    """Fuse a fix measured at ``t_meas_us`` (not after the filter's time).

    Returns None when fused, else the reason (``"too_old"``, ``"gate"``, or ``"reset"``
    when a gate lock-out reset the position to this fix).
    """
    m = f.history_index(t_meas_us)
    if m is None:
        return "too_old"
    Pm = f.ring_P[m]
    tau = (t_meas_us - f.ring_t[m]) * 1e-6
    C = Pm[:, _P] + tau * Pm[:, _V]  # P_m H^T, H = [I, tau I, 0]
    p0, p1, p2, v0, v1, v2 = f.ring_x[m][_PV].tolist()
    z0, z1, z2 = z
    innov = (z0 - (p0 + tau * v0), z1 - (p1 + tau * v1), z2 - (p2 + tau * v2))
    (s00, s01, s02), (_, s11, s12), (_, _, s22) = (C[_P] + tau * C[_V]).tolist()
    s00 += r
    s11 += r
    s22 += r
    st = f.status_position
    if not fill_status(st, t_meas_us, (z0, z1, z2), (r, r, r), innov, (s00, s11, s22),
                       f.gate_pos):
        if st.consecutive_rejected == 1:
            f.streak_innov0 = innov  # the streak's first innovation (velocity error below)
        elif _locked_out(f, st, t_meas_us) and all(math.isfinite(v) for v in innov):
            span = (t_meas_us - st.time_first_rejected_us) * 1e-6
            dv = tuple((a - b) / span for a, b in zip(innov, f.streak_innov0, strict=True))
            f.reset_position_by(innov, r, dv)
            st.reset_counter += 1
            st.time_last_reset_us = t_meas_us
            st.reset_reason = "gate_timeout"
            st.consecutive_rejected = 0
            st.time_first_rejected_us = None
            return "reset"
        return "gate"
    # S = L L^T, L^-1 (lower) and S^-1 nu, in floats
    l00 = math.sqrt(s00)
    l10, l20 = s01 / l00, s02 / l00
    d11 = s11 - l10 * l10
    l11 = math.sqrt(d11) if d11 > 0.0 else math.nan
    l21 = (s12 - l20 * l10) / l11
    d22 = s22 - l20 * l20 - l21 * l21
    l22 = math.sqrt(d22) if d22 > 0.0 else math.nan
    i00, i11, i22 = 1.0 / l00, 1.0 / l11, 1.0 / l22
    i10 = -l10 * i00 * i11
    i21 = -l21 * i11 * i22
    i20 = -(l20 * i00 + l21 * i10) * i22
    if not math.isfinite(i20 + i21 + i22):  # S not positive definite (numerically)
        st.rejected = True
        st.n_rejected += 1
        return "gate"
    n0, n1, n2 = innov
    e0 = i00 * n0
    e1 = i10 * n0 + i11 * n1
    e2 = i20 * n0 + i21 * n1 + i22 * n2
    w = np.array((i00 * e0 + i10 * e1 + i20 * e2, i11 * e1 + i21 * e2, i22 * e2))  # S^-1 nu
    Linv = np.array(((i00, 0.0, 0.0), (i10, i11, 0.0), (i20, i21, i22)))
    # the chain C_k = A_k C_{k-1} from the measurement's slot to the live one (sequential)
    n = f.ring_len
    head = f.head
    slots = [m]
    Cs = [C]
    k = m
    while k != head:
        k += 1
        if k == n:
            k = 0
        C = f.ring_F[k] @ C
        if f.ring_block[k]:
            C -= f.ring_Kt[k].T @ (f.ring_Hb[k] @ C)
        else:
            for j in range(f.ring_nk[k]):
                C -= np.outer(f.ring_K[k, j], f.ring_H[k, j] @ C)
        slots.append(k)
        Cs.append(C)
    # every state's update at once: x_k += C_k S^-1 nu, P_k -= Y_k^T Y_k (Y_k = L^-1 C_k^T)
    Cst = np.stack(Cs)  # (n_slots, N, 3)
    dx = Cst @ w
    Y = Linv @ Cst.transpose(0, 2, 1)
    dP = Y.transpose(0, 2, 1) @ Y
    if len(slots) > 1:  # the stored history (not the live state)
        hist = slots[:-1]
        Ph = f.ring_P[hist] - dP[:-1]
        f.ring_P[hist] = 0.5 * (Ph + Ph.transpose(0, 2, 1))
        f.ring_x[hist] += dx[:-1]
    f.x += dx[-1]
    P = f.P
    P -= dP[-1]
    P += P.T
    P *= 0.5
    f.ring_Px[head] = f.Px
    mark_fused(st, t_meas_us)
    return None
