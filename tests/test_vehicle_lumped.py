"""True lumped parameters: analytic hover linearisation vs the nonlinear model's steps."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import yaml

from dynest.tools.sim.vehicle.check import LOOPS, step_response_check, step_responses
from dynest.tools.sim.vehicle.config import BatteryConfig
from dynest.tools.sim.vehicle.lumped import (
    FoiptdParameters,
    SoiptdParameters,
    hover_point,
    true_lumped_parameters,
)
from dynest.tools.sim.vehicle.params import GRAVITY_M_S2
from dynest.tools.sim.vehicle.presets import PRESETS, get_preset

IDEAL_PACK = BatteryConfig(enabled=False, initial_soc=1.0)


@functools.cache
def _errors(preset: str, blade_flapping: bool, battery_sag: bool) -> dict[str, float]:
    return step_response_check(
        get_preset(preset), blade_flapping=blade_flapping, battery_sag=battery_sag
    )


@pytest.mark.parametrize("preset", sorted(PRESETS))
@pytest.mark.parametrize("loop", LOOPS)
def test_nonlinear_steps_match_the_lumped_models(preset, loop):
    # Given the disturbance-free plant, when each loop is stepped from hover, then the
    # nonlinear response follows its SOIPTD / FOIPTD model to within 3 % NRMSE
    error = _errors(preset, False, False)[loop]
    print(f"{preset} {loop}: NRMSE {100 * error:.3f} %")
    assert error < 0.03


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_lumped_models_hold_with_battery_sag_and_blade_flapping(preset):
    sag = _errors(preset, False, True)
    flap = _errors(preset, True, False)
    print(f"{preset} sag:      " + ", ".join(f"{k} {100 * v:.3f} %" for k, v in sag.items()))
    print(f"{preset} flapping: " + ", ".join(f"{k} {100 * v:.3f} %" for k, v in flap.items()))
    assert max(sag.values()) < 0.03  # the battery feedback beta is in the altitude model
    assert max(flap.values()) < 0.05  # flapping is left out of the lumped models


def test_the_check_detects_a_wrong_model():
    # A 20 % error in the drag time constant (gain kept) must fail the 3 % tolerance
    t, y, _ = step_responses(get_preset("small_1kg"), loops=("roll",))["roll"]
    true = true_lumped_parameters(get_preset("small_1kg"), IDEAL_PACK).roll
    wrong = SoiptdParameters(true.K, true.T_prop_s, 1.2 * true.T_drag_s, true.tau_s)
    amplitude = y[-1] / true.step_response(1.0, t[-1])
    ref = np.array([wrong.step_response(amplitude, ti) for ti in t])
    assert np.sqrt(np.mean((y - ref) ** 2)) / np.max(np.abs(ref)) > 0.045


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_lumped_parameters_follow_the_hover_derivation(preset):
    p = get_preset(preset)
    lp = true_lumped_parameters(p, IDEAL_PACK)
    mu0 = math.sqrt(p.mass_kg * GRAVITY_M_S2 / (4 * p.k_thrust_n_per_rad2_s2))
    kc = p.rotor_speed_per_command_rad_s  # voltage ratio 1 on a full ideal pack
    a = p.arm_length_m / math.sqrt(2.0)
    ixx, iyy, _ = p.inertia_kg_m2
    d_roll = 2 * p.inflow_drag_coeff * mu0 * p.arm_length_m**2 + p.rotational_drag_nm_per_rad_s[0]
    d_pitch = 2 * p.inflow_drag_coeff * mu0 * p.arm_length_m**2 + p.rotational_drag_nm_per_rad_s[1]
    m_u = 8 * a * p.k_thrust_n_per_rad2_s2 * mu0 * kc
    assert lp.roll.K == pytest.approx(m_u / d_roll)
    assert lp.roll.T_drag_s == pytest.approx(ixx / d_roll)
    assert lp.pitch.T_drag_s == pytest.approx(iyy / d_pitch)
    assert lp.roll.T_prop_s == p.motor_time_constant_s
    assert lp.roll.tau_s == p.actuator_delay_s
    d_z = p.profile_drag_n_per_m_s[2] + 4 * p.inflow_drag_coeff * mu0
    assert lp.altitude.K == pytest.approx(8 * p.k_thrust_n_per_rad2_s2 * mu0 * kc / d_z)
    assert lp.altitude.T_drag_s == pytest.approx(p.mass_kg / d_z)
    d_xy = p.profile_drag_n_per_m_s[0] + 4 * p.rotor_drag_coeff * mu0
    assert lp.x.T_s == pytest.approx(p.mass_kg / d_xy)
    assert lp.x.K == pytest.approx(-GRAVITY_M_S2 * lp.x.T_s)  # nose up moves south
    assert lp.y.K == pytest.approx(+GRAVITY_M_S2 * lp.y.T_s)  # right wing down moves east
    assert lp.hover_command == pytest.approx(mu0 / kc)


def test_small_1kg_sits_near_the_papers_qdrone():
    lp = true_lumped_parameters(get_preset("small_1kg"))
    assert 0.018 <= lp.roll.T_prop_s <= 0.064
    assert lp.roll.T_drag_s == pytest.approx(0.25, rel=0.05)
    assert lp.altitude.T_drag_s == pytest.approx(0.58, rel=0.05)
    assert lp.x.T_s == pytest.approx(1.16, rel=0.05) and lp.y.T_s == pytest.approx(1.16, rel=0.05)
    assert 0.40 < lp.hover_command < 0.55


def test_heavy_4kg_is_larger_and_slower():
    small = true_lumped_parameters(get_preset("small_1kg"))
    heavy = true_lumped_parameters(get_preset("heavy_4kg"))
    assert 0.08 <= heavy.roll.T_prop_s <= 0.1
    assert heavy.altitude.T_drag_s > small.altitude.T_drag_s
    assert heavy.x.T_s > small.x.T_s
    assert get_preset("heavy_4kg").battery_cells == 6


def test_battery_sag_feedback_lowers_the_collective_gain_only():
    p = get_preset("small_1kg")
    ideal = true_lumped_parameters(p, BatteryConfig(enabled=False, initial_soc=1.0))
    sag = true_lumped_parameters(p, BatteryConfig(enabled=True, initial_soc=1.0))
    hp = hover_point(p, BatteryConfig(enabled=True, initial_soc=1.0))
    assert 0.0 < hp.battery_feedback < 0.2
    assert sag.voltage_ratio < 1.0 == ideal.voltage_ratio
    assert sag.roll.K == pytest.approx(ideal.roll.K * sag.voltage_ratio)
    assert sag.altitude.K == pytest.approx(
        ideal.altitude.K * sag.voltage_ratio / (1 + hp.battery_feedback)
    )
    assert sag.altitude.T_prop_s == pytest.approx(
        p.motor_time_constant_s / (1 + hp.battery_feedback)
    )


def test_latencies_add_to_each_loop_delay():
    p = get_preset("small_1kg")
    lp = true_lumped_parameters(
        p, attitude_latency_s=0.001, altitude_latency_s=0.05, lateral_latency_s=0.04
    )
    assert lp.roll.tau_s == pytest.approx(p.actuator_delay_s + 0.001)
    assert lp.altitude.tau_s == pytest.approx(p.actuator_delay_s + 0.05)
    assert lp.x.tau_s == pytest.approx(0.04)
    with pytest.raises(ValueError, match="lateral_latency_s"):
        true_lumped_parameters(p, lateral_latency_s=-1.0)


def test_to_mapping_is_plain_yaml():
    mapping = true_lumped_parameters(get_preset("heavy_4kg")).to_mapping()
    assert set(mapping["roll"]) == {"K", "T_prop_s", "T_drag_s", "tau_s"}
    assert set(mapping["x"]) == {"K", "T_s", "tau_s"}
    assert yaml.safe_load(yaml.safe_dump(mapping)) == mapping


def test_analytic_step_responses():
    # SOIPTD ramps with slope K after the lags; the equal-time-constant branch is continuous
    s = SoiptdParameters(K=2.0, T_prop_s=0.1, T_drag_s=0.5, tau_s=0.01)
    assert s.step_response(1.0, 0.005) == 0.0
    assert s.step_response(1.0, 20.0) == pytest.approx(2.0 * (20.0 - 0.01 - 0.6))
    a = SoiptdParameters(1.0, 0.2, 0.2, 0.0).step_response(1.0, 0.7)
    b = SoiptdParameters(1.0, 0.2, 0.2 * (1 + 1e-6), 0.0).step_response(1.0, 0.7)
    assert a == pytest.approx(b, rel=1e-5)
    f = FoiptdParameters(K=-3.0, T_s=1.0, tau_s=0.0)
    assert f.step_response(0.1, 1.0) == pytest.approx(-0.3 * math.exp(-1.0))
