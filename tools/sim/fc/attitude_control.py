"""Attitude P on the quaternion error and the body-rate PID loops (plain floats).

Sign conventions (body FRD, normalised torque commands of :mod:`..vehicle.layout`):
positive roll rate error -> positive ``u_roll`` (right wing down), positive pitch rate
error -> positive ``u_pitch`` (nose up), positive yaw rate error -> positive ``u_yaw``
(nose right). The attitude error is ``q_e = conj(q) * q_sp`` (body frame, shortest way),
and the rate setpoint is ``2 k sign(w_e) v_e`` plus the feed-forward body rates.
"""

from __future__ import annotations

import math

from dynest.tools.sim.fc.config import AttitudeControlConfig, GainScales, RateControlConfig
from dynest.tools.sim.fc.mixer import LIMIT_RP, LIMIT_YAW

__all__ = ["AttitudeController", "RateController", "lpf_alpha"]


def lpf_alpha(cutoff_hz: float, dt: float) -> float:
    """Discrete first-order low-pass coefficient (1.0 = no filtering)."""
    if cutoff_hz <= 0.0:
        return 1.0
    return 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * dt)


class AttitudeController:
    """Quaternion-error P controller -> body-rate setpoints (rad/s), rate-limited."""

    __slots__ = ("kx", "ky", "kz", "mx", "my", "mz")

    def __init__(self, config: AttitudeControlConfig, scales: GainScales | None = None) -> None:
        b = scales.bandwidth if scales is not None else 1.0
        self.kx = 2.0 * config.p[0] * b
        self.ky = 2.0 * config.p[1] * b
        self.kz = 2.0 * config.p[2] * b
        self.mx, self.my, self.mz = (math.radians(v) for v in config.max_rate_deg_s)

    def update(
        self,
        qw: float, qx: float, qy: float, qz: float,
        sw: float, sx: float, sy: float, sz: float,
        ffx: float, ffy: float, ffz: float,
    ) -> tuple[float, float, float]:  # fmt: skip
        """Rate setpoints for attitude ``q`` to reach ``q_sp = s`` (+ feed-forward)."""
        # q_e = conj(q) * s (per-tick path: quat_mul / quat_conj of dynest.tools.sim.quat
        # inlined on purpose, on unpacked floats)
        ew = qw * sw + qx * sx + qy * sy + qz * sz
        ex = qw * sx - qx * sw - qy * sz + qz * sy
        ey = qw * sy + qx * sz - qy * sw - qz * sx
        ez = qw * sz - qx * sy + qy * sx - qz * sw
        if ew < 0.0:
            ex, ey, ez = -ex, -ey, -ez
        rx = self.kx * ex + ffx
        ry = self.ky * ey + ffy
        rz = self.kz * ez + ffz
        m = self.mx
        rx = m if rx > m else (-m if rx < -m else rx)
        m = self.my
        ry = m if ry > m else (-m if ry < -m else ry)
        m = self.mz
        rz = m if rz > m else (-m if rz < -m else rz)
        return rx, ry, rz


class RateController:
    """Three body-rate PIDs with gyro and derivative low-pass filters and anti-windup."""

    __slots__ = (
        "pr", "ir", "dr", "fr", "mr",
        "pp", "ip", "dp", "fp", "mp",
        "py", "iy", "dy", "fy", "my",
        "max_u", "gyro_hz", "d_hz", "t_hz", "_dt", "_ag", "_ad", "_at",
        "gx", "gy", "gz", "dx", "dy_", "dz", "int_x", "int_y", "int_z", "_primed",
        "tx", "ty", "tz", "ex", "ey", "ez",
    )  # fmt: skip

    def __init__(self, config: RateControlConfig, scales: GainScales | None = None) -> None:
        scales = scales or GainScales()
        b = scales.bandwidth
        tr, tp, ty = scales.torque
        # P, FF scale with torque * b, I with torque * b^2, D with torque / b (keeps the PD
        # zero at a fixed ratio to the motor pole when b = sqrt(tau_ref / tau)).
        r, p, y = config.roll, config.pitch, config.yaw
        self.pr, self.ir, self.dr, self.fr, self.mr = (
            r.p * tr * b,
            r.i * tr * b * b,
            r.d * tr / b,
            r.ff * tr * b,
            r.imax,
        )
        self.pp, self.ip, self.dp, self.fp, self.mp = (
            p.p * tp * b,
            p.i * tp * b * b,
            p.d * tp / b,
            p.ff * tp * b,
            p.imax,
        )
        self.py, self.iy, self.dy, self.fy, self.my = (
            y.p * ty * b, y.i * ty * b * b, y.d * ty / b, y.ff * ty * b, y.imax)  # fmt: skip
        self.max_u = config.max_torque_cmd
        self.gyro_hz = config.gyro_lpf_hz
        self.d_hz = config.d_lpf_hz
        self.t_hz = config.target_lpf_hz
        self._dt = -1.0
        self._ag = 1.0
        self._ad = 1.0
        self._at = 1.0
        self.reset()

    def reset(self) -> None:
        self.gx = self.gy = self.gz = 0.0
        self.dx = self.dy_ = self.dz = 0.0
        self.int_x = self.int_y = self.int_z = 0.0
        self.tx = self.ty = self.tz = 0.0
        self.ex = self.ey = self.ez = 0.0
        self._primed = False

    def reset_integrators(self) -> None:
        self.int_x = self.int_y = self.int_z = 0.0

    def update(
        self,
        dt: float,
        spx: float, spy: float, spz: float,
        wx: float, wy: float, wz: float,
        limits: int,
        freeze: int = 0,
    ) -> tuple[float, float, float]:  # fmt: skip
        """Torque commands for rate setpoints ``sp`` and measured rates ``w`` (rad/s).

        ``limits`` are the mixer's flags of the previous tick (integrators do not grow
        into a saturated output); ``freeze`` bit 0/1/2 freezes the roll/pitch/yaw
        integrator (axis overridden at the mixer).
        """
        if dt != self._dt:
            self._dt = dt
            self._ag = lpf_alpha(self.gyro_hz, dt)
            self._ad = lpf_alpha(self.d_hz, dt)
            self._at = lpf_alpha(self.t_hz, dt)
        if not self._primed:
            self.gx, self.gy, self.gz = wx, wy, wz
            self.tx, self.ty, self.tz = spx, spy, spz
            self.ex, self.ey, self.ez = spx - wx, spy - wy, spz - wz
            self._primed = True
        # gyro and target low-pass (INS_GYRO_FILTER, ATC_RAT_*_FLTT)
        ag = self._ag
        gx = self.gx + ag * (wx - self.gx)
        gy = self.gy + ag * (wy - self.gy)
        gz = self.gz + ag * (wz - self.gz)
        self.gx, self.gy, self.gz = gx, gy, gz
        at = self._at
        spx = self.tx + at * (spx - self.tx)
        spy = self.ty + at * (spy - self.ty)
        spz = self.tz + at * (spz - self.tz)
        self.tx, self.ty, self.tz = spx, spy, spz
        ex = spx - gx
        ey = spy - gy
        ez = spz - gz
        # derivative of the error, low-passed (ATC_RAT_*_FLTD)
        ad = self._ad
        inv = 1.0 / dt
        dx = self.dx + ad * ((ex - self.ex) * inv - self.dx)
        dy = self.dy_ + ad * ((ey - self.ey) * inv - self.dy_)
        dz = self.dz + ad * ((ez - self.ez) * inv - self.dz)
        self.dx, self.dy_, self.dz = dx, dy, dz
        self.ex, self.ey, self.ez = ex, ey, ez
        rp_lim = limits & LIMIT_RP
        # integrators (frozen while the output is saturated or the axis is overridden)
        if not (rp_lim or freeze & 1):
            i = self.int_x + self.ir * ex * dt
            m = self.mr
            self.int_x = m if i > m else (-m if i < -m else i)
        if not (rp_lim or freeze & 2):
            i = self.int_y + self.ip * ey * dt
            m = self.mp
            self.int_y = m if i > m else (-m if i < -m else i)
        if not (limits & LIMIT_YAW or freeze & 4):
            i = self.int_z + self.iy * ez * dt
            m = self.my
            self.int_z = m if i > m else (-m if i < -m else i)
        ux = self.fr * spx + self.pr * ex + self.int_x + self.dr * dx
        uy = self.fp * spy + self.pp * ey + self.int_y + self.dp * dy
        uz = self.fy * spz + self.py * ez + self.int_z + self.dy * dz
        m = self.max_u
        ux = m if ux > m else (-m if ux < -m else ux)
        uy = m if uy > m else (-m if uy < -m else uy)
        uz = m if uz > m else (-m if uz < -m else uz)
        return ux, uy, uz

    @property
    def filtered_rates(self) -> tuple[float, float, float]:
        return (self.gx, self.gy, self.gz)
