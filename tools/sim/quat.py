"""Quaternion and rotation helpers of the simulator, on plain tuples of floats.

Conventions (as in :mod:`dynest.tools.sim.samples`):

- a quaternion is ``(w, x, y, z)``, scalar first, Hamilton product;
- ``q_ned_from_body`` rotates body FRD vectors into NED:
  ``v_ned = R(q) v_frd = q * v_frd * conj(q)``;
- Euler angles are aerospace ZYX (yaw, then pitch, then roll), given as ``(roll, pitch,
  yaw)`` in radians;
- a rotation matrix is a row-major 9-tuple.

Plain floats and :mod:`math` only (no numpy), so a call costs well under a microsecond and
the helpers can be used at 1 kHz. The few per-tick inner loops that inline these formulas
(vehicle dynamics, FC controller, attitude estimator, mocap noise) say so where they do;
the functions here are the reference versions.
"""

from __future__ import annotations

import math

from dynest.tools.sim.samples import Quat, Vec3

__all__ = [
    "TWO_PI",
    "quat_mul",
    "quat_conj",
    "quat_normalize",
    "quat_from_euler",
    "quat_to_euler",
    "quat_yaw",
    "quat_from_rotvec",
    "quat_to_rot",
    "rot_to_quat",
    "rotate_body_to_ned",
    "rotate_ned_to_body",
    "quat_from_body_z_yaw",
    "quat_angle_between",
    "wrap_pi",
]

TWO_PI = 2.0 * math.pi


def quat_mul(a: Quat, b: Quat) -> Quat:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def quat_conj(q: Quat) -> Quat:
    """Conjugate (the inverse rotation of a unit quaternion)."""
    return (q[0], -q[1], -q[2], -q[3])


def quat_normalize(q: Quat) -> Quat:
    """Unit quaternion with non-negative w (the same rotation); ValueError if zero."""
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if n == 0.0:
        raise ValueError("cannot normalise a zero quaternion")
    if w < 0.0:
        n = -n
    return (w / n, x / n, y / n, z / n)


def quat_from_euler(roll: float, pitch: float, yaw: float) -> Quat:
    """``q_ned_from_body`` of ZYX Euler angles (yaw, then pitch, then roll)."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def quat_to_euler(q: Quat) -> Vec3:
    """ZYX Euler ``(roll, pitch, yaw)`` of unit ``q``; pitch in [-pi/2, pi/2]."""
    w, x, y, z = q
    sp = 2.0 * (w * y - z * x)
    sp = 1.0 if sp > 1.0 else (-1.0 if sp < -1.0 else sp)
    return (
        math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y)),
        math.asin(sp),
        math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)),
    )


def quat_yaw(q: Quat) -> float:
    """ZYX yaw (heading) of ``q``, radians in [-pi, pi]."""
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quat_from_rotvec(rx: float, ry: float, rz: float) -> Quat:
    """Quaternion of the rotation vector ``(rx, ry, rz)`` (axis * angle, radians)."""
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle < 1e-12:
        return (1.0, 0.5 * rx, 0.5 * ry, 0.5 * rz)
    s = math.sin(0.5 * angle) / angle
    return (math.cos(0.5 * angle), rx * s, ry * s, rz * s)


def quat_to_rot(q: Quat) -> tuple[float, ...]:
    """Row-major 3x3 rotation matrix R (9 floats) of unit ``q``: ``v_ned = R v_frd``."""
    w, x, y, z = q
    return (
        1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y),
        2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x),
        2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y),
    )  # fmt: skip


def rot_to_quat(
    r00: float, r01: float, r02: float,
    r10: float, r11: float, r12: float,
    r20: float, r21: float, r22: float,
) -> Quat:  # fmt: skip
    """Rotation matrix (row-major entries) -> unit quaternion with w >= 0 (Shepperd)."""
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    if q[0] < 0.0:
        q = (-q[0], -q[1], -q[2], -q[3])
    return q


def rotate_body_to_ned(q: Quat, v: Vec3) -> Vec3:
    """``R(q) v``: body FRD vector ``v`` expressed in NED."""
    w, x, y, z = q
    vx, vy, vz = v
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return (
        (1.0 - 2.0 * (yy + zz)) * vx + 2.0 * (xy - wz) * vy + 2.0 * (xz + wy) * vz,
        2.0 * (xy + wz) * vx + (1.0 - 2.0 * (xx + zz)) * vy + 2.0 * (yz - wx) * vz,
        2.0 * (xz - wy) * vx + 2.0 * (yz + wx) * vy + (1.0 - 2.0 * (xx + yy)) * vz,
    )


def rotate_ned_to_body(q: Quat, v: Vec3) -> Vec3:
    """``R(q)^T v``: NED vector ``v`` expressed in the body FRD frame."""
    w, x, y, z = q
    vx, vy, vz = v
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return (
        (1.0 - 2.0 * (yy + zz)) * vx + 2.0 * (xy + wz) * vy + 2.0 * (xz - wy) * vz,
        2.0 * (xy - wz) * vx + (1.0 - 2.0 * (xx + zz)) * vy + 2.0 * (yz + wx) * vz,
        2.0 * (xz + wy) * vx + 2.0 * (yz - wx) * vy + (1.0 - 2.0 * (xx + yy)) * vz,
    )


def quat_from_body_z_yaw(zx: float, zy: float, zz: float, yaw: float) -> Quat:
    """Attitude whose body z axis is the unit NED vector ``(zx, zy, zz)``, heading ``yaw``.

    PX4's ``bodyzToAttitude``: body x is the heading direction projected orthogonally to
    body z.
    """
    # y_C = (-sin yaw, cos yaw, 0); body_x = y_C x body_z
    syaw = math.sin(yaw)
    cyaw = math.cos(yaw)
    xx = cyaw * zz
    xy = syaw * zz
    xz = -syaw * zy - cyaw * zx
    if zz < 0.0:  # upside down: keep the heading sensible
        xx, xy, xz = -xx, -xy, -xz
    n = math.sqrt(xx * xx + xy * xy + xz * xz)
    if n < 1e-6:  # body z horizontal along the heading: pick x straight down
        xx, xy, xz, n = 0.0, 0.0, 1.0, 1.0
    xx /= n
    xy /= n
    xz /= n
    # body_y = body_z x body_x
    yx = zy * xz - zz * xy
    yy = zz * xx - zx * xz
    yz = zx * xy - zy * xx
    return rot_to_quat(xx, yx, zx, xy, yy, zy, xz, yz, zz)


def quat_angle_between(a: Quat, b: Quat) -> float:
    """Angle of the rotation taking attitude ``a`` to ``b``, radians in [0, pi]."""
    d = abs(a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3])
    return 2.0 * math.acos(min(1.0, d))


def wrap_pi(angle: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (angle + math.pi) % TWO_PI - math.pi
