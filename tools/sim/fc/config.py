"""Configuration of the emulated flight controller (the ``sim.fc`` section).

Everything is a frozen dataclass with working defaults, built from YAML by the generic
loader (:func:`dynest.companion.config.from_mapping`, see :meth:`FcConfig.from_mapping`).
Ranges are checked in ``__post_init__`` (``ValueError`` naming the field).

Units and conventions (ArduCopter / PX4 flavoured, SI throughout):

- The controller is called once per IMU sample (the caller owns the loop rate); the time
  step comes from consecutive ``t_us`` arguments.
- *Collective* thrust is the mean normalised motor command (the paper's ``u_T``, 0..1),
  exactly what ``SET_ATTITUDE_TARGET.thrust`` and actuator-control thrust mean here. The FC
  converts a desired specific force ``f`` into collective with a square-root thrust model
  around the learned hover command: ``u_T = hover * sqrt(f / g)`` (fixed-pitch rotors,
  command proportional to rotor speed; like PX4 ``THR_MDL_FAC = 1``).
- Rate-loop gains act on rad/s errors and produce normalised torque commands (``u_roll``
  etc., the mixer's units, like ArduPilot ``ATC_RAT_*``). They are tuned for the
  reference authority :attr:`RateControlConfig.reference_authority_rad_s2` (angular
  acceleration per unit torque command at hover). With a :class:`VehicleHint` and
  ``scale_gains_with_hint`` the inner loops are rescaled to the actual vehicle (see
  :func:`gain_scales`), which is what a tuned autopilot amounts to. The defaults fly the
  ``small_1kg`` preset without a hint; pass a hint for other airframes.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

__all__ = [
    "AxisRateGains",
    "RateControlConfig",
    "AttitudeControlConfig",
    "PositionControlConfig",
    "HoverThrustConfig",
    "PositionEstimatorConfig",
    "FcConfig",
    "VehicleHint",
    "GainScales",
    "gain_scales",
]

GRAVITY_M_S2 = 9.80665


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


def _finite(name: str, value: float) -> None:
    _check(math.isfinite(value), f"{name} must be finite, got {value!r}")


def _positive(name: str, value: float) -> None:
    _check(math.isfinite(value) and value > 0.0, f"{name} must be > 0, got {value!r}")


def _non_negative(name: str, value: float) -> None:
    _check(math.isfinite(value) and value >= 0.0, f"{name} must be >= 0, got {value!r}")


@dataclass(frozen=True)
class AxisRateGains:
    """Body-rate PID of one axis: rad/s error -> normalised torque command.

    ArduPilot's AC_PID structure: ``u = ff * sp + p * e + I + d * de/dt`` with
    ``e = sp_filtered - rate`` (the setpoint low-passed at ``target_lpf_hz``), the derivative
    of the error low-passed at ``d_lpf_hz``, ``|I| <= imax``.
    """

    p: float = 0.06
    i: float = 0.12
    d: float = 0.0018
    ff: float = 0.0
    imax: float = 0.2

    def __post_init__(self) -> None:
        for name in ("p", "i", "d", "ff", "imax"):
            _non_negative(f"rate gain {name}", getattr(self, name))


@dataclass(frozen=True)
class RateControlConfig:
    """Inner body-rate loops (ArduPilot ``ATC_RAT_*`` / PX4 ``MC_*RATE_*``)."""

    roll: AxisRateGains = field(default_factory=AxisRateGains)
    pitch: AxisRateGains = field(default_factory=AxisRateGains)
    yaw: AxisRateGains = field(
        default_factory=lambda: AxisRateGains(p=0.30, i=0.30, d=0.0, ff=0.0, imax=0.3)
    )
    # Extra gyro low-pass in the rate loop; 0 (default) disables: the AttitudeEstimate rate
    # is already the filtered gyro (sensors/attitude_estimator gyro_lpf_hz, INS_GYRO_FILTER).
    gyro_lpf_hz: float = 0.0
    target_lpf_hz: float = 20.0  # rate-setpoint filter (ATC_RAT_*_FLTT); 0 disables
    d_lpf_hz: float = 30.0  # derivative filter (ATC_RAT_*_FLTD); 0 disables
    max_torque_cmd: float = 0.5  # |u_roll|, |u_pitch|, |u_yaw| limit before the mixer
    # Angular acceleration per unit normalised torque command at hover the gains were tuned
    # for (rad/s^2): the small_1kg preset.
    reference_authority_rad_s2: tuple[float, float, float] = (616.0, 616.0, 46.5)
    reference_motor_time_constant_s: float = 0.03

    def __post_init__(self) -> None:
        _non_negative("gyro_lpf_hz", self.gyro_lpf_hz)
        _non_negative("d_lpf_hz", self.d_lpf_hz)
        _non_negative("target_lpf_hz", self.target_lpf_hz)
        _check(
            0.0 < self.max_torque_cmd <= 1.0,
            f"max_torque_cmd must be in (0, 1], got {self.max_torque_cmd}",
        )
        for a in self.reference_authority_rad_s2:
            _positive("reference_authority_rad_s2", a)
        _positive("reference_motor_time_constant_s", self.reference_motor_time_constant_s)


@dataclass(frozen=True)
class AttitudeControlConfig:
    """Attitude P on the quaternion error -> body-rate setpoints (ATC_ANG_*_P / MC_*_P)."""

    p: tuple[float, float, float] = (8.0, 8.0, 3.0)  # roll, pitch, yaw (1/s)
    max_rate_deg_s: tuple[float, float, float] = (220.0, 220.0, 120.0)
    max_yaw_slew_deg_s: float = 90.0  # held-heading changes in position modes
    # Rate-mode input shaping (ArduPilot's acceleration-limited rate inputs,
    # ATC_ACCEL_R/P/Y_MAX); 0 disables (default: rate setpoints are used as they arrive).
    rate_input_accel_max_rad_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # In rate mode the FC integrates an attitude target from the rate setpoints (as
    # ArduPilot's input_rate_bf_*): this caps how far that target may lead the estimate.
    rate_mode_max_error_deg: float = 30.0

    def __post_init__(self) -> None:
        for v in self.p:
            _non_negative("attitude p", v)
        for v in self.max_rate_deg_s:
            _positive("max_rate_deg_s", v)
        for v in self.rate_input_accel_max_rad_s2:
            _non_negative("rate_input_accel_max_rad_s2", v)
        _positive("max_yaw_slew_deg_s", self.max_yaw_slew_deg_s)
        _check(
            0.0 < self.rate_mode_max_error_deg <= 90.0,
            f"rate_mode_max_error_deg must be in (0, 90], got {self.rate_mode_max_error_deg}",
        )


@dataclass(frozen=True)
class PositionControlConfig:
    """Position P -> velocity PID -> acceleration -> tilt + collective (PSC_* / MPC_*)."""

    pos_xy_p: float = 2.5
    pos_z_p: float = 1.5
    vel_xy_p: float = 5.0
    vel_xy_i: float = 3.0
    vel_xy_d: float = 0.25  # on the estimated acceleration (filtered), s
    vel_xy_imax_m_s2: float = 2.5
    vel_z_p: float = 6.0
    vel_z_i: float = 6.0
    vel_z_d: float = 0.0
    vel_z_imax_m_s2: float = 4.0
    vel_d_lpf_hz: float = 5.0
    max_vel_xy_m_s: float = 4.0
    max_vel_up_m_s: float = 2.5
    max_vel_down_m_s: float = 1.5
    max_acc_up_m_s2: float = 5.0
    max_acc_down_m_s2: float = 5.0
    max_tilt_deg: float = 35.0
    # Integrated (velocity- or acceleration-only) targets are pulled back within this
    # distance of the estimate, as ArduPilot limits its position error.
    leash_xy_m: float = 2.0
    leash_z_m: float = 1.0
    collective_max: float = 0.95  # thrust headroom for attitude control
    collective_min: float = 0.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            _non_negative(f.name, getattr(self, f.name))
        for name in (
            "max_vel_xy_m_s",
            "max_vel_up_m_s",
            "max_vel_down_m_s",
            "max_acc_up_m_s2",
            "max_acc_down_m_s2",
            "leash_xy_m",
            "leash_z_m",
            "vel_d_lpf_hz",
        ):
            _positive(name, getattr(self, name))
        _check(
            1.0 <= self.max_tilt_deg <= 70.0,
            f"max_tilt_deg must be in [1, 70], got {self.max_tilt_deg}",
        )
        _check(
            0.0 <= self.collective_min < self.collective_max <= 1.0,
            "need 0 <= collective_min < collective_max <= 1, got "
            f"{self.collective_min}, {self.collective_max}",
        )


@dataclass(frozen=True)
class HoverThrustConfig:
    """Hover-thrust learning (ArduPilot MOT_THST_HOVER / MOT_HOVER_LEARN, PX4 MPC_THR_HOVER).

    The FC starts from ``initial`` (a possibly stale guess) and learns the collective that
    holds the vehicle up from the accelerometer: ``hover = sqrt(g * <mean(u_i^2)> / <f_z>)``
    with both averages low-passed at ``learn_tc_s``, only while flying steadily.
    """

    initial: float = 0.5
    learn: bool = True
    learn_tc_s: float = 5.0
    min: float = 0.1
    max: float = 0.8
    learn_max_vz_m_s: float = 1.0
    learn_max_tilt_deg: float = 30.0

    def __post_init__(self) -> None:
        _check(
            0.0 < self.min < self.max < 1.0,
            f"hover thrust limits need 0 < min < max < 1, got {self.min}, {self.max}",
        )
        _check(
            self.min <= self.initial <= self.max,
            f"hover thrust initial {self.initial} outside [{self.min}, {self.max}]",
        )
        _positive("learn_tc_s", self.learn_tc_s)
        _positive("learn_max_vz_m_s", self.learn_max_vz_m_s)
        _positive("learn_max_tilt_deg", self.learn_max_tilt_deg)


@dataclass(frozen=True)
class PositionEstimatorConfig:
    """The FC's own NED position/velocity filter (accelerometer-driven Kalman filter).

    States per axis: position, velocity, accelerometer bias (NED). Prediction with the
    accelerometer rotated by the FC attitude estimate; corrections from the position source
    at their measurement time (a short history buffer absorbs the source's latency).
    """

    accel_noise_m_s2: float = 0.35  # process noise density, m/s^2/sqrt(Hz) (accel + model error)
    accel_bias_walk_m_s3: float = 0.02
    mocap_pos_std_m: float = 0.005
    external_pos_std_m: float = 0.02
    external_vel_std_m_s: float = 0.1
    external_delay_s: float = 0.0  # like VISO_DELAY_MS / EKF2_EV_DELAY
    history_s: float = 0.25
    initial_vel_std_m_s: float = 0.5
    initial_bias_std_m_s2: float = 0.2
    max_bias_m_s2: float = 1.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            _non_negative(f.name, getattr(self, f.name))
        for name in (
            "accel_noise_m_s2",
            "mocap_pos_std_m",
            "external_pos_std_m",
            "external_vel_std_m_s",
            "history_s",
            "initial_vel_std_m_s",
        ):
            _positive(name, getattr(self, name))


@dataclass(frozen=True)
class FcConfig:
    """The emulated flight controller (ArduCopter-like modes, PX4-like cascade)."""

    rate: RateControlConfig = field(default_factory=RateControlConfig)
    attitude: AttitudeControlConfig = field(default_factory=AttitudeControlConfig)
    position: PositionControlConfig = field(default_factory=PositionControlConfig)
    hover: HoverThrustConfig = field(default_factory=HoverThrustConfig)
    estimator: PositionEstimatorConfig = field(default_factory=PositionEstimatorConfig)
    spin_min: float = 0.05  # armed idle command (MOT_SPIN_MIN analogue)
    spin_max: float = 1.0
    setpoint_timeout_s: float = 0.5  # GUIDED -> LOITER when the setpoint stream stops
    position_source: Literal["mocap", "external"] = "mocap"
    external_timeout_s: float = 0.3  # ExternalNav unhealthy after this (ArduPilot: 300 ms)
    initial_mode: Literal["STABILIZE", "ALT_HOLD", "AUTO", "GUIDED", "LOITER", "BRAKE"] = "LOITER"
    arming_max_tilt_deg: float = 30.0
    scale_gains_with_hint: bool = True
    nominal_dt_s: float = 0.001  # first tick; later ticks use the t_us difference
    max_dt_s: float = 0.02  # longer gaps are clamped (the FC would have missed loops)

    def __post_init__(self) -> None:
        _check(
            0.0 <= self.spin_min < self.spin_max <= 1.0,
            f"need 0 <= spin_min < spin_max <= 1, got {self.spin_min}, {self.spin_max}",
        )
        _positive("setpoint_timeout_s", self.setpoint_timeout_s)
        _positive("external_timeout_s", self.external_timeout_s)
        _check(
            0.0 < self.arming_max_tilt_deg <= 90.0,
            f"arming_max_tilt_deg must be in (0, 90], got {self.arming_max_tilt_deg}",
        )
        _positive("nominal_dt_s", self.nominal_dt_s)
        _check(
            self.max_dt_s >= self.nominal_dt_s,
            f"max_dt_s ({self.max_dt_s}) must be >= nominal_dt_s ({self.nominal_dt_s})",
        )
        if self.position_source not in ("mocap", "external"):
            raise ValueError(
                f"position_source must be 'mocap' or 'external', got {self.position_source!r}"
            )
        if self.initial_mode == "AUTO":
            raise ValueError("initial_mode cannot be AUTO (no trajectory is loaded at boot)")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any] | None, path: str = "sim.fc") -> FcConfig:
        """Build from a YAML mapping with the project's generic validated loader."""
        from dynest.companion.config import from_mapping

        return from_mapping(cls, data, path)


@dataclass(frozen=True)
class VehicleHint:
    """What the FC "was tuned for": optional airframe knowledge for gain scaling.

    ``*_authority_rad_s2``: angular acceleration produced by a unit normalised torque
    command at hover (``u_roll = 1`` on the mixer). ``motor_time_constant_s``: first-order
    motor lag. Build one from the vehicle parameters with
    :func:`dynest.tools.sim.fc.hint.hint_from_params`. The hint never sets the hover thrust:
    that is learned in flight from ``FcConfig.hover.initial``.
    """

    roll_authority_rad_s2: float
    pitch_authority_rad_s2: float
    yaw_authority_rad_s2: float
    motor_time_constant_s: float | None = None
    hover_thrust: float | None = None  # informational (reporting); not used for control

    def __post_init__(self) -> None:
        _positive("roll_authority_rad_s2", self.roll_authority_rad_s2)
        _positive("pitch_authority_rad_s2", self.pitch_authority_rad_s2)
        _positive("yaw_authority_rad_s2", self.yaw_authority_rad_s2)
        if self.motor_time_constant_s is not None:
            _positive("motor_time_constant_s", self.motor_time_constant_s)
        if self.hover_thrust is not None:
            _check(
                0.0 < self.hover_thrust < 1.0,
                f"hover_thrust must be in (0, 1), got {self.hover_thrust}",
            )


@dataclass(frozen=True)
class GainScales:
    """Multipliers applied to the configured inner-loop gains."""

    torque: tuple[float, float, float] = (1.0, 1.0, 1.0)  # 1/authority ratio per axis
    bandwidth: float = 1.0  # sqrt(reference motor tau / actual motor tau), <= 1

    @property
    def outer(self) -> float:
        """Horizontal position/velocity gain factor: ``sqrt(bandwidth)``."""
        return math.sqrt(self.bandwidth)


def gain_scales(config: FcConfig, hint: VehicleHint | None) -> GainScales:
    """Inner-loop gain scaling for a vehicle (identity without a hint or when disabled).

    Torque gains scale with ``t = reference_authority / authority`` per axis, so the loop
    gain in rad/s^2 per rad/s error is the tuned one. When the motors are slower than the
    reference (``tau > tau_ref``) the inner bandwidth is lowered by
    ``b = sqrt(tau_ref / tau)`` (capped at 1): rate P and FF times ``t b``, I times
    ``t b^2``, D times ``t / b`` (the PD zero keeps its ratio to the motor pole), attitude P
    times ``b``. The horizontal position loops (physical units) follow the slower attitude
    loop by ``o = sqrt(b)``: position and velocity P times ``o``, velocity I times ``o^2``
    (the vertical loop is not scaled).
    """
    if hint is None or not config.scale_gains_with_hint:
        return GainScales()
    ref = config.rate.reference_authority_rad_s2
    torque = (
        ref[0] / hint.roll_authority_rad_s2,
        ref[1] / hint.pitch_authority_rad_s2,
        ref[2] / hint.yaw_authority_rad_s2,
    )
    bw = 1.0
    if hint.motor_time_constant_s is not None:
        ratio = config.rate.reference_motor_time_constant_s / hint.motor_time_constant_s
        bw = min(1.0, math.sqrt(ratio))
    return GainScales(torque=torque, bandwidth=bw)
