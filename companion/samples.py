"""Typed samples on the flight controller's clock: what the cores consume.

``companion.decode`` (and replay, and tests) turn MAVLink into these once, at the edge; the
filters and the identification never see MAVLink. All SI; world NED, body FRD; quaternions
(w, x, y, z) rotate body vectors into NED. ``t_us`` is the flight controller's boot time in
microseconds of the instant the quantity was *measured* (for a delayed source such as motion
capture, the measurement time, not the arrival time).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "Vec3",
    "Quat",
    "ImuSample",
    "AttitudeSample",
    "MotorOutputSample",
    "CommandSample",
    "PositionSample",
    "TargetSample",
]

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


@dataclass(slots=True, frozen=True)
class ImuSample:
    """Specific force and body rate (HIGHRES_IMU / SCALED_IMU / RAW_IMU)."""

    t_us: int
    accel_frd_m_s2: Vec3
    gyro_frd_rad_s: Vec3


@dataclass(slots=True, frozen=True)
class AttitudeSample:
    """The autopilot's attitude estimate (ATTITUDE_QUATERNION / ATTITUDE)."""

    t_us: int
    q_ned_from_body: Quat


@dataclass(slots=True, frozen=True)
class MotorOutputSample:
    """Per-motor outputs normalised to 0..1 (SERVO_OUTPUT_RAW PWM mapped by the profile)."""

    t_us: int
    outputs: tuple[float, ...]


@dataclass(slots=True, frozen=True)
class CommandSample:
    """Collective and differential commands (inverse quad-X mixer of the motor outputs).

    ``thrust`` is the mean normalised motor command (the paper's u_T); ``roll``, ``pitch``,
    ``yaw`` the differential commands u_M with unit mixer factors (positive rolls right,
    pitches nose up, yaws nose right).
    """

    t_us: int
    thrust: float
    roll: float
    pitch: float
    yaw: float


@dataclass(slots=True, frozen=True)
class PositionSample:
    """An external position fix (motion capture, RTK, UWB) in world NED."""

    t_us: int
    pos_ned_m: Vec3
    std_m: float | None = None  # 1-sigma per axis if the source states it


@dataclass(slots=True, frozen=True)
class TargetSample:
    """The autopilot's own collective setpoint (ATTITUDE_TARGET ``thrust``, 0..1): the unit
    SET_ATTITUDE_TARGET's thrust is given in, which the motor outputs need not share
    (thrust curve, battery compensation, spin range)."""

    t_us: int
    thrust: float


# -- hot-path constructors ----------------------------------------------------------------
# ``Cls(...)`` of a frozen slotted dataclass sets each field through ``object.__setattr__``
# (~0.25 us a field); these build the same frozen objects through the slot descriptors (as
# ``filters.estimator._new_estimate``), for the samples made at the IMU and actuator rates.
_new = object.__new__
_I_T, _I_A, _I_G = (ImuSample.__dict__[n].__set__
                    for n in ("t_us", "accel_frd_m_s2", "gyro_frd_rad_s"))
_M_T, _M_U = (MotorOutputSample.__dict__[n].__set__ for n in ("t_us", "outputs"))
_C_T, _C_TH, _C_R, _C_P, _C_Y = (CommandSample.__dict__[n].__set__
                                 for n in ("t_us", "thrust", "roll", "pitch", "yaw"))


def make_imu_sample(t_us: int, accel: Vec3, gyro: Vec3) -> ImuSample:
    """``ImuSample(t_us, accel, gyro)``."""
    s = _new(ImuSample)
    _I_T(s, t_us)
    _I_A(s, accel)
    _I_G(s, gyro)
    return s


def make_motor_output_sample(t_us: int, outputs: tuple[float, ...]) -> MotorOutputSample:
    """``MotorOutputSample(t_us, outputs)``."""
    s = _new(MotorOutputSample)
    _M_T(s, t_us)
    _M_U(s, outputs)
    return s


def make_command_sample(t_us: int, thrust: float, roll: float, pitch: float,
                        yaw: float) -> CommandSample:
    """``CommandSample(t_us, thrust, roll, pitch, yaw)``."""
    s = _new(CommandSample)
    _C_T(s, t_us)
    _C_TH(s, thrust)
    _C_R(s, roll)
    _C_P(s, pitch)
    _C_Y(s, yaw)
    return s
