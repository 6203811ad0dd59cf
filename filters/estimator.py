"""``DynamicEstimator``: the thin orchestrator of the RDEKF and the TDEKF.

Per IMU sample (the tick, paper Sec. III and Fig. schematics)::

    validate -> delayed commands (DelayLine) -> RDEKF predict -> TDEKF predict (R from RDEKF)
      -> RDEKF gyro -> TDEKF accel -> TDEKF history -> due position fixes (delayed fusion)
      -> [Mahony orientation -> RDEKF attitude] -> Estimate

Attitude samples from the autopilot are fused when pushed (``push_attitude``); position
fixes are fused at their measurement time (``t_us - position_latency_s``) as soon as the
filter has reached it. Bad input never reaches the filters: each reason has a counter in
:attr:`DynamicEstimator.rejections` (non-finite values, duplicated or backwards
timestamps, stale or too-old samples, IMU gaps).
"""

from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from dynest.companion.samples import AttitudeSample, CommandSample, ImuSample, PositionSample
from dynest.filters.config import FilterConfig
from dynest.filters.delay import DelayLine
from dynest.filters.layout import Trans
from dynest.filters.orientation import MahonyOrientation
from dynest.filters.quat import qnormalize
from dynest.filters.rotational.filter import RotationalFilter
from dynest.filters.status import AidSourceStatus
from dynest.filters.translational.filter import TranslationalFilter
from dynest.filters.translational.model import GRAVITY_M_S2
from dynest.identification.parameters import VehicleModel

__all__ = ["DynamicEstimator", "Estimate"]

_isfinite = math.isfinite


@dataclass(slots=True, frozen=True)
class Estimate:
    """Both filters' outputs at ``t_us`` (world NED, body FRD, SI)."""

    t_us: int
    q_ned_from_body: tuple[float, float, float, float]
    omega_frd_rad_s: tuple[float, float, float]
    alpha_frd_rad_s2: tuple[float, float, float]  # z = 0.0 (not estimated)
    pos_ned_m: tuple[float, float, float]
    vel_ned_m_s: tuple[float, float, float]
    accel_ned_m_s2: tuple[float, float, float]  # inertial dv/dt in NED (gravity included)
    specific_force_frd_m_s2: tuple[float, float, float]
    pos_var_ned_m2: tuple[float, float, float]
    vel_var_ned_m2_s2: tuple[float, float, float]


class DynamicEstimator:
    """RDEKF + TDEKF driven sample by sample (see the module docstring)."""

    def __init__(self, model: VehicleModel, config: FilterConfig | None = None) -> None:
        cfg = config if config is not None else FilterConfig()
        self.model = model
        self.config = cfg
        tau_rp = cfg.attitude_input_delay_s
        if tau_rp is None:
            tau_rp = 0.5 * (model.roll.tau_s + model.pitch.tau_s)
        tau_t = cfg.thrust_input_delay_s
        if tau_t is None:
            tau_t = model.altitude.tau_s
        self._rot_cmd = DelayLine(tau_rp)
        self._thr_cmd = DelayLine(tau_t)
        self._hover_known = model.hover_command is not None
        hover = model.hover_command if model.hover_command is not None else 0.5
        self.rot = RotationalFilter(model, cfg)
        self.trans = TranslationalFilter(model, cfg, hover)
        self.rejections: Counter[str] = Counter()
        self._nominal_us = int(round(cfg.imu_dt_s * 1e6))
        self._gap_us = int(round(1.5 * self._nominal_us))
        self._max_gap_us = int(round(cfg.max_gap_s * 1e6))
        self._pos_latency_us = int(round(cfg.position_latency_s * 1e6))
        self._att_max_age_us = int(round(cfg.attitude_max_age_s * 1e6))
        self._r_pos = cfg.position_std_m**2
        self._t_us: int | None = None
        self._t_cmd_us: int | None = None
        self._attitude_initialised = False
        self._pos_initialised = False
        self._pending: deque[PositionSample] = deque()
        self._mahony = (
            MahonyOrientation(cfg.mahony_kp, cfg.mahony_ki)
            if cfg.orientation_source == "mahony" else None
        )
        self._mahony_count = 0
        self._last: Estimate | None = None
        self._status = {
            "gyro": self.rot.status_gyro,
            "attitude": self.rot.status_attitude,
            "accel": self.trans.status_accel,
            "position": self.trans.status_position,
        }

    # -- inputs ------------------------------------------------------------------------
    def push_command(self, s: CommandSample) -> None:
        """A collective/differential command (``filters.mixer.commands_from_motor_outputs``)."""
        if not (_isfinite(s.thrust) and _isfinite(s.roll) and _isfinite(s.pitch)):
            self.rejections["command_non_finite"] += 1
            return
        t = self._t_cmd_us
        if t is not None and s.t_us <= t:
            self.rejections["command_duplicate" if s.t_us == t else "command_backwards"] += 1
            return
        self._t_cmd_us = s.t_us
        value = (s.thrust, s.roll, s.pitch)
        self._rot_cmd.push(s.t_us, value)
        self._thr_cmd.push(s.t_us, value)
        if not self._hover_known and 0.0 < s.thrust < 1.0:
            self.trans.x[Trans.U_BIAS] = s.thrust  # the first command is the hover guess
            self._hover_known = True

    def push_attitude(self, s: AttitudeSample) -> None:
        """Orientation measurement (the autopilot's attitude) for the RDEKF."""
        q = s.q_ned_from_body
        if not all(_isfinite(v) for v in q):
            self.rejections["attitude_non_finite"] += 1
            return
        n = math.sqrt(sum(v * v for v in q))
        if not 0.9 < n < 1.1:
            self.rejections["attitude_not_unit"] += 1
            return
        q = qnormalize(q)
        if not self._attitude_initialised:
            self.rot.q = q
            self._attitude_initialised = True
            if self._mahony is not None:
                self._mahony.q = q
                self._mahony.initialised = True
            return
        if self._mahony is not None:
            return  # the Mahony filter is the orientation source; this one only initialised
        t = self._t_us
        if t is not None:
            if t - s.t_us > self._att_max_age_us:
                self.rejections["attitude_stale"] += 1
                return
            if s.t_us - t > self._max_gap_us:
                self.rejections["attitude_future"] += 1
                return
        self.rot.fuse_attitude(s.t_us, q)

    def push_position(self, s: PositionSample) -> None:
        """A position fix; ``t_us`` is its measurement time (fused there, delayed)."""
        p = s.pos_ned_m
        if not all(_isfinite(v) for v in p) or (
            s.std_m is not None and not (_isfinite(s.std_m) and s.std_m > 0.0)
        ):
            self.rejections["position_non_finite"] += 1
            return
        if self._pending and s.t_us <= self._pending[-1].t_us:
            self.rejections["position_backwards"] += 1
            return
        if self._pos_latency_us:
            s = PositionSample(s.t_us - self._pos_latency_us, s.pos_ned_m, s.std_m)
        self._pending.append(s)
        if len(self._pending) > 64:
            self._pending.popleft()
            self.rejections["position_queue_full"] += 1
        if self._t_us is not None:
            self._fuse_due_positions(self._t_us)

    def push_imu(self, s: ImuSample) -> Estimate | None:
        """Predict both filters to ``s.t_us`` and fuse gyro and accelerometer."""
        a = s.accel_frd_m_s2
        g = s.gyro_frd_rad_s
        if not (_isfinite(a[0]) and _isfinite(a[1]) and _isfinite(a[2])
                and _isfinite(g[0]) and _isfinite(g[1]) and _isfinite(g[2])):
            self.rejections["imu_non_finite"] += 1
            return None
        t = s.t_us
        t0 = self._t_us
        if t0 is None:
            self._t_us = t
            self.trans.end_tick(t)
            if self._mahony is not None and not self._mahony.initialised:
                self.rot.q = self._mahony.level(a)
                self._attitude_initialised = True
            return self._estimate(t)
        dt_us = t - t0
        if dt_us <= 0:
            self.rejections["imu_duplicate" if dt_us == 0 else "imu_backwards"] += 1
            return None
        long_gap = dt_us > self._max_gap_us
        if long_gap:
            self.rejections["imu_gap_reset"] += 1
            dt_us = self._max_gap_us
        elif dt_us > self._gap_us:
            self.rejections["imu_gap"] += 1
        mid = t0 + (dt_us >> 1)
        c = self._rot_cmd.at(mid)
        u_r, u_p = (c[1], c[2]) if c is not None else (0.0, 0.0)
        c = self._thr_cmd.at(mid)
        trans, rot = self.trans, self.rot
        u_t = c[0] if c is not None else float(trans.x[Trans.U_BIAS])
        rot.predict(dt_us, u_r, u_p, g[2])
        R = rot.R
        trans.predict(dt_us, R, u_t)
        if long_gap:
            rot.inflate()
            trans.inflate()
        rot.fuse_gyro(t, g[0], g[1])
        trans.fuse_accel(t, R, a)
        trans.end_tick(t)
        self._t_us = t
        if self._pending:
            self._fuse_due_positions(t)
        mh = self._mahony
        if mh is not None:
            last = self._last
            acc = last.accel_ned_m_s2 if last is not None else (0.0, 0.0, 0.0)
            q = mh.update(g, a, dt_us * 1e-6, acc)
            self._mahony_count += 1
            if self._mahony_count >= self.config.mahony_decimation:
                self._mahony_count = 0
                rot.fuse_attitude(t, q)
        return self._estimate(t, R)

    def _fuse_due_positions(self, t_now: int) -> None:
        pend = self._pending
        trans = self.trans
        while pend and pend[0].t_us <= t_now:
            s = pend.popleft()
            r = self._r_pos if s.std_m is None else s.std_m * s.std_m
            if not self._pos_initialised:
                # first fix: start the position there (moved to now with the velocity)
                dt = (t_now - s.t_us) * 1e-6
                v = trans.x[Trans.VEL]
                z = tuple(float(s.pos_ned_m[i] + v[i] * dt) for i in range(3))
                trans.reset_position(z, r)
                self._pos_initialised = True
                continue
            reason = trans.fuse_position(s.t_us, s.pos_ned_m, r)
            if reason is not None:
                self.rejections[f"position_{reason}"] += 1

    # -- outputs -----------------------------------------------------------------------
    def _estimate(self, t: int, R=None) -> Estimate:
        rot, trans = self.rot, self.trans
        if R is None:
            R = rot.R
        fx, fy, fz = trans.specific_force().tolist()
        x = trans.x.tolist()
        pv = trans.P.diagonal().tolist()
        r0, r1, r2 = R
        est = Estimate(
            t_us=t,
            q_ned_from_body=rot.q,
            omega_frd_rad_s=rot.omega,
            alpha_frd_rad_s2=rot.alpha,
            pos_ned_m=(x[0], x[1], x[2]),
            vel_ned_m_s=(x[3], x[4], x[5]),
            accel_ned_m_s2=(
                r0[0] * fx + r0[1] * fy + r0[2] * fz,
                r1[0] * fx + r1[1] * fy + r1[2] * fz,
                r2[0] * fx + r2[1] * fy + r2[2] * fz + GRAVITY_M_S2,
            ),
            specific_force_frd_m_s2=(fx, fy, fz),
            pos_var_ned_m2=(pv[0], pv[1], pv[2]),
            vel_var_ned_m2_s2=(pv[3], pv[4], pv[5]),
        )
        self._last = est
        return est

    @property
    def status(self) -> Mapping[str, AidSourceStatus]:
        """Latest fusion record per source: gyro, attitude, accel, position."""
        return self._status

    @property
    def estimate(self) -> Estimate | None:
        return self._last

    def covariances(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the RDEKF (error-state) and TDEKF covariances, symmetrised."""
        self.rot.symmetrise()
        self.trans.symmetrise()
        return self.rot.P.copy(), self.trans.P.copy()
