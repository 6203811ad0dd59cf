"""TDEKF prediction: exact thrust chain, rotation-dependent p/v block, F P F^T + Q.

With ``R`` held over the step, ``c = R e_z`` (thrust direction, reversed), ``M = R T_Lambda^-1
R^T`` (world-frame drag rates), ``dt_d = T_d (1 - e^{-dt/T_d})`` and the exact thrust
impulse ``int a_T = I_aa a_T + I_ab b + I_au u_T + I_a1`` (:func:`.model.thrust_integrals`)::

    v+ = (I - M dt) v + R dt_d d - c (I_aa a_T + I_ab b) - c (I_au u_T + I_a1) + g e_z dt
    p+ = p + (I dt - M dt^2/2) v + (dt/2) (the d, a_T, b and input terms of v+)
    d+ = e^{-dt/T_d} d,   [a_T, b]+ = Phi_thrust [a_T, b] + Gamma_thrust [u_T, 1]   (exact)

    v+ also gets  - [a_W x] psi dt  (tilt error; a_W = R a_bs at the step's start),
    psi+ = psi   (random walk)

The neglected terms are O(dt^2 |M|^2) on v and O(dt^3) on p (1e-6 relative at 1 kHz); the
tilt enters the other velocity columns only at second order (``|psi| |M| dt``), left out.

Hot path (block structure, few large BLAS calls). ``F`` and the input ``u`` live in one
13x14 buffer ``[F | u]``; per step only the velocity rows over ``[v, d, a_T, b, psi | u]``
(3x11, :func:`step_model`, plain floats from ``R`` and ``x``) are computed, the position rows
follow from them as ``(dt/2) (F_v + [I 0])`` (one 6x6 by 6x11 product writes both), the
thrust chain's input entries are two scalars, the rest (identity, disturbance decay,
``Phi_thrust``) is constant. The accelerometer rows ``H`` depend on the same ``R`` products
and are written here too. ``P`` and ``x`` share one 14x13 buffer ``Px = [P; x^T]`` so that::

    T = Px F^T = [P F^T; (F x)^T],   P <- F T[:13] + Q,   x <- T[13] + u

is two matrix products and one add for the whole mean and covariance (``P`` 13x13 here).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from dynest.filters.layout import Trans
from dynest.filters.npcall import dot as _dot

if TYPE_CHECKING:
    from dynest.filters.translational.filter import TranslationalFilter

SYMMETRISE_EVERY = 8  # F P F^T leaves ~1e-16 relative asymmetry; cleaned every 8 steps

__all__ = ["predict", "step_model"]

_add = np.add


def step_model(
    f: TranslationalFilter, R: tuple[tuple[float, float, float], ...], u_t: float,
    a_w: tuple[float, float, float] | None = None,
) -> None:
    """Write the step's ``R``/``u_t``-dependent entries of ``[F | u]`` and the accelerometer
    rows ``H`` (:func:`.accel.set_accel_rows`'s values) into ``f``'s buffers.

    ``H[j, v] = -D_j R[:, j]``; ``-M dt = R (-D) R^T dt`` reuses those products. ``a_w``:
    the world specific force ``R a_bs`` at the step's start for the tilt columns (the
    estimator passes the one it published last tick); ``None`` computes it from ``x``.
    """
    dt = f.dt_s
    dtd = f.dt_dist
    dx, dy, dz = f.drag
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    # accelerometer rows (velocity part): -D_j R[:, j]
    a0, a1, a2 = -dx * r00, -dx * r10, -dx * r20
    b0, b1, b2 = -dy * r01, -dy * r11, -dy * r21
    c0, c1, c2 = -dz * r02, -dz * r12, -dz * r22
    # -M dt = sum_k R[:, k] (-D_k R[:, k])^T dt (symmetric)
    m00 = (r00 * a0 + r01 * b0 + r02 * c0) * dt
    m01 = (r00 * a1 + r01 * b1 + r02 * c1) * dt
    m02 = (r00 * a2 + r01 * b2 + r02 * c2) * dt
    m11 = (r10 * a1 + r11 * b1 + r12 * c1) * dt
    m12 = (r10 * a2 + r11 * b2 + r12 * c2) * dt
    m22 = (r20 * a2 + r21 * b2 + r22 * c2) * dt
    naa, nab, iau, ia1 = f.thrust_coef
    imp = iau * u_t + ia1
    # tilt columns -[a_W x][:, :2] dt, a_W = R a_bs from the current estimate
    if a_w is None:
        _, _, _, v0, v1, v2, d0, d1, d2, a_t, _, _, _ = f.x.tolist()
        fx = a0 * v0 + a1 * v1 + a2 * v2 + d0
        fy = b0 * v0 + b1 * v1 + b2 * v2 + d1
        fz = c0 * v0 + c1 * v1 + c2 * v2 + d2 - a_t
        wx = (r00 * fx + r01 * fy + r02 * fz) * dt
        wy = (r10 * fx + r11 * fy + r12 * fz) * dt
        wz = (r20 * fx + r21 * fy + r22 * fz) * dt
    else:
        wx, wy, wz = a_w[0] * dt, a_w[1] * dt, a_w[2] * dt
    # velocity rows over [v, d, a_T, b, psi | u], then the accelerometer velocity entries
    f.rows_in[:] = (
        1.0 + m00, m01, m02, r00 * dtd, r01 * dtd, r02 * dtd, r02 * naa, r02 * nab,
        0.0, wz, -r02 * imp,
        m01, 1.0 + m11, m12, r10 * dtd, r11 * dtd, r12 * dtd, r12 * naa, r12 * nab,
        -wz, 0.0, -r12 * imp,
        m02, m12, 1.0 + m22, r20 * dtd, r21 * dtd, r22 * dtd, r22 * naa, r22 * nab,
        wy, -wx, f.g_dt - r22 * imp,
        a0, a1, a2, b0, b1, b2, c0, c1, c2,
    )
    # [F_p; F_v] = [[dt/2 I, dt/2 I], [0, I]] [[I 0]; F_v]  (F_p = dt/2 (F_v + [I 0]))
    _dot(f.rows_map, f.rows_src, out=f.rows_pv)
    f.Fpv[...] = f.rows_pv  # (a view assignment: less call overhead than np.copyto)
    f.Hv[...] = f.rows_h
    Fa = f.Fa
    Fa[Trans.A_T, Trans.N] = f.gamma_u0 * u_t + f.gamma_10
    Fa[Trans.U_BIAS, Trans.N] = f.gamma_u1 * u_t + f.gamma_11
    f.hv = (a0, a1, a2, b0, b1, b2, c0, c1, c2)
    f.rows_R = R


def predict(
    f: TranslationalFilter, R: tuple[tuple[float, float, float], ...], u_t: float,
    a_w: tuple[float, float, float] | None = None,
) -> None:
    """Advance ``f`` by its model's step (``R`` from the RDEKF, ``u_t`` delayed, held;
    ``a_w`` see :func:`step_model`)."""
    step_model(f, R, u_t, a_w)
    T = f.work12
    _dot(f.Px, f.F_T, out=T)  # [P F^T; (F x)^T]
    P = f.P
    _dot(f.F, f.work12_P, out=P)  # F P F^T
    _add(f.work12_x, f.gu, out=f.x)  # F x + u
    P += f.Q
    f.n_since_sym += 1
    if f.n_since_sym >= SYMMETRISE_EVERY:
        f.symmetrise()
