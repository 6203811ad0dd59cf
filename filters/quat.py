"""Plain-float quaternion helpers (w, x, y, z), Hamilton product, rotating body -> NED.

Plain floats, not small numpy arrays: at this size ``math`` is several times faster.
"""

from __future__ import annotations

import math

__all__ = ["qmul", "qnormalize", "qexp_mul", "qerror", "rotmat", "qconj", "euler_from_quat",
           "quat_from_euler"]

Quat = tuple[float, float, float, float]


def qmul(a: Quat, b: Quat) -> Quat:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def qconj(q: Quat) -> Quat:
    return (q[0], -q[1], -q[2], -q[3])


def qnormalize(q: Quat) -> Quat:
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not (n > 1e-12 and math.isfinite(n)):
        raise ValueError(f"cannot normalise quaternion {q!r}")
    if w < 0.0:
        n = -n
    return (w / n, x / n, y / n, z / n)


def qexp_mul(q: Quat, rx: float, ry: float, rz: float) -> Quat:
    """``q (x) exp([rx, ry, rz] / 2)`` (rotation vector in the body frame), normalised."""
    a2 = rx * rx + ry * ry + rz * rz
    if a2 < 1e-8:  # 2nd-order series, error < 1e-13
        c = 1.0 - a2 / 8.0
        s = 0.5 - a2 / 48.0
    else:
        a = math.sqrt(a2)
        c = math.cos(0.5 * a)
        s = math.sin(0.5 * a) / a
    w, x, y, z = qmul(q, (c, s * rx, s * ry, s * rz))
    n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    return (w * n, x * n, y * n, z * n)


def qerror(q_est: Quat, q_meas: Quat) -> tuple[float, float, float]:
    """Body-frame rotation vector ``dtheta`` with ``q_meas = q_est (x) exp(dtheta / 2)``."""
    w, x, y, z = qmul(qconj(q_est), q_meas)
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-9:
        return (2.0 * x, 2.0 * y, 2.0 * z)
    k = 2.0 * math.atan2(s, w) / s
    return (k * x, k * y, k * z)


def rotmat(q: Quat) -> tuple[tuple[float, float, float], ...]:
    """``R_ned_from_body`` (paper's ^W_B R)."""
    w, x, y, z = q
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def euler_from_quat(q: Quat) -> tuple[float, float, float]:
    """ZYX Euler (roll, pitch, yaw) of ``q_ned_from_body`` (w, x, y, z), rad."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = 2.0 * (w * y - z * x)
    pitch = math.asin(1.0 if s > 1.0 else (-1.0 if s < -1.0 else s))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def quat_from_euler(roll: float, pitch: float, yaw: float) -> Quat:
    """``q_ned_from_body`` (w, x, y, z) of ZYX Euler angles (rad)."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)
