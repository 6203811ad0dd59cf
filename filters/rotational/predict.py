"""RDEKF prediction: exact kinetic transition, quaternion kinematics, F P F^T + Q.

Mean: the kinetic 8-vector by ``[Phi | Gamma] [x; u]`` (exact for the held, delayed
command); the quaternion by the mean body rate over the step,
``q <- q (x) exp(omega_bar dt / 2)`` with ``omega_bar = ((w_x0 + w_x1)/2, (w_y0 + w_y1)/2,
gyro_z)`` (second-order accurate). Covariance: ``F`` is the precomputed ``F0`` with its
attitude block replaced by ``exp(-[omega]x dt)`` to second order; then ``P <- F P F^T + Q``,
symmetrised.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from dynest.filters.layout import Rot
from dynest.filters.npcall import dot as _dot

if TYPE_CHECKING:
    from dynest.filters.rotational.filter import RotationalFilter

SYMMETRISE_EVERY = 8  # F P F^T leaves ~1e-16 relative asymmetry; cleaned every 8 steps

__all__ = ["predict", "attitude_block", "attitude_block3"]

_WX = Rot.OMEGA_X - Rot.KIN0
_WY = Rot.OMEGA_Y - Rot.KIN0


def attitude_block(wx: float, wy: float, wz: float, dt: float) -> tuple[float, ...]:
    """Row-major ``exp(-[w]x dt)`` to second order (the ``dtheta`` Jacobian of one step)."""
    a, b, c = wx * dt, wy * dt, wz * dt
    aa, bb, cc, ab, ac, bc = a * a, b * b, c * c, 0.5 * a * b, 0.5 * a * c, 0.5 * b * c
    return (
        1.0 - 0.5 * (bb + cc), c + ab, -b + ac,
        -c + ab, 1.0 - 0.5 * (aa + cc), a + bc,
        b + ac, -a + bc, 1.0 - 0.5 * (aa + bb),
    )


def attitude_block3(wx: float, wy: float, wz: float, dt: float):
    """:func:`attitude_block` as three rows."""
    a, b, c = wx * dt, wy * dt, wz * dt
    aa, bb, cc, ab, ac, bc = a * a, b * b, c * c, 0.5 * a * b, 0.5 * a * c, 0.5 * b * c
    return (
        (1.0 - 0.5 * (bb + cc), c + ab, -b + ac),
        (-c + ab, 1.0 - 0.5 * (aa + cc), a + bc),
        (b + ac, -a + bc, 1.0 - 0.5 * (aa + bb)),
    )


def predict(f: RotationalFilter, u_roll: float, u_pitch: float, gyro_z: float) -> None:
    """Advance ``f`` by its model's step with the delayed commands held over the step.

    Hot path: the quaternion step (``q (x) exp(omega_bar dt / 2)``, normalised) inlined in
    plain floats, with the 4th-order series of ``cos``/``sinc`` for the small angles of one
    step (|angle| < 0.01 rad: truncation < 3e-17); the rotation matrix ``R`` of the
    predicted ``q`` is left in ``f.R_pred`` for the TDEKF.
    """
    m = f.model
    dt = m.dt_s
    xk = f.xk
    xu = f.xu
    wx0 = xk.item(_WX)
    wy0 = xk.item(_WY)
    xu[: Rot.N_KIN] = xk
    xu[Rot.N_KIN] = u_roll
    xu[Rot.N_KIN + 1] = u_pitch
    _dot(f.phi_gamma, xu, out=xk)
    wx = 0.5 * (wx0 + xk.item(_WX))
    wy = 0.5 * (wy0 + xk.item(_WY))
    # q <- q (x) exp([rx, ry, rz] / 2), normalised (quat.qexp_mul)
    rx, ry, rz = wx * dt, wy * dt, gyro_z * dt
    xx, yy, zz = rx * rx, ry * ry, rz * rz
    a2 = xx + yy + zz
    if a2 < 1e-4:
        c = 1.0 - a2 * (0.125 - a2 * (1.0 / 384.0))
        sn = 0.5 - a2 * ((1.0 / 48.0) - a2 * (1.0 / 3840.0))
    else:
        a = math.sqrt(a2)
        c = math.cos(0.5 * a)
        sn = math.sin(0.5 * a) / a
    bx, by, bz = sn * rx, sn * ry, sn * rz
    qw, qx, qy, qz = f.q
    w = qw * c - qx * bx - qy * by - qz * bz
    x = qw * bx + qx * c + qy * bz - qz * by
    y = qw * by - qx * bz + qy * c + qz * bx
    z = qw * bz + qx * by - qy * bx + qz * c
    n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w * n, x * n, y * n, z * n
    f.q = (w, x, y, z)
    # quat.rotmat (2 (x y - w z) = x (2 y) - w (2 z) exactly)
    x2, y2, z2 = x + x, y + y, z + z
    wx2, wy2, wz2 = w * x2, w * y2, w * z2
    xx2, xy2, xz2 = x * x2, x * y2, x * z2
    yy2, yz2, zz2 = y * y2, y * z2, z * z2
    f.R_pred = (
        (1.0 - (yy2 + zz2), xy2 - wz2, xz2 + wy2),
        (xy2 + wz2, 1.0 - (xx2 + zz2), yz2 - wx2),
        (xz2 - wy2, yz2 + wx2, 1.0 - (xx2 + yy2)),
    )
    f.omega_z = gyro_z
    # attitude block exp(-[w]x dt) to second order (attitude_block), same angles
    hxy, hxz, hyz = 0.5 * rx * ry, 0.5 * rx * rz, 0.5 * ry * rz
    f.F_att_buf[:] = (  # flat, then one view copy: faster than a nested-tuple assignment
        1.0 - 0.5 * (yy + zz), rz + hxy, -ry + hxz,
        -rz + hxy, 1.0 - 0.5 * (xx + zz), rx + hyz,
        ry + hxz, -rx + hyz, 1.0 - 0.5 * (xx + yy),
    )
    f.F_att[...] = f.F_att_src
    P, T = f.P, f.work
    _dot(f.F, P, out=T)
    _dot(T, f.F_T, out=P)
    P += m.Q
    f.n_since_sym += 1
    if f.n_since_sym >= SYMMETRISE_EVERY:
        f.symmetrise()
