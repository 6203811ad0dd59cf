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
