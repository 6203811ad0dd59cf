"""TDEKF prediction: exact thrust chain, rotation-dependent p/v block, F P F^T + Q.

With ``R`` held over the step, ``c = R e_z`` (thrust direction, reversed), ``M = R T_Lambda^-1
R^T`` (world-frame drag rates), ``dt_d = T_d (1 - e^{-dt/T_d})`` and the exact thrust
impulse ``int a_T = I_aa a_T + I_ab b + I_au u_T + I_a1`` (:func:`.model.thrust_integrals`)::

    v+ = (I - M dt) v + R dt_d d - c (I_aa a_T + I_ab b) - c (I_au u_T + I_a1) + g e_z dt
    p+ = p + (I dt - M dt^2/2) v + (dt/2) (the d, a_T, b and input terms of v+)
    d+ = e^{-dt/T_d} d,   [a_T, b]+ = Phi_thrust [a_T, b] + Gamma_thrust [u_T, 1]   (exact)

The neglected terms are O(dt^2 |M|^2) on v and O(dt^3) on p (1e-6 relative at 1 kHz).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from dynest.filters.layout import Trans

if TYPE_CHECKING:
    from dynest.filters.translational.filter import TranslationalFilter

SYMMETRISE_EVERY = 8  # F P F^T leaves ~1e-16 relative asymmetry; cleaned every 8 steps

__all__ = ["predict", "step_blocks"]

_V0, _V1 = Trans.VEL.start, Trans.VEL.stop
_B1 = Trans.U_BIAS + 1


def step_blocks(
    f: TranslationalFilter, R: tuple[tuple[float, float, float], ...], u_t: float
) -> tuple[list[float], list[float]]:
    """``W`` (3x8 row-major over [v, d, a_T, b], the v-row increments) and the v input."""
    m = f.model
    dt, dtd = m.dt_s, f.dt_dist
    dx, dy, dz = m.drag
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    # M = R diag(D) R^T (symmetric)
    m00 = (r00 * r00 * dx + r01 * r01 * dy + r02 * r02 * dz) * dt
    m11 = (r10 * r10 * dx + r11 * r11 * dy + r12 * r12 * dz) * dt
    m22 = (r20 * r20 * dx + r21 * r21 * dy + r22 * r22 * dz) * dt
    m01 = (r00 * r10 * dx + r01 * r11 * dy + r02 * r12 * dz) * dt
    m02 = (r00 * r20 * dx + r01 * r21 * dy + r02 * r22 * dz) * dt
    m12 = (r10 * r20 * dx + r11 * r21 * dy + r12 * r22 * dz) * dt
    iaa, iab, iau, ia1 = f.thrust_int
    W = [
        -m00, -m01, -m02, r00 * dtd, r01 * dtd, r02 * dtd, -r02 * iaa, -r02 * iab,
        -m01, -m11, -m12, r10 * dtd, r11 * dtd, r12 * dtd, -r12 * iaa, -r12 * iab,
        -m02, -m12, -m22, r20 * dtd, r21 * dtd, r22 * dtd, -r22 * iaa, -r22 * iab,
    ]
    imp = iau * u_t + ia1
    gv = [-r02 * imp, -r12 * imp, -r22 * imp + f.g_dt]
    return W, gv


def predict(
    f: TranslationalFilter, R: tuple[tuple[float, float, float], ...], u_t: float
) -> None:
    """Advance ``f`` by its model's step (``R`` from the RDEKF, ``u_t`` delayed, held)."""
    W, gv = step_blocks(f, R, u_t)
    w = f.w_flat
    w[:] = W
    F = f.F
    np.add(f.w, f.base_v, out=F[_V0:_V1, _V0:])
    np.multiply(f.w, f.half_dt, out=F[: _V0, _V0:])
    F[: _V0, _V0:] += f.base_p
    # input vector: p, v from gravity + thrust input impulse; thrust chain exact
    gu = f.gu
    hd = f.half_dt
    g0, g1, g2 = gv
    ut0, ut1 = f.gamma_u0 * u_t + f.gamma_10, f.gamma_u1 * u_t + f.gamma_11
    gu[:] = (hd * g0, hd * g1, hd * g2, g0, g1, g2, 0.0, 0.0, 0.0, ut0, ut1)
    x, T = f.x, f.work
    xt = f.xtmp
    np.dot(F, x, out=xt)
    np.add(xt, gu, out=x)
    P = f.P
    np.dot(F, P, out=T)
    np.dot(T, F.T, out=P)
    P += f.model.Q
    f.n_since_sym += 1
    if f.n_since_sym >= SYMMETRISE_EVERY:
        f.symmetrise()
