"""Unit tests of the emulated flight controller (no physics): conventions, rules, safety."""

from __future__ import annotations

import math
import random

import pytest

from dynest.companion.errors import ConfigError
from dynest.tools.sim.fc.attitude_control import AttitudeController, RateController
from dynest.tools.sim.fc.config import (
    AttitudeControlConfig,
    FcConfig,
    HoverThrustConfig,
    PositionControlConfig,
    RateControlConfig,
    VehicleHint,
    gain_scales,
)
from dynest.tools.sim.fc.controller import FlightController
from dynest.tools.sim.fc.mixer import LIMIT_RP, LIMIT_UP, LIMIT_YAW, mix_desaturate
from dynest.tools.sim.fc.modes import Ack, FlightMode
from dynest.tools.sim.fc.position_estimator import PositionEstimator
from dynest.tools.sim.quat import (
    quat_from_body_z_yaw,
    quat_from_euler,
    quat_mul,
    quat_to_euler,
    quat_to_rot,
    rot_to_quat,
    rotate_body_to_ned,
)
from dynest.tools.sim.samples import AttitudeEstimate, ImuSample, MocapSample
from dynest.tools.sim.vehicle import layout

G = 9.80665
NAN = float("nan")
LEVEL = (1.0, 0.0, 0.0, 0.0)
TICK = 1000


# ----------------------------------------------------------------------------- helpers
class Bench:
    """Feeds a FlightController synthetic, consistent measurements of a static vehicle."""

    def __init__(self, config: FcConfig | None = None, pos=(0.0, 0.0, -1.0), q=LEVEL):
        self.fc = FlightController(config or FcConfig())
        self.t = 0
        self.pos = pos
        self.q = q
        self.omega = (0.0, 0.0, 0.0)

    def tick(self, n: int = 1, mocap_every: int = 10):
        out = None
        for _ in range(n):
            r = quat_to_rot(self.q)
            # specific force of a vehicle at rest: -g up, expressed in body
            f = (-G * r[6], -G * r[7], -G * r[8])
            imu = ImuSample(self.t, f, self.omega)
            att = AttitudeEstimate(self.t, self.q, self.omega)
            mocap = None
            if (self.t // TICK) % mocap_every == 0:
                mocap = MocapSample(self.t, self.t, self.pos, self.q)
            out = self.fc.update(self.t, imu, att, mocap)
            self.t += TICK
        return out

    def armed_in(self, mode: FlightMode) -> Bench:
        self.tick(5)
        assert self.fc.arm()
        assert self.fc.set_mode(mode)
        self.tick()
        return self


# ----------------------------------------------------------------------------- config
def test_config_defaults_and_validation():
    cfg = FcConfig()
    assert cfg.setpoint_timeout_s == 0.5
    assert cfg.external_timeout_s == 0.3
    assert cfg.position.max_tilt_deg == 35.0
    assert cfg.hover.initial == 0.5
    with pytest.raises(ValueError, match="spin_min"):
        FcConfig(spin_min=0.5, spin_max=0.4)
    with pytest.raises(ValueError, match="position_source"):
        FcConfig(position_source="gps")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="max_tilt_deg"):
        PositionControlConfig(max_tilt_deg=80.0)
    with pytest.raises(ValueError, match="hover thrust initial"):
        HoverThrustConfig(initial=0.95)
    with pytest.raises(ValueError, match="max_rate_deg_s"):
        AttitudeControlConfig(max_rate_deg_s=(0.0, 100.0, 100.0))
    with pytest.raises(ValueError, match="max_torque_cmd"):
        RateControlConfig(max_torque_cmd=2.0)


def test_config_from_yaml_mapping():
    cfg = FcConfig.from_mapping(
        {
            "position_source": "external",
            "setpoint_timeout_s": 1,
            "hover": {"initial": 0.4},
            "rate": {"roll": {"p": 0.1}, "reference_authority_rad_s2": [600, 600, 40]},
            "attitude": {"p": [5, 5, 2]},
        }
    )
    assert cfg.position_source == "external"
    assert cfg.setpoint_timeout_s == 1.0 and isinstance(cfg.setpoint_timeout_s, float)
    assert cfg.hover.initial == 0.4
    assert cfg.rate.roll.p == 0.1 and cfg.rate.pitch.p == FcConfig().rate.pitch.p
    assert cfg.attitude.p == (5.0, 5.0, 2.0)
    with pytest.raises(ConfigError, match="sim.fc"):
        FcConfig.from_mapping({"no_such_key": 1})
    with pytest.raises(ConfigError, match="setpoint_timeout_s"):
        FcConfig.from_mapping({"setpoint_timeout_s": -1.0})


def test_gain_scaling_from_hint():
    cfg = FcConfig()
    assert gain_scales(cfg, None).torque == (1.0, 1.0, 1.0)
    ref = cfg.rate.reference_authority_rad_s2
    hint = VehicleHint(ref[0] / 2, ref[1] / 2, ref[2], motor_time_constant_s=0.12)
    sc = gain_scales(cfg, hint)
    assert sc.torque == pytest.approx((2.0, 2.0, 1.0))
    assert sc.bandwidth == pytest.approx(0.5)  # sqrt(0.03 / 0.12)
    assert gain_scales(FcConfig(scale_gains_with_hint=False), hint).bandwidth == 1.0
    fast = VehicleHint(ref[0], ref[1], ref[2], motor_time_constant_s=0.01)
    assert gain_scales(cfg, fast).bandwidth == 1.0  # never more aggressive than tuned


# ----------------------------------------------------------------------------- mixer
def test_mixer_matches_layout_without_saturation():
    m = mix_desaturate(0.5, 0.02, -0.03, 0.01, 0.05, 1.0)
    assert m[4] == 0
    assert m[:4] == pytest.approx(layout.mix(0.5, 0.02, -0.03, 0.01), abs=1e-12)
    assert layout.unmix(m[:4]) == pytest.approx((0.5, 0.02, -0.03, 0.01))


def test_mixer_roll_pitch_priority_over_yaw_and_thrust_headroom():
    # yaw demand that does not fit next to roll: yaw cut, roll kept exactly
    m = mix_desaturate(0.5, 0.3, 0.0, 0.4, 0.05, 1.0)
    t, r, p, y = layout.unmix(m[:4])
    assert m[4] & LIMIT_YAW and not m[4] & LIMIT_RP
    assert r == pytest.approx(0.3) and p == pytest.approx(0.0)
    assert 0.0 <= y < 0.4
    assert max(m[:4]) <= 1.0 + 1e-12 and min(m[:4]) >= 0.05 - 1e-12
    # thrust near the top: collective lowered so roll still fits
    m = mix_desaturate(0.98, 0.1, 0.0, 0.0, 0.05, 1.0)
    t, r, p, y = layout.unmix(m[:4])
    assert m[4] & LIMIT_UP and r == pytest.approx(0.1) and t == pytest.approx(0.9)
    # roll + pitch too large for the span: scaled together, ratio kept
    m = mix_desaturate(0.5, 0.6, 0.3, 0.2, 0.05, 1.0)
    t, r, p, y = layout.unmix(m[:4])
    assert m[4] & LIMIT_RP and m[4] & LIMIT_YAW
    assert r / p == pytest.approx(2.0) and 2.0 * (abs(r) + abs(p)) == pytest.approx(0.95)
    assert 0.0 <= y < 0.2  # only the headroom the scaled roll/pitch leave
    assert max(m[:4]) == pytest.approx(1.0) and min(m[:4]) == pytest.approx(0.05)


def test_mixer_outputs_always_in_range():
    rng = random.Random(7)
    for _ in range(2000):
        args = (rng.uniform(-0.5, 1.5), *(rng.uniform(-1.5, 1.5) for _ in range(3)))
        m = mix_desaturate(*args, 0.05, 1.0)
        assert all(0.05 <= v <= 1.0 for v in m[:4]), (args, m)


def test_mixer_sign_conventions():
    # positive u_roll raises the left motors (2 rear-left, 3 front-left): rolls right
    m = mix_desaturate(0.5, 0.1, 0.0, 0.0, 0.0, 1.0)
    assert m[1] > m[0] and m[2] > m[3]
    # positive u_pitch raises the front motors (1, 3): nose up
    m = mix_desaturate(0.5, 0.0, 0.1, 0.0, 0.0, 1.0)
    assert m[0] > m[1] and m[2] > m[3]
    # positive u_yaw speeds up the CCW rotors (1, 2): reaction yaws the nose right
    m = mix_desaturate(0.5, 0.0, 0.0, 0.1, 0.0, 1.0)
    assert m[0] > m[2] and m[1] > m[3]


# ----------------------------------------------------------------------------- conventions
def test_quaternion_helpers_round_trip():
    q = quat_from_euler(0.3, -0.2, 1.0)
    assert quat_to_euler(q) == pytest.approx((0.3, -0.2, 1.0))
    assert rot_to_quat(*quat_to_rot(q)) == pytest.approx(q)
    # body x of a 90 deg yaw points east
    assert rotate_body_to_ned(quat_from_euler(0, 0, math.pi / 2), (1, 0, 0)) == pytest.approx(
        (0, 1, 0), abs=1e-12
    )
    # attitude from body z and yaw: level, heading 0.7
    assert quat_from_body_z_yaw(0, 0, 1, 0.7) == pytest.approx(quat_from_euler(0, 0, 0.7))
    # tilted thrust towards north (body z leaning back) = nose down (negative pitch)
    q = quat_from_body_z_yaw(-math.sin(0.2), 0.0, math.cos(0.2), 0.0)
    assert quat_to_euler(q) == pytest.approx((0.0, -0.2, 0.0), abs=1e-12)
    assert quat_mul(q, (q[0], -q[1], -q[2], -q[3])) == pytest.approx(LEVEL)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_attitude_error_sign(axis):
    att = AttitudeController(AttitudeControlConfig())
    angles = [0.0, 0.0, 0.0]
    angles[axis] = math.radians(10.0)
    sp = quat_from_euler(*angles)
    rates = att.update(*LEVEL, *sp, 0.0, 0.0, 0.0)
    assert rates[axis] > 0.0
    assert all(abs(rates[i]) < 1e-12 for i in range(3) if i != axis)
    # shortest way: the same target with a negated quaternion gives the same rates
    neg = tuple(-c for c in sp)
    assert att.update(*LEVEL, *neg, 0.0, 0.0, 0.0) == pytest.approx(rates)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_rate_error_sign(axis):
    rc = RateController(RateControlConfig())
    sp = [0.0, 0.0, 0.0]
    sp[axis] = 1.0
    u = rc.update(0.001, *sp, 0.0, 0.0, 0.0, 0)
    assert u[axis] > 0.0
    assert all(u[i] == 0.0 for i in range(3) if i != axis)


def test_guided_positive_roll_rate_gives_positive_u_roll():
    b = Bench().armed_in(FlightMode.GUIDED)
    assert b.fc.set_attitude_target(b.t, None, (0.5, None, None), 0.5)
    m = b.tick(3)
    t, r, p, y = layout.unmix(m)
    assert r > 0.0 and abs(p) < 1e-9 and abs(y) < 1e-9
    assert t == pytest.approx(0.5)
    # a positive pitch rate: nose up
    assert b.fc.set_attitude_target(b.t, None, (None, 0.5, None), 0.5)
    t, r, p, y = layout.unmix(b.tick(3))
    assert p > 0.0


# ----------------------------------------------------------------------------- arming, modes
def test_flight_mode_numbers_match_pymavlink():
    from pymavlink import mavutil

    for mode in FlightMode:
        assert mavutil.mode_mapping_acm[int(mode)] == mode.name
    assert FlightMode.parse("guided") is FlightMode.GUIDED
    assert FlightMode.parse(17) is FlightMode.BRAKE
    with pytest.raises(ValueError):
        FlightMode.parse(99)


def test_arming_rules_and_outputs():
    b = Bench()
    ok, reason = b.fc.arm()
    assert not ok and "attitude" in reason
    assert b.tick(3) == (0.0, 0.0, 0.0, 0.0)  # disarmed: all zero
    assert b.fc.arm() == (True, "")
    m = b.tick()
    assert all(v >= FcConfig().spin_min for v in m)
    assert b.fc.status.flying
    ok, reason = b.fc.disarm()
    assert not ok and "flying" in reason  # in-air disarm needs force
    assert b.fc.disarm(force=True)
    assert b.tick() == (0.0, 0.0, 0.0, 0.0)


def test_arming_refused_when_leaning_and_without_position():
    b = Bench(q=quat_from_euler(math.radians(40), 0, 0))
    b.tick(3)
    ok, reason = b.fc.arm()
    assert not ok and "leaning" in reason
    assert b.fc.arm(force=True)
    b3 = FlightController()
    att = AttitudeEstimate(0, LEVEL, (0.0, 0.0, 0.0))
    b3.update(0, ImuSample(0, (0.0, 0.0, -G), (0.0, 0.0, 0.0)), att, None)
    ok, reason = b3.arm()
    assert not ok and "position" in reason  # LOITER needs a position estimate
    assert not b3.set_mode(FlightMode.GUIDED)
    assert b3.set_mode(FlightMode.STABILIZE)
    assert b3.arm()


def test_mode_rules():
    b = Bench().armed_in(FlightMode.LOITER)
    assert b.fc.mode is FlightMode.LOITER
    ack = b.fc.set_position_target(b.t, (1.0, 0.0, -1.0))
    assert isinstance(ack, Ack) and not ack and "GUIDED" in ack.reason
    assert not b.fc.set_attitude_target(b.t, LEVEL, None, 0.5)
    assert not b.fc.set_actuator_controls(b.t, (0.0, NAN, NAN, NAN))
    ok, reason = b.fc.set_mode(FlightMode.AUTO)
    assert not ok and "trajectory" in reason
    assert not b.fc.set_mode("ACRO")
    for mode in (FlightMode.BRAKE, FlightMode.ALT_HOLD, FlightMode.STABILIZE, 4, "LOITER"):
        assert b.fc.set_mode(mode)
    assert b.fc.mode is FlightMode.LOITER
    assert b.fc.set_mode(FlightMode.GUIDED)
    assert b.fc.set_position_target(b.t, (1.0, 0.0, -1.0))
    assert b.fc.targets.pos_ned_m == (1.0, 0.0, -1.0)


def test_auto_runs_trajectory_then_loiters():
    from dynest.tools.sim.fc.trajectories import make_trajectory

    b = Bench().armed_in(FlightMode.LOITER)
    traj = make_trajectory("ramp_z", (0.0, 0.0, -1.0))
    assert b.fc.start_trajectory(traj, b.t)
    assert b.fc.mode is FlightMode.AUTO
    b.tick(int(traj.duration_s * 1000) - 10)
    assert b.fc.mode is FlightMode.AUTO
    assert b.fc.targets.pos_ned_m == pytest.approx((0.0, 0.0, -2.0))
    b.tick(20)
    assert b.fc.mode is FlightMode.LOITER
    assert b.fc.targets.pos_ned_m == pytest.approx((0.0, 0.0, -2.0))  # holds the end
    assert any("trajectory complete" in s.text for s in b.fc.pop_status_texts())


# ----------------------------------------------------------------------------- timeout
def test_guided_timeout_reverts_to_loiter_after_half_a_second_not_before():
    b = Bench().armed_in(FlightMode.GUIDED)
    b.tick(100)
    assert b.fc.mode is FlightMode.GUIDED  # no stream yet: GUIDED just holds
    t0 = b.t
    assert b.fc.set_position_target(t0, (0.5, 0.0, -1.0))
    b.fc.pop_status_texts()
    while b.t <= t0 + 500_000:  # updates up to exactly 0.5 s after the last setpoint
        b.tick()
    assert b.fc.mode is FlightMode.GUIDED
    b.tick()  # 0.501 s
    assert b.fc.mode is FlightMode.LOITER
    texts = b.fc.pop_status_texts()
    assert any("timeout" in s.text for s in texts)
    assert "timeout" in b.fc.status.last_reason
    # LOITER holds where the vehicle is (the estimate), not the old setpoint
    assert b.fc.targets.pos_ned_m == pytest.approx((0.0, 0.0, -1.0), abs=1e-3)


def test_setpoint_stream_keeps_guided():
    b = Bench().armed_in(FlightMode.GUIDED)
    for _ in range(30):  # 3 s of 10 Hz attitude setpoints
        assert b.fc.set_attitude_target(b.t, LEVEL, None, None)
        b.tick(100)
    assert b.fc.mode is FlightMode.GUIDED and b.fc.status.guided_submode == "attitude"


# ----------------------------------------------------------------------------- safety
@pytest.mark.parametrize(
    "call",
    [
        lambda fc, t: fc.set_position_target(t, (NAN, 0.0, -1.0)),
        lambda fc, t: fc.set_position_target(t, None, (0.0, math.inf, 0.0)),
        lambda fc, t: fc.set_position_target(t, None, None, (0.0, 0.0, NAN)),
        lambda fc, t: fc.set_position_target(t, (0.0, 0.0, -1.0), yaw_rad=NAN),
        lambda fc, t: fc.set_position_target(t, (0.0, 0.0), None),
        lambda fc, t: fc.set_attitude_target(t, (NAN, 0.0, 0.0, 0.0), None, 0.5),
        lambda fc, t: fc.set_attitude_target(t, (0.0, 0.0, 0.0, 0.0), None, 0.5),
        lambda fc, t: fc.set_attitude_target(t, None, (0.0, math.inf, None), 0.5),
        lambda fc, t: fc.set_attitude_target(t, LEVEL, None, NAN),
        lambda fc, t: fc.set_attitude_target(t, LEVEL, None, 1.5),
        lambda fc, t: fc.set_actuator_controls(t, (math.inf, NAN, NAN, NAN)),
        lambda fc, t: fc.set_actuator_controls(t, (0.0, 0.0, 0.0, 1.2)),
        lambda fc, t: fc.set_actuator_controls(t, (0.0, 0.0)),
        lambda fc, t: fc.set_external_position(t, (NAN, 0.0, 0.0)),
    ],
)
def test_non_finite_setpoints_rejected(call):
    b = Bench().armed_in(FlightMode.GUIDED)
    before = b.fc.targets
    ok, reason = call(b.fc, b.t)
    assert not ok and reason.startswith("rejected")
    assert b.fc.targets == before
    m = b.tick(5)
    assert all(math.isfinite(v) for v in m)


def test_nan_measurements_never_reach_the_motors():
    b = Bench().armed_in(FlightMode.LOITER)
    fc = b.fc
    bad_imu = ImuSample(b.t, (NAN, 0.0, -G), (NAN, 0.0, 0.0))
    bad_att = AttitudeEstimate(b.t, (NAN, NAN, NAN, NAN), (0.0, NAN, 0.0))
    for k in range(5):
        m = fc.update(b.t + k * TICK, bad_imu, bad_att, None)
        assert all(math.isfinite(v) and 0.0 <= v <= 1.0 for v in m)
    texts = [s.text for s in fc.pop_status_texts()]
    assert texts.count("FC: invalid attitude estimate") == 1
    b.t += 5 * TICK
    m = b.tick(5)  # recovers with good data
    assert all(math.isfinite(v) for v in m)
    assert fc.position_estimate[0] == pytest.approx((0.0, 0.0, -1.0), abs=1e-3)


# ----------------------------------------------------------------------------- actuator overrides
def _pair():
    a = Bench().armed_in(FlightMode.GUIDED)
    b = Bench().armed_in(FlightMode.GUIDED)
    for bench in (a, b):  # same non-trivial controller state in both
        bench.fc.set_position_target(bench.t, (0.3, -0.2, -1.2), yaw_rad=0.2)
        bench.tick(20)
    return a, b


def test_actuator_override_roll_only_keeps_other_axes():
    a, b = _pair()
    assert a.fc.set_actuator_controls(a.t, (0.05, NAN, NAN, NAN))
    assert b.fc.set_position_target(b.t, (0.3, -0.2, -1.2), yaw_rad=0.2)  # same refresh
    ma, mb = a.tick(), b.tick()
    ta, ra, pa, ya = layout.unmix(ma)
    tb, rb, pb, yb = layout.unmix(mb)
    assert ra == pytest.approx(0.05)
    assert rb != pytest.approx(0.05)
    assert (ta, pa, ya) == pytest.approx((tb, pb, yb), abs=1e-12)  # NaN = controller's
    assert a.fc.status.actuator_override == (True, False, False, False)


def test_actuator_override_thrust_and_all_axes():
    b = Bench().armed_in(FlightMode.GUIDED)
    assert b.fc.set_actuator_controls(b.t, (NAN, NAN, NAN, 0.3))
    t, *_ = layout.unmix(b.tick())
    assert t == pytest.approx(0.3)
    assert b.fc.set_actuator_controls(b.t, (0.01, -0.02, 0.03, 0.4))
    assert layout.unmix(b.tick()) == pytest.approx((0.4, 0.01, -0.02, 0.03))
    # all NaN: the controller again
    assert b.fc.set_actuator_controls(b.t, (NAN, NAN, NAN, NAN))
    assert b.fc.status.actuator_override == (False, False, False, False)


def test_actuator_override_expires_with_the_stream():
    b = Bench().armed_in(FlightMode.GUIDED)
    assert b.fc.set_actuator_controls(b.t, (0.02, NAN, NAN, NAN))
    for _ in range(10):  # position setpoints keep GUIDED alive, override not refreshed
        b.fc.set_position_target(b.t, (0.0, 0.0, -1.0))
        b.tick(100)
    assert b.fc.mode is FlightMode.GUIDED
    assert b.fc.status.actuator_override == (False, False, False, False)
    assert any("override" in s.text for s in b.fc.pop_status_texts())


# ----------------------------------------------------------------------------- position source
def test_external_position_source_and_fallback():
    b = Bench(FcConfig(position_source="external"))
    b.tick(5)
    assert not b.fc.position_source_healthy
    ext = (0.2, 0.1, -1.0)  # the companion's estimate, offset from mocap
    for _ in range(100):  # 1 s at 50 Hz
        b.fc.set_external_position(b.t, ext, (0.0, 0.0, 0.0))
        b.tick(20)
    st = b.fc.status
    assert st.position_source_healthy and st.position_source_active == "external"
    assert b.fc.position_estimate[0] == pytest.approx(ext, abs=0.01)
    b.fc.pop_status_texts()
    t_last = b.t - 20 * TICK
    while b.t <= t_last + 300_000:
        b.tick()
    assert b.fc.position_source_healthy  # exactly 0.3 s: still fresh
    b.tick(2)
    st = b.fc.status
    assert not st.position_source_healthy and st.position_source_active == "mocap"
    b.tick(2000)  # falls back to mocap: converges to the mocap position
    assert b.fc.position_estimate[0] == pytest.approx((0.0, 0.0, -1.0), abs=0.01)
    lost = [s for s in b.fc.pop_status_texts() if "lost" in s.text]
    assert len(lost) == 1  # once


# ----------------------------------------------------------------------------- estimator
def test_position_estimator_handles_latency_and_bias():
    est = PositionEstimator()
    v = 1.0  # constant north velocity, accelerometer with a 0.3 m/s^2 bias
    r = quat_to_rot(LEVEL)
    latency = 30  # ticks
    for k in range(6000):
        t = k * TICK
        est.predict(t, 0.001, r, 0.3, 0.0, -G)
        if k % 10 == 0 and k >= latency:
            tm = t - latency * TICK
            est.fuse_position(t, tm, (v * tm * 1e-6, 0.0, -1.0), 0.005)
    true_now = v * 5999 * 1e-3
    assert est.px == pytest.approx(true_now, abs=0.01)  # the current, not the delayed
    assert est.vx == pytest.approx(v, abs=0.02)
    assert 0.2 < est.bias_ned_m_s2[0] < 0.35  # learning the bias (slowly, as it should)
    assert est.pz == pytest.approx(-1.0, abs=0.005)
