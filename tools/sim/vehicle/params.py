"""Physical parameters of a simulated quad-X multirotor (SI units, body FRD).

One frozen record per airframe; :mod:`.presets` holds the named ones. Symbols follow the
paper's Section II ("System Model"):

- ``k_thrust_n_per_rad2_s2`` is k_T of eq. (forces_thrust): rotor thrust k_T mu^2 along -b_z.
- ``k_moment_nm_per_rad2_s2`` is k_m of eq. (moments_thrust): reaction torque k_m mu^2.
- ``rotor_speed_per_command_rad_s`` is k_C (mu = k_C u): the steady rotor speed for a
  normalised command u in [0, 1] at the ESC reference voltage (full-charge open-circuit
  voltage, ``battery_cells * 4.2 V``); the ESC output, hence the rotor speed, scales with
  ``V_battery / V_reference`` so the thrust gain drops as the battery sags.
- ``inflow_drag_coeff`` is c_r of eq. (motion_inflow_change), in N s^2 / (m rad): the thrust
  of rotor i changes by c_r mu_i w_i, w_i the body-z (down) air velocity of its hub including
  omega x r_i. Descending raises thrust, so this damps heave (4 c_r mu0) and roll/pitch
  (2 c_r mu0 L^2) -- the ``F_m`` / ``M_m`` terms of eqs. (forces_drag), (moments_drag).
- ``rotor_drag_coeff`` is k_rd, in N s^2 / (m rad): lateral induced / flapping drag force of
  rotor i, -k_rd mu_i v_hub_lateral_i (body x-y plane).
- ``flapping_moment_coeff`` is k_f of eq. (moments_flapping), in N s^2 / rad: moment
  -k_f mu_i (v_hub_i x b_z) per rotor, b_z = FRD down (forward flight pitches the nose up).
- ``profile_drag_n_per_m_s`` is Lambda_b of eq. (forces_drag) and
  ``rotational_drag_nm_per_rad_s`` the profile term of eq. (moments_drag), both per body axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["VehicleParams", "GRAVITY_M_S2", "CELL_VOLTAGE_FULL_V"]

GRAVITY_M_S2 = 9.80665
CELL_VOLTAGE_FULL_V = 4.2  # LiPo open-circuit voltage at 100 % state of charge


def _positive(name: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")


def _non_negative(name: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0.0):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")


def _triple(name: str, value: tuple[float, ...], check) -> None:
    if not isinstance(value, tuple) or len(value) != 3:
        raise ValueError(f"{name} must be a tuple of 3 numbers (x, y, z), got {value!r}")
    for axis, v in zip("xyz", value, strict=True):
        check(f"{name}[{axis}]", v)


@dataclass(frozen=True, slots=True)
class VehicleParams:
    """Physical parameters of one quad-X airframe (see the module docstring for symbols)."""

    name: str
    mass_kg: float
    inertia_kg_m2: tuple[float, float, float]  # (Ixx, Iyy, Izz), principal axes, body FRD
    arm_length_m: float  # centre of mass to rotor hub
    k_thrust_n_per_rad2_s2: float  # k_T
    k_moment_nm_per_rad2_s2: float  # k_m
    rotor_speed_per_command_rad_s: float  # k_C at the ESC reference voltage
    rotor_speed_min_rad_s: float  # idle: any positive command spins at least this fast
    motor_time_constant_s: float  # T_prop: first-order rotor speed response
    actuator_delay_s: float  # transport delay FC output -> ESC (applied by the caller)
    profile_drag_n_per_m_s: tuple[float, float, float]  # Lambda_b, body FRD
    inflow_drag_coeff: float  # c_r, N s^2 / (m rad)
    rotor_drag_coeff: float  # k_rd, N s^2 / (m rad)
    flapping_moment_coeff: float  # k_f, N s^2 / rad
    rotational_drag_nm_per_rad_s: tuple[float, float, float]  # profile rotational drag
    rotor_inertia_kg_m2: float  # J_r of one rotor (prop + motor bell) about its axis
    battery_cells: int  # series LiPo cells
    battery_capacity_ah: float
    battery_internal_resistance_ohm: float  # R0: instantaneous sag
    battery_polarization_resistance_ohm: float  # R_p of the RC pair: slow sag
    battery_polarization_capacitance_f: float  # C_p; tau_p = R_p C_p (tens of seconds)
    motor_efficiency: float  # shaft power / battery power (motor + ESC), (0, 1]
    avionics_current_a: float = 0.5  # FC, radio, companion: constant load

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name must be a non-empty string, got {self.name!r}")
        for field in (
            "mass_kg",
            "arm_length_m",
            "k_thrust_n_per_rad2_s2",
            "k_moment_nm_per_rad2_s2",
            "rotor_speed_per_command_rad_s",
            "motor_time_constant_s",
            "rotor_inertia_kg_m2",
            "battery_capacity_ah",
            "battery_polarization_capacitance_f",
        ):
            _positive(field, getattr(self, field))
        for field in (
            "rotor_speed_min_rad_s",
            "actuator_delay_s",
            "inflow_drag_coeff",
            "rotor_drag_coeff",
            "flapping_moment_coeff",
            "battery_internal_resistance_ohm",
            "battery_polarization_resistance_ohm",
            "avionics_current_a",
        ):
            _non_negative(field, getattr(self, field))
        _triple("inertia_kg_m2", self.inertia_kg_m2, _positive)
        _triple("profile_drag_n_per_m_s", self.profile_drag_n_per_m_s, _non_negative)
        _triple("rotational_drag_nm_per_rad_s", self.rotational_drag_nm_per_rad_s, _non_negative)
        if isinstance(self.battery_cells, bool) or not isinstance(self.battery_cells, int):
            raise ValueError(f"battery_cells must be an integer, got {self.battery_cells!r}")
        if not 1 <= self.battery_cells <= 14:
            raise ValueError(f"battery_cells must be in 1..14, got {self.battery_cells}")
        _positive("motor_efficiency", self.motor_efficiency)
        if self.motor_efficiency > 1.0:
            raise ValueError(f"motor_efficiency must be <= 1, got {self.motor_efficiency}")
        if self.rotor_speed_min_rad_s >= self.rotor_speed_per_command_rad_s:
            raise ValueError(
                f"rotor_speed_min_rad_s ({self.rotor_speed_min_rad_s}) must be below "
                f"rotor_speed_per_command_rad_s ({self.rotor_speed_per_command_rad_s})"
            )
        if self.hover_rotor_speed_rad_s >= self.rotor_speed_per_command_rad_s:
            raise ValueError(
                f"{self.name}: cannot hover: full-command thrust "
                f"{4 * self.k_thrust_n_per_rad2_s2 * self.rotor_speed_per_command_rad_s**2:.3g} N "
                f"<= weight {self.mass_kg * GRAVITY_M_S2:.3g} N"
            )
        if self.rotor_speed_min_rad_s >= self.hover_rotor_speed_rad_s:
            raise ValueError(
                f"rotor_speed_min_rad_s ({self.rotor_speed_min_rad_s}) must be below the hover "
                f"rotor speed ({self.hover_rotor_speed_rad_s:.1f} rad/s)"
            )

    @property
    def hover_rotor_speed_rad_s(self) -> float:
        """mu0 = sqrt(m g / (4 k_T)): nominal rotor speed at hover (eq. forces_thrust)."""
        return math.sqrt(self.mass_kg * GRAVITY_M_S2 / (4.0 * self.k_thrust_n_per_rad2_s2))

    @property
    def reference_voltage_v(self) -> float:
        """ESC reference voltage at which mu = k_C u holds: full-charge open circuit."""
        return self.battery_cells * CELL_VOLTAGE_FULL_V
