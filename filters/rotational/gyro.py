"""RDEKF gyroscope update (paper's H_gyro): ``z = omega_{x,y} + n``, ``h = e_omega``.

Two scalar sequential updates on the error state; the attitude part of the correction
(through the omega-theta cross-covariance) is injected into the quaternion afterwards.
``omega_z`` is not a state: the z gyro drives the kinematics directly (yaw from outside).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dynest.filters.layout import Rot
from dynest.filters.status import fill_status, mark_fused

if TYPE_CHECKING:
    from dynest.filters.rotational.filter import RotationalFilter

__all__ = ["fuse_gyro"]

_WX = Rot.OMEGA_X - Rot.KIN0
_WY = Rot.OMEGA_Y - Rot.KIN0


def fuse_gyro(f: RotationalFilter, t_us: int, gx: float, gy: float) -> bool:
    """Fuse one gyro sample (x, y); returns True when fused."""
    P, xk, r = f.P, f.xk, f.r_gyro
    px = float(xk[_WX])
    py = float(xk[_WY])
    ix, iy = gx - px, gy - py
    sx = float(P[Rot.OMEGA_X, Rot.OMEGA_X]) + r
    sy = float(P[Rot.OMEGA_Y, Rot.OMEGA_Y]) + r
    st = f.status_gyro
    if not fill_status(st, t_us, (gx, gy), (r, r), (ix, iy), (sx, sy), f.gate_gyro):
        return False
    fu, dx = f.fuser, f.dx
    s = fu.prepare_unit(P, Rot.OMEGA_X, r)
    fu.fuse(P, dx, ix, s)
    s = fu.prepare_unit(P, Rot.OMEGA_Y, r)
    fu.fuse(P, dx, gy - py - float(dx[Rot.OMEGA_Y]), s)
    f.inject()
    mark_fused(st, t_us)
    return True
