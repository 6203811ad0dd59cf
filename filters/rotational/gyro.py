"""RDEKF gyroscope update (paper's H_gyro): ``z = omega_{x,y} + n``, ``h = e_omega``.

Both axes pass their gates (prior innovations): one 2-axis block update. With the diagonal
``R`` it is the same update as two sequential scalar ones; written with the Cholesky factor
``S = L L^T`` and the rows ``C^T = P[omega, :]`` (``P`` symmetric)::

    Y = L^-1 C^T (2x11),   e = L^-1 nu,   dx = Y^T e,   P <- P - Y^T Y

(``Y^T Y = C S^-1 C^T``, the Joseph form for the optimal gain), evaluated as one 3x2 by
2x11 product ``[L^-1; e^T L^-1] C^T = [Y; dx^T]``, one 11x2 by 2x11 product and a subtract.
If an axis fails its gate, the axes are fused sequentially, each gated on its own
innovation (as the accelerometer), ``rejected`` when any was. The attitude part of the
correction (through the omega-theta cross-covariance) is injected into the quaternion.
``omega_z`` is not a state: the z gyro drives the kinematics directly (yaw from outside).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from dynest.filters.layout import Rot
from dynest.filters.npcall import dot as _dot
from dynest.filters.quat import qexp_mul
from dynest.filters.status import fill_status, mark_fused

if TYPE_CHECKING:
    from dynest.filters.rotational.filter import RotationalFilter

__all__ = ["fuse_gyro"]

_WX = Rot.OMEGA_X - Rot.KIN0
_WY = Rot.OMEGA_Y - Rot.KIN0
_OX, _OY = Rot.OMEGA_X, Rot.OMEGA_Y
_sqrt = math.sqrt


def _fuse_sequential(f: RotationalFilter, t_us: int, gx: float, gy: float) -> bool:
    """Two scalar updates, each gated on its own (sequential) innovation."""
    P, xk, gate = f.P, f.xk, f.gate_gyro
    fu, dx = f.fuser, f.dx
    g2 = gate * gate
    innovs, svars = [], []
    n = 0
    for i, z, r in ((_OX, gx, f.r2_gyro[0]), (_OY, gy, f.r2_gyro[1])):
        s = fu.prepare_unit(P, i, r)
        v = z - xk.item(i - Rot.KIN0) - dx.item(i)
        innovs.append(v)
        svars.append(s)
        if v * v <= g2 * s:
            fu.fuse(P, dx, v, s)
            n += 1
    st = f.status_gyro
    fill_status(st, t_us, (gx, gy), f.r2_gyro, tuple(innovs), tuple(svars), gate)
    if n:
        f.inject()
        mark_fused(st, t_us)
    return n == 2


def fuse_gyro(f: RotationalFilter, t_us: int, gx: float, gy: float) -> bool:
    """Fuse one gyro sample (x, y); returns True when both axes were fused."""
    P, xk = f.P, f.xk
    r0, r1 = f.r2_gyro
    ix = gx - xk.item(_WX)
    iy = gy - xk.item(_WY)
    s00 = P.item(_OX, _OX) + r0
    s01 = P.item(_OX, _OY)
    s11 = P.item(_OY, _OY) + r1
    g2 = f.gate_gyro * f.gate_gyro
    if not (ix * ix <= g2 * s00 and iy * iy <= g2 * s11):
        return _fuse_sequential(f, t_us, gx, gy)
    l00 = _sqrt(s00)
    l10 = s01 / l00
    i00 = 1.0 / l00
    i11 = 1.0 / _sqrt(s11 - l10 * l10)
    i10 = -l10 * i00 * i11
    e0 = i00 * ix
    e1 = i10 * ix + i11 * iy
    f.gyro_G_flat[:] = (i00, 0.0, i10, i11, e0 * i00 + e1 * i10, e1 * i11)
    _dot(f.gyro_G, f.P_omega, out=f.gyro_Y3)  # [Y; dx^T]
    W = f.work
    _dot(f.gyro_Y_T, f.gyro_Y, out=W)
    P -= W
    xk += f.gyro_dkin
    # q <- q (x) exp(dtheta / 2), normalised (quat.qexp_mul, series for the small angle)
    rx, ry, rz = f.gyro_dtheta.tolist()
    a2 = rx * rx + ry * ry + rz * rz
    if a2 < 1e-4:
        c = 1.0 - a2 * (0.125 - a2 * (1.0 / 384.0))
        sn = 0.5 - a2 * ((1.0 / 48.0) - a2 * (1.0 / 3840.0))
        bx, by, bz = sn * rx, sn * ry, sn * rz
        qw, qx, qy, qz = f.q
        w = qw * c - qx * bx - qy * by - qz * bz
        x = qw * bx + qx * c + qy * bz - qz * by
        y = qw * by - qx * bz + qy * c + qz * bx
        z = qw * bz + qx * by - qy * bx + qz * c
        n = 1.0 / _sqrt(w * w + x * x + y * y + z * z)
        f.q = (w * n, x * n, y * n, z * n)
    else:
        f.q = qexp_mul(f.q, rx, ry, rz)
    st = f.status_gyro  # the passing case of status.fill_status + mark_fused, inlined
    st.timestamp_us = t_us
    st.observation = (gx, gy)
    st.observation_variance = f.r2_gyro
    st.innovation = (ix, iy)
    st.innovation_variance = (s00, s11)
    st.test_ratio = (ix * ix / (g2 * s00), iy * iy / (g2 * s11))
    st.rejected = False
    st.fused = True
    st.consecutive_rejected = 0
    st.time_last_fuse_us = t_us
    st.n_fused += 1
    return True
