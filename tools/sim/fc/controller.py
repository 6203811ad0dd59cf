"""The emulated flight controller: modes, arming, setpoints, the control cascade.

One :meth:`FlightController.update` per IMU sample (the caller owns the loop rate)::

    attitude estimate -> R(q)
    accelerometer + R -> position estimator predict; mocap / external position -> correct
    failsafes: GUIDED setpoint timeout -> LOITER, external position stale -> mocap
    mode -> position target (P) -> velocity (PID) -> acceleration -> thrust vector
         -> attitude target + collective (learned hover thrust, sqrt thrust model)
    attitude P (quaternion error) -> body-rate PID -> torque commands
    actuator overrides (SET_ACTUATOR_CONTROL_TARGET) -> desaturating X mixer -> motors

Everything is plain floats (no numpy per tick); time only from ``t_us`` arguments.

Setpoint semantics (all mirror the MAVLink messages the endpoint decodes; timestamps are
the receipt times, in the same simulated microseconds as :meth:`update`):

- :meth:`set_position_target` (SET_POSITION_TARGET_LOCAL_NED): position, velocity and
  acceleration (NED) each optional; what is missing is integrated from what is given
  (velocity-only moves the position target, acceleration-only moves the velocity and
  position targets, ArduCopter style), with the target pulled back to within a leash of
  the estimate. ``yaw`` sets the heading (slew-limited), ``yaw_rate`` turns it.
- :meth:`set_attitude_target` (SET_ATTITUDE_TARGET): with a quaternion, the attitude target
  (body rates are feed-forward); without, body rates are rate setpoints (a missing axis
  means 0 rad/s; the FC integrates an attitude target from them, as ArduPilot's
  ``input_rate_bf_*``, so the angle does not drift). ``thrust`` is the collective 0..1 sent
  to the mixer (GUID_OPTIONS bit 3 / PX4); ``None`` keeps the FC's altitude hold.
- :meth:`set_actuator_controls` (SET_ACTUATOR_CONTROL_TARGET group 0): roll, pitch, yaw
  torque (-1..1) and thrust (0..1) replace the controller output of that axis at the mixer;
  NaN leaves the axis to the controller (which keeps running the current mode). An
  override expires when no actuator message arrives for ``setpoint_timeout_s``.

Setpoints are accepted only in GUIDED. Once a stream has started, no setpoint of any kind
for ``setpoint_timeout_s`` switches to LOITER at the current position (status text).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from dynest.tools.sim.fc.attitude_control import AttitudeController, RateController, lpf_alpha
from dynest.tools.sim.fc.config import GRAVITY_M_S2, FcConfig, VehicleHint, gain_scales
from dynest.tools.sim.fc.mixer import LIMIT_DOWN, LIMIT_UP, mix_desaturate
from dynest.tools.sim.fc.modes import (
    POSITION_MODES,
    Ack,
    FcStatus,
    FcTargets,
    FlightMode,
    Severity,
    StatusText,
)
from dynest.tools.sim.fc.position_estimator import PositionEstimator
from dynest.tools.sim.fc.trajectories import Trajectory
from dynest.tools.sim.quat import quat_yaw, rot_to_quat, wrap_pi
from dynest.tools.sim.samples import AttitudeEstimate, ImuSample, MocapSample, Quat, Vec3

__all__ = ["FlightController"]

_G = GRAVITY_M_S2
_NAN = float("nan")
_MAX_STATUS = 64  # status texts kept until popped


def _finite(x: float) -> bool:
    return x - x == 0.0  # False for NaN and +-inf


def _vec(name: str, v: Sequence[float] | None, n: int) -> tuple[float, ...] | None:
    """Validate an optional finite vector; raise ValueError with a reason."""
    if v is None:
        return None
    try:
        out = tuple(float(c) for c in v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {n} numbers") from None
    if len(out) != n:
        raise ValueError(f"{name} must have {n} components, got {len(out)}")
    for c in out:
        if not _finite(c):
            raise ValueError(f"{name} is not finite: {out!r}")
    return out


def _quat(name: str, q: Sequence[float] | None) -> Quat | None:
    out = _vec(name, q, 4)
    if out is None:
        return None
    n = math.sqrt(sum(c * c for c in out))
    if not 0.5 < n < 1.5:
        raise ValueError(f"{name} is not a unit quaternion (norm {n:.3g})")
    w, x, y, z = (c / n for c in out)
    return (w, x, y, z)


class FlightController:
    """ArduCopter-like flight-controller emulation (see the module docstring)."""

    def __init__(self, config: FcConfig | None = None, vehicle_hint: VehicleHint | None = None):
        cfg = config or FcConfig()
        self.config = cfg
        self.vehicle_hint = vehicle_hint
        self.gain_scales = gain_scales(cfg, vehicle_hint)
        self._att = AttitudeController(cfg.attitude, self.gain_scales)
        self._rate = RateController(cfg.rate, self.gain_scales)
        self._est = PositionEstimator(cfg.estimator)

        pc = cfg.position
        o = self.gain_scales.outer
        self._kp_xy = pc.pos_xy_p * o
        self._kp_z = pc.pos_z_p
        self._kv_xy = pc.vel_xy_p * o
        self._ki_xy = pc.vel_xy_i * o * o
        self._kd_xy = pc.vel_xy_d
        self._imax_xy = pc.vel_xy_imax_m_s2
        self._kv_z = pc.vel_z_p
        self._ki_z = pc.vel_z_i
        self._kd_z = pc.vel_z_d
        self._imax_z = pc.vel_z_imax_m_s2
        self._vmax_xy = pc.max_vel_xy_m_s
        self._vmax_up = pc.max_vel_up_m_s
        self._vmax_down = pc.max_vel_down_m_s
        self._amax_up = pc.max_acc_up_m_s2
        self._amax_down = min(pc.max_acc_down_m_s2, 0.8 * _G)
        self._tan_tilt = math.tan(math.radians(pc.max_tilt_deg))
        self._amax_xy = _G * self._tan_tilt
        self._leash_xy = pc.leash_xy_m
        self._leash_z = pc.leash_z_m
        self._coll_max = min(pc.collective_max, cfg.spin_max)
        self._coll_min = pc.collective_min
        self._vel_d_hz = pc.vel_d_lpf_hz
        self._vd_dt = -1.0
        self._vd_alpha = 1.0
        self._yaw_slew = math.radians(cfg.attitude.max_yaw_slew_deg_s)
        self._rate_err_max = math.radians(cfg.attitude.rate_mode_max_error_deg)
        self._shape = tuple(cfg.attitude.rate_input_accel_max_rad_s2)
        self._spin_min = cfg.spin_min
        self._spin_max = cfg.spin_max
        self._sp_timeout_us = int(round(cfg.setpoint_timeout_s * 1e6))
        self._sp_timeout_action = "mode"  # "mode": switch to _sp_timeout_mode; "hold": stay
        self._sp_timeout_mode = FlightMode.LOITER
        self._sp_timeout_text = "GUIDED: setpoint timeout, switching to LOITER"
        self._ext_timeout_us = int(round(cfg.external_timeout_s * 1e6))
        self._ext_delay_us = int(round(cfg.estimator.external_delay_s * 1e6))
        self._mocap_std = cfg.estimator.mocap_pos_std_m
        self._ext_std = cfg.estimator.external_pos_std_m
        self._ext_vel_std = cfg.estimator.external_vel_std_m_s
        self._use_external = cfg.position_source == "external"
        hv = cfg.hover
        self._hover_learn = hv.learn
        self._hover_tc = hv.learn_tc_s
        self._hover_min = hv.min
        self._hover_max = hv.max
        self._hover_vz = hv.learn_max_vz_m_s
        self._hover_cos = math.cos(math.radians(hv.learn_max_tilt_deg))
        self._arm_cos = math.cos(math.radians(cfg.arming_max_tilt_deg))

        self._texts: list[StatusText] = []
        self._last_reason = ""
        self._trajectory: Trajectory | None = None
        self._traj_t0_us: int | None = None
        self._hover = hv.initial
        self._lp_u2 = hv.initial * hv.initial
        self._lp_f = _G
        self._mode = FlightMode[cfg.initial_mode]
        self._armed = False
        self._t_arm_us = 0
        self._t_us: int | None = None
        self._have_att = False
        self._att_invalid = False
        self._qw, self._qx, self._qy, self._qz = 1.0, 0.0, 0.0, 0.0
        self._r22 = 1.0
        self._ext_pending: list[tuple[int, Vec3, Vec3 | None]] = []
        self._ext_last_us: int | None = None
        self._ext_healthy = False
        self._ext_q: Quat | None = None
        self._reset_control()
        self._reset_targets()
        self._motors = (0.0, 0.0, 0.0, 0.0)

    # ------------------------------------------------------------------ internal state
    def _reset_control(self) -> None:
        self._rate.reset()
        self._ivx = self._ivy = self._ivz = 0.0
        self._afx = self._afy = self._afz = 0.0
        self._limits = 0
        self._flying = False
        self._sw, self._sx, self._sy, self._sz = self._qw, self._qx, self._qy, self._qz
        self._rsx = self._rsy = self._rsz = 0.0
        self._thr_sp = 0.0
        self._shaped = [0.0, 0.0, 0.0]

    def _reset_targets(self) -> None:
        """Hold targets at the current estimate (position, altitude, heading)."""
        e = self._est
        self._tpx, self._tpy, self._tpz = e.px, e.py, e.pz
        self._tvx = self._tvy = self._tvz = 0.0
        self._tax = self._tay = self._taz = 0.0
        self._int_pos = False
        self._int_vel = False
        self._xy_ctrl = True
        self._targets_valid = e.valid  # re-captured once the estimate is initialised
        yaw = self._yaw_est()
        self._yaw_sp = yaw
        self._yaw_goal = yaw
        self._yaw_rate_ff = 0.0
        self._yaw_integrate = False
        self._guided_sub = "position"
        self._stream_active = False
        self._last_sp_us = 0
        self._q_cmd: Quat | None = None
        self._rate_cmd = (0.0, 0.0, 0.0)
        self._thr_cmd: float | None = None
        self._climb = False  # attitude/rate sub-mode: _tvz is a commanded climb rate
        self._qi = (self._qw, self._qx, self._qy, self._qz)
        self._ovr = [_NAN, _NAN, _NAN, _NAN]
        self._ovr_active = False
        self._ovr_last_us = 0

    def _yaw_est(self) -> float:
        return quat_yaw((self._qw, self._qx, self._qy, self._qz))

    def _text(self, text: str, severity: Severity = Severity.WARNING) -> None:
        if severity <= Severity.WARNING:
            self._last_reason = text
        if len(self._texts) >= _MAX_STATUS:
            del self._texts[0]
        self._texts.append(StatusText(self._t_us or 0, severity, text))

    def _enter_mode(self, mode: FlightMode) -> None:
        self._mode = mode
        self._reset_targets()
        if mode in (FlightMode.STABILIZE, FlightMode.ALT_HOLD):
            self._xy_ctrl = False

    # ------------------------------------------------------------------ commands
    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def mode(self) -> FlightMode:
        return self._mode

    @property
    def hover_thrust(self) -> float:
        """Learned hover collective (MOT_THST_HOVER)."""
        return self._hover

    @property
    def position_source_healthy(self) -> bool:
        """The configured position source is fresh (always True for mocap)."""
        return self._ext_healthy if self._use_external else True

    @property
    def position_estimate(self) -> tuple[Vec3, Vec3]:
        """The FC's own (pos_ned_m, vel_ned_m_s) estimate (LOCAL_POSITION_NED)."""
        return self._est.pos_ned_m, self._est.vel_ned_m_s

    @property
    def estimator(self) -> PositionEstimator:
        return self._est

    @property
    def motor_commands(self) -> tuple[float, float, float, float]:
        """The last output of :meth:`update`."""
        return self._motors

    @property
    def status(self) -> FcStatus:
        ext = self._use_external
        return FcStatus(
            t_us=self._t_us or 0,
            armed=self._armed,
            mode=self._mode,
            position_valid=self._est.valid,
            position_source=self.config.position_source,
            position_source_active="external" if ext and self._ext_healthy else "mocap",
            position_source_healthy=self.position_source_healthy,
            hover_thrust=self._hover,
            guided_submode=self._guided_sub if self._mode == FlightMode.GUIDED else "",
            actuator_override=tuple(_finite(v) for v in self._ovr)  # type: ignore[arg-type]
            if self._ovr_active
            else (False, False, False, False),
            flying=self._flying,
            last_reason=self._last_reason,
        )

    @property
    def targets(self) -> FcTargets:
        mode = self._mode
        pos_loop = mode in (FlightMode.LOITER, FlightMode.BRAKE, FlightMode.AUTO) or (
            mode == FlightMode.GUIDED and self._guided_sub == "position"
        )
        return FcTargets(
            t_us=self._t_us or 0,
            q_ned_from_body=(self._sw, self._sx, self._sy, self._sz),
            body_rates_frd_rad_s=(self._rsx, self._rsy, self._rsz),
            thrust=self._thr_sp,
            pos_ned_m=(self._tpx, self._tpy, self._tpz) if pos_loop else None,
            vel_ned_m_s=(self._tvx, self._tvy, self._tvz) if pos_loop else None,
            acc_ned_m_s2=(self._tax, self._tay, self._taz) if pos_loop else None,
            yaw_rad=self._yaw_sp,
        )

    def pop_status_texts(self) -> list[StatusText]:
        """Status texts since the last call (for STATUSTEXT), oldest first."""
        out = self._texts
        self._texts = []
        return out

    def arm(self, force: bool = False) -> Ack:
        """Arm (MAV_CMD_COMPONENT_ARM_DISARM); ``force`` skips the pre-arm checks."""
        if self._armed:
            return Ack(True, "already armed")
        if not force:
            reason = ""
            if not self._have_att:
                reason = "PreArm: waiting for attitude estimate"
            elif self._r22 < self._arm_cos:
                reason = "PreArm: leaning"
            elif self._mode in POSITION_MODES and not self._est.valid:
                reason = "PreArm: need position estimate"
            elif self._mode == FlightMode.AUTO:
                reason = "PreArm: cannot arm in AUTO"
            if reason:
                self._text(reason, Severity.CRITICAL)
                return Ack(False, reason)
        keep_guided = self._mode == FlightMode.GUIDED and self._stream_active
        self._reset_control()
        if not keep_guided:
            self._enter_mode(self._mode)
        self._armed = True
        self._t_arm_us = self._t_us or 0
        self._text("Arming motors", Severity.INFO)
        return Ack(True, "")

    def disarm(self, force: bool = False) -> Ack:
        """Disarm; refused while flying unless ``force`` (ArduPilot's in-air check)."""
        if not self._armed:
            return Ack(True, "already disarmed")
        if self._flying and not force:
            reason = "Disarm refused: vehicle is flying (use force)"
            self._text(reason, Severity.WARNING)
            return Ack(False, reason)
        self._armed = False
        self._flying = False
        self._motors = (0.0, 0.0, 0.0, 0.0)
        self._text("Disarming motors", Severity.INFO)
        return Ack(True, "")

    def set_mode(self, mode: FlightMode | int | str) -> Ack:
        """Change mode (MAV_CMD_DO_SET_MODE / SET_MODE, ArduCopter custom mode numbers)."""
        try:
            m = FlightMode.parse(mode)
        except ValueError:
            return Ack(False, f"unknown mode {mode!r}")
        if m in POSITION_MODES and not self._est.valid:
            return Ack(False, f"{m.name} requires a position estimate")
        if m == FlightMode.AUTO:
            if self._trajectory is None:
                return Ack(False, "AUTO requires a trajectory (start_trajectory)")
            if not self._armed:
                return Ack(False, "AUTO requires the vehicle to be armed")
            self._enter_mode(m)
            self._traj_t0_us = None  # (re)start at the next update
            return Ack(True, "")
        self._enter_mode(m)
        return Ack(True, "")

    def start_trajectory(self, traj: Trajectory, t_us: int) -> Ack:
        """Load ``traj`` and fly it in AUTO from ``t_us``; LOITER at its end."""
        if not (hasattr(traj, "sample") and hasattr(traj, "duration_s")):
            return Ack(False, "not a trajectory")
        if not self._est.valid:
            return Ack(False, "AUTO requires a position estimate")
        if not self._armed:
            return Ack(False, "AUTO requires the vehicle to be armed")
        self._trajectory = traj
        self._enter_mode(FlightMode.AUTO)
        self._traj_t0_us = int(t_us)
        return Ack(True, "")

    # ------------------------------------------------------------------ setpoints
    def _accept(self, t_us: int) -> None:
        self._stream_active = True
        self._last_sp_us = max(self._last_sp_us, int(t_us))

    def set_position_target(
        self,
        t_us: int,
        pos_ned_m: Sequence[float] | None = None,
        vel_ned_m_s: Sequence[float] | None = None,
        acc_ned_m_s2: Sequence[float] | None = None,
        yaw_rad: float | None = None,
        yaw_rate_rad_s: float | None = None,
    ) -> Ack:
        """SET_POSITION_TARGET_LOCAL_NED (see the module docstring)."""
        if self._mode != FlightMode.GUIDED:
            return Ack(False, "setpoints are accepted only in GUIDED")
        try:
            pos = _vec("position", pos_ned_m, 3)
            vel = _vec("velocity", vel_ned_m_s, 3)
            acc = _vec("acceleration", acc_ned_m_s2, 3)
            yaw = None if yaw_rad is None else float(yaw_rad)
            yaw_rate = None if yaw_rate_rad_s is None else float(yaw_rate_rad_s)
            if yaw is not None and not _finite(yaw):
                raise ValueError("yaw is not finite")
            if yaw_rate is not None and not _finite(yaw_rate):
                raise ValueError("yaw rate is not finite")
        except (ValueError, TypeError) as exc:
            return Ack(False, f"rejected: {exc}")
        e = self._est
        if self._guided_sub != "position":
            self._guided_sub = "position"
            self._tpx, self._tpy, self._tpz = e.px, e.py, e.pz
            self._int_pos = self._int_vel = False
            self._tvx = self._tvy = self._tvz = 0.0
            self._tax = self._tay = self._taz = 0.0
            self._yaw_sp = self._yaw_goal = self._yaw_est()
        if pos is not None:
            self._tpx, self._tpy, self._tpz = pos
            self._int_pos = False
            self._int_vel = False
            self._tvx, self._tvy, self._tvz = vel if vel is not None else (0.0, 0.0, 0.0)
            self._tax, self._tay, self._taz = acc if acc is not None else (0.0, 0.0, 0.0)
        elif vel is not None:
            if not self._int_pos:
                self._tpx, self._tpy, self._tpz = e.px, e.py, e.pz
            self._int_pos = True
            self._int_vel = False
            self._tvx, self._tvy, self._tvz = vel
            self._tax, self._tay, self._taz = acc if acc is not None else (0.0, 0.0, 0.0)
        elif acc is not None:
            if not self._int_vel:
                self._tpx, self._tpy, self._tpz = e.px, e.py, e.pz
                self._tvx, self._tvy, self._tvz = e.vx, e.vy, e.vz
            self._int_pos = True
            self._int_vel = True
            self._tax, self._tay, self._taz = acc
        if yaw is not None:
            self._yaw_goal = yaw
            self._yaw_rate_ff = yaw_rate if yaw_rate is not None else 0.0
            self._yaw_integrate = False
        elif yaw_rate is not None:
            self._yaw_rate_ff = yaw_rate
            self._yaw_integrate = True
        else:
            self._yaw_rate_ff = 0.0
            self._yaw_integrate = False
        self._accept(t_us)
        return Ack(True, "")

    def set_attitude_target(
        self,
        t_us: int,
        q_ned_from_body: Sequence[float] | None = None,
        body_rates_frd_rad_s: Sequence[float | None] | None = None,
        thrust: float | None = None,
        *,
        climb_rate_m_s: float | None = None,
    ) -> Ack:
        """SET_ATTITUDE_TARGET (see the module docstring).

        ``climb_rate_m_s`` (with ``thrust`` None): the FC's altitude loop tracks this climb
        rate (up positive), ArduCopter's meaning of thrust without GUID_OPTIONS bit 3."""
        if self._mode != FlightMode.GUIDED:
            return Ack(False, "setpoints are accepted only in GUIDED")
        try:
            q = _quat("attitude quaternion", q_ned_from_body)
            rates = (0.0, 0.0, 0.0)
            if body_rates_frd_rad_s is not None:
                if len(body_rates_frd_rad_s) != 3:
                    raise ValueError("body rates must have 3 components")
                rr = []
                for c in body_rates_frd_rad_s:
                    v = 0.0 if c is None else float(c)
                    if not _finite(v):
                        raise ValueError(f"body rate is not finite: {c!r}")
                    rr.append(v)
                rates = (rr[0], rr[1], rr[2])
            thr = None if thrust is None else float(thrust)
            if thr is not None and not (_finite(thr) and 0.0 <= thr <= 1.0):
                raise ValueError(f"thrust must be in [0, 1], got {thrust!r}")
            climb = None if climb_rate_m_s is None else float(climb_rate_m_s)
            if climb is not None and not _finite(climb):
                raise ValueError(f"climb rate is not finite: {climb_rate_m_s!r}")
        except (ValueError, TypeError) as exc:
            return Ack(False, f"rejected: {exc}")
        prev = self._guided_sub
        if thr is None and (prev == "position" or self._thr_cmd is not None):
            # FC altitude hold from the current height, no vertical feed-forward
            self._tpz = self._est.pz
            self._tvz = self._taz = 0.0
        if q is not None:
            self._guided_sub = "attitude"
            self._q_cmd = q
        else:
            if prev != "rate":
                self._qi = (self._qw, self._qx, self._qy, self._qz)
                self._shaped = [self._rate.gx, self._rate.gy, self._rate.gz]
            self._guided_sub = "rate"
        self._rate_cmd = rates
        self._thr_cmd = thr
        if climb is not None and thr is None:
            if not self._climb:
                self._tpz = self._est.pz
            self._climb = True
            self._tvz = -climb
            self._taz = 0.0
        elif self._climb:
            self._climb = False
            self._tpz = self._est.pz
            self._tvz = 0.0
        self._accept(t_us)
        return Ack(True, "")

    def configure_setpoint_timeout(
        self, timeout_s: float, action: str = "mode", mode: FlightMode | int | str = "LOITER",
        text: str | None = None,
    ) -> None:
        """What happens when a GUIDED setpoint stream stops for ``timeout_s``.

        ``action`` "mode": switch to ``mode`` (the loopback's LOITER, PX4's offboard-loss
        failsafe); "hold": stay in GUIDED and hold (ArduCopter after GUID_TIMEOUT: level
        attitude and zero climb rate for attitude / rate targets, zero velocity for
        velocity / acceleration targets)."""
        t = float(timeout_s)
        if not (_finite(t) and t > 0.0):
            raise ValueError(f"setpoint timeout must be > 0 s, got {timeout_s!r}")
        if action not in ("mode", "hold"):
            raise ValueError(f"setpoint timeout action must be 'mode' or 'hold', got {action!r}")
        self._sp_timeout_us = int(round(t * 1e6))
        self._sp_timeout_action = action
        self._sp_timeout_mode = FlightMode.parse(mode)
        self._sp_timeout_text = text or (
            f"GUIDED: setpoint timeout, switching to {self._sp_timeout_mode.name}"
            if action == "mode" else "GUIDED: setpoint timeout, holding"
        )

    @property
    def setpoint_timeout_s(self) -> float:
        return self._sp_timeout_us * 1e-6

    def _guided_hold(self) -> None:
        """ArduCopter's GUIDED timeout: level (heading kept), altitude held, no motion."""
        e = self._est
        sub = self._guided_sub
        if sub in ("attitude", "rate"):
            yaw = self._yaw_est()
            self._q_cmd = (math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw))
            self._guided_sub = "attitude"
            self._rate_cmd = (0.0, 0.0, 0.0)
            if self._thr_cmd is not None or self._climb:
                self._tpz = e.pz
            self._thr_cmd = None
            self._climb = False
            self._tvz = self._taz = 0.0
        elif self._int_pos or self._int_vel:
            self._tpx, self._tpy, self._tpz = e.px, e.py, e.pz
            self._tvx = self._tvy = self._tvz = 0.0
            self._tax = self._tay = self._taz = 0.0
            self._int_pos = self._int_vel = False
            self._yaw_rate_ff = 0.0
            self._yaw_integrate = False
        self._stream_active = False

    def set_actuator_controls(self, t_us: int, controls: Sequence[float]) -> Ack:
        """SET_ACTUATOR_CONTROL_TARGET group 0: roll, pitch, yaw (-1..1), thrust (0..1)."""
        if self._mode != FlightMode.GUIDED:
            return Ack(False, "setpoints are accepted only in GUIDED")
        try:
            c = [float(v) for v in controls]
        except (TypeError, ValueError):
            return Ack(False, "rejected: controls must be numbers")
        if len(c) < 4:
            return Ack(False, f"rejected: need 4 controls (roll, pitch, yaw, thrust), got {len(c)}")
        c = c[:4]
        for i, v in enumerate(c):
            if v != v:  # NaN: axis left to the controller
                continue
            if not _finite(v):
                return Ack(False, f"rejected: control {i} is not finite")
            lo = 0.0 if i == 3 else -1.0
            if not lo <= v <= 1.0:
                return Ack(False, f"rejected: control {i} = {v} outside [{lo:g}, 1]")
        self._ovr = c
        self._ovr_active = any(v == v for v in c)
        self._ovr_last_us = int(t_us)
        self._accept(t_us)
        return Ack(True, "")

    def set_external_position(
        self,
        t_us: int,
        pos_ned_m: Sequence[float],
        vel_ned_m_s: Sequence[float] | None = None,
        q_ned_from_body: Sequence[float] | None = None,
    ) -> Ack:
        """ODOMETRY / VISION_POSITION_ESTIMATE from the companion (ExternalNav source).

        Fused when ``position_source == "external"``; ``q`` is kept for reporting only
        (yaw comes from the FC's attitude estimator). Measurement time is ``t_us`` minus
        ``estimator.external_delay_s``.
        """
        try:
            pos = _vec("external position", pos_ned_m, 3)
            vel = _vec("external velocity", vel_ned_m_s, 3)
            q = _quat("external attitude", q_ned_from_body)
        except (ValueError, TypeError) as exc:
            return Ack(False, f"rejected: {exc}")
        if pos is None:
            return Ack(False, "rejected: external position missing")
        self._ext_pending.append((int(t_us), pos, vel))  # type: ignore[arg-type]
        if len(self._ext_pending) > 32:
            del self._ext_pending[0]
        self._ext_last_us = int(t_us)
        if q is not None:
            self._ext_q = q
        return Ack(True, "")

    # ------------------------------------------------------------------ the loop
    def update(
        self,
        t_us: int,
        imu: ImuSample,
        attitude: AttitudeEstimate,
        mocap: MocapSample | None = None,
    ) -> tuple[float, float, float, float]:
        """One control loop; returns the four motor commands (0..1, motor order 1..4)."""
        last = self._t_us
        dt = self.config.nominal_dt_s if last is None else (t_us - last) * 1e-6
        if not dt > 0.0:
            dt = self.config.nominal_dt_s
        elif dt > self.config.max_dt_s:
            dt = self.config.max_dt_s
        self._t_us = t_us

        # ---- attitude estimate -> rotation matrix
        # (per-tick path: normalisation and quat_to_rot of dynest.tools.sim.quat inlined
        # on purpose, the squares are shared)
        qw, qx, qy, qz = attitude.q_ned_from_body
        nq = qw * qw + qx * qx + qy * qy + qz * qz
        att_ok = 0.5 < nq < 1.5
        if att_ok:
            if nq != 1.0:
                inv = 1.0 / math.sqrt(nq)
                qw *= inv
                qx *= inv
                qy *= inv
                qz *= inv
            self._qw, self._qx, self._qy, self._qz = qw, qx, qy, qz
            self._have_att = True
        else:
            qw, qx, qy, qz = self._qw, self._qx, self._qy, self._qz
        xx = qx * qx
        yy = qy * qy
        zz = qz * qz
        r = (
            1.0 - 2.0 * (yy + zz), 2.0 * (qx * qy - qw * qz), 2.0 * (qx * qz + qw * qy),
            2.0 * (qx * qy + qw * qz), 1.0 - 2.0 * (xx + zz), 2.0 * (qy * qz - qw * qx),
            2.0 * (qx * qz - qw * qy), 2.0 * (qy * qz + qw * qx), 1.0 - 2.0 * (xx + yy),
        )  # fmt: skip
        r22 = r[8]
        self._r22 = r22

        # ---- position estimate
        est = self._est
        fx, fy, fz = imu.accel_frd_m_s2
        if _finite(fx + fy + fz):
            est.predict(t_us, dt, r, fx, fy, fz)
        else:
            fz = -_G * r22
        self._fuse_position_sources(t_us, mocap)
        if not self._targets_valid and est.valid and self._mode != FlightMode.STABILIZE:
            # armed / mode entered before the first position fix: hold where we are now
            self._enter_mode(self._mode)

        # ---- failsafes
        if self._mode == FlightMode.GUIDED:
            if self._stream_active and t_us - self._last_sp_us > self._sp_timeout_us:
                if self._sp_timeout_action == "hold":
                    self._guided_hold()
                else:
                    self._enter_mode(self._sp_timeout_mode)
                self._text(self._sp_timeout_text)
            elif self._ovr_active and t_us - self._ovr_last_us > self._sp_timeout_us:
                self._ovr = [_NAN, _NAN, _NAN, _NAN]
                self._ovr_active = False
                self._text("GUIDED: actuator override timeout, released")

        if not self._armed:
            self._motors = (0.0, 0.0, 0.0, 0.0)
            return self._motors

        wx, wy, wz = attitude.omega_frd_rad_s
        if not (att_ok and _finite(wx + wy + wz)):
            # no usable attitude: all motors at hover thrust, never NaN
            if not self._att_invalid:
                self._att_invalid = True
                self._text("FC: invalid attitude estimate", Severity.CRITICAL)
            self._rate.reset()
            h = self._hover
            m = self._spin_min if h < self._spin_min else h
            self._motors = (m, m, m, m)
            return self._motors

        self._att_invalid = False

        # ---- mode -> attitude target (s*), rate feed-forward, collective
        mode = self._mode
        ffx = ffy = ffz = 0.0
        sub = self._guided_sub if mode == FlightMode.GUIDED else ""
        collective = 0.0
        if sub == "attitude" or sub == "rate":
            rcx, rcy, rcz = self._rate_cmd
            if sub == "attitude":
                sw, sx, sy, sz = self._q_cmd  # type: ignore[misc]
                ffx, ffy, ffz = rcx, rcy, rcz
            else:
                if self._shape[0] or self._shape[1] or self._shape[2]:
                    rcx, rcy, rcz = self._shape_rates(dt, rcx, rcy, rcz)
                sw, sx, sy, sz = self._integrate_rate_target(dt, rcx, rcy, rcz)
                ffx, ffy, ffz = rcx, rcy, rcz
            if self._thr_cmd is not None:
                collective = self._thr_cmd
            else:
                if self._climb:  # commanded climb rate: move the altitude target (leashed)
                    pz = self._tpz + self._tvz * dt
                    dz = pz - est.pz
                    lz = self._leash_z
                    self._tpz = est.pz + (lz if dz > lz else (-lz if dz < -lz else dz))
                az = self._z_control(dt, est)
                collective = self._collective(_G - az, r22)
        elif mode == FlightMode.STABILIZE or not est.valid:
            # (also the fallback of the other modes while there is no position estimate)
            sw, sx, sy, sz = self._level_target(dt)
            collective = self._collective(_G, r22)
        else:
            if mode == FlightMode.AUTO:
                self._auto_targets(t_us)
            elif sub == "position" and (self._int_pos or self._int_vel):
                self._integrate_targets(dt, est)
            if mode == FlightMode.ALT_HOLD:
                ax = ay = 0.0
            else:
                ax, ay = self._xy_control(dt, est)
            az = self._z_control(dt, est)
            sw, sx, sy, sz, collective = self._thrust_to_attitude(dt, ax, ay, az, r22)
            yr = self._yaw_rate_ff
            if yr:
                ffx, ffy, ffz = yr * r[6], yr * r[7], yr * r[8]
        self._sw, self._sx, self._sy, self._sz = sw, sx, sy, sz

        # ---- attitude and rate loops
        rsx, rsy, rsz = self._att.update(qw, qx, qy, qz, sw, sx, sy, sz, ffx, ffy, ffz)
        self._rsx, self._rsy, self._rsz = rsx, rsy, rsz
        freeze = 0
        ovr = self._ovr
        if self._ovr_active:
            freeze = (
                (1 if ovr[0] == ovr[0] else 0)
                | (2 if ovr[1] == ovr[1] else 0)
                | (4 if ovr[2] == ovr[2] else 0)
            )
        ur, up, uy = self._rate.update(dt, rsx, rsy, rsz, wx, wy, wz, self._limits, freeze)
        cmax = self._coll_max
        collective = (
            self._coll_min if collective < self._coll_min
            else (cmax if collective > cmax else collective)
        )  # fmt: skip
        if self._ovr_active:
            if ovr[0] == ovr[0]:
                ur = ovr[0]
            if ovr[1] == ovr[1]:
                up = ovr[1]
            if ovr[2] == ovr[2]:
                uy = ovr[2]
            if ovr[3] == ovr[3]:
                collective = ovr[3]
        if not _finite(collective + ur + up + uy):  # never propagate NaN to the motors
            self._text("FC: non-finite control output, reset", Severity.CRITICAL)
            self._reset_control()
            collective, ur, up, uy = self._hover, 0.0, 0.0, 0.0
        self._thr_sp = collective

        # ---- mixer
        m1, m2, m3, m4, flags = mix_desaturate(
            collective, ur, up, uy, self._spin_min, self._spin_max
        )
        self._limits = flags
        self._motors = (m1, m2, m3, m4)

        # ---- flying state and hover-thrust learning
        mean_u = 0.25 * (m1 + m2 + m3 + m4)
        self._flying = mean_u > self._spin_min + 0.05
        if (
            self._hover_learn
            and self._flying
            and not flags & (LIMIT_UP | LIMIT_DOWN)
            and t_us - self._t_arm_us > 1_000_000
            and r22 > self._hover_cos
            and -self._hover_vz < est.vz < self._hover_vz
            and -fz > 0.3 * _G
        ):
            a = dt / (self._hover_tc + dt)
            u2 = 0.25 * (m1 * m1 + m2 * m2 + m3 * m3 + m4 * m4)
            self._lp_u2 += a * (u2 - self._lp_u2)
            self._lp_f += a * (-fz - self._lp_f)
            h = math.sqrt(_G * self._lp_u2 / self._lp_f) if self._lp_f > 0.3 * _G else self._hover
            self._hover = (
                self._hover_min
                if h < self._hover_min
                else (self._hover_max if h > self._hover_max else h)
            )
        return self._motors

    # ------------------------------------------------------------------ loop helpers
    def _fuse_position_sources(self, t_us: int, mocap: MocapSample | None) -> None:
        est = self._est
        use_mocap = True
        if self._use_external:
            last = self._ext_last_us
            healthy = last is not None and t_us - last <= self._ext_timeout_us
            if healthy != self._ext_healthy:
                self._ext_healthy = healthy
                if healthy:
                    self._text("External position OK: using external source", Severity.INFO)
                else:
                    self._text("External position lost: falling back to mocap")
            if healthy:
                use_mocap = False
                if self._ext_pending:
                    delay = self._ext_delay_us
                    for t, pos, vel in self._ext_pending:
                        est.fuse_position(t_us, t - delay, pos, self._ext_std)
                        if vel is not None:
                            est.fuse_velocity(t_us, vel, self._ext_vel_std)
            self._ext_pending.clear()
        if use_mocap and mocap is not None:
            est.fuse_position(t_us, mocap.t_measured_us, mocap.pos_ned_m, self._mocap_std)

    def _auto_targets(self, t_us: int) -> None:
        traj = self._trajectory
        if traj is None:  # pragma: no cover - guarded by set_mode / start_trajectory
            self._enter_mode(FlightMode.LOITER)
            return
        if self._traj_t0_us is None:
            self._traj_t0_us = t_us
        t = (t_us - self._traj_t0_us) * 1e-6
        if t >= traj.duration_s:
            pos, _, _, yaw = traj.sample(traj.duration_s)
            self._enter_mode(FlightMode.LOITER)
            self._tpx, self._tpy, self._tpz = pos
            self._yaw_sp = self._yaw_goal = yaw
            self._text("AUTO: trajectory complete, switching to LOITER", Severity.INFO)
            return
        (px, py, pz), (vx, vy, vz), (ax, ay, az), yaw = traj.sample(t)
        self._tpx, self._tpy, self._tpz = px, py, pz
        self._tvx, self._tvy, self._tvz = vx, vy, vz
        self._tax, self._tay, self._taz = ax, ay, az
        self._yaw_sp = self._yaw_goal = yaw

    def _integrate_targets(self, dt: float, est: PositionEstimator) -> None:
        if self._int_vel:
            vx = self._tvx + self._tax * dt
            vy = self._tvy + self._tay * dt
            vz = self._tvz + self._taz * dt
            n = math.sqrt(vx * vx + vy * vy)
            if n > self._vmax_xy:
                s = self._vmax_xy / n
                vx *= s
                vy *= s
            vz = (
                -self._vmax_up
                if vz < -self._vmax_up
                else (self._vmax_down if vz > self._vmax_down else vz)
            )
            self._tvx, self._tvy, self._tvz = vx, vy, vz
        if self._int_pos:
            px = self._tpx + self._tvx * dt
            py = self._tpy + self._tvy * dt
            pz = self._tpz + self._tvz * dt
            dx = px - est.px
            dy = py - est.py
            d = math.sqrt(dx * dx + dy * dy)
            if d > self._leash_xy:
                s = self._leash_xy / d
                px = est.px + dx * s
                py = est.py + dy * s
            dz = pz - est.pz
            if dz > self._leash_z:
                pz = est.pz + self._leash_z
            elif dz < -self._leash_z:
                pz = est.pz - self._leash_z
            self._tpx, self._tpy, self._tpz = px, py, pz

    def _xy_control(self, dt: float, est: PositionEstimator) -> tuple[float, float]:
        """Horizontal position P -> velocity PID -> acceleration (NED x, y)."""
        kp = self._kp_xy
        vx = self._tvx + kp * (self._tpx - est.px)
        vy = self._tvy + kp * (self._tpy - est.py)
        n = vx * vx + vy * vy
        vm = self._vmax_xy
        if n > vm * vm:
            s = vm / math.sqrt(n)
            vx *= s
            vy *= s
        ex = vx - est.vx
        ey = vy - est.vy
        if dt != self._vd_dt:
            self._vd_dt = dt
            self._vd_alpha = lpf_alpha(self._vel_d_hz, dt)
        a = self._vd_alpha
        self._afx += a * (est.ax - self._afx)
        self._afy += a * (est.ay - self._afy)
        kv = self._kv_xy
        kd = self._kd_xy
        ax = self._tax + kv * ex + self._ivx + kd * (self._tax - self._afx)
        ay = self._tay + kv * ey + self._ivy + kd * (self._tay - self._afy)
        n = ax * ax + ay * ay
        am = self._amax_xy
        if n > am * am:
            s = am / math.sqrt(n)
            ax *= s
            ay *= s
        elif not self._limits & LIMIT_UP:
            ki = self._ki_xy * dt
            ix = self._ivx + ki * ex
            iy = self._ivy + ki * ey
            n = ix * ix + iy * iy
            im = self._imax_xy
            if n > im * im:
                s = im / math.sqrt(n)
                ix *= s
                iy *= s
            self._ivx, self._ivy = ix, iy
        return ax, ay

    def _z_control(self, dt: float, est: PositionEstimator) -> float:
        """Vertical position P -> velocity PI(D) -> acceleration (NED z, down positive)."""
        vz = self._tvz + self._kp_z * (self._tpz - est.pz)
        vz = (
            -self._vmax_up
            if vz < -self._vmax_up
            else (self._vmax_down if vz > self._vmax_down else vz)
        )
        ez = vz - est.vz
        if self._kd_z:
            if dt != self._vd_dt:
                self._vd_dt = dt
                self._vd_alpha = lpf_alpha(self._vel_d_hz, dt)
            self._afz += self._vd_alpha * (est.az - self._afz)
        az = self._taz + self._kv_z * ez + self._ivz + self._kd_z * (self._taz - self._afz)
        lim = self._limits
        sat = False
        if az < -self._amax_up:
            az = -self._amax_up
            sat = True
        elif az > self._amax_down:
            az = self._amax_down
            sat = True
        thr_ovr = self._ovr_active and self._ovr[3] == self._ovr[3]
        # anti-windup: no integration into a saturated collective or motor limit
        if not (sat or thr_ovr or (lim & LIMIT_UP and ez < 0.0) or (lim & LIMIT_DOWN and ez > 0.0)):
            i = self._ivz + self._ki_z * ez * dt
            im = self._imax_z
            self._ivz = im if i > im else (-im if i < -im else i)
        return az

    def _collective(self, f_up: float, r22: float) -> float:
        """Collective for an upward (NED -z) specific force ``f_up`` with angle boost."""
        c = r22 if r22 > 0.5 else 0.5
        f = f_up / c
        if f <= 0.0:
            return 0.0
        return self._hover * math.sqrt(f / _G)

    def _yaw_slew_step(self, dt: float) -> float:
        y = self._yaw_sp + self._yaw_rate_ff * dt
        if self._yaw_integrate:
            self._yaw_goal = y
        d = wrap_pi(self._yaw_goal - y)
        m = self._yaw_slew * dt
        y += m if d > m else (-m if d < -m else d)
        y = wrap_pi(y)
        self._yaw_sp = y
        return y

    def _level_target(self, dt: float) -> tuple[float, float, float, float]:
        y = self._yaw_slew_step(dt)
        h = 0.5 * y
        return math.cos(h), 0.0, 0.0, math.sin(h)

    def _thrust_to_attitude(
        self, dt: float, ax: float, ay: float, az: float, r22: float
    ) -> tuple[float, float, float, float, float]:
        """Acceleration (NED) -> attitude target with held heading + collective."""
        # desired specific force F = a - g (NED); thrust acts along -body z
        fzu = _G - az  # upward component (> 0 by the acceleration limits)
        h2 = ax * ax + ay * ay
        lim = fzu * self._tan_tilt
        if h2 > lim * lim:
            s = lim / math.sqrt(h2)
            ax *= s
            ay *= s
            h2 = lim * lim
        n = math.sqrt(h2 + fzu * fzu)
        # body z (NED) = -F / |F| = (-ax, -ay, fzu) / n
        zx = -ax / n
        zy = -ay / n
        zz = fzu / n
        yaw = self._yaw_slew_step(dt)
        # Per-tick path: quat_from_body_z_yaw of dynest.tools.sim.quat inlined on purpose
        # (zz > 0 here, so without its upside-down and degenerate branches).
        sy = math.sin(yaw)
        cy = math.cos(yaw)
        # body x = y_C x body_z with y_C = (-sin, cos, 0) (PX4 bodyzToAttitude)
        bx = cy * zz
        by = sy * zz
        bz = -sy * zy - cy * zx
        nb = math.sqrt(bx * bx + by * by + bz * bz)
        bx /= nb
        by /= nb
        bz /= nb
        # body y = body_z x body_x
        yx = zy * bz - zz * by
        yy = zz * bx - zx * bz
        yz = zx * by - zy * bx
        # rotation [x y z] (columns) -> quaternion; level-ish so the trace branch is typical
        tr = bx + yy + zz
        if tr > 0.0:
            s = 2.0 * math.sqrt(tr + 1.0)
            sw = 0.25 * s
            sx = (yz - zy) / s
            sy_ = (zx - bz) / s
            sz = (by - yx) / s
        else:
            sw, sx, sy_, sz = rot_to_quat(bx, yx, zx, by, yy, zy, bz, yz, zz)
        return sw, sx, sy_, sz, self._collective(fzu, r22)

    def _integrate_rate_target(
        self, dt: float, wx: float, wy: float, wz: float
    ) -> tuple[float, float, float, float]:
        """Rate mode: advance the attitude target by body rates, leashed to the estimate."""
        # Per-tick path: the quaternion products of dynest.tools.sim.quat inlined on purpose.
        w, x, y, z = self._qi
        hx, hy, hz = 0.5 * wx * dt, 0.5 * wy * dt, 0.5 * wz * dt
        nw = w - x * hx - y * hy - z * hz
        nx = x + w * hx + y * hz - z * hy
        ny = y + w * hy - x * hz + z * hx
        nz = z + w * hz + x * hy - y * hx
        inv = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        nw *= inv
        nx *= inv
        ny *= inv
        nz *= inv
        # error conj(q) * target
        qw, qx, qy, qz = self._qw, self._qx, self._qy, self._qz
        ew = qw * nw + qx * nx + qy * ny + qz * nz
        if ew < 0.0:
            ew = -ew
            nw, nx, ny, nz = -nw, -nx, -ny, -nz
        half_max = 0.5 * self._rate_err_max
        if ew < math.cos(half_max):
            ex = qw * nx - qx * nw - qy * nz + qz * ny
            ey = qw * ny + qx * nz - qy * nw - qz * nx
            ez = qw * nz - qx * ny + qy * nx - qz * nw
            ne = math.sqrt(ex * ex + ey * ey + ez * ez)
            s = math.sin(half_max) / ne
            ew, ex, ey, ez = math.cos(half_max), ex * s, ey * s, ez * s
            # target = q * e
            nw = qw * ew - qx * ex - qy * ey - qz * ez
            nx = qw * ex + qx * ew + qy * ez - qz * ey
            ny = qw * ey - qx * ez + qy * ew + qz * ex
            nz = qw * ez + qx * ey - qy * ex + qz * ew
        self._qi = (nw, nx, ny, nz)
        return nw, nx, ny, nz

    def _shape_rates(self, dt: float, rx: float, ry: float, rz: float) -> tuple[float, ...]:
        """Acceleration-limited rate inputs (ArduPilot ATC_ACCEL_*_MAX input shaping)."""
        out = self._shaped
        for i, target in enumerate((rx, ry, rz)):
            amax = self._shape[i]
            if amax <= 0.0:
                out[i] = target
                continue
            step = amax * dt
            d = target - out[i]
            out[i] += step if d > step else (-step if d < -step else d)
        return out[0], out[1], out[2]
