"""RDEKF prediction: exact kinetic transition, quaternion kinematics, F P F^T + Q.

Mean: the kinetic 8-vector by ``[Phi | Gamma] [x; u]`` (exact for the held, delayed
command); the quaternion by the mean body rate over the step,
``q <- q (x) exp(omega_bar dt / 2)`` with ``omega_bar = ((w_x0 + w_x1)/2, (w_y0 + w_y1)/2,
gyro_z)`` (second-order accurate). Covariance: ``F`` is the precomputed ``F0`` with its
attitude block replaced by ``exp(-[omega]x dt)`` to second order; then ``P <- F P F^T + Q``,
symmetrised.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from dynest.filters.layout import Rot
from dynest.filters.quat import qexp_mul

if TYPE_CHECKING:
    from dynest.filters.rotational.filter import RotationalFilter

SYMMETRISE_EVERY = 8  # F P F^T leaves ~1e-16 relative asymmetry; cleaned every 8 steps

__all__ = ["predict", "attitude_block"]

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


def predict(f: RotationalFilter, u_roll: float, u_pitch: float, gyro_z: float) -> None:
    """Advance ``f`` by its model's step with the delayed commands held over the step."""
    m = f.model
    dt = m.dt_s
    xk = f.xk
    wx0 = float(xk[_WX])
    wy0 = float(xk[_WY])
    xu = f.xu
    xu[: Rot.N_KIN] = xk
    xu[Rot.N_KIN] = u_roll
    xu[Rot.N_KIN + 1] = u_pitch
    np.dot(f.phi_gamma, xu, out=xk)
    wx = 0.5 * (wx0 + float(xk[_WX]))
    wy = 0.5 * (wy0 + float(xk[_WY]))
    f.q = qexp_mul(f.q, wx * dt, wy * dt, gyro_z * dt)
    f.omega_z = gyro_z
    F = f.F
    (F[0, 0], F[0, 1], F[0, 2], F[1, 0], F[1, 1], F[1, 2], F[2, 0], F[2, 1], F[2, 2]) = (
        attitude_block(wx, wy, gyro_z, dt)
    )
    P, T = f.P, f.work
    np.dot(F, P, out=T)
    np.dot(T, F.T, out=P)
    P += m.Q
    f.n_since_sym += 1
    if f.n_since_sym >= SYMMETRISE_EVERY:
        f.symmetrise()
