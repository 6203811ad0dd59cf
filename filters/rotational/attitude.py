"""RDEKF orientation update (paper's H_orient), as a 3-DOF error-state measurement.

The paper writes ``q_orient = q + n`` with ``H = [I_4 0]``; a quaternion has 3 degrees of
freedom, so the 4-D additive form is rank-deficient (and breaks the unit norm). We measure
the body-frame rotation vector ``dtheta_meas`` with ``q_meas = q (x) exp(dtheta_meas / 2)``
(``h = e_theta``, three scalar updates with the prior innovations gated together), inject
the correction multiplicatively (q stays unit) and neglect the error-reset Jacobian
``I - [dtheta/2]x`` (second order in the correction, as in most MEKF implementations).
The z-axis update is what takes the yaw from the outside source.

The three axes pass or fail their gates together, so they are fused as one 3-axis block:
with the diagonal ``R`` the same update as three sequential scalar ones, written (as the
gyro's block, :mod:`.gyro`) with the Cholesky factor ``S = L L^T`` of ``S = P_theta + r I``
and the rows ``C^T = P[theta, :]``: ``[L^-1; e^T L^-1] C^T = [Y; dx^T]``, ``e = L^-1 nu``,
``P <- P - Y^T Y`` (four numpy calls instead of twenty). Should ``S`` not factor
numerically, the sequential scalar updates run instead.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from dynest.filters.layout import Rot
from dynest.filters.npcall import dot as _dot
from dynest.filters.quat import Quat, qerror, qexp_mul
from dynest.filters.status import fill_status, mark_fused

if TYPE_CHECKING:
    from dynest.filters.rotational.filter import RotationalFilter

__all__ = ["fuse_attitude"]

_THETA = (Rot.THETA_X, Rot.THETA_Y, Rot.THETA_Z)


def fuse_attitude(f: RotationalFilter, t_us: int, q_meas: Quat) -> bool:
    """Fuse one unit quaternion (NED from body); returns True when fused."""
    P, r = f.P, f.r_att
    z = qerror(f.q, q_meas)
    (s00, s01, s02), (_, s11, s12), (_, _, s22) = P[Rot.THETA, Rot.THETA].tolist()
    s00 += r
    s11 += r
    s22 += r
    st = f.status_attitude
    if not fill_status(st, t_us, z, (r, r, r), z, (s00, s11, s22), f.gate_att):
        return False
    # S = L L^T and L^-1 (lower), in floats
    l00 = math.sqrt(s00)
    l10, l20 = s01 / l00, s02 / l00
    d11 = s11 - l10 * l10
    l11 = math.sqrt(d11) if d11 > 0.0 else 0.0
    l21 = (s12 - l20 * l10) / l11 if l11 else 0.0
    d22 = s22 - l20 * l20 - l21 * l21
    if not (l11 and d22 > 0.0):
        _fuse_sequential(f, z)
        f.inject()
    else:
        i00, i11, i22 = 1.0 / l00, 1.0 / l11, 1.0 / math.sqrt(d22)
        i10 = -l10 * i00 * i11
        i21 = -l21 * i11 * i22
        i20 = -(l20 * i00 + l21 * i10) * i22
        n0, n1, n2 = z
        e0 = i00 * n0
        e1 = i10 * n0 + i11 * n1
        e2 = i20 * n0 + i21 * n1 + i22 * n2
        f.att_G_flat[:] = (i00, 0.0, 0.0, i10, i11, 0.0, i20, i21, i22,
                           e0 * i00 + e1 * i10 + e2 * i20, e1 * i11 + e2 * i21, e2 * i22)
        _dot(f.att_G, f.P_theta, out=f.att_Y4)  # [Y; dx^T]
        W = f.work
        _dot(f.att_Y_T, f.att_Y, out=W)
        P -= W
        f.xk += f.att_dkin  # the correction injected (RotationalFilter.inject, dx = 0)
        rx, ry, rz = f.att_dtheta.tolist()
        f.q = qexp_mul(f.q, rx, ry, rz)
    mark_fused(st, t_us)
    return True


def _fuse_sequential(f: RotationalFilter, z: tuple[float, float, float]) -> None:
    """Three scalar updates (the block's fallback; the reference the block is tested on)."""
    P, r = f.P, f.r_att
    fu, dx = f.fuser, f.dx
    for axis, i in enumerate(_THETA):
        si = fu.prepare_unit(P, i, r)
        fu.fuse(P, dx, z[axis] - float(dx[i]), si)
