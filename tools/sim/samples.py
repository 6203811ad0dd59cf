"""Records that cross module boundaries inside the simulator (all SI, named frames).

World frame: NED (x north, y east, z down). Body frame: FRD (x forward, y right, z down),
as MAVLink uses. Quaternions are (w, x, y, z) and rotate body vectors into NED:
``v_ned = R(q_ned_from_body) @ v_frd``. Time is integer microseconds of simulated boot
time (``t_us``); the simulator never reads the wall clock for physics.

Records are plain slotted dataclasses holding tuples of floats: cheap to build at 1 kHz,
safe to keep (immutable payloads), trivially serialisable.
"""

from __future__ import annotations

from dataclasses import dataclass

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Vec4 = tuple[float, float, float, float]


@dataclass(slots=True, frozen=True)
class VehicleTruth:
    """Exact state of the simulated vehicle at ``t_us`` (after the physics step)."""

    t_us: int
    pos_ned_m: Vec3
    vel_ned_m_s: Vec3
    # true inertial acceleration d^2p/dt^2 = dv/dt in NED (zero at hover; the specific
    # force is specific_force_frd_m_s2)
    accel_ned_m_s2: Vec3
    q_ned_from_body: Quat
    omega_frd_rad_s: Vec3
    alpha_frd_rad_s2: Vec3  # angular acceleration d(omega)/dt, body FRD
    specific_force_frd_m_s2: Vec3  # (non-gravitational force)/mass, body FRD: ideal accel
    rotor_speed_rad_s: Vec4  # motor order 1..4 (ArduPilot/PX4 quad-X)
    motor_command: Vec4  # normalised 0..1 commands the ESCs are acting on (after delay)
    battery_voltage_v: float
    battery_current_a: float
    wind_ned_m_s: Vec3


@dataclass(slots=True, frozen=True)
class ImuSample:
    """One IMU reading as the flight controller sees it (body FRD).

    ``t_us`` is the measurement time (HIGHRES_IMU ``time_usec``); the world delivers the
    sample ``imu.latency_s`` later.
    """

    t_us: int
    accel_frd_m_s2: Vec3  # specific force + noise + bias + vibration
    gyro_frd_rad_s: Vec3
    temperature_c: float = 35.0


@dataclass(slots=True, frozen=True)
class MocapSample:
    """One motion-capture pose, delivered at ``t_us`` but measured at ``t_measured_us``."""

    t_us: int
    t_measured_us: int
    pos_ned_m: Vec3
    q_ned_from_body: Quat


@dataclass(slots=True, frozen=True)
class AttitudeEstimate:
    """The flight controller's own attitude estimate (from the simulated IMU, not truth)."""

    t_us: int
    q_ned_from_body: Quat
    omega_frd_rad_s: Vec3  # bias-corrected gyro as the FC reports it
