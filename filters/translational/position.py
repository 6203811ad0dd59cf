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
3x3: factored once (Cholesky ``S = L L^T``, in plain floats) and the three axes are gated
together.

Cost (a 300 Hz source fuses a fix every third tick; item 3 of issue 13): the chain ``C_k``
is sequential (four small products per stored step, in place into a preallocated buffer:
storing ``A_k`` per tick instead costs every tick more than it saves per fix); everything
after it is a fixed handful of numpy calls, whatever the lag, and nothing is allocated per
fix:

- with ``W_k = C_k L^-T`` and ``w = L^-1 nu`` the update is ``P_k -= W_k W_k^T``,
  ``x_k += W_k w``: one product ``[W_k; -w^T] = [C_k; -nu^T] L^-T`` for every slot at once;
- the live state (the head) gets the update at once, ``[P; x^T] -= [W; -w^T] W^T``, and is
  stored back into the head slot. Its ``P`` is symmetric to rounding here and symmetrised
  by the predict's periodic clean-up (as after the accelerometer's block update);
- a stored (past) slot is only ever read again by a later fix, which reads one slot (its
  measurement time's), and fixes come in stamp order (the estimator rejects duplicate and
  backwards ones), so the past slots are corrected lazily: the fix keeps its
  ``[W_k; -w^T]`` (a few preallocated buffers) and a later fix applies the pending
  corrections to the one slot it reads, once, before reading it (:func:`_correct_slot`); a
  correction whose slots all lie before the slot read is dropped (nothing reads them
  again). With a 300 Hz source and 4 ms latency one correction is pending at a time.
  :func:`settle_history` applies everything pending (inspection, tests).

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
from dynest.filters.npcall import dot as _dot
from dynest.filters.status import AidSourceStatus, fill_status

if TYPE_CHECKING:
    from dynest.filters.translational.filter import TranslationalFilter

__all__ = ["fuse_position", "settle_history"]

_N = Trans.N


def _locked_out(f: TranslationalFilter, st: AidSourceStatus, t_meas_us: int) -> bool:
    """The gate has rejected every fix for the configured timeout (and count)."""
    t0 = st.time_first_rejected_us
    return (t0 is not None and st.consecutive_rejected >= f.reset_min_rejections
            and t_meas_us - t0 >= f.reset_timeout_us)


def _correct_slot(f: TranslationalFilter, m: int) -> None:
    """Apply to ring slot ``m`` the pending corrections of earlier fixes that cover it
    (``[P_m; x_m^T] -= [W_m; -w^T] W_m^T`` each), once; forget the corrections whose slots
    all lie before it (fixes come in stamp order: nothing reads those slots again; the
    pending ones are in that order too, so those are at the front)."""
    t_m = f.ring_t[m]
    pend = f.pos_pending
    while pend and t_m > pend[0][3]:
        f.pos_free.append(pend.pop(0)[0])
    for e in pend:
        if t_m > e[4]:
            Ek = f.pos_E_k[e[0]][(m - e[1]) % f.ring_len]
            _dot(Ek, Ek[:_N].T, out=f.pos_u)
            f.ring_Px_k[m] -= f.pos_u
            e[4] = t_m


def _flush_oldest(f: TranslationalFilter) -> None:
    """Every correction buffer is in use: apply the oldest correction to all its slots not
    yet corrected, and free its buffer."""
    b, m0, _, t1, done = f.pos_pending.pop(0)
    n = f.ring_len
    E = f.pos_E[b]
    k, off = m0, 0
    while f.ring_t[k] <= t1:
        if f.ring_t[k] > done:
            Ek = E[off]
            _dot(Ek, Ek[:_N].T, out=f.pos_u)
            f.ring_Px_k[k] -= f.pos_u
        if f.ring_t[k] == t1:
            break
        k = k + 1 if k + 1 < n else 0
        off += 1
    f.pos_free.append(b)


def settle_history(f: TranslationalFilter) -> None:
    """Apply every pending correction to the ring now (what the next fixes would apply to
    the slots they read; for inspection and tests)."""
    while f.pos_pending:
        _flush_oldest(f)


def fuse_position(
    f: TranslationalFilter, t_meas_us: int, z: tuple[float, float, float], r: float
) -> str | None:
    """Fuse a fix measured at ``t_meas_us`` (not after the filter's time, not before the
    previous fix's: the lazy history correction relies on the stamp order).

    Returns None when fused, else the reason (``"too_old"``, ``"backwards"``, ``"gate"``,
    or ``"reset"`` when a gate lock-out reset the position to this fix).
    """
    if t_meas_us < f.pos_t_last_us:
        return "backwards"
    m = f.history_index(t_meas_us)
    if m is None:
        return "too_old"
    f.pos_t_last_us = t_meas_us
    if f.pos_pending:
        _correct_slot(f, m)  # what this fix reads of the slot, with the earlier fixes
    # [C; (H x_m)^T] = [P_m; x_m^T] H^T (C = P_m H^T) in the chain buffer's first slot, one
    # product; S - R = H C = C_p + tau C_v in floats
    tau = (t_meas_us - f.ring_t[m]) * 1e-6
    f.pos_Ht_tau[:] = tau
    D = f.pos_D
    _dot(f.Px if m == f.head else f.ring_Px[m], f.pos_Ht, out=D[0])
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
    g2 = f.gate_pos * f.gate_pos
    i0, i1, i2 = innov
    q0 = i0 * i0 / (g2 * s00) if s00 > 0.0 else math.inf
    q1 = i1 * i1 / (g2 * s11) if s11 > 0.0 else math.inf
    q2 = i2 * i2 / (g2 * s22) if s22 > 0.0 else math.inf
    if q0 <= 1.0 and q1 <= 1.0 and q2 <= 1.0:  # (the passing case of fill_status, inlined)
        st.timestamp_us = t_meas_us
        st.observation = (z0, z1, z2)
        st.observation_variance = (r, r, r)
        st.innovation = innov
        st.innovation_variance = (s00, s11, s22)
        st.test_ratio = (q0, q1, q2)
        st.rejected = False
        st.fused = False
        st.consecutive_rejected = 0
    elif not fill_status(st, t_meas_us, (z0, z1, z2), (r, r, r), innov, (s00, s11, s22),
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
    # S = L L^T and L^-1 (lower), in floats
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
    lt = f.pos_linv_t_flat  # L^-T (its zeros stay)
    lt[0] = i00
    lt[1] = i10
    lt[2] = i20
    lt[4] = i11
    lt[5] = i21
    lt[8] = i22
    # the chain C_k = A_k C_{k-1} from the measurement's slot to the live one (sequential),
    # written in place into D[i] = [C_k; -nu^T]
    n = f.ring_len
    head = f.head
    Cs = f.pos_C_k
    C = Cs[0]
    t3, t13 = f.pos_t3, f.pos_t13
    ring_F, ring_block, ring_Hb, ring_K = f.ring_F_k, f.ring_block, f.ring_Hb_k, f.ring_K_k
    dot = _dot
    k = m
    i = 0
    while k != head:
        k += 1
        if k == n:
            k = 0
        i += 1
        Cn = Cs[i]
        dot(ring_F[k], C, out=Cn)  # F_k C, then the accelerometer update: - K_k (H_k F_k C)
        if ring_block[k]:
            dot(ring_Hb[k], Cn, out=t3)
            dot(ring_K[k], t3, out=t13)
            Cn -= t13
        else:
            for j in range(f.ring_nk[k]):
                Cn -= np.outer(f.ring_K[k, j], f.ring_H[k, j] @ Cn)
        C = Cn
    ns = i + 1
    # [W_k; -w^T] = [C_k; -nu^T] L^-T for every slot at once, into a correction buffer
    nn = f.pos_negnu
    nn[0] = -i0
    nn[1] = -i1
    nn[2] = -i2
    D[:ns, _N] = nn
    free = f.pos_free
    if not free:
        _flush_oldest(f)
    b = free.pop()
    nr = ns * (_N + 1)
    dot(f.pos_D2[:nr], f.pos_linv_t, out=f.pos_E2[b][:nr])
    E = f.pos_E[b]
    if ns > 1:  # the past slots m .. head - 1: corrected when a later fix reads one
        t0 = f.ring_t[m]
        f.pos_pending.append([b, m, t0, f.ring_t[k - 1 if k else n - 1], t0 - 1])
    else:
        free.append(b)
    # the live state: [P; x^T] -= [W; -w^T] W^T (P -= W W^T, x += W w), stored back
    Eh = E[ns - 1]  # (a free buffer is only written by a later fix)
    upd = f.O12
    dot(Eh, Eh[:_N].T, out=upd)
    f.Px -= upd
    f.ring_Px[head] = f.Px
    st.fused = True
    st.time_last_fuse_us = t_meas_us
    st.n_fused += 1
    return None
