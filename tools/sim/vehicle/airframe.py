"""An airframe given as configuration (``sim.vehicle.airframe``) instead of a preset name.

The same inputs the presets are built from (:func:`.presets.airframe_from_targets`): the
measurable physics (mass, inertia, arm, rotor coefficients, motor lag, delay, battery) and
the hover damping time constants, from which c_r, k_rd and the rotational drag are solved.
The vehicle family (:mod:`dynest.tools.sim.family`) writes one of these per member, so a
generated vehicle is a plain configuration file that ``dynest sim --config`` can fly.
"""

from __future__ import annotations

from dataclasses import dataclass

from dynest.tools.sim.vehicle.params import VehicleParams
from dynest.tools.sim.vehicle.presets import airframe_from_targets

__all__ = ["AirframeConfig"]


@dataclass(frozen=True, slots=True)
class AirframeConfig:
    """One quad-X airframe (SI units, body FRD; symbols of :mod:`.params`).

    ``t_lambda_z_s``, ``t_lambda_xy_s``, ``t_gamma_s``: the heave, lateral and roll/pitch
    damping time constants at hover; ``flapping_moment_per_m_s``: the whole vehicle's
    flapping moment per m/s of airspeed at hover. :meth:`params` validates the whole set
    (``ValueError`` naming what is wrong: an airframe that cannot hover, unreachable damping).
    """

    name: str = "custom"
    mass_kg: float = 1.0
    inertia_kg_m2: tuple[float, float, float] = (0.0085, 0.0085, 0.015)
    arm_length_m: float = 0.17
    k_thrust_n_per_rad2_s2: float = 1.0e-5
    k_moment_nm_per_rad2_s2: float = 1.6e-7
    rotor_speed_per_command_rad_s: float = 1100.0
    rotor_speed_min_rad_s: float = 110.0
    motor_time_constant_s: float = 0.03
    actuator_delay_s: float = 0.002
    profile_drag_n_per_m_s: tuple[float, float, float] = (0.15, 0.15, 0.20)
    yaw_drag_nm_per_rad_s: float = 0.01
    t_lambda_z_s: float = 0.58
    t_lambda_xy_s: float = 1.16
    t_gamma_s: float = 0.25
    flapping_moment_per_m_s: float = 0.02
    rotor_inertia_kg_m2: float = 3.0e-5
    battery_cells: int = 4
    battery_capacity_ah: float = 1.5
    battery_internal_resistance_ohm: float = 0.04
    battery_polarization_resistance_ohm: float = 0.02
    battery_polarization_capacitance_f: float = 1500.0
    motor_efficiency: float = 0.70
    avionics_current_a: float = 0.5

    def __post_init__(self) -> None:
        self.params()  # the whole set must make a valid airframe

    def params(self) -> VehicleParams:
        """The physical parameters (damping coefficients solved from the targets)."""
        for name in ("t_lambda_z_s", "t_lambda_xy_s", "t_gamma_s", "mass_kg"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and v > 0.0):
                raise ValueError(f"airframe.{name} must be > 0, got {v!r}")
        return airframe_from_targets(
            name=self.name,
            mass_kg=self.mass_kg,
            inertia_kg_m2=tuple(self.inertia_kg_m2),
            arm_length_m=self.arm_length_m,
            k_thrust=self.k_thrust_n_per_rad2_s2,
            k_moment_nm_per_rad2_s2=self.k_moment_nm_per_rad2_s2,
            rotor_speed_per_command_rad_s=self.rotor_speed_per_command_rad_s,
            rotor_speed_min_rad_s=self.rotor_speed_min_rad_s,
            motor_time_constant_s=self.motor_time_constant_s,
            actuator_delay_s=self.actuator_delay_s,
            profile_drag=tuple(self.profile_drag_n_per_m_s),
            yaw_drag=self.yaw_drag_nm_per_rad_s,
            t_lambda_z_s=self.t_lambda_z_s,
            t_lambda_xy_s=self.t_lambda_xy_s,
            t_gamma_s=self.t_gamma_s,
            flapping_moment_per_m_s=self.flapping_moment_per_m_s,
            rotor_inertia_kg_m2=self.rotor_inertia_kg_m2,
            battery_cells=self.battery_cells,
            battery_capacity_ah=self.battery_capacity_ah,
            battery_internal_resistance_ohm=self.battery_internal_resistance_ohm,
            battery_polarization_resistance_ohm=self.battery_polarization_resistance_ohm,
            battery_polarization_capacitance_f=self.battery_polarization_capacitance_f,
            motor_efficiency=self.motor_efficiency,
            avionics_current_a=self.avionics_current_a,
        )
