"""RDEKF orientation update (paper's H_orient), as a 3-DOF error-state measurement.

The paper writes ``q_orient = q + n`` with ``H = [I_4 0]``; a quaternion has 3 degrees of
freedom, so the 4-D additive form is rank-deficient (and breaks the unit norm). We measure
the body-frame rotation vector ``dtheta_meas`` with ``q_meas = q (x) exp(dtheta_meas / 2)``
(``h = e_theta``, three scalar updates with the prior innovations gated together), inject
the correction multiplicatively (q stays unit) and neglect the error-reset Jacobian
``I - [dtheta/2]x`` (second order in the correction, as in most MEKF implementations).
The z-axis update is what takes the yaw from the outside source.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dynest.filters.layout import Rot
from dynest.filters.quat import Quat, qerror
from dynest.filters.status import fill_status, mark_fused

if TYPE_CHECKING:
    from dynest.filters.rotational.filter import RotationalFilter

__all__ = ["fuse_attitude"]

_THETA = (Rot.THETA_X, Rot.THETA_Y, Rot.THETA_Z)


def fuse_attitude(f: RotationalFilter, t_us: int, q_meas: Quat) -> bool:
    """Fuse one unit quaternion (NED from body); returns True when fused."""
    P, r = f.P, f.r_att
    z = qerror(f.q, q_meas)
    s = tuple(float(P[i, i]) + r for i in _THETA)
    st = f.status_attitude
    if not fill_status(st, t_us, z, (r, r, r), z, s, f.gate_att):
        return False
    fu, dx = f.fuser, f.dx
    for axis, i in enumerate(_THETA):
        si = fu.prepare_unit(P, i, r)
        fu.fuse(P, dx, z[axis] - float(dx[i]), si)
    f.inject()
    mark_fused(st, t_us)
    return True
