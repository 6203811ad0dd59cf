"""World: start state, tick order, actuator delay, ground plane, determinism; SimConfig."""

from __future__ import annotations

import dataclasses
import math

import pytest

from dynest.companion.config import ConfigError, from_mapping, to_mapping
from dynest.tools.sim.config import SimConfig, load_sim_config
from dynest.tools.sim.world import World, relay_altitude_delay_s, sim_lumped_parameters


def _cfg(**kw) -> SimConfig:
    return dataclasses.replace(SimConfig(seed=5), **kw)


def test_starts_hovering_armed_in_loiter():
    w = World(_cfg())
    assert w.armed and w.mode == 5 and w.boot_messages == []
    assert w.truth.pos_ned_m == pytest.approx((0.0, 0.0, -1.5))
    assert not w.on_ground
    for _ in range(1000):
        w.step()
    assert w.t_us == 1_000_000
    assert w.truth.pos_ned_m[2] == pytest.approx(-1.5, abs=0.3)
    assert all(1200 < p < 1800 for p in w.motor_pwm_us)
    assert w.position_estimate is not None
    # FC attitude estimate, not truth, but close to it
    qa, qt = w.attitude.q_ned_from_body, w.truth.q_ned_from_body
    dot = abs(sum(a * b for a, b in zip(qa, qt, strict=True)))
    assert qa != qt and 2 * math.degrees(math.acos(min(1.0, dot))) < 2.0
    assert w.lumped.roll.tau_s == pytest.approx(0.002 + 0.001 + 0.0005)
    assert w.lumped.altitude.tau_s == pytest.approx(0.002 + 0.0005)
    assert w.lumped.y.tau_s == pytest.approx(0.004)


@pytest.mark.parametrize("mocap_latency_s", [0.0, 0.004, 0.03])
def test_true_altitude_delay_holds_no_motion_capture_latency(mocap_latency_s):
    """Regression (issue 13, item 4): the true altitude tau counted the motion-capture
    latency, which the filters compensate as measurement latency (fixes fused at their
    measurement time), so it was counted twice (the default thrust input delay is the
    model's altitude tau). Given worlds differing only in the mocap latency, then the true
    altitude tau is the plant's (actuator delay + zero-order hold) in all of them, and the
    delay a relay on the delivered height sees is that plus the latency."""
    cfg = _cfg(mocap=dataclasses.replace(SimConfig().mocap, latency_s=mocap_latency_s))
    lumped, note = sim_lumped_parameters(cfg)
    assert lumped.altitude.tau_s == pytest.approx(0.002 + 0.0005)
    assert relay_altitude_delay_s(cfg) == pytest.approx(0.002 + 0.0005 + mocap_latency_s)
    assert lumped.y.tau_s == pytest.approx(mocap_latency_s)  # the lateral relay's view
    assert "altitude without the motion-capture latency" in note


def test_auto_start_flies_the_trajectory():
    cfg = _cfg()
    cfg = dataclasses.replace(cfg, trajectory=dataclasses.replace(cfg.trajectory,
                                                                  name="ramp_z"))
    assert cfg.trajectory.fly_auto
    w = World(cfg)
    assert w.mode == 3
    for _ in range(4000):  # 1 s hold + 2 s at 0.5 m/s up + 1 s
        w.step()
    assert w.truth.pos_ned_m[2] == pytest.approx(-1.5 - 1.0, abs=0.25)


def test_actuator_delay_ring_buffer():
    w = World(_cfg())
    assert w.actuator_delay_ticks == 2
    outs, applied = [], []
    for _ in range(20):
        w.step()
        outs.append(w.motor_command)
        applied.append(w.truth.motor_command)
    # the ESCs act on the FC output of two ticks earlier
    for k in range(2, 20):
        assert applied[k] == pytest.approx(outs[k - 2])


def test_ground_plane_and_rest():
    w = World(_cfg())
    assert w.disarm(force=True)
    for _ in range(2000):
        w.step()
    assert w.on_ground
    assert w.truth.pos_ned_m[2] == 0.0 and w.truth.vel_ned_m_s == (0.0, 0.0, 0.0)
    assert w.truth.specific_force_frd_m_s2[2] == pytest.approx(-9.80665)
    assert w.imu.accel_frd_m_s2[2] == pytest.approx(-9.81, abs=0.3)
    assert w.motor_pwm_us == (1000, 1000, 1000, 1000)
    # a start on the ground: disarmed, resting
    cfg = _cfg()
    w2 = World(dataclasses.replace(cfg, trajectory=dataclasses.replace(
        cfg.trajectory, start_pos_ned_m=(0.0, 0.0, 0.0))))
    assert not w2.armed and w2.on_ground
    for _ in range(100):
        w2.step()
    assert w2.truth.pos_ned_m == (0.0, 0.0, 0.0)


def test_world_is_deterministic():
    def run(seed):
        w = World(_cfg(seed=seed))
        out = []
        for _ in range(300):
            w.step()
            out.append((w.imu.accel_frd_m_s2, w.truth.pos_ned_m, w.motor_command))
        return out

    assert run(2) == run(2)
    assert run(2) != run(3)


def test_sim_config_defaults_round_trip_and_errors(tmp_path):
    cfg = SimConfig()
    assert from_mapping(SimConfig, to_mapping(cfg), "sim") == cfg
    assert cfg.tick_us == 1000 and cfg.mavlink.peer == "127.0.0.1:14550"
    assert cfg.mavlink.mocap_component_id == 158
    p = tmp_path / "config.yaml"
    p.write_text(
        "service: {anything: 1}\n"  # the product's section: not checked here
        "sim:\n  seed: 9\n  time_scale: 4\n  vehicle: {preset: heavy_4kg}\n"
        "  mavlink: {peer: '127.0.0.1:14551', streams: {attitude_quaternion_hz: 100}}\n"
        "  trajectory: {name: figure_eight}\n"
    )
    c = load_sim_config(p)
    assert c.seed == 9 and c.time_scale == 4.0 and c.vehicle.preset == "heavy_4kg"
    assert c.mavlink.streams.attitude_quaternion_hz == 100.0
    assert c.trajectory.fly_auto
    for bad, where in (
        ("sim: {physics_rate_hz: 333}", "physics_rate_hz"),
        ("sim: {time_scale: -1}", "time_scale"),
        ("sim: {mavlink: {peer: nonsense}}", "peer"),
        ("sim: {mavlink: {mocap_component_id: 1}}", "mocap_component_id"),
        ("sim: {mavlink: {streams: {highres_imu_hz: -5}}}", "highres_imu_hz"),
        ("sim: {trajectory: {name: loop}}", "trajectory.name"),
        ("sim: {bogus: 1}", "bogus"),
        ("sim: {imu: {rate_hz: 2000}}", "imu.rate_hz"),
    ):
        p.write_text(bad)
        with pytest.raises(ConfigError, match=where.split(".")[-1]):
            load_sim_config(p)
    p.write_text("service: 1\nfilters: {anything: 1}\n")  # registered, not read here
    assert load_sim_config(p) == SimConfig()
    p.write_text("simm: {seed: 9}\n")  # a misspelt section never falls back to defaults
    with pytest.raises(ConfigError, match=r"unknown top-level section 'simm' \(did you mean "
                                          r"'sim'\?\)"):
        load_sim_config(p)
