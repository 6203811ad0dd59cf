"""In-flight identification inside the service (companion/identify_session.py), end to end
in lockstep with the simulated vehicle (CoreLoop: real MAVLink packets, simulated clock).

Calm air (wind off) so that the attitude loops identify in a few seconds; the wind cases are
the bench's (``dynest bench identify-flight``). Every abort test checks the same hand-back:
no relay setpoint after the abort decision, the hold (or the override cleared) sent in the
same tick, the autopilot parameters the test changed restored.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from dynest.companion.identify_session import IdentificationSession, MemoryJournal
from dynest.companion.profiles import PROFILES
from dynest.companion.samples import AttitudeSample, PositionSample
from dynest.companion.settings import IdentificationSettings
from dynest.identification.parameters import load_parameters
from dynest.tools.sim.fc.modes import FlightMode

from _service_harness import CoreLoop, sim_config

RELAY = ("SET_ACTUATOR_CONTROL_TARGET", "SET_ATTITUDE_TARGET")


def _loop(tmp_path, personality: str = "loopback", loops=("roll",), drop=(), **ident):
    cfg = sim_config(calm=True)
    cfg = dataclasses.replace(cfg, mavlink=dataclasses.replace(cfg.mavlink,
                                                               personality=personality))
    svc = {"profile": personality, "parameters_file": str(tmp_path / "parameters.yaml"),
           "identification": {"loops": list(loops), **ident}}
    loop = CoreLoop(cfg, svc)
    if drop:
        deliver = loop.deliver

        def filtered(pkts, _d=deliver):
            out = []
            for pkt in pkts:
                msgs = loop._parse(pkt)
                if not any(m.get_type() in loop.dropped for m in msgs):
                    out.append(pkt)
            _d(out)

        loop.dropped = set()
        loop.deliver = filtered
    loop.run(3.0)
    return loop


def _start(loop) -> None:
    ok, reason = loop.core.request_identification("test")
    assert ok, reason
    loop.send(loop.core.poll())


def _run_until(loop, pred, limit_s: float = 40.0) -> None:
    t_end = loop.now() + limit_s
    while not pred() and loop.now() < t_end:
        loop.run(0.01)
    assert pred(), f"condition not reached in {limit_s} s: {loop.core.ident.status()}"


def _is_relay(m) -> bool:
    if m.get_type() == "SET_ACTUATOR_CONTROL_TARGET":
        return any(c == c for c in m.controls[:4])  # all NaN is the clear, not a relay level
    return m.get_type() == "SET_ATTITUDE_TARGET"


def _assert_handed_back(loop, *, hold: bool = True) -> None:
    """Nothing relay-driven after the abort; the hold in the same tick."""
    ident = loop.core.ident
    t_abort = ident.abort_s
    assert t_abort is not None
    after = [(t, m) for t, m in zip(loop.sent_at, loop.to_vehicle, strict=True) if t >= t_abort]
    assert not [m for t, m in after if t > t_abort and _is_relay(m)], "relay output after abort"
    same = [m.get_type() for t, m in after if t == t_abort]
    if hold:
        assert "SET_POSITION_TARGET_LOCAL_NED" in same, same
    assert not ident.journal.pending() or not hold


def _excite(loop) -> None:
    _run_until(loop, lambda: loop.core.ident.state == "experiment"
               and loop.core.ident._exp.phase.value == "excite")  # noqa: SLF001


# ---------------------------------------------------------------------- unit: the trigger
def _session(**kw) -> IdentificationSession:
    return IdentificationSession(IdentificationSettings(**kw), PROFILES["loopback"], 1, 1)


def _feed_hover(s: IdentificationSession, now: float, height: float = 1.5, v: float = 0.0):
    for k in range(60):
        t = now + k * 0.01
        s.on_sample(t, AttitudeSample(int(t * 1e6), (1.0, 0.0, 0.0, 0.0)))
        s.on_sample(t, PositionSample(int(t * 1e6), (v * k * 0.01, 0.0, -height)))
    return now + 0.6


def test_request_is_refused_with_the_reason_unless_armed_hovering_and_positioned():
    s = _session()
    assert s.request(0.0)[1] == "refused: the vehicle is not armed"
    s.on_heartbeat(0.0, M.MAV_MODE_FLAG_SAFETY_ARMED, 5)
    ok, why = s.request(0.0)
    assert not ok and "attitude" in why
    now = _feed_hover(s, 0.0, height=0.2)
    s.on_heartbeat(now, M.MAV_MODE_FLAG_SAFETY_ARMED, 5)
    ok, why = s.request(now)
    assert not ok and "height 0.20 m" in why
    now = _feed_hover(s, now, v=1.0)
    s.on_heartbeat(now, M.MAV_MODE_FLAG_SAFETY_ARMED, 5)
    ok, why = s.request(now)
    assert not ok and "speed 1.00 m/s" in why
    now = _feed_hover(s, now)
    s.on_heartbeat(now, M.MAV_MODE_FLAG_SAFETY_ARMED, 5)
    s.on_sample(now + 1.0, AttitudeSample(int((now + 1.0) * 1e6), (1.0, 0.0, 0.0, 0.0)))
    s.on_heartbeat(now + 1.0, M.MAV_MODE_FLAG_SAFETY_ARMED, 5)
    ok, why = s.request(now + 1.0)
    assert not ok and "position source" in why  # a second without a fix
    now = _feed_hover(s, now + 1.0)
    s.on_heartbeat(now, M.MAV_MODE_FLAG_SAFETY_ARMED, 5)
    ok, why = s.request(now)
    assert ok, why
    assert s.request(now)[0] is False  # one at a time
    assert s.abort(now)[0] and s.state in ("aborted", "finishing")
    assert not _session(enabled=False).request(0.0)[0]


def test_settings_are_validated():
    from dynest.companion.errors import ConfigError
    from dynest.companion.settings import service_from_mapping

    for bad in ({"loops": ["yaw"]}, {"loops": []}, {"loops": ["x", "x"]},
                {"max_tilt_deg": 80}, {"guided_timeout_s": 5}, {"refresh_s": 1.0},
                {"relay_h": {"roll": -1}}, {"max_speed_m_s": 0}):
        with pytest.raises(ConfigError):
            service_from_mapping({"identification": bad})


# ---------------------------------------------------------------------- MAVLink trigger
def test_mavlink_command_starts_and_aborts_with_acks(tmp_path):
    loop = _loop(tmp_path)
    core = loop.core
    ls = core.s.link
    cmd = M.MAVLink_command_long_message(ls.system_id, ls.component_id,
                                         M.MAV_CMD_DO_AUTOTUNE_ENABLE, 0, 1, 0, 0, 0, 0, 0, 0)
    cmd._header = M.MAVLink_header(cmd.id, srcSystem=255, srcComponent=190)
    out = core.handle(cmd, loop.now())
    acks = [m for d, m in out if m.get_type() == "COMMAND_ACK"]
    assert acks and acks[0].result == M.MAV_RESULT_ACCEPTED
    assert acks[0].target_system == 255 and acks[0].target_component == 190
    loop.send(out)
    out = core.handle(cmd, loop.now())  # already running: denied with the reason
    assert [m.result for d, m in out if m.get_type() == "COMMAND_ACK"] == [M.MAV_RESULT_DENIED]
    assert any(m.get_type() == "STATUSTEXT" for d, m in out)
    stop = M.MAVLink_command_long_message(ls.system_id, ls.component_id,
                                          M.MAV_CMD_DO_AUTOTUNE_ENABLE, 0, 0, 0, 0, 0, 0, 0, 0)
    stop._header = M.MAVLink_header(stop.id, srcSystem=255, srcComponent=190)
    out = core.handle(stop, loop.now())
    assert [m.result for d, m in out if m.get_type() == "COMMAND_ACK"] == [M.MAV_RESULT_ACCEPTED]
    loop.send(out)
    assert core.ident.state in ("aborted", "finishing")
    other = M.MAVLink_command_long_message(ls.system_id, 1, M.MAV_CMD_DO_AUTOTUNE_ENABLE, 0,
                                           1, 0, 0, 0, 0, 0, 0)
    other._header = M.MAVLink_header(other.id, srcSystem=255, srcComponent=190)
    assert core.handle(other, loop.now()) == []  # for the autopilot, not us


# ---------------------------------------------------------------------- a full run
def test_loopback_identifies_and_estimates_on_the_result(tmp_path):
    loop = _loop(tmp_path, loops=("roll",))
    _start(loop)
    _run_until(loop, lambda: loop.core.ident.state == "done", 60.0)
    st = loop.core.identification_status()
    assert [o["ok"] for o in st["outcomes"]] == [True], st
    assert st["max_tilt_deg"] < 10
    texts = [t for _, t in loop.core.ident.events]
    for word in ("roll: settle", "roll: excite", "roll: released",
                 "roll: classified, refining in the background", "roll: refined (",
                 "identification done: 1 of 1"):
        assert any(word in t for t in texts), (word, texts)
    sent = [m for m in loop.to_vehicle if m.get_type() == "STATUSTEXT"]
    assert any(b"dynest: roll: excite" in bytes(m.text, "utf8") if isinstance(m.text, str)
               else b"dynest: roll: excite" in m.text for m in sent)
    model = load_parameters(tmp_path / "parameters.yaml")
    assert model.source == "identified"
    assert model.roll.K == pytest.approx(st["outcomes"][0]["model"]["K"])
    prov = model.provenance  # where it came from, and what the relay could not see
    assert prov.autopilot_profile == "loopback" and prov.vehicle_system_id == 1
    # the refined model (the fit on the cycles), T_drag left at the class value: its pole
    # lies far below the oscillation, the standard error says the cycles do not pin it; K
    # then follows that value (only K / T_drag is seen) and is not claimed either
    out = loop.core.ident.outcomes[0]
    assert prov.loops.roll.model == "refined" and prov.loops.roll.cycles >= 2
    assert {"T_drag_s", "K"} <= set(prov.loops.roll.unobserved)
    assert out.refined.follows == {"K": "T_drag_s"}
    assert out.refined is not None and out.model.T_drag_s == out.class_model.T_drag_s
    assert st["outcomes"][0]["model_kind"] == "refined" and "class_model" in st["outcomes"][0]
    assert prov.loops.pitch is None  # not identified in this run: from the stored model
    # a restart with the stored parameters goes straight to estimation
    from dynest.companion.core import ServiceCore

    core2 = ServiceCore(loop.core.s, loop.core.filters, clock=loop.now)  # loads the file
    assert core2.model is not None and core2.model.roll == model.roll
    loop.core = core2
    # the next heartbeat (1 Hz) names the autopilot, then the IMU rate window (1 s) fills
    loop.run(2.5)
    assert core2.estimator is not None and core2.published["ODOMETRY"] > 0
    assert loop.world.mode == FlightMode.LOITER  # handed back: the loopback's hold mode
    assert not loop.vlink.events.of_kind("failsafe")  # commanded, not a setpoint timeout


def test_refinement_runs_in_the_background_and_the_results_wait_for_it(tmp_path):
    loop = _loop(tmp_path, loops=("roll", "pitch"))
    loop.held_jobs = []  # the refinements "take long": held until released below
    _start(loop)
    _run_until(loop, lambda: loop.core.ident.state == "refining", 60.0)
    ident = loop.core.ident
    texts = [t for _, t in ident.events]
    first = next(i for i, t in enumerate(texts) if "roll: classified, refining" in t)
    assert any("pitch: settle" in t for t in texts[first:])  # the sequence did not wait
    assert [j.loop for j in loop.held_jobs][:1] == ["roll"] and not ident.active  # handed back
    assert loop.world.mode == FlightMode.LOITER
    assert not (tmp_path / "parameters.yaml").exists()  # the results wait for the fits
    ok, why = loop.core.request_identification("again")
    assert not ok and "refined" in why
    loop.run(1.0)
    assert ident.state == "refining"  # polls do not end it while the fits run
    loop.run_held_jobs()
    assert ident.state == "done"
    model = load_parameters(tmp_path / "parameters.yaml")
    assert model.provenance.loops.roll.model == "refined"
    assert model.roll.K == pytest.approx(ident.outcomes[0].model.K)


def _first_attempt_fails(ident, reason: str) -> list[str]:
    """The session's first identification fails with ``reason`` (as a gust would make it),
    the later ones run; returns the loops identified, in order, as they come."""
    from dynest.identification.plan import LoopOutcome

    real, calls = ident.identify, []

    def first_fails(plan, rec):
        calls.append(plan.loop)
        if len(calls) == 1:
            return LoopOutcome(plan.loop, plan.injection, False, reason=reason)
        return real(plan, rec)

    ident.identify = first_fails
    return calls


@pytest.mark.parametrize("retries", [1, 0])
def test_a_loop_that_failed_is_flown_again_once_after_the_sequence(tmp_path, retries):
    loop = _loop(tmp_path, loops=("roll",), retry_failed=retries)
    ident = loop.core.ident
    calls = _first_attempt_fails(ident, "no 4 steady cycles in a row (test)")
    _start(loop)
    _run_until(loop, lambda: ident.state in ("done", "aborted"), 90.0)
    texts = [t for _, t in ident.events]
    st = loop.core.identification_status()
    if retries:
        assert calls == ["roll", "roll"]
        assert any("roll: flying it again (attempt 2): no 4 steady" in t for t in texts), texts
        assert [o["ok"] for o in st["outcomes"]] == [True] and st["retries"] == {"roll": 1}
        assert st["loops"] == ["roll"] and any("1 of 1 loops identified" in t for t in texts)
        assert load_parameters(tmp_path / "parameters.yaml").source == "identified"
    else:
        assert calls == ["roll"] and st["retries"] == {}
        assert [o["ok"] for o in st["outcomes"]] == [False]
        assert any("0 of 1 loops identified" in t for t in texts), texts
    assert loop.world.mode == FlightMode.LOITER  # handed back either way


def test_px4_flies_a_failed_altitude_loop_again_before_the_loops_that_need_it(tmp_path):
    loop = _loop(tmp_path, "px4", loops=("altitude", "x"))
    ident = loop.core.ident
    calls = _first_attempt_fails(ident, "ambiguous classification (test)")
    _start(loop)
    _run_until(loop, lambda: ident.state in ("done", "aborted"), 120.0)
    texts = [t for _, t in ident.events]
    assert calls[:2] == ["altitude", "altitude"], calls
    assert any("altitude: flying it again (attempt 2, the next loops need it)" in t
               for t in texts), texts
    assert not any("x: cannot run" in t for t in texts), texts  # x ran on the retry's model
    st = loop.core.identification_status()
    assert {o["loop"]: o["ok"] for o in st["outcomes"]}["altitude"] is True
    assert st["retries"] == {"altitude": 1}


def test_an_abort_while_refining_writes_the_class_models(tmp_path):
    loop = _loop(tmp_path, loops=("roll",))
    loop.held_jobs = []
    _start(loop)
    _run_until(loop, lambda: loop.core.ident.state == "refining", 60.0)
    ok, why = loop.core.abort_identification("operator")
    assert ok and "refinement cut short" in why
    ident = loop.core.ident
    assert ident.state == "done"
    model = load_parameters(tmp_path / "parameters.yaml")
    assert model.provenance.loops.roll.model == "class"
    assert model.roll.K == pytest.approx(ident.outcomes[0].class_model.K)
    loop.run_held_jobs()  # a fit that comes back late changes nothing
    assert load_parameters(tmp_path / "parameters.yaml").provenance.loops.roll.model == "class"


# ---------------------------------------------------------------------- aborts
def test_operator_abort_mid_excitation_clears_the_override_and_holds(tmp_path):
    loop = _loop(tmp_path)
    _start(loop)
    _excite(loop)
    loop.run(0.3)
    ok, _ = loop.core.abort_identification("test")
    assert ok
    loop.send(loop.core.poll())
    clear = [m for m in loop.to_vehicle if m.get_type() == "SET_ACTUATOR_CONTROL_TARGET"
             and all(c != c for c in m.controls[:4])]
    assert clear
    loop.run(1.0)
    _assert_handed_back(loop)
    assert loop.core.ident.state == "aborted"
    assert "operator abort" in loop.core.ident.reason
    assert not any(v == v for v in loop.world.fc._ovr)  # noqa: SLF001 - override cleared


def test_tilt_beyond_the_envelope_aborts_on_the_sample(tmp_path):
    loop = _loop(tmp_path, max_tilt_deg=1.0)
    _start(loop)
    _run_until(loop, lambda: loop.core.ident.state == "aborted", 30.0)
    assert "tilt" in loop.core.ident.reason
    _assert_handed_back(loop)


def test_mode_change_by_someone_else_aborts_without_fighting_it(tmp_path):
    loop = _loop(tmp_path)
    _start(loop)
    _excite(loop)
    t_change = loop.now()
    loop.world.set_mode(FlightMode.LOITER)
    _run_until(loop, lambda: loop.core.ident.state == "aborted", 3.0)
    ident = loop.core.ident
    assert "mode changed to LOITER" in ident.reason
    assert ident.abort_s - t_change <= 1.1  # seen at the next heartbeat (1 Hz)
    _assert_handed_back(loop, hold=False)
    after = [m for t, m in zip(loop.sent_at, loop.to_vehicle, strict=True)
             if t >= ident.abort_s and m.get_type() == "COMMAND_LONG"]
    assert not after  # the pilot's mode is left alone
    assert loop.world.mode == FlightMode.LOITER


def test_the_mode_switch_is_taken_on_its_ack_not_the_next_heartbeat(tmp_path):
    loop = _loop(tmp_path)
    _start(loop)
    _run_until(loop, lambda: loop.core.ident.state == "settle", 3.0)
    t_mode = [t for t, m in zip(loop.sent_at, loop.to_vehicle, strict=True)
              if m.get_type() == "COMMAND_LONG" and m.command == M.MAV_CMD_DO_SET_MODE][0]
    ident = loop.core.ident
    t_in = [t for t, e in ident.events if "(acknowledged)" in e]
    assert t_in and t_in[0] - t_mode < 0.05  # the ACK's round trip, not the 1 Hz heartbeat
    assert loop.world.mode == FlightMode.GUIDED
    # a heartbeat after the ACK that shows another mode: someone else changed it
    ident.on_heartbeat(loop.now(), M.MAV_MODE_FLAG_SAFETY_ARMED, int(FlightMode.LOITER))
    assert ident.state in ("aborted", "finishing") and "mode changed" in ident.reason


def test_a_refused_mode_switch_aborts_with_the_result():
    s = _session()
    s.on_heartbeat(0.0, M.MAV_MODE_FLAG_SAFETY_ARMED, 5)
    now = _feed_hover(s, 0.0)
    s.on_heartbeat(now, M.MAV_MODE_FLAG_SAFETY_ARMED, 5)
    assert s.request(now)[0]
    for k in range(5):
        s.poll(now + 0.1 * k)
    assert s.state == "entering"
    s.on_command_ack(now + 0.5, M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_DENIED)
    assert not s.active or s.state in ("aborted", "finishing")
    assert "refused the mode switch" in s.reason


def test_disarm_aborts(tmp_path):
    loop = _loop(tmp_path)
    _start(loop)
    _excite(loop)
    loop.world.disarm(force=True)
    _run_until(loop, lambda: loop.core.ident.state == "aborted", 3.0)
    assert "disarmed" in loop.core.ident.reason
    _assert_handed_back(loop, hold=False)


def test_link_loss_aborts_within_the_link_timeout(tmp_path):
    loop = _loop(tmp_path)
    _start(loop)
    _excite(loop)
    t_cut = loop.now()
    loop.silence(1.0)
    ident = loop.core.ident
    # the attitude stream's staleness (stream_timeout_s 0.1 s, seen at the 10 Hz poll)
    # comes before the link timeout (0.5 s)
    assert ident.state == "aborted"
    assert "attitude stream stale" in ident.reason or "link lost" in ident.reason
    assert ident.abort_s - t_cut <= ident.s.stream_timeout_s + 0.11
    assert not [m for t, m in zip(loop.sent_at, loop.to_vehicle, strict=True)
                if t > ident.abort_s and _is_relay(m)]


def test_stale_position_aborts(tmp_path):
    loop = _loop(tmp_path, loops=("x",), drop=True)
    _start(loop)
    _excite(loop)
    loop.dropped.add("ATT_POS_MOCAP")
    _run_until(loop, lambda: loop.core.ident.state == "aborted", 3.0)
    assert "position" in loop.core.ident.reason
    _assert_handed_back(loop)


def test_service_shutdown_aborts_and_hands_back(tmp_path):
    loop = _loop(tmp_path)
    _start(loop)
    _excite(loop)
    loop.send(loop.core.shutdown(loop.now()))
    assert loop.core.ident.state == "aborted" and "shutdown" in loop.core.ident.reason
    _assert_handed_back(loop)


# ---------------------------------------------------------------------- profiles
def test_ardupilot_sets_and_restores_guided_parameters(tmp_path):
    loop = _loop(tmp_path, "ardupilot", loops=("altitude", "x"))
    _start(loop)
    sets = lambda: [(m.param_id, m.param_value) for m in loop.sent("PARAM_SET")]  # noqa: E731
    _run_until(loop, lambda: loop.core.ident.state == "settle")
    assert ("GUID_TIMEOUT", pytest.approx(0.4)) in sets()
    assert ("GUID_OPTIONS", 8.0) in sets()  # altitude: thrust as thrust
    _run_until(loop, lambda: loop.core.ident.state == "experiment")
    assert loop.core.ident.inj.thrust_as_thrust
    n = len(loop.sent("SET_ATTITUDE_TARGET"))
    _run_until(loop, lambda: len(loop.sent("SET_ATTITUDE_TARGET")) > n + 5)
    # x: GUID_OPTIONS back to its original before the attitude relay (thrust = climb rate)
    _run_until(loop, lambda: loop.core.ident._k == 1  # noqa: SLF001
               and loop.core.ident.state == "experiment", 40.0)
    assert sets()[-1] == ("GUID_OPTIONS", 0.0)
    assert not loop.core.ident.inj.thrust_as_thrust
    assert loop.vlink.params.get("GUID_OPTIONS") == 0
    _excite(loop)  # the x relay's attitude setpoints (after its own quiet window)
    loop.run(0.3)
    loop.core.abort_identification("test")
    loop.send(loop.core.poll())
    _run_until(loop, lambda: not loop.core.ident.active, 5.0)
    _assert_handed_back(loop)
    assert sets()[-1] == ("GUID_TIMEOUT", pytest.approx(3.0))
    assert loop.core.ident.journal.pending() == []
    assert loop.vlink.params.get("GUID_TIMEOUT") == pytest.approx(3.0)
    # every attitude setpoint carried a thrust (ArduCopter stops on one without): the
    # collective during the altitude relay, 0.5 (zero climb rate) during x
    thr = [m.thrust for m in loop.sent("SET_ATTITUDE_TARGET")]
    assert all(not m.type_mask & M.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
               for m in loop.sent("SET_ATTITUDE_TARGET"))
    assert thr[-1] == 0.5 and min(thr) < 0.5


def test_ardupilot_roll_through_body_rates_gets_the_open_loop_model_from_motor_outputs(
        tmp_path):
    """Stock ArduPilot takes no actuator override: the roll relay drives body-rate setpoints,
    the class is the closed rate loop's, and the open-loop model the filters need (mixer
    command -> angle) is fitted from SERVO_OUTPUT_RAW and the attitude at two oscillation
    frequencies (the classified segment and the probe at another beta); K and T_drag apart
    are marked not observed. Measured here: K / T_drag -12.5 %, T_prop -18 %, tau 0 (its
    bound): T_drag is held at the 0.5 s stand-in (the sim's is 0.25 s), and the streams'
    stamps put the angle ahead of the true lumped delay (companion/README.md)."""
    from dynest.tools.sim.world import sim_lumped_parameters

    loop = _loop(tmp_path, "ardupilot", loops=("roll",))
    _start(loop)
    _run_until(loop, lambda: loop.core.ident.state == "done", 60.0)
    assert all(m.type_mask & M.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
               for m in loop.sent("SET_ATTITUDE_TARGET")[5:12])  # rates, not an attitude
    out = loop.core.ident.outcomes[0]
    assert out.ok, out.reason
    assert out.identified.model.wn_rad_s > 0 and out.class_model is None  # closed rate loop
    true = sim_lumped_parameters(loop.sim_cfg)[0].roll
    m = out.model
    assert len(out.refined.response.w_rad_s) == 2  # the two segments' fundamentals
    assert out.refined.response.w_rad_s[1] < 0.85 * out.refined.response.w_rad_s[0]
    assert m.K / m.T_drag_s == pytest.approx(true.K / true.T_drag_s, rel=0.2)
    assert m.T_prop_s == pytest.approx(true.T_prop_s, rel=0.3)
    assert m.tau_s <= 0.5 * math.pi / out.refined.w0_rad_s  # no phase wrapped into the delay
    assert out.observed["K"] is False and out.observed["T_drag_s"] is False
    prov = load_parameters(tmp_path / "parameters.yaml", ).provenance.loops.roll
    assert prov.model == "refined" and set(prov.unobserved) >= {"K", "T_drag_s"}


def test_a_crash_mid_test_is_restored_at_the_next_connection(tmp_path):
    journal = MemoryJournal()
    loop = _loop(tmp_path, "ardupilot", loops=("x",))
    loop.core.journal = journal
    loop.core.ident.journal = journal
    _start(loop)
    _run_until(loop, lambda: loop.core.ident.state == "settle")
    assert [e[1] for e in journal.pending()] == ["GUID_TIMEOUT"]
    assert loop.vlink.params.get("GUID_TIMEOUT") == pytest.approx(0.4)
    # the service dies here; a new one starts with the same journal
    from dynest.companion.core import ServiceCore

    core2 = ServiceCore(loop.core.s, loop.core.filters, model=loop.core.model,
                        load_model=False, clock=loop.now)
    core2.journal = journal
    loop.core = core2
    loop.run(3.0)
    assert journal.pending() == []
    assert loop.vlink.params.get("GUID_TIMEOUT") == pytest.approx(3.0)
    assert any("interrupted test" in t for _, t in core2.ident.events)
    assert not any("ABORT" in t for _, t in core2.ident.events)  # a clean restore


def test_px4_streams_setpoints_before_offboard_and_hands_back_to_hold(tmp_path):
    loop = _loop(tmp_path, "px4", loops=("altitude",))
    _start(loop)
    t0 = loop.now()
    _run_until(loop, lambda: loop.core.ident.state == "settle")
    modes = [(t, m) for t, m in zip(loop.sent_at, loop.to_vehicle, strict=True)
             if m.get_type() == "COMMAND_LONG" and m.command == M.MAV_CMD_DO_SET_MODE]
    t_mode = modes[0][0]
    assert modes[0][1].param2 == 6  # OFFBOARD main mode
    before = [t for t, m in zip(loop.sent_at, loop.to_vehicle, strict=True)
              if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and t0 <= t < t_mode]
    assert t_mode - t0 >= 1.0 and len(before) >= 5  # >= 2 Hz for a second
    _excite(loop)
    loop.run(0.5)
    thr = [m.thrust for m in loop.sent("SET_ATTITUDE_TARGET")]
    assert thr and all(0.0 < v < 1.0 for v in thr)  # the collective relay
    loop.core.abort_identification("test")
    loop.send(loop.core.poll())
    _run_until(loop, lambda: not loop.core.ident.active, 5.0)
    _assert_handed_back(loop)
    last = [m for m in loop.sent("COMMAND_LONG") if m.command == M.MAV_CMD_DO_SET_MODE][-1]
    assert (last.param2, last.param3) == (4, 3)  # AUTO.LOITER
    loop.run(0.5)
    assert loop.world.mode == FlightMode.BRAKE  # the simulated PX4's AUTO.LOITER


def test_px4_needs_the_altitude_loop_to_hold_the_height(tmp_path):
    loop = _loop(tmp_path, "px4", loops=("x",))
    _start(loop)
    _run_until(loop, lambda: not loop.core.ident.active, 30.0)
    (out,) = loop.core.ident.outcomes
    assert not out.ok and "altitude loop" in out.reason and "not identified" in out.reason
    assert not loop.sent("SET_ATTITUDE_TARGET")  # nothing without a collective went out
    assert math.isfinite(loop.world.t_us)


def test_px4_holds_the_height_with_a_gentle_pd_on_the_identified_altitude_model():
    from dynest.identification.experiment import AltitudeHold
    from dynest.identification.plan import LoopOutcome, LoopPlan

    s = IdentificationSession(IdentificationSettings(), PROFILES["px4"], 1, 1)
    from dynest.identification.parameters import SoiptdModel

    model = SoiptdModel(22.0, 0.03, 0.57, 0.002)
    s.outcomes = [LoopOutcome("altitude", "thrust", True, model=model)]
    kw = s._altitude_hold(LoopPlan("x", "attitude", 0.1))  # noqa: SLF001
    hold = kw["altitude_hold"]
    assert hold == AltitudeHold.from_model(model)
    # the loop gain of the PD on the model is 1 at the 3 rad/s crossover
    w = 3.0
    g = model.K / (1j * w * (1j * w * model.T_drag_s + 1) * (1j * w * model.T_prop_s + 1))
    assert abs(hold.kc * (1 + 1j * w * hold.td_s) * g) == pytest.approx(1.0)
    assert hold.kc < 0.5  # not the relay class's aggressive PD (kc ~13 collective per m)
    assert s._altitude_hold(LoopPlan("altitude", "thrust", 0.1)) == {}  # noqa: SLF001
    ap = IdentificationSession(IdentificationSettings(), PROFILES["ardupilot"], 1, 1)
    assert ap._altitude_hold(LoopPlan("x", "attitude", 0.1)) == {}  # noqa: SLF001 - 0.5 holds


# ---------------------------------------------------------------------- reports
def test_reports_count_a_loop_not_run_and_merge_truth_only_where_not_identified():
    from dynest.identification.parameters import SoiptdModel
    from dynest.identification.plan import LoopOutcome
    from dynest.tools.bench.identify_flight import _loop_rows
    from dynest.tools.demo import _model_for_comparison
    from dynest.tools.sim.world import sim_lumped_parameters

    lumped, _ = sim_lumped_parameters(sim_config())
    roll = SoiptdModel(100.0, 0.02, 0.2, 0.003)
    outs = [LoopOutcome("altitude", "actuator", False, reason="aborted: no steady cycles"),
            LoopOutcome("roll", "actuator", True, model=roll)]
    rows = _loop_rows(outs, lumped, -0.8, ("altitude", "roll", "pitch", "x", "y"), 0.004)
    assert [r["loop"] for r in rows] == ["altitude", "roll", "pitch", "x", "y"]
    # the altitude delay compared with the identified one is the relay's: plant + mocap
    alt = rows[0]["true"]
    assert alt["tau_s"] == pytest.approx(lumped.altitude.tau_s + 0.004)
    assert alt["plant_tau_s"] == lumped.altitude.tau_s
    assert rows[1]["true"]["tau_s"] == lumped.roll.tau_s
    assert [r["ok"] for r in rows] == [False, True, False, False, False]
    assert "not run" in rows[2]["reason"]
    model, source = _model_for_comparison(outs, lumped)
    assert model.roll == roll and model.pitch.K == pytest.approx(lumped.pitch.K)
    assert source["roll"] == "identified" and source["pitch"].startswith("truth")


def test_a_corrupt_parameters_file_is_kept_and_the_results_go_beside_it(tmp_path):
    loop = _loop(tmp_path)
    bad = tmp_path / "parameters.yaml"
    bad.write_text("format: dynest-parameters/1\nroll: {K: oops\n")
    _start(loop)
    _run_until(loop, lambda: loop.core.ident.state == "done", 60.0)
    assert bad.read_text() == "format: dynest-parameters/1\nroll: {K: oops\n"
    new = tmp_path / "parameters.yaml.new"
    assert load_parameters(new).source == "identified"
    texts = [t for _, t in loop.core.ident.events]
    assert any("results not written" in t and "parameters.yaml.new" in t for t in texts), texts


# ---------------------------------------------------------------------- over UDP
@pytest.mark.udp
def test_over_udp_the_daemon_identifies_and_writes_the_parameters(tmp_path):
    """The real Service (UDP link, jobs, shutdown) against the simulated vehicle, calm air:
    what ``dynest demo`` and ``dynest bench identify-flight`` fly."""
    import asyncio

    from dynest.tools.bench.flight_rig import FlightRig, rig_sim_config
    from dynest.tools.bench.identify_flight import fly_identification

    params = tmp_path / "parameters.yaml"

    async def main():
        cfg = rig_sim_config(calm=True, seed=3)
        async with FlightRig(cfg, {"parameters_file": str(params),
                                   "identification": {"loops": ["roll"]}}) as rig:
            out = await fly_identification(rig, limit_s=40.0)
            return out, rig.core.identification_status()

    out, st = asyncio.run(main())
    assert st["state"] == "done" and [o["ok"] for o in st["outcomes"]] == [True], st
    assert out["flight_s"] is not None and out["flight_s"] < 30.0
    assert out["rates_hz"]["ATTITUDE_QUATERNION"] == pytest.approx(250, rel=0.1)
    assert not params.exists()  # no stored parameters: one loop cannot make a whole file
    assert any("results not written" in e for _, e in out["events"])


def test_an_unseen_lateral_drag_keeps_the_stored_one(tmp_path):
    from types import SimpleNamespace

    from dynest.companion.core import ServiceCore
    from dynest.companion.settings import service_from_mapping
    from dynest.filters.config import FilterConfig
    from dynest.identification.parameters import FoiptdModel
    from dynest.identification.plan import LoopOutcome

    from _service_harness import true_model
    from dynest.tools.sim.world import World

    truth = true_model(World(sim_config()))
    s = service_from_mapping({"parameters_file": str(tmp_path / "p.yaml")})
    core = ServiceCore(s, FilterConfig(), model=truth, load_model=False)
    stand_in = FoiptdModel(-9.80665 * 6.0, 6.0, 0.05)  # K / T = g, T the stand-in
    ident = SimpleNamespace(observed={"K_over_T": True, "T_s": False, "K": False},
                            provenance=None)
    core._write_results([LoopOutcome("x", "attitude", True, model=stand_in,
                                     identified=ident, cycles=9)], {})
    got = load_parameters(tmp_path / "p.yaml")
    assert got.x.T_s == pytest.approx(truth.x.T_s)
    assert got.x.K / got.x.T_s == pytest.approx(-9.80665)  # the seen part kept
    assert got.x.tau_s == pytest.approx(0.05)
    assert got.provenance.loops.x.unobserved == ("K", "T_s")
    assert "not observed by the relay" in got.notes
