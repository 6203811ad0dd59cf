"""The in-flight MRFT experiment (identification/experiment.py) and its simulator driver."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from dynest.companion.errors import ConfigError, InputError
from dynest.companion.samples import AttitudeSample, CommandSample, ImuSample, PositionSample
from dynest.identification.cycles import detect_steady_cycle
from dynest.identification.experiment import (
    ActuatorSetpoint,
    AttitudeSetpoint,
    ExperimentConfig,
    Hold,
    MrftExperiment,
    Phase,
    Release,
    SafetyEnvelope,
    euler_from_quat,
    quat_from_euler,
)
from dynest.identification.identify import default_classifier, identify_loop
from dynest.identification.processes import DiscreteBatch, SoiptdBatch
from dynest.identification.relay import MrftConfig

ROLL = (146.18, 0.03, 0.25, 0.0035)  # small_1kg's true roll loop (K, T_prop, T_drag, tau)


def _relay(h: float = 0.05) -> MrftConfig:
    clf = default_classifier()
    return dataclasses.replace(clf.relay, beta=clf.beta, h=h, peak_noise_band=0.0)


def _config(loop: str = "roll", h: float = 0.05, **kw) -> ExperimentConfig:
    clf = default_classifier()
    kw.setdefault("trim", 0.0 if loop != "altitude" else 0.5)
    return ExperimentConfig.for_loop(loop, _relay(h), rate_hz=clf.sample_rate_hz,
                                     cycles=clf.feature_config,
                                     peak_band_fraction=clf.peak_band_fraction, **kw)


def _att(t_us: int, roll: float = 0.0, pitch: float = 0.0) -> AttitudeSample:
    return AttitudeSample(t_us, quat_from_euler(roll, pitch, 0.3))


def _to_excite(exp: MrftExperiment, t_us: int = 0, dt_us: int = 1000) -> int:
    """Level, quiet attitude samples until the relay starts; returns the next time."""
    while exp.phase == Phase.SETTLE:
        out = exp.step(_att(t_us))
        t_us += dt_us
        assert t_us < 2_000_000, "never left the settle phase"
    assert isinstance(out, ActuatorSetpoint)
    return t_us


def _run_linear(exp: MrftExperiment, process=ROLL, *, bias: float = 0.0, dt_us=None,
                t_max_s: float = 8.0):
    """The experiment in closed loop with a SOIPTD roll loop simulated at 1 kHz; samples
    every ``dt_us(k)`` us (default 1000). Returns the applied relay inputs."""
    sim = DiscreteBatch(SoiptdBatch.of(*process), 1e-3)
    t_us, applied, next_sample = 0, [], 0
    u, relay = 0.0, False
    for _ in range(int(t_max_s * 1000)):
        if t_us >= next_sample:
            out = exp.step(_att(t_us, float(sim.output()[0])))
            if isinstance(out, Release):
                break
            relay = isinstance(out, ActuatorSetpoint)
            u = out.roll - exp.trim if relay else 0.0
            applied.append(u)
            next_sample = t_us + (dt_us(len(applied)) if dt_us else 1000)
        # the input disturbance acts once the autopilot's roll loop is overridden
        sim.advance(u + (bias if relay else 0.0))
        t_us += 1000
    return np.array(applied)


# ---------------------------------------------------------------------------- helpers
def test_euler_round_trip():
    for rpy in [(0.1, -0.2, 0.3), (-0.5, 0.4, -2.0), (0.0, 0.0, 3.0)]:
        assert np.allclose(euler_from_quat(quat_from_euler(*rpy)), rpy, atol=1e-12)


def test_config_errors():
    with pytest.raises(ConfigError, match="loop"):
        ExperimentConfig(loop="yaw", relay=_relay())
    with pytest.raises(ConfigError, match="max_relay_amplitude"):
        _config(h=0.1, envelope=SafetyEnvelope(max_relay_amplitude=0.08))
    with pytest.raises(ConfigError, match="max_angle_rad"):
        SafetyEnvelope(max_angle_rad=float("nan"))
    exp = MrftExperiment(_config())
    with pytest.raises(InputError, match="unsupported sample"):
        exp.step("not a sample")
    with pytest.raises(InputError, match="nothing recorded"):
        exp.record()


# ---------------------------------------------------------------------------- envelope
def test_settle_holds_then_relay_starts_at_plus_h():
    exp = MrftExperiment(_config(h=0.05))
    assert isinstance(exp.step(_att(0)), Hold)
    assert isinstance(exp.step(ImuSample(0, (0.0, 0.0, -9.8), (0.0, 0.0, 0.0))), Hold)
    _to_excite(exp)
    sp = exp.setpoint
    assert sp.roll == pytest.approx(0.05) and math.isnan(sp.pitch) and math.isnan(sp.thrust)


def test_sample_beyond_envelope_aborts_and_releases_at_once():
    exp = MrftExperiment(_config(envelope=SafetyEnvelope(max_angle_rad=0.2)))
    t = _to_excite(exp)
    assert isinstance(exp.step(_att(t, roll=0.01)), ActuatorSetpoint)
    out = exp.step(_att(t + 1000, roll=0.01, pitch=0.25))  # tilt beyond 0.2 rad
    assert isinstance(out, Release) and "tilt" in out.reason
    assert out.safety  # an envelope breach ends the whole test, not just this loop
    assert exp.phase == Phase.ABORTED
    assert isinstance(exp.step(_att(t + 2000)), Release)  # stays released


def _settled_at_one_metre(exp: MrftExperiment) -> int:
    """Level attitude and a 250 Hz position at 1 m height until the relay starts; the next
    time (us)."""
    t = 0
    exp.step(PositionSample(t, (0.0, 0.0, -1.0)))
    while exp.phase == Phase.SETTLE:
        exp.step(_att(t))
        if t % 4000 == 0:
            exp.step(PositionSample(t, (0.0, 0.0, -1.0)))
        t += 1000
    return t


def test_position_envelopes_abort():
    for pos, word in (((0.0, 0.0, -1.0 - 0.6), "altitude"), ((2.0, 2.5, -1.0), "lateral")):
        exp = MrftExperiment(_config())
        t = _settled_at_one_metre(exp)
        out = exp.step(PositionSample(t, pos))
        assert isinstance(out, Release) and word in out.reason and out.safety


def test_a_drift_near_the_envelope_releases_the_loop_without_ending_the_test():
    exp = MrftExperiment(_config())  # envelope 3 m: released past 2 m, not a safety abort
    t = _settled_at_one_metre(exp)
    out = None
    for k in range(1, 1000):  # a gust carries it east at 4 m/s
        exp.step(_att(t))
        if t % 4000 == 0:
            out = exp.step(PositionSample(t, (0.0, 0.001 * k * 4, -1.0)))
            if isinstance(out, Release):
                break
        t += 1000
    assert isinstance(out, Release) and "drifted 2.0" in out.reason and not out.safety
    assert exp.phase == Phase.ABORTED
    with pytest.raises(ConfigError):
        _config(drift_release_fraction=1.0)


@pytest.mark.parametrize("bias", [-0.04, 0.04])
def test_setpoints_stay_inside_the_relay_envelope_under_large_bias(bias):
    # an input disturbance of 0.8 h: the bias compensation winds up against its limit
    # (0.07 - h here), and the injected command never leaves +/- max_relay_amplitude
    env = SafetyEnvelope(max_relay_amplitude=0.07)
    exp = MrftExperiment(_config(h=0.05, envelope=env))
    u = _run_linear(exp, bias=bias, t_max_s=6.0)
    assert u.size > 1000
    assert np.max(np.abs(u)) <= 0.07 + 1e-12
    # the compensation moved the levels out to the limit
    assert np.max(np.abs(u)) == pytest.approx(0.07)
    assert np.sign(np.mean(u)) == -np.sign(bias)
    assert np.ptp(u[-500:]) == pytest.approx(0.1)  # both relay levels, still 2 h apart
    # the recorded relay output: within every cycle one level per relay state, the clamped
    # compensation applied from the cycle's first sample on (not one tick later)
    rec = exp.record()
    up = np.nonzero((rec.sign[1:] > 0) & (rec.sign[:-1] < 0))[0] + 1
    assert up.size >= 3
    for a, b in zip(up[:-1], up[1:], strict=True):
        seg, sg = rec.u[a:b], rec.sign[a:b]
        assert np.ptp(seg[sg > 0]) < 1e-12 and np.ptp(seg[sg < 0]) < 1e-12
        assert np.max(np.abs(seg)) <= 0.07 + 1e-12


# ---------------------------------------------------------------------------- aborts
def test_operator_abort_releases():
    exp = MrftExperiment(_config())
    t = _to_excite(exp)
    out = exp.abort()
    assert isinstance(out, Release) and out.reason == "operator abort"
    assert not out.safety  # the caller decides what an operator's abort ends
    assert isinstance(exp.step(_att(t)), Release)


def test_mode_change_aborts():
    exp = MrftExperiment(_config())
    _to_excite(exp)
    assert isinstance(exp.report_mode(True, "GUIDED"), ActuatorSetpoint)
    out = exp.report_mode(False, "LOITER")
    assert isinstance(out, Release) and "mode change" in out.reason and "LOITER" in out.reason
    assert out.safety


@pytest.mark.parametrize("bad, word", [
    (lambda t: AttitudeSample(t, (float("nan"), 0.0, 0.0, 1.0)), "non-finite"),
    (lambda t: AttitudeSample(t - 5000, (1.0, 0.0, 0.0, 0.0)), "backwards"),
    (lambda t: AttitudeSample(t + 80_000, (1.0, 0.0, 0.0, 0.0)), "gap"),
    (lambda t: AttitudeSample(t, (2.0, 0.0, 0.0, 0.0)), "unit quaternion"),
])
def test_bad_samples_abort(bad, word):
    exp = MrftExperiment(_config())
    t = _to_excite(exp)
    out = exp.step(bad(t))
    assert isinstance(out, Release) and word in out.reason
    assert out.safety  # data that cannot be trusted
    assert exp.phase == Phase.ABORTED


def test_missing_position_stream_aborts_a_lateral_loop():
    exp = MrftExperiment(_config("y"))
    t = 0
    while exp.phase == Phase.SETTLE:  # position at 250 Hz, attitude at 1 kHz
        exp.step(_att(t))
        if t % 4000 == 0:
            exp.step(PositionSample(t, (0.0, 0.0, -1.0)))
        t += 1000
    assert isinstance(exp.setpoint, AttitudeSetpoint)
    for k in range(60):  # attitude keeps coming, position stops
        out = exp.step(_att(t + 1000 * k))
    assert isinstance(out, Release) and "position samples missing" in out.reason
    assert out.safety


def test_altitude_without_trim_or_commands_aborts_clearly():
    exp = MrftExperiment(_config("altitude", trim=None))
    t = 0
    while exp.active and t < 2_000_000:
        exp.step(_att(t))
        exp.step(PositionSample(t, (0.0, 0.0, -1.0)))
        t += 2000
    assert exp.phase == Phase.ABORTED and "hover collective" in exp.reason
    assert not exp.setpoint.safety  # this loop cannot run; the next one may


def test_trim_learned_from_commands_and_lateral_sign():
    # altitude: trim = mean autopilot collective over the quiet window
    exp = MrftExperiment(_config("altitude", h=0.08, trim=None))
    t = 0
    while exp.phase == Phase.SETTLE:
        exp.step(_att(t))
        exp.step(CommandSample(t, 0.47, 0.0, 0.0, 0.0))
        exp.step(PositionSample(t, (0.0, 0.0, -1.0)))
        t += 2000
    assert exp.trim == pytest.approx(0.47)
    assert exp.setpoint.thrust == pytest.approx(0.47 + 0.08)
    # x: K < 0, the relay's +h is a nose-down tilt (pitch = trim - h); y: roll = trim + h
    for loop, axis, sign in (("x", 1, -1), ("y", 0, 1)):
        exp = MrftExperiment(_config(loop, h=0.1, trim=None))
        t = 0
        while exp.phase == Phase.SETTLE:
            exp.step(_att(t, roll=0.02, pitch=0.05))
            if t % 4000 == 0:
                exp.step(PositionSample(t, (0.0, 0.0, -1.0)))
            t += 1000
        sp = exp.setpoint
        assert isinstance(sp, AttitudeSetpoint) and sp.thrust is None
        rpy = euler_from_quat(sp.q_ned_from_body)
        trim = (0.02, 0.05)[axis]
        assert exp.trim == pytest.approx(trim)
        assert rpy[axis] == pytest.approx(trim + sign * 0.1, abs=1e-9)
        assert rpy[2] == pytest.approx(0.3)  # heading held


def test_lateral_holds_the_other_axis():
    # y loop: x drifts north -> the injected pitch goes nose up (accelerates south), bounded
    exp = MrftExperiment(_config("y", h=0.1, off_axis_max_rad=0.05))
    t = 0
    while exp.phase == Phase.SETTLE:
        exp.step(_att(t))
        if t % 4000 == 0:
            exp.step(PositionSample(t, (0.0, 0.0, -1.0)))
        t += 1000
    pitches = []
    for k in range(1, 40):
        t += 4000
        exp.step(_att(t))
        sp = exp.step(PositionSample(t, (0.01 * k, 0.0, -1.0)))
        pitches.append(euler_from_quat(sp.q_ned_from_body)[1])
    assert pitches[-1] > 0.01 and max(pitches) <= 0.05 + 1e-9
    assert all(b >= a - 1e-9 for a, b in zip(pitches[5:], pitches[6:], strict=False))


# ---------------------------------------------------------------------------- completion
def test_completes_on_a_linear_loop_and_identifies_it():
    exp = MrftExperiment(_config(h=0.05))
    _run_linear(exp, bias=0.01)
    assert exp.phase == Phase.DONE, exp.reason
    assert isinstance(exp.setpoint, Release) and exp.setpoint.reason == ""
    rec = exp.record()
    assert rec.dt_s == pytest.approx(1e-3)
    assert rec.y.shape == rec.u.shape == rec.sign.shape
    y, u, sign = rec.window()
    st = detect_steady_cycle(y, sign, rec.dt_s, exp.config.cycles)
    assert st.cycles_to_steady >= exp.config.cycles.skip_cycles + 1
    assert rec.cycles >= st.cycles_to_steady + exp.config.cycles_after_steady
    assert rec.relay.peak_noise_band == pytest.approx(0.1 * st.amplitude, rel=0.2)
    out = identify_loop(y, u, rec.dt_s, rec.relay, sign=sign)
    k_true, _, t2_true, _ = ROLL
    # K / T_drag (the gain at the oscillation frequency) is what a class pins down
    assert out.model.K / out.model.T_drag_s == pytest.approx(k_true / t2_true, rel=0.25)


def test_a_steady_run_that_spans_the_record_time_ends_before_its_cycle_count():
    # the roll loop's cycles are ~0.1 s: 8 after the steady one span ~0.9 s; with 0.45 s
    # asked for, 4 (the minimum) suffice, and with 5 s the count decides
    by_count = MrftExperiment(_config(h=0.05, cycles_after_steady=8))
    by_time = MrftExperiment(_config(h=0.05, cycles_after_steady=8, record_after_steady_s=0.45,
                                     min_cycles_after_steady=3))
    long = MrftExperiment(_config(h=0.05, cycles_after_steady=8, record_after_steady_s=5.0,
                                  min_cycles_after_steady=3))
    n = {}
    for name, exp in (("count", by_count), ("time", by_time), ("long", long)):
        _run_linear(exp)
        assert exp.phase == Phase.DONE, exp.reason
        y, _, sign = exp.record().window()
        st = detect_steady_cycle(y, sign, 1e-3, exp.config.cycles)
        n[name] = exp.record().cycles - st.cycles_to_steady
        if name == "time":
            assert float(np.sum(st.periods_s[st.cycles_to_steady - 1:])) >= 0.45 - 0.12
    assert n["count"] == n["long"] >= 8
    assert 3 <= n["time"] < n["count"]
    with pytest.raises(ConfigError):
        _config(cycles_after_steady=2, min_cycles_after_steady=3, record_after_steady_s=1.0)
    with pytest.raises(ConfigError):
        _config(record_after_steady_s=float("nan"))


def test_the_relay_goes_on_to_its_minimum_excitation_once_steady():
    quick = MrftExperiment(_config(h=0.05))
    long = MrftExperiment(_config(h=0.05, min_excite_s=3.0))
    for exp in (quick, long):
        _run_linear(exp)
        assert exp.phase == Phase.DONE and exp.setpoint.reason == "", exp.reason
    rq, rl = quick.record(), long.record()
    assert rq.y.size * rq.dt_s < 3.0 <= rl.y.size * rl.dt_s < 3.0 + 0.3  # a cycle past it
    # the identification window is the steady run found first, not moved by later cycles
    yq, _, sq = rq.window()
    yl, _, sl = rl.window()
    assert np.array_equal(yl[:yq.size], yq) and yl.size > yq.size
    with pytest.raises(ConfigError):
        _config(min_excite_s=-1.0)


def test_non_uniform_samples_are_held_on_the_relay_grid():
    rng = np.random.default_rng(3)
    exp = MrftExperiment(_config(h=0.05))
    _run_linear(exp, dt_us=lambda k: int(rng.choice([1000, 2000, 3000])), t_max_s=8.0)
    assert exp.phase == Phase.DONE, exp.reason
    rec = exp.record()
    # one record entry per 1 ms grid tick, whatever the sample spacing (the last sample
    # may end the run before its remaining ticks)
    last_t = max(exp._last_t.values())
    assert 0 <= last_t - (rec.t_start_us + (rec.y.size - 1) * 1000) < 3000
    assert rec.y.size > 1000


# ---------------------------------------------------------------------------- simulator
def test_closed_loop_roll_on_the_simulated_vehicle():
    from dynest.identification.identify import default_classifier
    from dynest.tools.bench.identification_vehicle import _j_pairs, identify_record, run_loop

    # every FC tick (1 kHz): the classifier's training rate; at the link's 250 Hz the
    # identification needs the stream-rate-aware simulation (the bench's default now)
    run = run_loop("heavy_4kg", "roll", seed=1, h=0.1, attitude_hz=None, actuator_hz=None)
    assert run.phase == "done", run.abort_reason
    rec = run.record
    assert run.sim_seconds < 10.0
    assert rec.max_excursion["tilt_rad"] < 0.35
    out = identify_record(rec)
    true = run.world.lumped.roll
    # what a class pins down: the gain at the oscillation frequency (K / T_drag) and the
    # controller's performance (J); K and T_drag apart only as well as the class shape fits
    assert out.model.K / out.model.T_drag_s == pytest.approx(true.K / true.T_drag_s, rel=0.3)
    m = out.model
    ((j, j_norm),) = _j_pairs([((m.K, m.T_prop_s, m.T_drag_s, m.tau_s),
                                (true.K, true.T_prop_s, true.T_drag_s, true.tau_s))],
                              default_classifier().beta)
    assert j_norm < 1.2 and j < 1.2  # the honest J sees the gain and time scale too


# ---------------------------------------------------------------- injections (plan)
def test_injection_is_validated_per_loop():
    with pytest.raises(ConfigError, match="injection"):
        _config("x", injection="rate")
    with pytest.raises(ConfigError, match="injection"):
        _config("altitude", injection="rate")
    assert _config("roll").injection == "actuator"
    assert _config("x").injection == "attitude"


def test_rate_injection_commands_body_rates_with_zero_trim():
    exp = MrftExperiment(_config("pitch", h=0.3, injection="rate", trim=None))
    t = 0
    while exp.phase == Phase.SETTLE:
        out = exp.step(_att(t))
        t += 1000
    from dynest.identification.experiment import RateSetpoint

    assert isinstance(out, RateSetpoint)
    assert exp.trim == 0.0
    p, q, r = out.body_rates_frd_rad_s
    assert p == pytest.approx(0.0, abs=1e-9) and r == pytest.approx(0.0, abs=1e-9)
    assert q == pytest.approx(0.3)  # level at the start angles: nothing on the other axes
    assert out.thrust is None


def test_rate_injection_holds_the_other_tilt_and_the_heading():
    """A zero body rate holds no angle: through body-rate setpoints the pitch loop's relay
    leaves roll and yaw to a P on their angle error (the start's angles), so a gust's tilt
    is brought back instead of integrated."""
    from dynest.identification.experiment import RateSetpoint

    exp = MrftExperiment(_config("pitch", h=0.3, injection="rate", trim=None))
    t = 0
    while exp.phase == Phase.SETTLE:
        exp.step(_att(t))
        t += 1000
    kp = exp.config.off_axis_att_kp
    out = exp.step(AttitudeSample(t, quat_from_euler(0.05, 0.0, 0.3 + 0.02)))
    assert isinstance(out, RateSetpoint)
    p, q, r = out.body_rates_frd_rad_s
    assert p == pytest.approx(-kp * 0.05, rel=1e-6)  # rolled right: roll back left
    assert r == pytest.approx(-kp * 0.02, rel=1e-6)  # yawed: back to the start heading
    assert abs(q) == pytest.approx(0.3)  # the relay itself untouched


def test_thrust_injection_holds_attitude_and_takes_the_autopilots_thrust_as_trim():
    from dynest.companion.samples import TargetSample

    exp = MrftExperiment(_config("altitude", h=0.05, injection="thrust", trim=None))
    t = 0
    out = None
    while exp.phase == Phase.SETTLE and t < 2_000_000:
        exp.step(CommandSample(t, 0.61, 0.0, 0.0, 0.0))  # motor collective: another unit
        exp.step(TargetSample(t, 0.42))
        exp.step(_att(t, 0.02, -0.01))
        out = exp.step(PositionSample(t, (1.0, 2.0, -3.0)))
        t += 10_000
    assert exp.phase == Phase.EXCITE
    assert isinstance(out, AttitudeSetpoint)
    assert exp.trim == pytest.approx(0.42)
    assert out.thrust == pytest.approx(0.42 + 0.05)
    roll, pitch, _ = euler_from_quat(out.q_ned_from_body)
    assert roll == pytest.approx(0.02, abs=1e-9) and pitch == pytest.approx(-0.01, abs=1e-9)


def test_release_says_what_to_send_and_raw_series_are_recorded():
    exp = MrftExperiment(_config("roll"))
    t = _to_excite(exp)
    for k in range(200):
        exp.step(ImuSample(t, (0.0, 0.0, -9.8), (0.01 * k, 0.0, 0.0)))
        exp.step(CommandSample(t, 0.5, 0.001 * k, 0.0, 0.0))
        exp.step(PositionSample(t, (0.5, -0.5, -2.0)))
        exp.step(_att(t, 0.001 * math.sin(k / 10)))
        t += 1000
    rel = exp.abort("operator")
    assert rel.clear_override  # an override went out
    assert rel.hold is not None and rel.hold.pos_ned_m == (0.5, -0.5, -2.0)
    assert rel.hold.yaw_rad == pytest.approx(0.3)
    rec = exp.record()
    assert rec.injection == "actuator"
    assert rec.output_series.shape[1] == 2 and len(rec.output_series) >= 200
    assert rec.command_series.shape == (200, 4)
    assert rec.gyro_series.shape == (200, 4)
    assert rec.command_series[-1, 2] == pytest.approx(0.199)


def test_release_before_any_injection_clears_nothing():
    exp = MrftExperiment(_config("roll"))
    exp.step(_att(0))
    rel = exp.abort("operator")
    assert not rel.clear_override and rel.hold is None


def test_flight_plan_orders_loops_and_pairs_injections():
    from dynest.identification.plan import SEQUENCE, LoopPlan, experiment_config, flight_plan

    stock = flight_plan(actuator_override=False)
    assert tuple(p.loop for p in stock) == SEQUENCE == ("altitude", "roll", "pitch", "x", "y")
    assert [p.injection for p in stock] == ["thrust", "rate", "rate", "attitude", "attitude"]
    assert [p.classifier_kind for p in stock] == ["altitude", "rate", "rate", "lateral",
                                                  "lateral"]
    assert [p.classifier_kind for p in flight_plan(actuator_override=True)] == [
        "altitude", "soiptd", "soiptd", "lateral", "lateral"]
    sim = flight_plan(actuator_override=True, loops=["y", "roll"], h={"roll": 0.07})
    assert [(p.loop, p.injection, p.h) for p in sim] == [("roll", "actuator", 0.07),
                                                         ("y", "attitude", 0.1)]
    with pytest.raises(ConfigError):
        flight_plan(True, loops=["yaw"])
    with pytest.raises(ConfigError):
        LoopPlan("x", "rate", 0.1)
    cfg = experiment_config(sim[0], default_classifier())
    clf = default_classifier()
    assert cfg.relay.beta == clf.beta and cfg.relay.h == 0.07
    assert cfg.rate_hz == clf.sample_rate_hz and cfg.injection == "actuator"
    # where the service commands the whole attitude, its position hold is the firm one
    from dynest.identification.plan import POSITION_HOLD

    thrust = experiment_config(stock[0], default_classifier())
    rate = experiment_config(stock[1], default_classifier())
    for c in (thrust, rate):
        assert (c.off_axis_kp, c.off_axis_kd, c.off_axis_max_rad) == (
            POSITION_HOLD["off_axis_kp"], POSITION_HOLD["off_axis_kd"],
            POSITION_HOLD["off_axis_max_rad"])
    assert cfg.off_axis_kp < POSITION_HOLD["off_axis_kp"]  # the autopilot holds it there
    assert cfg.max_excite_cycles == rate.max_excite_cycles > 40


# ---------------------------------------------------------------------------- safety in wind
def test_release_hold_is_where_the_vehicle_stops_not_where_it_was():
    # moving east at 1 m/s at the release: the hold is 1 m/s * release_stop_s further east,
    # so the autopilot's position loop starts with the vehicle's velocity (no hard brake)
    exp = MrftExperiment(_config("roll", release_stop_s=0.8))
    t = 0
    while exp.phase == Phase.SETTLE or t < 1_500_000:
        exp.step(_att(t))
        if t % 10_000 == 0:
            exp.step(PositionSample(t, (0.5, 1.0 * t * 1e-6, -2.0)))
        t += 1000
    rel = exp.abort("operator")
    p0 = rel.hold.release_pos_ned_m
    assert rel.hold.vel_ned_m_s[1] == pytest.approx(1.0, rel=0.02)
    assert rel.hold.pos_ned_m[1] == pytest.approx(p0[1] + 0.8 * rel.hold.vel_ned_m_s[1])
    assert rel.hold.pos_ned_m[0] == pytest.approx(0.5) and rel.hold.pos_ned_m[2] == -2.0


def _rate_config(loop: str = "roll", **kw) -> ExperimentConfig:
    clf = default_classifier()
    relay = dataclasses.replace(clf.relay, beta=clf.beta, h=0.5, peak_noise_band=0.0)
    return ExperimentConfig.for_loop(loop, relay, injection="rate", rate_hz=clf.sample_rate_hz,
                                     cycles=clf.feature_config, **kw)


def test_altitude_hold_fills_the_thrust_of_rate_and_attitude_setpoints():
    from dynest.identification.experiment import AltitudeHold, RateSetpoint

    hold = AltitudeHold(kc=0.2, td_s=0.5, ti_s=2.0)
    exp = MrftExperiment(_rate_config(altitude_hold=hold))
    t = 0
    while exp.phase == Phase.SETTLE:
        exp.step(CommandSample(t, 0.45, 0.0, 0.0, 0.0))  # the hover collective, learned
        exp.step(PositionSample(t, (0.0, 0.0, -2.0)))
        exp.step(_att(t))
        t += 1000
    out = exp.step(_att(t))
    assert isinstance(out, RateSetpoint) and out.thrust == pytest.approx(0.45)
    # 10 cm low (NED z -1.9 > -2.0): the PD adds kc * 0.1, the integral grows on top
    exp.step(PositionSample(t, (0.0, 0.0, -1.9)))
    t += 1000
    out = exp.step(_att(t))
    first = out.thrust - 0.45
    assert first > 0.02 - 1e-9  # kc * 0.1, plus the derivative of the step (sinking)
    for _ in range(500):
        exp.step(PositionSample(t, (0.0, 0.0, -1.9)))
        t += 1000
        out = exp.step(_att(t))
    # settled velocity: PD = kc * 0.1; integral 0.5 s * kc * 0.1 / ti
    assert out.thrust == pytest.approx(0.45 + 0.02 + 0.5 * 0.02 / 2.0, abs=2e-3)
    # too high: less thrust than hover
    for _ in range(200):
        exp.step(PositionSample(t, (0.0, 0.0, -2.3)))
        t += 1000
        out = exp.step(_att(t))
    assert out.thrust < 0.45
    # without a hold the autopilot keeps the height: no thrust
    exp2 = MrftExperiment(_rate_config())
    t = 0
    while exp2.phase == Phase.SETTLE:
        exp2.step(_att(t))
        t += 1000
    assert exp2.setpoint.thrust is None
    with pytest.raises(ConfigError, match="altitude_hold"):
        _config("altitude", altitude_hold=hold)
    with pytest.raises(ConfigError, match="kc"):
        AltitudeHold(kc=0.0, td_s=0.1)


def test_altitude_hold_without_a_hover_collective_aborts():
    from dynest.identification.experiment import AltitudeHold

    exp = MrftExperiment(_rate_config(altitude_hold=AltitudeHold(kc=0.2, td_s=0.5)))
    t = 0
    while exp.active and t < 2_000_000:
        exp.step(PositionSample(t, (0.0, 0.0, -2.0)))
        exp.step(_att(t))
        t += 1000
    assert exp.phase == Phase.ABORTED and "hover collective" in exp.reason


def _run_roll_in_wind(exp: MrftExperiment, wind_acc: float, t_max_s: float = 8.0):
    """Roll SOIPTD at 1 kHz plus the lateral motion it drives (east: y'' = g roll - y' / T +
    a wind acceleration); attitude samples at 1 kHz, positions at 100 Hz. Returns the
    largest east drift from the start of the excitation."""
    sim = DiscreteBatch(SoiptdBatch.of(*ROLL), 1e-3)
    y = vy = 0.0
    t_us, u, drift, y0 = 0, 0.0, 0.0, None
    for k in range(int(t_max_s * 1000)):
        roll = float(sim.output()[0])
        out = exp.step(_att(t_us, roll))
        if k % 10 == 0:
            out = exp.step(PositionSample(t_us, (0.0, y, -2.0)))
        if isinstance(out, Release):
            break
        relay = isinstance(out, ActuatorSetpoint)
        u = out.roll - exp.trim if relay else 0.0
        if exp.phase == Phase.EXCITE:
            y0 = y if y0 is None else y0
            drift = max(drift, abs(y - y0))
            vy += (9.80665 * roll - vy / 1.16 + wind_acc) * 1e-3
        else:  # the autopilot holds the position while settling
            vy = 0.0
        y += vy * 1e-3
        sim.advance(u)
        t_us += 1000
    return drift


def test_drift_hold_bounds_the_relay_axis_drift_and_keeps_the_identification():
    # a steady crosswind of 0.5 m/s^2 along the roll axis' motion: without a position loop
    # on that axis the vehicle drifts; the drift hold leans the relay's reference into it
    free = MrftExperiment(_config("roll", h=0.05, drift_hold_kp=0.0, cycles_after_steady=8))
    held = MrftExperiment(_config("roll", h=0.05, cycles_after_steady=8))
    d_free = _run_roll_in_wind(free, 0.5)
    d_held = _run_roll_in_wind(held, 0.5)
    assert free.phase == held.phase == Phase.DONE
    assert d_held < 0.7 * d_free  # measured: 0.54 m vs 0.89 m
    assert 0 < held.record().max_excursion["reference_offset_rad"] <= 0.1
    clf = default_classifier()
    ids = []
    for exp in (free, held):
        rec = exp.record()
        y, u, s = rec.window()
        ids.append(identify_loop(y, u, rec.dt_s, rec.relay, sign=s, classifier=clf))
    a, b = (i.provenance.class_index for i in ids)
    assert clf.agree(a, b)  # the same class or a near-equivalent one
    assert ids[1].model.K == pytest.approx(ids[0].model.K, rel=0.1)


def _run_rate_loop(exp: MrftExperiment, t_max_s: float = 12.0) -> None:
    """The experiment through body-rate setpoints on a closed rate loop (first order, 20 ms,
    5 ms delay) integrated into the roll angle, at 1 kHz."""
    from dynest.identification.experiment import RateSetpoint

    delay = [0.0] * 5
    rate, angle, p_cmd = 0.0, 0.0, 0.0
    for k in range(int(t_max_s * 1000)):
        out = exp.step(_att(k * 1000, angle))
        if isinstance(out, Release):
            return
        if isinstance(out, RateSetpoint):
            p_cmd = out.body_rates_frd_rad_s[0]
        delay.append(p_cmd)
        rate += (delay.pop(0) - rate) * 1e-3 / 0.02
        angle += rate * 1e-3


def test_rate_injection_probe_segment_runs_at_another_beta_after_the_classified_one():
    """Behind a closed rate loop the relay goes on at ``probe_beta`` once the classified
    segment is done: a second, slower oscillation for the open-loop fit; the record's relay
    grid is the classified segment's alone."""
    main = MrftExperiment(_rate_config())
    _run_rate_loop(main)
    assert main.phase == Phase.DONE, main.reason
    ref = main.record()
    assert ref.probe_beta is None and ref.probe_switches_s.size == 0

    exp = MrftExperiment(_rate_config(probe_beta=0.3, probe_skip_cycles=2, probe_cycles=6))
    _run_rate_loop(exp)
    assert exp.phase == Phase.DONE, exp.reason
    rec = exp.record()
    assert rec.probe_beta == 0.3 and rec.relay.beta == ref.relay.beta  # the classified beta
    assert rec.probe_switches_s.size == 2 + 6 + 1
    # the classified segment is the run without a probe, tick for tick
    assert rec.y.size == ref.y.size and np.array_equal(rec.sign, ref.sign)
    assert rec.cycles == ref.cycles
    # the probe starts at the classified segment's last up-switch and oscillates slower
    t_grid = rec.t_start_us * 1e-6 + np.arange(rec.y.size) * rec.dt_s
    ups = t_grid[1:][(rec.sign[:-1] < 0) & (rec.sign[1:] > 0)]
    assert rec.probe_switches_s[0] == pytest.approx(ups[-1])
    p_main = float(np.median(np.diff(ups[-4:])))
    p_probe = float(np.median(np.diff(rec.probe_switches_s[2:])))
    assert p_probe > 1.2 * p_main
    # the raw series span both segments
    assert rec.output_series[-1, 0] * 1e-6 >= rec.probe_switches_s[-1] - 2 * rec.dt_s


def test_probe_segment_ends_at_its_time_limit_and_keeps_the_classified_record():
    exp = MrftExperiment(_rate_config(probe_beta=0.3, probe_cycles=50, probe_max_s=0.5))
    _run_rate_loop(exp)
    assert exp.phase == Phase.DONE and exp.reason == ""
    rec = exp.record()
    assert 1 <= rec.probe_switches_s.size < 50
    assert rec.probe_switches_s[-1] - rec.probe_switches_s[0] <= 0.5 + 1e-9


def test_probe_beta_is_validated():
    with pytest.raises(ConfigError, match="probe_beta"):
        _config("roll", probe_beta=0.3)  # actuator injection: no probe
    with pytest.raises(ConfigError, match="probe_beta"):
        _rate_config(probe_beta=1.5)
