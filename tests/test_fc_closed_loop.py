"""The emulated FC flying the real physics (disturbances off, ideal truth-derived sensors).

Numbers are printed (``pytest -s``) so regressions in tracking quality are visible.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from dynest.tools.sim.fc.config import FcConfig, HoverThrustConfig
from dynest.tools.sim.fc.harness import IdealLoop
from dynest.tools.sim.fc.modes import FlightMode
from dynest.tools.sim.fc.trajectories import make_trajectory
from dynest.tools.sim.quat import quat_from_euler, quat_to_euler

START = (0.0, 0.0, -1.5)
NAN = float("nan")


def _euler(q_rows: np.ndarray) -> np.ndarray:
    return np.array([quat_to_euler(tuple(q)) for q in q_rows])


def _stream(period_us: int, send):
    """on_tick hook calling ``send(loop)`` every ``period_us``."""

    def tick(loop):
        if loop.t_us % period_us == 0:
            send(loop)

    return tick


@pytest.mark.parametrize("preset", ["small_1kg", "heavy_4kg"])
def test_hover_holds_position(preset):
    loop = IdealLoop(preset, start_pos_ned_m=START)
    a = loop.run(10.0).arrays()
    err = np.linalg.norm(a["pos"] - np.array(START), axis=1)
    settled = err[a["t_s"] > 5.0]
    true_hover = loop.fc.vehicle_hint.hover_thrust
    print(
        f"\n{preset} hover (stale hover thrust 0.50, true {true_hover:.3f}, learned "
        f"{loop.fc.hover_thrust:.3f}): max error {err.max() * 100:.1f} cm over 10 s, "
        f"{settled.max() * 100:.2f} cm after 5 s"
    )
    assert settled.max() < 0.03
    assert err.max() < 0.15  # the initial climb from the stale hover thrust
    assert abs(loop.fc.hover_thrust - true_hover) < 0.02  # MOT_THST_HOVER learned
    # with a correct hover guess the hold is tight from the start
    cfg = FcConfig(hover=HoverThrustConfig(initial=round(true_hover, 2)))
    loop = IdealLoop(preset, cfg, start_pos_ned_m=START)
    err = np.linalg.norm(loop.run(3.0).arrays()["pos"] - np.array(START), axis=1)
    print(f"{preset} hover with a good hover guess: max error {err.max() * 100:.2f} cm")
    assert err.max() < 0.01


@pytest.mark.parametrize("preset", ["small_1kg", "heavy_4kg"])
def test_guided_position_step_converges(preset):
    loop = IdealLoop(preset, start_pos_ned_m=START)
    loop.run(5.0, log=False)  # hover thrust mostly learned
    assert loop.fc.set_mode(FlightMode.GUIDED)
    target = (1.0, 0.0, -1.5)
    loop.on_tick = _stream(20_000, lambda lp: lp.fc.set_position_target(lp.t_us, target))
    a = loop.run(5.0).arrays()
    err = np.linalg.norm(a["pos"] - np.array(target), axis=1)
    t = a["t_s"] - a["t_s"][0]
    overshoot = a["pos"][:, 0].max() - 1.0
    t_conv = t[np.argmax(err < 0.05)]
    print(
        f"\n{preset} 1 m GUIDED step: within 5 cm after {t_conv:.2f} s, overshoot "
        f"{overshoot * 100:.1f} cm, final error {err[-1] * 100:.2f} cm"
    )
    assert loop.fc.mode is FlightMode.GUIDED
    assert t_conv < 3.0
    assert err[t > 3.0].max() < 0.05
    assert overshoot < 0.25


def test_attitude_target_roll_is_tracked():
    loop = IdealLoop("small_1kg", start_pos_ned_m=START)
    loop.run(5.0, log=False)
    assert loop.fc.set_mode(FlightMode.GUIDED)
    q = quat_from_euler(math.radians(10.0), 0.0, 0.0)
    # thrust None: the FC keeps the altitude
    loop.on_tick = _stream(10_000, lambda lp: lp.fc.set_attitude_target(lp.t_us, q, None, None))
    a = loop.run(1.2).arrays()
    eul = np.degrees(_euler(a["q"]))
    t = a["t_s"] - a["t_s"][0]
    t90 = t[np.argmax(eul[:, 0] > 9.0)]
    print(
        f"\nroll 10 deg attitude target: t90 {t90:.3f} s, overshoot "
        f"{eul[:, 0].max() - 10:.2f} deg, final {eul[-1, 0]:.2f} deg"
    )
    assert t90 < 0.4
    assert np.abs(eul[t > 0.6, 0] - 10.0).max() < 0.5
    assert np.abs(eul[:, 1]).max() < 1.0 and np.abs(eul[:, 2]).max() < 1.0
    assert abs(a["pos"][-1, 2] - START[2]) < 0.05  # altitude held while tilted
    assert a["vel"][-1, 1] > 0.5  # rolled right: accelerating east


def test_body_rate_setpoints_are_tracked():
    loop = IdealLoop("small_1kg", start_pos_ned_m=START)
    loop.run(1.0, log=False)
    assert loop.fc.set_mode(FlightMode.GUIDED)
    rate = 0.5
    loop.on_tick = _stream(
        5_000, lambda lp: lp.fc.set_attitude_target(lp.t_us, None, (rate, None, None), None)
    )
    a = loop.run(0.4).arrays()
    t = a["t_s"] - a["t_s"][0]
    w = a["omega"]
    mean_rate = w[t > 0.2, 0].mean()
    roll = _euler(a["q"])[:, 0]
    print(
        f"\nroll rate 0.5 rad/s: mean {mean_rate:.3f} rad/s over 0.2-0.4 s, "
        f"roll after 0.4 s {math.degrees(roll[-1]):.1f} deg"
    )
    assert mean_rate == pytest.approx(rate, rel=0.1)
    assert roll[-1] == pytest.approx(rate * 0.4, abs=0.04)
    assert np.abs(w[:, 1:]).max() < 0.1  # the other axes held
    # rate 0 on all axes holds the attitude reached (integrated target, no drift)
    loop.on_tick = _stream(
        5_000, lambda lp: lp.fc.set_attitude_target(lp.t_us, None, (0.0, 0.0, 0.0), None)
    )
    b = loop.run(0.5).arrays()
    roll_b = _euler(b["q"])[:, 0]
    assert np.abs(b["omega"][-100:, 0]).max() < 0.05
    assert np.ptp(roll_b[-200:]) < math.radians(0.5)


def test_actuator_override_roll_torque_rolls_the_vehicle():
    loop = IdealLoop("small_1kg", start_pos_ned_m=START)
    loop.run(5.0, log=False)
    assert loop.fc.set_mode(FlightMode.GUIDED)
    loop.on_tick = _stream(
        5_000, lambda lp: lp.fc.set_actuator_controls(lp.t_us, (0.02, NAN, NAN, NAN))
    )
    a = loop.run(0.25).arrays()
    eul = _euler(a["q"])
    print(
        f"\nroll torque override 0.02 for 0.25 s: roll {math.degrees(eul[-1, 0]):.1f} deg, "
        f"roll rate {a['omega'][-1, 0]:.2f} rad/s, pitch {math.degrees(eul[-1, 1]):.2f} deg"
    )
    assert a["omega"][-1, 0] > 0.5 and eul[-1, 0] > math.radians(4.0)
    assert abs(eul[-1, 1]) < math.radians(1.0)  # pitch still controlled
    assert abs(a["pos"][-1, 2] - START[2]) < 0.05  # thrust still controlled
    # release: all-NaN controls hand the axis back; the controller recovers and holds
    assert loop.fc.set_actuator_controls(loop.t_us, (NAN, NAN, NAN, NAN))
    hold = tuple(loop.fc.position_estimate[0])
    loop.on_tick = _stream(20_000, lambda lp: lp.fc.set_position_target(lp.t_us, hold))
    b = loop.run(3.0).arrays()
    assert abs(_euler(b["q"][-1:])[0, 0]) < math.radians(1.0)  # levelled again
    assert np.linalg.norm(b["pos"][-1] - np.array(hold)) < 0.1


def test_setpoint_stream_loss_holds_position():
    loop = IdealLoop("small_1kg", start_pos_ned_m=START)
    loop.run(5.0, log=False)
    assert loop.fc.set_mode(FlightMode.GUIDED)
    # a climbing velocity setpoint stream that stops: the FC must not keep climbing
    loop.on_tick = _stream(
        20_000, lambda lp: lp.fc.set_position_target(lp.t_us, None, (0.0, 0.5, -0.5))
    )
    loop.run(1.0, log=False)
    loop.on_tick = None
    stop_pos = np.array(loop.truth.pos_ned_m)
    a = loop.run(4.0).arrays()
    assert loop.fc.mode is FlightMode.LOITER
    drift = np.linalg.norm(a["pos"][-1] - stop_pos)
    print(f"\nsetpoint loss: LOITER after timeout, drift {drift:.2f} m from the last setpoint")
    assert drift < 0.6  # ~0.5 s of coasting at 0.7 m/s, then held
    assert np.linalg.norm(a["vel"][-1]) < 0.05


def test_thrust_setpoint_changes_altitude():
    loop = IdealLoop("small_1kg", start_pos_ned_m=START)
    loop.run(8.0, log=False)
    assert loop.fc.set_mode(FlightMode.GUIDED)
    thrust = loop.fc.hover_thrust + 0.03
    level = (1.0, 0.0, 0.0, 0.0)
    loop.on_tick = _stream(
        10_000, lambda lp: lp.fc.set_attitude_target(lp.t_us, level, None, thrust)
    )
    a = loop.run(1.0).arrays()
    u_t = a["motors"].mean(axis=1)
    assert u_t[-100:] == pytest.approx(thrust, abs=0.005)  # collective passed through
    assert a["pos"][-1, 2] < START[2] - 0.2  # climbing (NED z up is negative)


@pytest.mark.parametrize("preset,limit", [("small_1kg", 0.12), ("heavy_4kg", 0.15)])
def test_figure_eight_tracking(preset, limit):
    loop = IdealLoop(preset, start_pos_ned_m=START)
    loop.run(5.0, log=False)
    traj = make_trajectory("figure_eight", START)
    t0 = loop.t_us
    assert loop.fc.start_trajectory(traj, t0)
    a = loop.run(traj.duration_s + 2.0).arrays()
    t = a["t_s"] - t0 * 1e-6
    ref = np.array([traj.sample(x)[0] for x in t])
    d = a["pos"] - ref
    rmse = math.sqrt(np.mean(np.sum(d**2, axis=1)))
    rmse_xy = math.sqrt(np.mean(np.sum(d[:, :2] ** 2, axis=1)))
    emax = np.linalg.norm(d, axis=1).max()
    tilt = np.degrees(np.arccos(np.clip(1 - 2 * (a["q"][:, 1] ** 2 + a["q"][:, 2] ** 2), -1, 1)))
    print(
        f"\n{preset} figure-eight (2.5 x 1.25 m, 10 s): RMSE {rmse * 100:.1f} cm "
        f"(horizontal {rmse_xy * 100:.1f} cm), max {emax * 100:.1f} cm, "
        f"max tilt {tilt.max():.1f} deg"
    )
    assert rmse < limit
    assert loop.fc.mode is FlightMode.LOITER  # back to holding at the end
    assert np.linalg.norm(a["pos"][-1] - np.array(START)) < 0.1


def test_ramp_z_tracking():
    loop = IdealLoop("small_1kg", start_pos_ned_m=START)
    loop.run(5.0, log=False)
    traj = make_trajectory("ramp_z", START)
    t0 = loop.t_us
    assert loop.fc.start_trajectory(traj, t0)
    a = loop.run(traj.duration_s).arrays()
    t = a["t_s"] - t0 * 1e-6
    ref = np.array([traj.sample(x)[0] for x in t])
    ez = a["pos"][:, 2] - ref[:, 2]
    ramp = (t > 1.5) & (t < 3.0)
    rmse = math.sqrt(np.mean(ez**2))
    print(
        f"\nramp z 0.5 m/s x 2 s: RMSE {rmse * 100:.1f} cm, lag during the ramp "
        f"{np.abs(ez[ramp]).max() * 100:.1f} cm, final {abs(ez[-1]) * 100:.1f} cm"
    )
    assert np.abs(ez[ramp]).max() < 0.10
    assert abs(ez[-1]) < 0.03
    assert a["pos"][-1, 2] == pytest.approx(START[2] - 1.0, abs=0.03)


def test_velocity_acceleration_and_yaw_targets():
    loop = IdealLoop("small_1kg", start_pos_ned_m=START)
    loop.run(5.0, log=False)
    assert loop.fc.set_mode(FlightMode.GUIDED)
    x0 = loop.truth.pos_ned_m[0]
    # velocity-only: 0.5 m/s north for 2 s (the position target integrates the velocity)
    loop.on_tick = _stream(
        20_000, lambda lp: lp.fc.set_position_target(lp.t_us, None, (0.5, 0.0, 0.0))
    )
    a = loop.run(2.0).arrays()
    assert a["vel"][-500:, 0].mean() == pytest.approx(0.5, abs=0.05)
    assert loop.truth.pos_ned_m[0] - x0 == pytest.approx(1.0, abs=0.15)
    # acceleration-only: -0.5 m/s^2 north brakes to a stop in ~1 s
    loop.on_tick = _stream(
        20_000, lambda lp: lp.fc.set_position_target(lp.t_us, None, None, (-0.5, 0.0, 0.0))
    )
    loop.run(0.9, log=False)
    assert loop.truth.vel_ned_m_s[0] == pytest.approx(0.05, abs=0.1)
    assert abs(loop.truth.pos_ned_m[2] - START[2]) < 0.05
    # heading: yaw 90 deg, held position, slew-limited turn
    hold = tuple(loop.fc.position_estimate[0])
    loop.on_tick = _stream(
        20_000, lambda lp: lp.fc.set_position_target(lp.t_us, hold, yaw_rad=math.pi / 2)
    )
    b = loop.run(3.0).arrays()
    yaw = _euler(b["q"])[:, 2]
    assert yaw[-1] == pytest.approx(math.pi / 2, abs=0.02)
    assert np.linalg.norm(b["pos"][-1] - np.array(hold)) < 0.05
    # yaw rate only: 0.5 rad/s
    loop.on_tick = _stream(
        20_000,
        lambda lp: lp.fc.set_position_target(lp.t_us, hold, yaw_rate_rad_s=0.5),
    )
    c = loop.run(1.0).arrays()
    assert c["omega"][-300:, 2].mean() == pytest.approx(0.5, abs=0.05)


@pytest.mark.parametrize("mode", [FlightMode.ALT_HOLD, FlightMode.STABILIZE, FlightMode.BRAKE])
def test_holding_modes_stay_level(mode):
    cfg = FcConfig(hover=HoverThrustConfig(initial=0.45))  # no hover-learning transient
    loop = IdealLoop("small_1kg", cfg, start_pos_ned_m=START)
    loop.run(3.0, log=False)
    entry = np.array(loop.truth.pos_ned_m)
    assert loop.fc.set_mode(mode)
    a = loop.run(2.0).arrays()
    eul = np.degrees(_euler(a["q"]))
    assert np.abs(eul[:, :2]).max() < 1.0
    dz = abs(a["pos"][-1, 2] - entry[2])
    if mode == FlightMode.STABILIZE:  # no altitude loop: drifts with the hover-thrust error
        assert dz < 1.0
    else:  # altitude (and for BRAKE position) held where entered
        assert dz < 0.01
        if mode == FlightMode.BRAKE:
            assert np.linalg.norm(a["pos"][-1] - entry) < 0.01


def test_update_cost_per_tick():
    """Mean CPU time (this process's, not wall: robust to a loaded machine) per update()."""
    import time

    loop = IdealLoop("small_1kg", start_pos_ned_m=START)
    loop.run(1.0, log=False)
    assert loop.fc.start_trajectory(make_trajectory("figure_eight", START), loop.t_us)
    fc = loop.fc
    update = fc.update
    total = [0.0, 0]

    def timed(*args):
        t0 = time.process_time()
        out = update(*args)
        total[0] += time.process_time() - t0
        total[1] += 1
        return out

    fc.update = timed  # type: ignore[method-assign]
    loop.run(3.0, log=False)
    us = total[0] / total[1] * 1e6
    print(f"\nFlightController.update(): {us:.1f} us per call (AUTO figure-eight, CPython)")
    assert us < 150.0  # generous: the target is < 40 us; CI machines vary
