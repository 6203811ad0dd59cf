"""Build a :class:`~dynest.tools.sim.fc.config.VehicleHint` from vehicle parameters.

This stands for the tuning a real airframe gets: the FC knows its torque authority and
motor lag (through its gains), never the true hover thrust (that is learned in flight).
Duck-typed on :class:`dynest.tools.sim.vehicle.params.VehicleParams`.
"""

from __future__ import annotations

import math
from typing import Any

from dynest.tools.sim.fc.config import GRAVITY_M_S2, VehicleHint

__all__ = ["hint_from_params"]


def hint_from_params(params: Any, voltage_ratio: float = 1.0) -> VehicleHint:
    """Angular acceleration per unit normalised torque command at hover, per body axis.

    A unit ``u_roll`` changes each rotor command by +-1, each rotor speed by ``k_C`` and its
    thrust by ``2 k_T mu0 k_C`` (linearised at the hover speed ``mu0``); the four hubs at
    ``L / sqrt 2`` from the roll and pitch axes give ``8 (L / sqrt 2) k_T mu0 k_C`` (the
    ``M_u`` of :mod:`dynest.tools.sim.vehicle.lumped`), divided by the axis inertia. Yaw:
    ``8 k_m mu0 k_C / I_zz`` (steady reaction torque; the spin-up transient is ignored).
    """
    mu0 = math.sqrt(params.mass_kg * GRAVITY_M_S2 / (4.0 * params.k_thrust_n_per_rad2_s2))
    kc = params.rotor_speed_per_command_rad_s * voltage_ratio
    a = params.arm_length_m / math.sqrt(2.0)
    m_rp = 8.0 * a * params.k_thrust_n_per_rad2_s2 * mu0 * kc
    m_y = 8.0 * params.k_moment_nm_per_rad2_s2 * mu0 * kc
    ixx, iyy, izz = params.inertia_kg_m2
    return VehicleHint(
        roll_authority_rad_s2=m_rp / ixx,
        pitch_authority_rad_s2=m_rp / iyy,
        yaw_authority_rad_s2=m_y / izz,
        motor_time_constant_s=params.motor_time_constant_s,
        hover_thrust=min(0.99, mu0 / kc),
    )
