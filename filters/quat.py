"""Plain-float quaternion helpers (w, x, y, z), Hamilton product, rotating body -> NED.

Plain floats, not small numpy arrays: at this size ``math`` is several times faster.
"""

from __future__ import annotations

import math

__all__ = ["qmul", "qnormalize", "qexp_mul", "qerror", "rotmat", "qconj"]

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
