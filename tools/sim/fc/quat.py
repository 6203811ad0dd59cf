"""Small quaternion helpers on plain floats, (w, x, y, z), rotating body vectors into NED.

Hot-path code inlines the same formulas; these are the reference versions (and the ones
used off the per-tick path).
"""

from __future__ import annotations

import math

from dynest.tools.sim.samples import Quat, Vec3

__all__ = [
    "quat_mul",
    "quat_conj",
    "quat_normalize",
    "quat_from_euler",
    "quat_to_euler",
    "quat_rotate",
    "quat_to_rot",
    "rot_to_quat",
    "quat_from_body_z_yaw",
    "quat_angle",
    "yaw_of",
    "wrap_pi",
]


def quat_mul(a: Quat, b: Quat) -> Quat:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def quat_conj(q: Quat) -> Quat:
    return (q[0], -q[1], -q[2], -q[3])


def quat_normalize(q: Quat) -> Quat:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not n > 0.0:
        raise ValueError("zero quaternion")
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def quat_from_euler(roll: float, pitch: float, yaw: float) -> Quat:
    """ZYX (yaw, then pitch, then roll) Euler angles -> quaternion."""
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
    """Quaternion -> ZYX Euler (roll, pitch, yaw)."""
    w, x, y, z = q
    sinp = 2.0 * (w * y - z * x)
    sinp = 1.0 if sinp > 1.0 else (-1.0 if sinp < -1.0 else sinp)
    return (
        math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y)),
        math.asin(sinp),
        math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)),
    )


def yaw_of(q: Quat) -> float:
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quat_to_rot(q: Quat) -> tuple[float, ...]:
    """Row-major 3x3 rotation matrix (9 floats) of ``q``: v_ned = R v_frd."""
    w, x, y, z = q
    return (
        1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y),
        2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x),
        2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y),
    )  # fmt: skip


def quat_rotate(q: Quat, v: Vec3) -> Vec3:
    r = quat_to_rot(q)
    return (
        r[0] * v[0] + r[1] * v[1] + r[2] * v[2],
        r[3] * v[0] + r[4] * v[1] + r[5] * v[2],
        r[6] * v[0] + r[7] * v[1] + r[8] * v[2],
    )


def rot_to_quat(
    r00: float, r01: float, r02: float,
    r10: float, r11: float, r12: float,
    r20: float, r21: float, r22: float,
) -> Quat:  # fmt: skip
    """Rotation matrix -> unit quaternion with w >= 0 (Shepperd's method)."""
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


def quat_from_body_z_yaw(zx: float, zy: float, zz: float, yaw: float) -> Quat:
    """Attitude whose body z axis is the unit NED vector ``(zx, zy, zz)`` and heading ``yaw``.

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


def quat_angle(a: Quat, b: Quat) -> float:
    """Rotation angle (rad, 0..pi) between two attitudes."""
    d = abs(a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3])
    return 2.0 * math.acos(min(1.0, d))


def wrap_pi(a: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi
