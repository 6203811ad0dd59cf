"""Small quaternion helpers on plain tuples (w, x, y, z), Hamilton product.

``q`` rotates body (FRD) vectors into NED: ``v_ned = q * v_frd * conj(q)``. Plain floats
and ``math`` only, so they are cheap enough for the 1 kHz sensor loop.
"""

from __future__ import annotations

import math

Quat = tuple[float, float, float, float]
Vec3 = tuple[float, float, float]

TWO_PI = 2.0 * math.pi


def quat_mul(a: Quat, b: Quat) -> Quat:
    """Hamilton product ``a * b``."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def quat_normalize(q: Quat) -> Quat:
    """Unit quaternion with non-negative w (the same rotation)."""
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if n == 0.0:
        raise ValueError("cannot normalise a zero quaternion")
    if w < 0.0:
        n = -n
    return (w / n, x / n, y / n, z / n)


def quat_conj(q: Quat) -> Quat:
    """Conjugate (the inverse rotation for a unit quaternion)."""
    return (q[0], -q[1], -q[2], -q[3])


def quat_from_rotvec(rx: float, ry: float, rz: float) -> Quat:
    """Quaternion of the rotation vector (rx, ry, rz), radians."""
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle < 1e-12:
        return (1.0, 0.5 * rx, 0.5 * ry, 0.5 * rz)
    s = math.sin(0.5 * angle) / angle
    return (math.cos(0.5 * angle), rx * s, ry * s, rz * s)


def quat_from_euler(roll: float, pitch: float, yaw: float) -> Quat:
    """NED-from-FRD quaternion of aerospace ZYX Euler angles (yaw, then pitch, then roll)."""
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
    """(roll, pitch, yaw) in radians, aerospace ZYX convention."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    sp = 2.0 * (w * y - z * x)
    pitch = math.asin(max(-1.0, min(1.0, sp)))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return (roll, pitch, yaw)


def quat_yaw(q: Quat) -> float:
    """ZYX yaw (heading) of ``q``, radians in (-pi, pi]."""
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def rotate_ned_to_body(q: Quat, v: Vec3) -> Vec3:
    """``R(q)^T v``: a NED vector expressed in the body frame."""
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


def rotate_body_to_ned(q: Quat, v: Vec3) -> Vec3:
    """``R(q) v``: a body vector expressed in NED."""
    return rotate_ned_to_body((q[0], -q[1], -q[2], -q[3]), v)


def quat_angle_between(a: Quat, b: Quat) -> float:
    """Angle of the rotation taking ``a`` to ``b``, radians in [0, pi]."""
    d = abs(a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3])
    return 2.0 * math.acos(min(1.0, d))


def wrap_pi(angle: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (angle + math.pi) % TWO_PI - math.pi
