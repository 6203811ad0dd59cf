"""Mahony complementary filter on the raw IMU: the alternative orientation source.

Mahony, Hamel, Pflimlin, "Nonlinear complementary filters on the special orthogonal
group", IEEE TAC 2008 (explicit complementary filter, passive form). The accelerometer's
direction is compared with the specific force the current attitude predicts,
``f_pred = R^T (a_ned - g_ned)``; the cross product ``e = f_meas x f_pred`` (normalised
vectors) drives the rate correction ``omega + kp e + b`` and the gyro-bias integrator
``b' = ki e``. For a multirotor the accelerometer sees mostly thrust and drag, not gravity,
so ``a_ned`` (the inertial acceleration, e.g. the TDEKF's) should be passed when known;
with ``a_ned = 0`` the tilt is biased during accelerated flight (the classic limitation).
Yaw is not observable from the accelerometer: it is the gyro's integral from the initial
heading.
"""

from __future__ import annotations

import math

from dynest.filters.quat import Quat, qexp_mul, rotmat

__all__ = ["MahonyOrientation"]

_G = 9.80665


class MahonyOrientation:
    """Explicit complementary filter (see the module docstring)."""

    __slots__ = ("kp", "ki", "q", "bias", "initialised")

    def __init__(self, kp: float = 1.0, ki: float = 0.05, q0: Quat | None = None) -> None:
        self.kp = kp
        self.ki = ki
        self.q: Quat = q0 if q0 is not None else (1.0, 0.0, 0.0, 0.0)
        self.bias = [0.0, 0.0, 0.0]
        self.initialised = q0 is not None

    def level(self, accel: tuple[float, float, float], yaw_rad: float = 0.0) -> Quat:
        """Initialise roll and pitch from a specific force at rest (FRD reads -g on z)."""
        ax, ay, az = accel
        roll = math.atan2(-ay, -az)
        pitch = math.atan2(ax, math.hypot(ay, az))
        cr, sr = math.cos(roll / 2), math.sin(roll / 2)
        cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
        cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
        self.q = (
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        )
        self.initialised = True
        return self.q

    def update(
        self,
        gyro: tuple[float, float, float],
        accel: tuple[float, float, float],
        dt_s: float,
        accel_ned: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> Quat:
        if not self.initialised:
            return self.level(accel)
        R = rotmat(self.q)
        fx, fy, fz = accel_ned[0], accel_ned[1], accel_ned[2] - _G
        px = R[0][0] * fx + R[1][0] * fy + R[2][0] * fz
        py = R[0][1] * fx + R[1][1] * fy + R[2][1] * fz
        pz = R[0][2] * fx + R[1][2] * fy + R[2][2] * fz
        mx, my, mz = accel
        nm = math.sqrt(mx * mx + my * my + mz * mz)
        npd = math.sqrt(px * px + py * py + pz * pz)
        ex = ey = ez = 0.0
        if nm > 1e-3 and npd > 1e-3:
            k = 1.0 / (nm * npd)
            ex = (my * pz - mz * py) * k
            ey = (mz * px - mx * pz) * k
            ez = (mx * py - my * px) * k
        b = self.bias
        b[0] += self.ki * ex * dt_s
        b[1] += self.ki * ey * dt_s
        b[2] += self.ki * ez * dt_s
        kp = self.kp
        wx = gyro[0] + kp * ex + b[0]
        wy = gyro[1] + kp * ey + b[1]
        wz = gyro[2] + kp * ez + b[2]
        self.q = qexp_mul(self.q, wx * dt_s, wy * dt_s, wz * dt_s)
        return self.q
