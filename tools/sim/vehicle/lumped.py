"""True lumped parameters: the nonlinear model linearised at hover (paper Section II-B).

These are the values DNN-MRFT should identify on this airframe. Notation: mu0 hover rotor
speed (``sqrt(m g / 4 k_T)``), ``vr = V_hover / V_ref`` the loaded battery voltage ratio,
``k_C' = k_C vr`` the rotor speed per command, ``r_i = (x_i, y_i, 0)`` the hubs.

Attitude (eq. siso_attitude), input the differential command of ``layout.mix`` (u_roll or
u_pitch), output the Euler angle (rad), positive right-wing-down / nose-up::

    moment gain  M_u  = sum_i |y_i| 2 k_T mu0 k_C'     (= 8 a k_T mu0 k_C', a = L / sqrt 2)
    damping      D_x  = gamma_x + c_r mu0 sum_i y_i^2  (= gamma_x + 2 c_r mu0 L^2; eqs.
                        motion_inflow_change, moments_drag)
    T_prop = T_motor,  T_gamma = I_xx / D_x,  K = M_u / D_x,  tau = delay + latency

(pitch: x_i and I_yy). Altitude (eq. siso_altitude), input collective u_T, output height
up = -z_ned (m)::

    thrust gain  F_u = 8 k_T mu0 k_C' / (1 + beta)      (the inflow term c_r mu w is 0 at hover)
    damping      d_z = lambda_z + 4 c_r mu0             (eq. forces_drag)
    T_prop = T_motor / (1 + beta),  T_lambda_z = m / d_z,  K = F_u / d_z

``beta = -3 P dV/dP / V`` is the battery's voltage feedback: more collective draws more power
(P = sum k_m mu^3), the pack sags and the ESCs lower the rotor speed (0 without sag; it
cancels for differential commands). Lateral (eq. siso_outer), input the tilt angle (rad),
output position (m)::

    d_xy = lambda_x + 4 k_rd mu0,  T = m / d_xy,
    x north from pitch:  K_x = -g T_x   (nose up accelerates backwards: sign is negative)
    y east from roll:    K_y = +g T_y,  tau = latency only (no actuator in the path)

Gyroscopic coupling (eq. moments_gyroscopic) and blade flapping (eq. moments_flapping)
vanish in this linearisation, as the paper assumes; :mod:`.check` measures what they cost.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from dynest.tools.sim.vehicle.battery import Battery
from dynest.tools.sim.vehicle.config import BatteryConfig
from dynest.tools.sim.vehicle.layout import motor_positions_frd
from dynest.tools.sim.vehicle.params import GRAVITY_M_S2, VehicleParams

__all__ = [
    "SoiptdParameters",
    "FoiptdParameters",
    "HoverPoint",
    "TrueLumpedParameters",
    "hover_point",
    "true_lumped_parameters",
]


@dataclass(frozen=True, slots=True)
class SoiptdParameters:
    """``K e^{-tau s} / ((T_prop s + 1)(T_drag s + 1) s)`` (eqs. siso_attitude/altitude)."""

    K: float  # noqa: N815 - the paper's symbol
    T_prop_s: float  # noqa: N815
    T_drag_s: float  # noqa: N815
    tau_s: float

    def step_response(self, amplitude: float, t_s: float) -> float:
        """Output at ``t_s`` for a step of ``amplitude`` applied at t = 0."""
        t = t_s - self.tau_s
        if t <= 0.0:
            return 0.0
        t1, t2 = self.T_prop_s, self.T_drag_s
        if abs(t1 - t2) < 1e-9 * max(t1, t2):
            shape = t - 2.0 * t1 + (2.0 * t1 + t) * math.exp(-t / t1)
        else:
            shape = (
                t
                - t1
                - t2
                + (t1 * t1 * math.exp(-t / t1) - t2 * t2 * math.exp(-t / t2)) / (t1 - t2)
            )
        return amplitude * self.K * shape


@dataclass(frozen=True, slots=True)
class FoiptdParameters:
    """``K e^{-tau s} / ((T s + 1) s)`` (eq. siso_outer)."""

    K: float  # noqa: N815
    T_s: float  # noqa: N815
    tau_s: float

    def step_response(self, amplitude: float, t_s: float) -> float:
        t = t_s - self.tau_s
        if t <= 0.0:
            return 0.0
        return amplitude * self.K * (t - self.T_s * (1.0 - math.exp(-t / self.T_s)))


@dataclass(frozen=True, slots=True)
class HoverPoint:
    """Operating point of the linearisation."""

    rotor_speed_rad_s: float  # mu0
    voltage_v: float  # loaded pack voltage at hover (rested pack, polarisation 0)
    voltage_ratio: float  # voltage / ESC reference voltage
    command: float  # per-motor hover command u0 = mu0 / (k_C vr)
    battery_feedback: float  # beta (see module docstring)


@dataclass(frozen=True, slots=True)
class TrueLumpedParameters:
    """Hover linearisation of one airframe; the frames and signs are in the module docstring."""

    vehicle: str
    roll: SoiptdParameters
    pitch: SoiptdParameters
    altitude: SoiptdParameters
    x: FoiptdParameters
    y: FoiptdParameters
    hover_command: float
    hover_rotor_speed_rad_s: float
    voltage_ratio: float
    thrust_per_command_n: float  # dF/du_T, all four rotors
    roll_moment_per_command_nm: float
    pitch_moment_per_command_nm: float

    def to_mapping(self) -> dict[str, Any]:
        """Plain nested dict (floats and strings) for YAML."""
        return dataclasses.asdict(self)


def hover_point(params: VehicleParams, battery: BatteryConfig | None = None) -> HoverPoint:
    """Hover operating point on a fresh pack (``battery`` defaults to ``BatteryConfig()``)."""
    mu0 = params.hover_rotor_speed_rad_s
    pack = Battery(params, battery if battery is not None else BatteryConfig())
    power_w = 4.0 * params.k_moment_nm_per_rad2_s2 * mu0**3
    voltage_v, _ = pack.terminal(power_w)
    beta = -3.0 * power_w * pack.voltage_sensitivity_v_per_w(power_w) / voltage_v
    vr = voltage_v / params.reference_voltage_v
    return HoverPoint(
        rotor_speed_rad_s=mu0,
        voltage_v=voltage_v,
        voltage_ratio=vr,
        command=mu0 / (params.rotor_speed_per_command_rad_s * vr),
        battery_feedback=beta,
    )


def true_lumped_parameters(
    params: VehicleParams,
    battery: BatteryConfig | None = None,
    *,
    attitude_latency_s: float = 0.0,
    altitude_latency_s: float = 0.0,
    lateral_latency_s: float = 0.0,
) -> TrueLumpedParameters:
    """Linearise ``params`` at hover; latencies add measurement delay to each loop's tau."""
    for name, value in (
        ("attitude_latency_s", attitude_latency_s),
        ("altitude_latency_s", altitude_latency_s),
        ("lateral_latency_s", lateral_latency_s),
    ):
        if not (math.isfinite(value) and value >= 0.0):
            raise ValueError(f"{name} must be >= 0, got {value!r}")
    hp = hover_point(params, battery)
    mu0 = hp.rotor_speed_rad_s
    kc = params.rotor_speed_per_command_rad_s * hp.voltage_ratio
    k_t = params.k_thrust_n_per_rad2_s2
    c_r = params.inflow_drag_coeff
    ixx, iyy, _ = params.inertia_kg_m2
    gx, gy, _ = params.rotational_drag_nm_per_rad_s
    lx, ly, lz = params.profile_drag_n_per_m_s
    r = motor_positions_frd(params.arm_length_m)
    t_motor = params.motor_time_constant_s
    m = params.mass_kg

    roll_gain = sum(abs(y) for _, y, _ in r) * 2.0 * k_t * mu0 * kc
    pitch_gain = sum(abs(x) for x, _, _ in r) * 2.0 * k_t * mu0 * kc
    d_roll = gx + c_r * mu0 * sum(y * y for _, y, _ in r)
    d_pitch = gy + c_r * mu0 * sum(x * x for x, _, _ in r)
    tau_att = params.actuator_delay_s + attitude_latency_s
    roll = SoiptdParameters(roll_gain / d_roll, t_motor, ixx / d_roll, tau_att)
    pitch = SoiptdParameters(pitch_gain / d_pitch, t_motor, iyy / d_pitch, tau_att)

    one_beta = 1.0 + hp.battery_feedback
    thrust_gain = 8.0 * k_t * mu0 * kc / one_beta
    d_z = lz + 4.0 * c_r * mu0
    altitude = SoiptdParameters(
        thrust_gain / d_z, t_motor / one_beta, m / d_z, params.actuator_delay_s + altitude_latency_s
    )

    t_x = m / (lx + 4.0 * params.rotor_drag_coeff * mu0)
    t_y = m / (ly + 4.0 * params.rotor_drag_coeff * mu0)
    x = FoiptdParameters(-GRAVITY_M_S2 * t_x, t_x, lateral_latency_s)
    y = FoiptdParameters(GRAVITY_M_S2 * t_y, t_y, lateral_latency_s)
    return TrueLumpedParameters(
        vehicle=params.name,
        roll=roll,
        pitch=pitch,
        altitude=altitude,
        x=x,
        y=y,
        hover_command=hp.command,
        hover_rotor_speed_rad_s=mu0,
        voltage_ratio=hp.voltage_ratio,
        thrust_per_command_n=thrust_gain,
        roll_moment_per_command_nm=roll_gain,
        pitch_moment_per_command_nm=pitch_gain,
    )
