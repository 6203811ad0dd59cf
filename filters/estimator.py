"""``DynamicEstimator``: the thin orchestrator of the RDEKF and the TDEKF.

Per IMU sample (the tick, paper Sec. III and Fig. schematics)::

    validate -> delayed commands (DelayLine) -> [airframe-mode resonator: clean the sample]
      -> RDEKF predict -> TDEKF predict (R from RDEKF)
      -> RDEKF gyro -> TDEKF accel -> [resonator correction] -> TDEKF history
      -> due position fixes (delayed fusion) -> [Mahony orientation -> RDEKF attitude]
      -> Estimate

When the vehicle model carries an identified airframe mode (``VehicleModel.airframe_mode``)
and ``FilterConfig.airframe_mode_gyro`` / ``airframe_mode_accel`` are on, the gyro x/y
and accelerometer samples are cleaned of the mode's prediction before fusion and the
resonator is corrected with the filters' innovations (:mod:`dynest.filters.resonator`).

Attitude samples from the autopilot are fused when pushed (``push_attitude``), carried from
their measurement time to the filter's with the estimated body rate; position
fixes are fused at their measurement time (``t_us - position_latency_s``) as soon as the
filter has reached it. Bad input never reaches the filters: each reason has a counter in
:attr:`DynamicEstimator.rejections` (non-finite values, duplicated or backwards
timestamps, stale or too-old samples, IMU gaps). A position gate lock-out (every fix
rejected for ``position_reset_timeout_s``) resets the TDEKF position to the fix
(:mod:`dynest.filters.translational.position`), counted as ``rejections["position_reset"]``
and in :attr:`DynamicEstimator.reset_counter` (ODOMETRY ``reset_counter``).
"""

from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace

import numpy as np

from dynest.companion.samples import AttitudeSample, CommandSample, ImuSample, PositionSample
from dynest.filters.config import FilterConfig
from dynest.filters.delay import DelayLine
from dynest.filters.layout import Rot, Trans
from dynest.filters.noise import position_variance_terms
from dynest.filters.orientation import MahonyOrientation
from dynest.filters.quat import qexp_mul, qnormalize
from dynest.filters.refinement import ModelRefiner
from dynest.filters.resonator import AirframeResonator
from dynest.filters.rotational.filter import RotationalFilter
from dynest.filters.status import AidSourceStatus
from dynest.filters.translational.filter import TranslationalFilter
from dynest.filters.translational.model import GRAVITY_M_S2
from dynest.identification.parameters import VehicleModel

__all__ = ["DynamicEstimator", "Estimate"]

_isfinite = math.isfinite
_object_new = object.__new__


@dataclass(slots=True, frozen=True)
class Estimate:
    """Both filters' outputs at ``t_us`` (world NED, body FRD, SI)."""

    t_us: int
    q_ned_from_body: tuple[float, float, float, float]
    omega_frd_rad_s: tuple[float, float, float]
    alpha_frd_rad_s2: tuple[float, float, float]  # z = 0.0 (not estimated)
    pos_ned_m: tuple[float, float, float]
    vel_ned_m_s: tuple[float, float, float]
    # inertial acceleration d^2p/dt^2 = dv/dt in NED: R a_bs + g, zero at hover (not the
    # specific force, which is specific_force_frd_m_s2)
    accel_ned_m_s2: tuple[float, float, float]
    specific_force_frd_m_s2: tuple[float, float, float]
    pos_var_ned_m2: tuple[float, float, float]
    vel_var_ned_m2_s2: tuple[float, float, float]


# _estimate unpacks the state vectors in layout order
assert (Trans.POS_N, Trans.VEL_N, Trans.DIST_X, Trans.A_T, Trans.TILT_N, Trans.N) == (
    0, 3, 6, 9, 11, 13)
assert (Rot.OMEGA_X, Rot.OMEGA_Y, Rot.ALPHA_X, Rot.ALPHA_Y, Rot.KIN0, Rot.N_KIN) == (
    3, 4, 5, 6, 3, 8)

(_S_T, _S_Q, _S_W, _S_AL, _S_P, _S_V, _S_A, _S_F, _S_PV, _S_VV) = (
    Estimate.__dict__[f.name].__set__ for f in fields(Estimate))


def _new_estimate(t, q, w, al, p, v, a, sf, pv, vv) -> Estimate:
    """``Estimate(...)`` (positional, field order) through the slot descriptors: the same
    frozen object, without the frozen ``__init__``'s per-field ``object.__setattr__`` (half
    the cost; hot path)."""
    e = _object_new(Estimate)
    _S_T(e, t)
    _S_Q(e, q)
    _S_W(e, w)
    _S_AL(e, al)
    _S_P(e, p)
    _S_V(e, v)
    _S_A(e, a)
    _S_F(e, sf)
    _S_PV(e, pv)
    _S_VV(e, vv)
    return e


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
        self._r_pos, self._pos_j2 = position_variance_terms(model, cfg)
        self._t_us: int | None = None
        self._t_cmd_us: int | None = None
        self._t_pos_us: int | None = None  # stamp of the last accepted fix (as received)
        self._attitude_initialised = False
        self._pos_initialised = False
        self._pending: deque[PositionSample] = deque()
        self._mahony = (
            MahonyOrientation(cfg.mahony_kp, cfg.mahony_ki)
            if cfg.orientation_source == "mahony" else None
        )
        self._mahony_count = 0
        mode = model.airframe_mode
        if mode is not None and not cfg.airframe_mode_gyro:
            mode = replace(mode, gyro_rms_rad_s=(0.0, 0.0))
        if mode is not None and not cfg.airframe_mode_accel:
            mode = replace(mode, accel_rms_m_s2=(0.0, 0.0, 0.0))
        self._resonator = (
            AirframeResonator(mode, self.rot.r2_gyro, self.trans.r3_acc)
            if mode is not None and (cfg.airframe_mode_gyro or cfg.airframe_mode_accel)
            else None
        )
        self.u_attitude = (0.0, 0.0)  # the delayed differential commands of the last step
        self.u_thrust = hover  # and the delayed collective
        self._refiner = (ModelRefiner(model, cfg)
                         if cfg.refine_translational or cfg.refine_attitude else None)
        self._last: Estimate | None = None
        self._a_w: tuple[float, float, float] | None = None  # R a_bs published last tick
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
            age = t - s.t_us
            if age > self._att_max_age_us:
                self.rejections["attitude_stale"] += 1
                return
            if -age > self._max_gap_us:
                self.rejections["attitude_future"] += 1
                return
            if age > 0:  # carry the sample to the filter's time with the estimated rate
                rot = self.rot
                w0 = rot.xk.item(Rot.OMEGA_X - Rot.KIN0)
                w1 = rot.xk.item(Rot.OMEGA_Y - Rot.KIN0)
                dt = age * 1e-6
                q = qexp_mul(q, w0 * dt, w1 * dt, rot.omega_z * dt)
        self.rot.fuse_attitude(s.t_us, q)

    def push_position(self, s: PositionSample) -> None:
        """A position fix; ``t_us`` is its measurement time (fused there, delayed)."""
        p0, p1, p2 = s.pos_ned_m
        std = s.std_m
        if not (_isfinite(p0) and _isfinite(p1) and _isfinite(p2)) or (
            std is not None and not (_isfinite(std) and std > 0.0)
        ):
            self.rejections["position_non_finite"] += 1
            return
        t_last = self._t_pos_us  # the last accepted fix's stamp, fused or pending
        if t_last is not None and s.t_us <= t_last:
            self.rejections["position_duplicate" if s.t_us == t_last
                            else "position_backwards"] += 1
            return
        self._t_pos_us = s.t_us
        t_now = self._t_us
        t_meas = s.t_us - self._pos_latency_us
        if (t_now is not None and t_meas <= t_now and not self._pending
                and self._pos_initialised):  # due now, nothing queued: fused at once
            reason = self.trans.fuse_position(
                t_meas, s.pos_ned_m, self._pos_var(std))
            if reason is not None:
                self.rejections[f"position_{reason}"] += 1
            return
        if self._pos_latency_us:
            s = PositionSample(t_meas, s.pos_ned_m, std)
        self._pending.append(s)
        if len(self._pending) > 64:
            self._pending.popleft()
            self.rejections["position_queue_full"] += 1
        if self._t_us is not None:
            self._fuse_due_positions(self._t_us)

    def push_imu(self, s: ImuSample) -> Estimate | None:
        """Predict both filters to ``s.t_us`` and fuse gyro and accelerometer.

        The hot path (see ``python -m dynest.filters.timing``): the sample's values should be
        plain Python floats (as decoded MAVLink gives them); numpy scalars would make every
        float operation of both filters several times slower.
        """
        a = s.accel_frd_m_s2
        g = s.gyro_frd_rad_s
        a0, a1, a2 = a
        g0, g1, g2 = g
        if not (_isfinite(a0) and _isfinite(a1) and _isfinite(a2)
                and _isfinite(g0) and _isfinite(g1) and _isfinite(g2)):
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
        res = self._resonator
        if res is not None:
            if long_gap:
                res.reset()
            y0, y1, y2, y3, y4 = res.predict(dt_us)
            g0 -= y0
            g1 -= y1
            a = (a0 - y2, a1 - y3, a2 - y4)
        mid = t0 + (dt_us >> 1)
        c = self._rot_cmd.at(mid)
        if c is not None:
            _, u_r, u_p = c
        else:
            u_r = u_p = 0.0
        self.u_attitude = (u_r, u_p)
        c = self._thr_cmd.at(mid)
        trans, rot = self.trans, self.rot
        u_t = c[0] if c is not None else trans.x.item(Trans.U_BIAS)
        self.u_thrust = u_t
        rot.predict(dt_us, u_r, u_p, g2)
        R = rot.R_pred
        trans.predict(dt_us, R, u_t, self._a_w)
        if long_gap:
            rot.inflate()
            trans.inflate()
        rot.fuse_gyro(t, g0, g1)
        trans.fuse_accel(t, R, a)
        if res is not None:
            sg, sa = rot.status_gyro, trans.status_accel
            res.correct(None if sg.rejected else sg.innovation,
                        None if sa.rejected else sa.innovation)
        trans.end_tick(t)
        self._t_us = t
        ref = self._refiner
        if ref is not None:
            ref.sample(self, t, R, (g0, g1), a)
        if self._pending:
            self._fuse_due_positions(t)
        mh = self._mahony
        if mh is not None:
            last = self._last
            acc = last.accel_ned_m_s2 if last is not None else (0.0, 0.0, 0.0)
            q = mh.update((g0, g1, g2), a, dt_us * 1e-6, acc)
            self._mahony_count += 1
            if self._mahony_count >= self.config.mahony_decimation:
                self._mahony_count = 0
                rot.fuse_attitude(t, q)
        return self._estimate(t, R)

    def _pos_var(self, std: float | None) -> float:
        """A fix's variance: its own std, else the measured or configured noise plus the
        stamp jitter times the current speed (filters.noise.position_variance_terms)."""
        if std is not None:
            return std * std
        j2 = self._pos_j2
        if not j2:
            return self._r_pos
        _, _, _, v0, v1, v2 = self.trans.x[:6].tolist()
        m = max(v0 * v0, v1 * v1, v2 * v2)
        return self._r_pos + j2 * m

    def _fuse_due_positions(self, t_now: int) -> None:
        pend = self._pending
        trans = self.trans
        while pend and pend[0].t_us <= t_now:
            s = pend.popleft()
            r = self._pos_var(s.std_m)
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
        p0, p1, p2, v0, v1, v2, d0, d1, d2, a_t, _, en, ee = trans.x.tolist()
        h0, h1, h2, h3, h4, h5, h6, h7, h8 = trans.hv  # a_bs = H x (TDEKF accel rows)
        fx = h0 * v0 + h1 * v1 + h2 * v2 + d0
        fy = h3 * v0 + h4 * v1 + h5 * v2 + d1
        fz = h6 * v0 + h7 * v1 + h8 * v2 + d2 - a_t
        pv = trans.pdiag.tolist()
        w0, w1, al0, al1, _, _, _, _ = rot.xk.tolist()
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
        ax = r00 * fx + r01 * fy + r02 * fz
        ay = r10 * fx + r11 * fy + r12 * fz
        az = r20 * fx + r21 * fy + r22 * fz
        self._a_w = (ax, ay, az)
        # tilt-corrected: (I + [psi x]) R a_bs + g, q <- exp(psi / 2) (x) q (world frame)
        qw, qx, qy, qz = rot.q
        hn, he = 0.5 * en, 0.5 * ee
        cw = qw - hn * qx - he * qy
        cx = qx + hn * qw + he * qz
        cy = qy + he * qw - hn * qz
        cz = qz + hn * qy - he * qx
        nq = 1.0 / math.sqrt(cw * cw + cx * cx + cy * cy + cz * cz)
        est = _new_estimate(
            t,
            (cw * nq, cx * nq, cy * nq, cz * nq),
            (w0, w1, rot.omega_z),
            (al0, al1, 0.0),
            (p0, p1, p2),
            (v0, v1, v2),
            (ax + ee * az, ay - en * az, az + en * ay - ee * ax + GRAVITY_M_S2),
            (fx, fy, fz),
            (pv[0], pv[1], pv[2]),
            (pv[3], pv[4], pv[5]),
        )
        self._last = est
        return est

    @property
    def status(self) -> Mapping[str, AidSourceStatus]:
        """Latest fusion record per source: gyro, attitude, accel, position."""
        return self._status

    @property
    def adaptation(self):
        """What the in-flight noise adaptation learned, its frozen windows and the sensor
        faults it flagged (:class:`dynest.filters.adaptation.AdaptationStatus`)."""
        return self.trans.adaptation

    @property
    def refinement(self):
        """What the in-flight model refinement changed (:class:`dynest.filters.refinement.
        RefinementStatus`; None when it is off)."""
        return None if self._refiner is None else self._refiner.status

    @property
    def attitude_delay_s(self) -> float:
        """The attitude loops' input delay the RDEKF reads its commands at."""
        return self._rot_cmd.delay_us * 1e-6

    @attitude_delay_s.setter
    def attitude_delay_s(self, value: float) -> None:
        self._rot_cmd.delay_us = int(round(value * 1e6))

    def set_vehicle(self, model: VehicleModel, *, trans: bool = True, rot: bool = True
                    ) -> None:
        """Continue on a refined model (:mod:`dynest.filters.refinement`): the filters are
        re-discretised, their states kept."""
        self.model = model
        if trans:
            self.trans.set_vehicle(model)
        if rot:
            self.rot.set_vehicle(model)

    @property
    def reset_counter(self) -> int:
        """Discontinuities of the published state: position resets after a gate lock-out."""
        return self.trans.status_position.reset_counter

    @property
    def estimate(self) -> Estimate | None:
        return self._last

    def covariances(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the RDEKF (error-state) and TDEKF covariances, symmetrised."""
        self.rot.symmetrise()
        self.trans.symmetrise()
        return self.rot.P.copy(), self.trans.P.copy()
