"""Named airframes.

Each preset fixes the measurable physics (mass, inertia, arm, rotor coefficients, motor time
constant, battery) and the body profile drag; the rotor aerodynamic coefficients c_r and k_rd
and the profile rotational drag are then solved so that the hover linearisation
(:mod:`.lumped`) lands on target damping time constants:

- ``T_lambda_z = m / (lambda_z + 4 c_r mu0)``          -> c_r   (eqs. forces_drag, siso_altitude)
- ``T_lambda_xy = m / (lambda_x + 4 k_rd mu0)``        -> k_rd  (eq. siso_outer)
- ``T_gamma = I_xx / (gamma_x + 2 c_r mu0 L^2)``       -> gamma (eqs. moments_drag, siso_attitude)

``small_1kg`` is modelled on the paper's ~1 kg Quanser QDrone (identified: attitude
T_prop 0.064 s, T_gamma 0.25 s; altitude T_prop 0.018 s, T_lambda_z 0.58 s; lateral
T_lambda 1.16 s). This airframe has one motor time constant, 0.03 s, between the two.
``heavy_4kg`` is a 4 kg, 6S, 0.30 m-arm quad with slow 13-inch rotors.
"""

from __future__ import annotations

import math
from types import MappingProxyType

from dynest.tools.sim.vehicle.params import GRAVITY_M_S2, VehicleParams

__all__ = ["PRESETS", "get_preset", "airframe_from_targets"]


def airframe_from_targets(
    *,
    mass_kg: float,
    inertia_kg_m2: tuple[float, float, float],
    arm_length_m: float,
    k_thrust: float,
    profile_drag: tuple[float, float, float],
    yaw_drag: float,
    t_lambda_z_s: float,
    t_lambda_xy_s: float,
    t_gamma_s: float,
    flapping_moment_per_m_s: float,
    **rest: float | int | str,
) -> VehicleParams:
    """Solve c_r, k_rd, gamma_xy and k_f from the damping targets (module docstring);
    ``ValueError`` when a target is not reachable with the given profile drag."""
    mu0 = math.sqrt(mass_kg * GRAVITY_M_S2 / (4.0 * k_thrust))
    c_r = (mass_kg / t_lambda_z_s - profile_drag[2]) / (4.0 * mu0)
    k_rd = (mass_kg / t_lambda_xy_s - profile_drag[0]) / (4.0 * mu0)
    gamma_xy = inertia_kg_m2[0] / t_gamma_s - 2.0 * c_r * mu0 * arm_length_m**2
    if min(c_r, k_rd, gamma_xy) < 0.0:
        raise ValueError(
            f"damping targets not reachable with this profile drag (c_r {c_r:.3g}, "
            f"k_rd {k_rd:.3g}, gamma_xy {gamma_xy:.3g} must be >= 0)"
        )
    return VehicleParams(
        mass_kg=mass_kg,
        inertia_kg_m2=inertia_kg_m2,
        arm_length_m=arm_length_m,
        k_thrust_n_per_rad2_s2=k_thrust,
        profile_drag_n_per_m_s=profile_drag,
        inflow_drag_coeff=c_r,
        rotor_drag_coeff=k_rd,
        rotational_drag_nm_per_rad_s=(gamma_xy, gamma_xy, yaw_drag),
        flapping_moment_coeff=flapping_moment_per_m_s / (4.0 * mu0),
        **rest,  # type: ignore[arg-type]
    )


_SMALL_1KG = airframe_from_targets(
    name="small_1kg",
    mass_kg=1.0,
    inertia_kg_m2=(0.0085, 0.0085, 0.015),
    arm_length_m=0.17,
    k_thrust=1.0e-5,  # hover at mu0 = 495 rad/s, command ~0.45 (0.47 on a loaded 90 % pack)
    k_moment_nm_per_rad2_s2=1.6e-7,  # k_m = 0.016 k_T (8-inch props)
    rotor_speed_per_command_rad_s=1100.0,
    rotor_speed_min_rad_s=110.0,
    motor_time_constant_s=0.03,
    actuator_delay_s=0.002,
    profile_drag=(0.15, 0.15, 0.20),
    yaw_drag=0.01,
    t_lambda_z_s=0.58,
    t_lambda_xy_s=1.16,
    t_gamma_s=0.25,
    flapping_moment_per_m_s=0.02,  # N m per m/s of airspeed, whole vehicle at hover
    rotor_inertia_kg_m2=3.0e-5,
    battery_cells=4,
    battery_capacity_ah=1.5,
    battery_internal_resistance_ohm=0.04,
    battery_polarization_resistance_ohm=0.02,
    battery_polarization_capacitance_f=1500.0,  # tau_p = 30 s
    motor_efficiency=0.70,
    avionics_current_a=0.5,
)

_HEAVY_4KG = airframe_from_targets(
    name="heavy_4kg",
    mass_kg=4.0,
    inertia_kg_m2=(0.065, 0.070, 0.12),
    arm_length_m=0.30,
    k_thrust=5.5e-5,  # hover at mu0 = 422 rad/s, command ~0.50
    k_moment_nm_per_rad2_s2=1.1e-6,  # k_m = 0.02 k_T (13-inch props)
    rotor_speed_per_command_rad_s=850.0,
    rotor_speed_min_rad_s=90.0,
    motor_time_constant_s=0.09,
    actuator_delay_s=0.003,
    profile_drag=(0.40, 0.40, 0.50),
    yaw_drag=0.05,
    t_lambda_z_s=0.90,
    t_lambda_xy_s=1.80,
    t_gamma_s=0.30,
    flapping_moment_per_m_s=0.08,
    rotor_inertia_kg_m2=2.0e-4,
    battery_cells=6,
    battery_capacity_ah=5.0,
    battery_internal_resistance_ohm=0.025,
    battery_polarization_resistance_ohm=0.012,
    battery_polarization_capacitance_f=3000.0,  # tau_p = 36 s
    motor_efficiency=0.72,
    avionics_current_a=0.8,
)

PRESETS: MappingProxyType[str, VehicleParams] = MappingProxyType(
    {p.name: p for p in (_SMALL_1KG, _HEAVY_4KG)}
)


def get_preset(name: str) -> VehicleParams:
    """The preset called ``name``; ``ValueError`` naming the available presets otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown vehicle preset {name!r}; available: {sorted(PRESETS)}") from None
