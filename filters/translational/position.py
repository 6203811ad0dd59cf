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

so later delayed fixes see corrected history too. The chain ``C_k`` is sequential (written in
place into a preallocated buffer); the updates of all the stored states, the live one as the
head slot, are then applied at once on ``[P_k; x_k^T]``, as the accelerometer block update
does, over ring slices (no gather/scatter): a few numpy calls per slot, not a dozen.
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
_N = Trans.N


def _update_slots(Px: np.ndarray, U: np.ndarray, work: np.ndarray) -> None:
    """``[P; x^T] -= U`` over a run of ring slots, then ``P <- (P + P^T) / 2`` per slot
    (through ``work``: an in-place transposed add makes numpy copy the operand)."""
    Px -= U
    P = Px[:, :_N]
    W = work[: len(P)]
    np.add(P, P.transpose(0, 2, 1), out=W)
    np.multiply(W, 0.5, out=P)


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
    # [C; (H x_m)^T] = [P_m; x_m^T] H^T (C = P_m H^T) in the chain buffer's first slot, one
    # product; S - R = H C = C_p + tau C_v in floats
    tau = (t_meas_us - f.ring_t[m]) * 1e-6
    f.pos_Ht_tau[:] = tau
    D = f.pos_D
    np.dot(f.ring_Px[m], f.pos_Ht, out=D[0])
    rows = D[0].tolist()
    (c00, c01, c02), (_, c11, c12), (_, _, c22), (v00, v01, v02), (_, v11, v12), (_, _, v22) = (
        rows[:6])
    s00, s01, s02 = c00 + tau * v00, c01 + tau * v01, c02 + tau * v02
    s11, s12 = c11 + tau * v11, c12 + tau * v12
    s22 = c22 + tau * v22
    h0, h1, h2 = rows[_N]
    z0, z1, z2 = z
    innov = (z0 - h0, z1 - h1, z2 - h2)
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
    # S^-1 = L^-T L^-1, written flat
    f.sinv_flat[:] = (
        i00 * i00 + i10 * i10 + i20 * i20, i10 * i11 + i20 * i21, i20 * i22,
        i10 * i11 + i20 * i21, i11 * i11 + i21 * i21, i21 * i22,
        i20 * i22, i21 * i22, i22 * i22)
    # the chain C_k = A_k C_{k-1} from the measurement's slot to the live one (sequential),
    # written in place into D[i] = [C_k; -nu^T] (no per-slot allocation)
    n = f.ring_len
    head = f.head
    C = D[0, :_N]
    t3, t13 = f.pos_t3, f.pos_t13
    dot = np.dot
    k = m
    i = 0
    while k != head:
        k += 1
        if k == n:
            k = 0
        i += 1
        Cn = D[i, :_N]
        dot(f.ring_F[k], C, out=Cn)
        if f.ring_block[k]:
            dot(f.ring_Hb[k], Cn, out=t3)
            dot(f.ring_Kt[k].T, t3, out=t13)
            Cn -= t13
        else:
            for j in range(f.ring_nk[k]):
                Cn -= np.outer(f.ring_K[k, j], f.ring_H[k, j] @ Cn)
        C = Cn
    ns = i + 1
    # every state's update at once (Px = [P; x^T] per slot, as in .accel):
    # [P_k; x_k^T] -= [C_k; -nu^T] S^-1 C_k^T  (P_k -= C_k S^-1 C_k^T, x_k += C_k S^-1 nu)
    Ds = D[:ns]
    Ds[:, _N] = (-innov[0], -innov[1], -innov[2])
    U = Ds @ (f.sinv @ Ds[:, :_N].transpose(0, 2, 1))  # (ns, N + 1, N)
    # slots m .. head (maybe wrapped); the live state joins as the head slot (the publish may
    # have symmetrised P since end_tick stored it) and is read back
    ring, work = f.ring_Px, f.pos_work
    ring[head] = f.Px
    if m <= head:
        _update_slots(ring[m : head + 1], U, work)
    else:
        _update_slots(ring[m:], U[: n - m], work)
        _update_slots(ring[: head + 1], U[n - m :], work)
    f.Px[...] = ring[head]
    mark_fused(st, t_meas_us)
    return None
