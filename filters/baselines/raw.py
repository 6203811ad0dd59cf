"""Raw sensors as an estimator (comparison baseline, no filtering at all).

- ``omega`` = gyro; ``alpha`` = first difference of the gyro;
- ``specific_force`` = accelerometer; ``accel_ned = R(attitude) f_imu + g`` (the autopilot's
  attitude brought forward to the IMU time with the gyro, see :class:`AttitudeTracker`);
- ``pos`` = the latest position fix, held (so it lags by the source's latency plus up to a
  sample period); ``vel`` = first difference of the last two fixes (measurement times);
- variances: the fix's (``std_m`` or ``RawConfig.position_std_m``) squared, and for the
  velocity ``2 sigma^2 / dt_fix^2``.

Same push_* API and :class:`Estimate` record as the product's estimator. ``push_imu`` returns
None until an attitude and a position fix have arrived, and for a sample that is rejected
(non-finite values, or a timestamp not after the previous IMU sample).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from dynest.companion.samples import ImuSample, PositionSample
from dynest.filters.baselines._common import (
    BaselineInputs,
    GRAVITY_M_S2,
    AttitudeTracker,
    Estimate,
    position_ok,
    rot_matrix,
    rotate,
)

__all__ = ["RawConfig", "RawSensors", "PositionHold"]


@dataclass(frozen=True, slots=True)
class RawConfig:
    position_std_m: float = 0.001  # used when a fix does not state its std

    def __post_init__(self) -> None:
        if not (math.isfinite(self.position_std_m) and self.position_std_m > 0.0):
            raise ValueError(f"position_std_m must be > 0, got {self.position_std_m!r}")


class PositionHold:
    """Latest fix held, velocity by first difference of the last two fixes."""

    __slots__ = ("pos", "vel", "pos_var", "vel_var", "t_us", "_default_var", "rejected")

    def __init__(self, default_std_m: float) -> None:
        self.pos: tuple[float, float, float] | None = None
        self.vel = (0.0, 0.0, 0.0)
        self.pos_var = (default_std_m**2,) * 3
        self.vel_var = (math.inf,) * 3
        self.t_us = -(1 << 62)
        self._default_var = default_std_m**2
        self.rejected = 0

    def push(self, s: PositionSample) -> bool:
        if not position_ok(s) or s.t_us <= self.t_us:
            self.rejected += 1
            return False
        var = self._default_var if s.std_m is None else s.std_m * s.std_m
        p = s.pos_ned_m
        if self.pos is not None:
            dt = (s.t_us - self.t_us) * 1e-6
            q = self.pos
            self.vel = ((p[0] - q[0]) / dt, (p[1] - q[1]) / dt, (p[2] - q[2]) / dt)
            vv = 2.0 * var / (dt * dt)
            self.vel_var = (vv, vv, vv)
        self.pos = (float(p[0]), float(p[1]), float(p[2]))
        self.pos_var = (var, var, var)
        self.t_us = s.t_us
        return True


class RawSensors(BaselineInputs):
    """Raw-sensor baseline (see the module docstring)."""

    name = "raw"

    def __init__(self, model: object | None = None, config: RawConfig | None = None) -> None:
        # ``model`` is accepted (and ignored) so every estimator builds the same way.
        self.config = config or RawConfig()
        self.attitude = AttitudeTracker()
        self.position = PositionHold(self.config.position_std_m)
        self._t_us: int | None = None
        self._gyro_prev = (0.0, 0.0, 0.0)
        self.imu_rejected = 0

    def push_position(self, s: PositionSample) -> None:
        self.position.push(s)

    def push_imu(self, s: ImuSample) -> Estimate | None:
        if not self._accept_imu(s):
            return None
        g = s.gyro_frd_rad_s
        if self._t_us is None:
            alpha = (0.0, 0.0, 0.0)
        else:
            k = 1e6 / (s.t_us - self._t_us)
            gp = self._gyro_prev
            alpha = ((g[0] - gp[0]) * k, (g[1] - gp[1]) * k, (g[2] - gp[2]) * k)
        self._t_us = s.t_us
        self._gyro_prev = g
        q = self.attitude.advance(s.t_us, g)
        pos = self.position.pos
        if q is None or pos is None:
            return None
        f = s.accel_frd_m_s2
        a = rotate(rot_matrix(q), f)
        return Estimate(
            t_us=s.t_us,
            q_ned_from_body=q,
            omega_frd_rad_s=g,
            alpha_frd_rad_s2=alpha,
            pos_ned_m=pos,
            vel_ned_m_s=self.position.vel,
            accel_ned_m_s2=(a[0], a[1], a[2] + GRAVITY_M_S2),
            specific_force_frd_m_s2=f,
            pos_var_ned_m2=self.position.pos_var,
            vel_var_ned_m2_s2=self.position.vel_var,
        )
