"""Nonlinear quadrotor physics: equilibria, signs, conservation laws, determinism."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from dynest.tools.sim.quat import quat_to_rot
from dynest.tools.sim.vehicle.check import ideal_config
from dynest.tools.sim.vehicle.config import BatteryConfig, VehicleConfig, WindConfig
from dynest.tools.sim.vehicle.dynamics import Quadrotor
from dynest.tools.sim.vehicle.layout import mix
from dynest.tools.sim.vehicle.params import GRAVITY_M_S2
from dynest.tools.sim.vehicle.presets import PRESETS, get_preset

DT = 0.001
SMALL = get_preset("small_1kg")


def _quad(params=SMALL, config=None, seed=0, **overrides) -> Quadrotor:
    config = config or dataclasses.replace(ideal_config(params), **overrides)
    return Quadrotor(params, config, np.random.default_rng(seed))


def _rotation(q):
    return np.array(quat_to_rot(q)).reshape(3, 3)


@pytest.mark.parametrize("preset", sorted(PRESETS))
@pytest.mark.parametrize("mismatch", [0.0, 0.03])
def test_hover_equilibrium_holds_for_two_seconds(preset, mismatch):
    # Given a vehicle reset at hover (no wind, no sag), holding its hover commands
    params = get_preset(preset)
    quad = _quad(params, motor_mismatch_std=mismatch, seed=7)
    quad.reset(pos_ned_m=(1.0, -2.0, -3.0), yaw_rad=0.7, hover=True)
    q0 = quad.truth(0).q_ned_from_body
    u = quad.hover_command()
    # When it flies 2 s
    for _ in range(2000):
        quad.step(u, DT)
    t = quad.truth(2000)
    # Then it stays put and the ideal accelerometer reads -g along body z
    assert np.allclose(t.pos_ned_m, (1.0, -2.0, -3.0), atol=1e-6)
    assert np.allclose(t.vel_ned_m_s, 0.0, atol=1e-6)
    assert np.allclose(t.q_ned_from_body, q0, atol=1e-9)
    assert np.allclose(t.specific_force_frd_m_s2, (0.0, 0.0, -GRAVITY_M_S2), atol=1e-9)
    assert np.allclose(t.accel_ned_m_s2, 0.0, atol=1e-9)
    assert np.allclose(t.alpha_frd_rad_s2, 0.0, atol=1e-9)


def test_free_fall_reads_only_drag():
    # Given stopped rotors, level, at rest
    quad = _quad()
    quad.reset(hover=False)
    assert quad.truth(0).specific_force_frd_m_s2 == (0.0, 0.0, 0.0)
    # When it falls for 0.5 s
    for _ in range(500):
        quad.step((0.0, 0.0, 0.0, 0.0), DT)
    t = quad.truth(500)
    # Then it follows the linear-drag free fall and the accelerometer sees only that drag
    lam = SMALL.profile_drag_n_per_m_s[2] / SMALL.mass_kg
    v_expected = GRAVITY_M_S2 / lam * (1.0 - math.exp(-lam * 0.5))
    assert t.vel_ned_m_s[2] == pytest.approx(v_expected, rel=1e-9)
    fx, fy, fz = t.specific_force_frd_m_s2
    assert fz == pytest.approx(-lam * t.vel_ned_m_s[2], rel=1e-12)
    assert abs(fx) < 1e-12 and abs(fy) < 1e-12
    assert math.hypot(fx, fy, fz) < 1.0  # ~0 compared with g
    assert t.accel_ned_m_s2[2] == pytest.approx(GRAVITY_M_S2 + fz, rel=1e-12)


def test_rotors_spin_down_exactly_exponentially():
    quad = _quad()
    quad.reset(hover=True)
    mu0 = quad.rotor_speed_rad_s
    for _ in range(100):
        quad.step((0.0, 0.0, 0.0, 0.0), DT)
    expected = np.array(mu0) * math.exp(-0.1 / SMALL.motor_time_constant_s)
    assert np.allclose(quad.rotor_speed_rad_s, expected, rtol=1e-9)


def test_idle_speed_and_command_clipping():
    quad = _quad()
    quad.reset(hover=False)
    for _ in range(1000):
        quad.step((0.01, 1.7, -0.3, 0.0), DT)
    t = quad.truth(1000)
    assert t.motor_command == (0.01, 1.0, 0.0, 0.0)
    mu = t.rotor_speed_rad_s
    assert mu[0] == pytest.approx(SMALL.rotor_speed_min_rad_s, rel=1e-9)
    assert mu[1] == pytest.approx(SMALL.rotor_speed_per_command_rad_s * quad.voltage_ratio, 1e-9)
    assert mu[2] == 0.0 and mu[3] == 0.0


@pytest.mark.parametrize(
    ("axis", "mixer_args"),
    [(0, (0.0, 0.02, 0.0, 0.0)), (1, (0.0, 0.0, 0.02, 0.0)), (2, (0.0, 0.0, 0.0, 0.05))],
)
def test_positive_commands_roll_right_pitch_up_yaw_right(axis, mixer_args):
    quad = _quad()
    quad.reset(hover=True)
    u0 = quad.hover_command()[0]
    u = mix(u0 + mixer_args[0], *mixer_args[1:])
    for _ in range(200):
        quad.step(u, DT)
    omega = quad.truth(200).omega_frd_rad_s
    assert omega[axis] > 0.05
    others = [abs(w) for i, w in enumerate(omega) if i != axis]
    assert max(others) < 1e-3 * omega[axis]


def _torque_free(params):
    return dataclasses.replace(
        params,
        rotational_drag_nm_per_rad_s=(0.0, 0.0, 0.0),
        inertia_kg_m2=(0.010, 0.020, 0.030),
        rotor_drag_coeff=0.0,
        inflow_drag_coeff=0.0,
        flapping_moment_coeff=0.0,
        k_moment_nm_per_rad2_s2=1e-15,  # no aerodynamic yaw torque on the system
    )


@pytest.mark.parametrize("gyroscopic", [True, False])
def test_tumbling_rigid_body_conserves_energy_and_world_momentum(gyroscopic):
    # Given a tumbling asymmetric body with stopped rotors and no rotational drag
    params = _torque_free(SMALL)
    quad = _quad(params, gyroscopic=gyroscopic)
    quad.reset(hover=False)
    quad.set_state(omega_frd_rad_s=(2.0, 0.3, -1.0))
    inertia = np.diag(params.inertia_kg_m2)

    def invariants():
        t = quad.truth(0)
        w = np.array(t.omega_frd_rad_s)
        return 0.5 * w @ inertia @ w, _rotation(t.q_ned_from_body) @ inertia @ w

    e0, l0 = invariants()
    # When it tumbles for 2 s
    for _ in range(2000):
        quad.step((0.0, 0.0, 0.0, 0.0), DT)
    e1, l1 = invariants()
    # Then energy and world-frame angular momentum are conserved (eq. moments_gyroscopic);
    # without the omega x I omega term the world momentum is not.
    drift = np.linalg.norm(l1 - l0) / np.linalg.norm(l0)
    if gyroscopic:
        assert e1 == pytest.approx(e0, rel=1e-8)
        assert drift < 1e-7
    else:
        assert drift > 0.05


def test_rotor_spin_up_and_gyroscopic_moments_conserve_total_momentum():
    # Given the two CCW rotors (a diagonal pair: their thrust moments cancel) spinning up
    # from rest on a body that is already rolling
    params = _torque_free(SMALL)
    quad = _quad(params)
    quad.reset(hover=False)
    quad.set_state(omega_frd_rad_s=(0.5, 0.0, 0.0))
    j = params.rotor_inertia_kg_m2
    inertia = np.diag(params.inertia_kg_m2)

    def total_momentum_ned():
        t = quad.truth(0)
        h_rotors = np.array([0.0, 0.0, -j * (t.rotor_speed_rad_s[0] + t.rotor_speed_rad_s[1])])
        h = inertia @ np.array(t.omega_frd_rad_s) + h_rotors
        return _rotation(t.q_ned_from_body) @ h

    l0 = total_momentum_ned()
    for _ in range(300):
        quad.step((0.4, 0.4, 0.0, 0.0), DT)
    t = quad.truth(300)
    # Then the body yaws nose right (reaction to CCW spin-up), the rolling axis precesses,
    # and body + rotor angular momentum is conserved in the world frame
    assert t.omega_frd_rad_s[2] > 0.05
    assert abs(t.omega_frd_rad_s[1]) > 1e-3
    assert np.linalg.norm(total_momentum_ned() - l0) < 1e-8


def test_blade_flapping_pitches_nose_up_in_forward_flight():
    for flapping in (True, False):
        quad = _quad(blade_flapping=flapping)
        quad.reset(hover=True)
        quad.set_state(vel_ned_m_s=(2.0, 0.0, 0.0))
        alpha = quad.truth(0).alpha_frd_rad_s2
        mu0 = SMALL.hover_rotor_speed_rad_s
        expected = 4 * SMALL.flapping_moment_coeff * mu0 * 2.0 / SMALL.inertia_kg_m2[1]
        assert alpha[1] == pytest.approx(expected if flapping else 0.0, abs=1e-12)
        assert alpha[0] == pytest.approx(0.0, abs=1e-12)


def test_descending_raises_thrust_inflow_damping():
    quad = _quad()
    quad.reset(hover=True)
    quad.set_state(vel_ned_m_s=(0.0, 0.0, 1.0))
    f = quad.truth(0).specific_force_frd_m_s2
    mu0 = SMALL.hover_rotor_speed_rad_s
    d_z = SMALL.profile_drag_n_per_m_s[2] + 4 * SMALL.inflow_drag_coeff * mu0
    assert f[2] == pytest.approx(-GRAVITY_M_S2 - d_z / SMALL.mass_kg, rel=1e-12)


def test_aerodynamics_use_air_relative_velocity():
    wind = WindConfig(enabled=True, mean_ned_m_s=(3.0, 0.0, 0.0), gust_std_m_s=(0.0, 0.0, 0.0))
    quad = _quad(wind=wind)
    quad.reset(hover=True)
    t = quad.truth(0)
    mu0 = SMALL.hover_rotor_speed_rad_s
    d_x = SMALL.profile_drag_n_per_m_s[0] + 4 * SMALL.rotor_drag_coeff * mu0
    assert t.wind_ned_m_s == (3.0, 0.0, 0.0)
    assert t.accel_ned_m_s2[0] == pytest.approx(d_x * 3.0 / SMALL.mass_kg, rel=1e-12)


def test_hold_attitude_clamps_rotation_and_releases():
    quad = _quad()
    quad.reset(hover=True)
    tilt = (math.cos(0.05), math.sin(0.05), 0.0, 0.0)
    quad.hold_attitude(tilt)
    u = mix(quad.hover_command()[0], 0.05, 0.0, 0.0)  # a roll command cannot rotate it
    for _ in range(300):
        quad.step(u, DT)
    t = quad.truth(300)
    assert t.q_ned_from_body == pytest.approx(tilt, abs=1e-15)
    assert t.omega_frd_rad_s == (0.0, 0.0, 0.0) and t.alpha_frd_rad_s2 == (0.0, 0.0, 0.0)
    assert t.vel_ned_m_s[1] > 0.1  # tilted right: accelerates east
    quad.hold_attitude(None)
    quad.step(u, DT)
    assert quad.truth(301).omega_frd_rad_s[0] > 0.0


def test_same_seed_same_flight_other_seed_other_flight():
    def fly(seed):
        quad = Quadrotor(SMALL, VehicleConfig(), np.random.default_rng(seed))  # unkind world
        quad.reset(hover=True)
        u = quad.hover_command()
        out = []
        for k in range(300):
            quad.step(u, DT)
            out.append(quad.truth(k))
        return out

    assert fly(42) == fly(42)
    assert fly(42)[-1].pos_ned_m != fly(43)[-1].pos_ned_m


def test_motor_mismatch_is_seeded_scattered_and_independent_of_wind():
    def k_t(seed, **overrides):
        config = dataclasses.replace(VehicleConfig(), **overrides)
        return np.array(Quadrotor(SMALL, config, np.random.default_rng(seed)).k_thrust_per_rotor)

    nominal = SMALL.k_thrust_n_per_rad2_s2
    rel = k_t(1) / nominal - 1.0
    assert np.all(rel != 0.0) and np.all(np.abs(rel) < 5 * 0.03)
    assert np.array_equal(k_t(1), k_t(1, wind=WindConfig(enabled=False)))
    assert not np.array_equal(k_t(1), k_t(2))
    assert np.all(k_t(1, motor_mismatch_std=0.0) == nominal)
    spread = np.concatenate([k_t(s) / nominal - 1.0 for s in range(200)])
    assert np.std(spread) == pytest.approx(0.03, rel=0.1)


def test_battery_sag_lowers_thrust_per_command():
    config = dataclasses.replace(ideal_config(SMALL), battery=BatteryConfig(enabled=True))
    quad = Quadrotor(SMALL, config, np.random.default_rng(0))
    quad.reset(hover=True)
    t0 = quad.truth(0)
    u0 = quad.hover_command()
    for _ in range(3000):
        quad.step(quad.hover_command(), DT)
    t1 = quad.truth(3000)
    assert t1.battery_voltage_v < t0.battery_voltage_v  # polarisation builds, pack drains
    assert quad.hover_command()[0] > u0[0]
    assert 5.0 < t1.battery_current_a < 10.0  # ~110 W at ~16 V


def test_step_rejects_bad_input():
    quad = _quad()
    with pytest.raises(ValueError, match="4 motor commands"):
        quad.step((0.5, 0.5, 0.5), DT)
    with pytest.raises(ValueError, match="dt_s"):
        quad.step((0.5,) * 4, 0.0)
    with pytest.raises(ValueError, match="quaternion"):
        quad.hold_attitude((0.0, 0.0, 0.0, 0.0))


@pytest.mark.parametrize("axis", [0, 1])
def test_roll_and_pitch_rates_are_damped_by_inflow_and_profile_drag(axis):
    quad = _quad(gyroscopic=False)
    quad.reset(hover=True)
    omega = [0.0, 0.0, 0.0]
    omega[axis] = 1.0
    quad.set_state(omega_frd_rad_s=omega)
    alpha = quad.truth(0).alpha_frd_rad_s2
    mu0 = SMALL.hover_rotor_speed_rad_s
    damping = (
        SMALL.rotational_drag_nm_per_rad_s[axis]
        + 2 * SMALL.inflow_drag_coeff * mu0 * SMALL.arm_length_m**2
    )
    assert alpha[axis] == pytest.approx(-damping / SMALL.inertia_kg_m2[axis], rel=1e-12)
