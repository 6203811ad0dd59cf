"""LiPo pack: open-circuit voltage vs state of charge, R0 sag, polarisation RC, drain.

Equivalent circuit (Thevenin, one RC pair)::

    V = OCV(soc) - V_p - R0 I,     dV_p/dt = (R_p I - V_p) / (R_p C_p),
    d soc/dt = -I / (3600 C_ah),   I = P_shaft / (eta V) + I_avionics

The load is a power (ESCs regulate rotor speed, not current), so the terminal voltage solves
``V^2 - B V + R0 P_e = 0`` with ``B = OCV - V_p - R0 I_avionics`` and
``P_e = P_shaft / eta``; the shaft power is sum(k_m mu_i^3) (reaction torque times speed,
eq. moments_thrust). The ESC output scales with V / V_reference (``VehicleParams``), so the
thrust available for a given command drops as the pack sags: the slow drift the paper's
TDEKF bias state u_Tb absorbs. Per-tick code: scalar floats only.
"""

from __future__ import annotations

import math

from dynest.tools.sim.vehicle.config import BatteryConfig
from dynest.tools.sim.vehicle.params import VehicleParams

__all__ = ["Battery", "cell_open_circuit_voltage_v"]

# Resting LiPo cell voltage at soc = 0, 0.05, ..., 1.0 (typical discharge curve).
_OCV_STEP = 0.05
_OCV_TABLE_V: tuple[float, ...] = (
    3.30, 3.50, 3.60, 3.66, 3.70, 3.73, 3.75, 3.77, 3.79, 3.81, 3.83,
    3.85, 3.87, 3.895, 3.92, 3.95, 3.98, 4.02, 4.06, 4.12, 4.20,
)  # fmt: skip


def cell_open_circuit_voltage_v(soc: float) -> float:
    """Open-circuit voltage of one cell at state of charge ``soc`` (clamped to [0, 1])."""
    if soc <= 0.0:
        return _OCV_TABLE_V[0]
    if soc >= 1.0:
        return _OCV_TABLE_V[-1]
    x = soc / _OCV_STEP
    i = int(x)
    f = x - i
    return _OCV_TABLE_V[i] + f * (_OCV_TABLE_V[i + 1] - _OCV_TABLE_V[i])


class Battery:
    """One battery pack; ``update(shaft_power_w, dt_s)`` once per physics tick."""

    def __init__(self, params: VehicleParams, config: BatteryConfig) -> None:
        self._cells = params.battery_cells
        self._capacity_c = params.battery_capacity_ah * 3600.0
        self._r0 = params.battery_internal_resistance_ohm
        self._rp = params.battery_polarization_resistance_ohm
        self._tau_p = params.battery_polarization_resistance_ohm * (
            params.battery_polarization_capacitance_f
        )
        self._inv_eta = 1.0 / params.motor_efficiency
        self._i_av = params.avionics_current_a
        self._sag = config.enabled
        self._initial_soc = config.initial_soc
        self._decay_dt = -1.0
        self._decay = 0.0
        self.soc = self._initial_soc
        self.polarization_v = 0.0
        self.voltage_v = 0.0
        self.current_a = 0.0
        self.reset()

    def reset(self, shaft_power_w: float = 0.0) -> None:
        """Rested pack at the initial state of charge, then loaded with ``shaft_power_w``."""
        self.soc = self._initial_soc
        self.polarization_v = 0.0
        self.voltage_v, self.current_a = self.terminal(shaft_power_w)

    def open_circuit_voltage_v(self) -> float:
        return self._cells * cell_open_circuit_voltage_v(self.soc)

    def terminal(self, shaft_power_w: float) -> tuple[float, float]:
        """(voltage, current) for a shaft-power load in the present state (no mutation)."""
        p_e = shaft_power_w * self._inv_eta
        ocv = self._cells * cell_open_circuit_voltage_v(self.soc)
        if not self._sag:
            return ocv, p_e / ocv + self._i_av
        b = ocv - self.polarization_v - self._r0 * self._i_av
        disc = b * b - 4.0 * self._r0 * p_e
        v = 0.5 * (b + math.sqrt(disc)) if disc > 0.0 else 0.5 * b  # past max power: collapse
        return v, p_e / v + self._i_av

    def voltage_sensitivity_v_per_w(self, shaft_power_w: float) -> float:
        """dV/dP_shaft at the present state (0 without sag): used by the linearisation."""
        if not self._sag:
            return 0.0
        v, _ = self.terminal(shaft_power_w)
        b = self._cells * cell_open_circuit_voltage_v(self.soc) - self.polarization_v
        b -= self._r0 * self._i_av
        return -self._r0 * self._inv_eta / (2.0 * v - b)

    def update(self, shaft_power_w: float, dt_s: float) -> None:
        """Deliver ``shaft_power_w`` for ``dt_s``: sets voltage/current, advances RC and soc."""
        v, i = self.terminal(shaft_power_w)
        self.voltage_v = v
        self.current_a = i
        if not self._sag:
            return
        if dt_s != self._decay_dt:
            self._decay_dt = dt_s
            self._decay = math.exp(-dt_s / self._tau_p)
        target = i * self._rp
        self.polarization_v = target + (self.polarization_v - target) * self._decay
        soc = self.soc - i * dt_s / self._capacity_c
        self.soc = soc if soc > 0.0 else 0.0
