"""Step responses of the nonlinear :class:`.Quadrotor` against its true lumped models.

For each loop a small step is applied from hover (through an actuator delay line of
``round(actuator_delay_s / dt)`` ticks, as the world applies it) and the nonlinear response
minus an unexcited baseline run is compared with the analytic SOIPTD / FOIPTD step response
of :func:`.lumped.true_lumped_parameters`. The error is the normalised RMS error
``rms(y_nonlinear - y_lumped) / max |y_lumped|`` over the window.

- roll / pitch: differential command ``layout.mix`` step sized for ~0.1 rad at the end of a
  window of 1.5 (T_prop + T_gamma); output the Euler angle;
- altitude: collective step sized for ~0.1 m over 1.6 (T_prop + T_lambda_z); output -z;
- x / y: attitude clamped (``hold_attitude``) at 0.05 rad pitch / roll, collective raised to
  m g / cos; output north / east over 2 T_lambda.
"""

from __future__ import annotations

import math

import numpy as np

from dynest.tools.sim.quat import quat_to_euler
from dynest.tools.sim.vehicle.config import BatteryConfig, VehicleConfig, WindConfig
from dynest.tools.sim.vehicle.dynamics import Quadrotor
from dynest.tools.sim.vehicle.layout import PITCH_FACTOR, ROLL_FACTOR
from dynest.tools.sim.vehicle.lumped import (
    FoiptdParameters,
    SoiptdParameters,
    true_lumped_parameters,
)
from dynest.tools.sim.vehicle.params import VehicleParams
from dynest.tools.sim.vehicle.presets import PRESETS

__all__ = ["LOOPS", "ideal_config", "step_response_check", "step_responses"]

LOOPS = ("roll", "pitch", "altitude", "x", "y")
_TILT_RAD = 0.05


def ideal_config(
    params: VehicleParams, *, blade_flapping: bool = False, battery_sag: bool = False
) -> VehicleConfig:
    """Disturbance-free configuration: no wind, no motor scatter, full fresh pack."""
    return VehicleConfig(
        preset=params.name if params.name in PRESETS else "small_1kg",
        blade_flapping=blade_flapping,
        motor_mismatch_std=0.0,
        wind=WindConfig(enabled=False),
        battery=BatteryConfig(enabled=battery_sag, initial_soc=1.0),
    )


def _run(
    params: VehicleParams, config: VehicleConfig, loop: str, amplitude: float, n: int, dt: float
) -> np.ndarray:
    quad = Quadrotor(params, config, np.random.default_rng(0))
    quad.reset(hover=True)
    base = quad.hover_command()
    delay = round(params.actuator_delay_s / dt)
    if loop in ("x", "y"):
        tilt = amplitude
        h = 0.5 * tilt
        c, s = math.cos(h), math.sin(h)
        q = (c, 0.0, s, 0.0) if loop == "x" else (c, s, 0.0, 0.0)
        scale = 1.0 / math.sqrt(math.cos(tilt))  # thrust ~ mu^2: m g / cos(tilt)
        quad.hold_attitude(q)
        quad.set_state(rotor_speed_rad_s=[m * scale for m in quad.rotor_speed_rad_s])
        stepped = [b * scale for b in base]
        delay = 0  # the input is the attitude itself: no actuator in the path
    elif loop == "altitude":
        stepped = [b + amplitude for b in base]
    else:
        factor = ROLL_FACTOR if loop == "roll" else PITCH_FACTOR
        stepped = [b + f * amplitude for b, f in zip(base, factor, strict=True)]
    out = np.empty(n)
    for k in range(n):
        quad.step(stepped if k >= delay else base, dt)
        t = quad.truth(k)
        if loop == "roll":
            out[k] = quat_to_euler(t.q_ned_from_body)[0]
        elif loop == "pitch":
            out[k] = quat_to_euler(t.q_ned_from_body)[1]
        elif loop == "altitude":
            out[k] = -t.pos_ned_m[2]
        elif loop == "x":
            out[k] = t.pos_ned_m[0]
        else:
            out[k] = t.pos_ned_m[1]
    return out


def step_responses(
    params: VehicleParams,
    *,
    blade_flapping: bool = False,
    battery_sag: bool = False,
    dt_s: float = 0.001,
    loops: tuple[str, ...] = LOOPS,
) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per loop: (t_s, nonlinear response, lumped response) for the steps of the docstring."""
    config = ideal_config(params, blade_flapping=blade_flapping, battery_sag=battery_sag)
    lumped = true_lumped_parameters(params, config.battery)
    out = {}
    for loop in loops:
        model: SoiptdParameters | FoiptdParameters = getattr(lumped, loop)
        if isinstance(model, FoiptdParameters):
            duration = 2.0 * model.T_s
            amplitude = _TILT_RAD  # input: tilt angle (rad)
        else:
            window = 1.6 if loop == "altitude" else 1.5
            duration = window * (model.T_prop_s + model.T_drag_s) + model.tau_s
            amplitude = 0.1 / model.step_response(1.0, duration)  # ~0.1 rad or m at the end
        n = round(duration / dt_s)
        t = dt_s * np.arange(1, n + 1)
        excited = _run(params, config, loop, amplitude, n, dt_s)
        y = excited - _run(params, config, loop, 0.0, n, dt_s)
        ref = np.array([model.step_response(amplitude, ti) for ti in t])
        out[loop] = (t, y, ref)
    return out


def step_response_check(
    params: VehicleParams,
    *,
    blade_flapping: bool = False,
    battery_sag: bool = False,
    dt_s: float = 0.001,
) -> dict[str, float]:
    """Normalised RMS error of the nonlinear vs the lumped step response, per loop."""
    errors = {}
    for loop, (_, y, ref) in step_responses(
        params, blade_flapping=blade_flapping, battery_sag=battery_sag, dt_s=dt_s
    ).items():
        errors[loop] = float(np.sqrt(np.mean((y - ref) ** 2)) / np.max(np.abs(ref)))
    return errors
