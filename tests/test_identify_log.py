"""``dynest identify LOG`` (issue 12, item 4): the relay segments of a flight log identified
offline with the product's classifier and refinement.

The key property: a tlog of a simulated flight in which the service identified (lockstep
against the loopback vehicle, recorded packet by packet as ``dynest run``'s recorder does),
identified offline, gives the models the service wrote in flight, bit for bit (the same
experiment re-run on the same decoded samples from the service's ``excite`` marker, the same
classifier and refinement): tolerance 1e-12 relative, found exact.
"""

from __future__ import annotations

import json

import pytest

from dynest.companion.identify_log import (
    ServiceSegments,
    TextAssembler,
    loop_envelope,
    parse_marker,
)
from dynest.companion.identify_session import IdentificationSession
from dynest.companion.profiles import PROFILES
from dynest.companion.settings import IdentificationSettings, service_from_mapping
from dynest.identification.parameters import load_parameters, save_parameters
from dynest.identification.plan import flight_plan
from dynest.tools.cli import main
from dynest.tools.replay.identify import identify_log

from _ident_logs import RecordingLoop, identified_flight
from _service_harness import sim_config, true_model

SETTINGS = service_from_mapping({"profile": "loopback",
                                 "identification": {"loops": ["roll"]}})


@pytest.fixture(scope="module")
def roll_flight(tmp_path_factory):
    """A loopback flight whose service identified roll, its tlog and a stored model for the
    loops the log does not hold."""
    d = tmp_path_factory.mktemp("roll_flight")
    loop = identified_flight(d, ("roll",))
    assert loop.core.ident.state == "done", loop.core.ident.status()
    log = loop.write(d / "flight.tlog")
    prev = d / "stored.yaml"
    save_parameters(true_model(loop.world), prev)
    return loop, log, prev, d


@pytest.fixture
def loopback_config(tmp_path):
    """The run's configuration (the loopback profile; the repository's config.yaml says
    auto, which takes the simulator's heartbeat for ArduPilot)."""
    cfg = tmp_path / "run.yaml"
    cfg.write_text(f"service:\n  profile: loopback\n  parameters_file: {tmp_path}/none.yaml\n")
    return cfg


@pytest.fixture(scope="module")
def roll_offline(roll_flight):
    _, log, _, _ = roll_flight
    return identify_log(log, SETTINGS)


# ---------------------------------------------------------------------- units
def test_statustext_chunks_are_joined_and_markers_parsed():
    a = TextAssembler()
    assert a.feed(1.0, "dynest: roll: excite") == [(1.0, "dynest: roll: excite")]
    long = "dynest: roll: released after 33 cycles, identifying"
    assert a.feed(2.0, long[:50], 7) == []
    assert a.feed(2.0, long[50:], 7) == [(2.0, long)]
    assert a.feed(3.0, "x" * 50, 8) == [] and a.flush() == [(3.0, "x" * 50)]
    mk = parse_marker(0.5, "dynest: pitch: settle (rate, h 0.5)")
    assert (mk.kind, mk.loop, mk.injection, mk.h) == ("settle", "pitch", "rate", 0.5)
    assert parse_marker(0.0, "dynest: ABORT: link lost").kind == "abort"
    assert parse_marker(0.0, "PreArm: roll: excite") is None
    assert parse_marker(0.0, "dynest: yaw: excite") is None


@pytest.mark.parametrize("override", [True, False])
def test_the_envelope_is_the_sessions(override):
    """loop_envelope mirrors IdentificationSession._envelope (a change to one shows here)."""
    s = IdentificationSettings()
    prof = PROFILES["loopback" if override else "ardupilot"]
    sess = IdentificationSession(s, prof, 1, 1, position_stale_s=0.4)
    for plan in flight_plan(override):
        for iv in (None, 0.01, 0.1):
            sess.trk.pos_hist.clear()
            if iv is not None:
                for k in range(20):
                    sess.trk.pos_hist.append((int(k * iv * 1e6), (0.0, 0.0, 0.0)))
            got = loop_envelope(s, plan, sess.trk.interval_s(), 0.4)
            assert got == sess._envelope(plan), (plan, iv)  # noqa: SLF001


def test_a_settle_marker_this_build_cannot_take_is_reported_not_raised():
    r = ServiceSegments(IdentificationSettings(), position_stale_s=0.5)
    r.on_text(1.0, "dynest: roll: settle (thrust, h 0.1)")  # roll cannot be thrust-injected
    r.on_text(2.0, "dynest: roll: excite")
    segs = r.finish()
    assert segs and not any(s.ok for s in segs)
    assert "settle marker not usable" in segs[0].reason


# ---------------------------------------------------------------------- the round trip
def test_offline_identification_of_the_service_tlog_gives_the_flight_models(roll_flight,
                                                                             roll_offline):
    loop, _, _, d = roll_flight
    res = roll_offline
    assert not res.problems, res.problems
    assert res.profile == "loopback" and res.markers >= 4
    [seg] = res.segments
    assert seg.ok and seg.found_by == "service markers"
    assert seg.flight.startswith("roll: released after")
    live = loop.core.ident.outcomes[0]
    off = seg.outcome
    assert live.ok and live.refined is not None and off.refined is not None
    for name in ("K", "T_prop_s", "T_drag_s", "tau_s"):
        assert getattr(off.model, name) == pytest.approx(getattr(live.model, name), rel=1e-12)
        assert getattr(off.class_model, name) == pytest.approx(
            getattr(live.class_model, name), rel=1e-12)
    assert off.cycles == live.cycles and off.observed == live.observed
    assert off.identified.provenance.class_index == live.identified.provenance.class_index
    # the segment's times: inside the log, the FC clock span of the relay
    assert res.first_stamp_s < seg.t_start_s < seg.t_end_s
    assert seg.fc_end_us - seg.fc_start_us == pytest.approx(off.excite_s * 1e6, rel=0.01)
    flight_file = load_parameters(d / "parameters.yaml")
    assert flight_file.roll == off.model


def test_cli_writes_the_parameters_file_with_the_log_as_provenance(roll_flight, tmp_path,
                                                                   capsys, loopback_config):
    loop, log, prev, d = roll_flight
    out = tmp_path / "out"
    rc = main(["identify", str(log), "--params", str(prev), "--out", str(out),
               "--config", str(loopback_config)])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "roll" in text and "service markers" in text and "refined" in text
    model = load_parameters(out / "parameters.yaml")
    flight = load_parameters(d / "parameters.yaml")
    assert model.roll == flight.roll  # the flight's model, from the log alone
    assert model.pitch == load_parameters(prev).pitch  # not in the log: the stored one
    pv = model.provenance
    assert pv.autopilot_profile == "loopback" and pv.vehicle_system_id == 1
    assert pv.loops.roll.model == "refined" and pv.loops.pitch is None
    assert "offline from log flight.tlog" in pv.loops.roll.note
    assert pv.loops.roll.unobserved == flight.provenance.loops.roll.unobserved
    assert "identified offline from flight.tlog" in model.notes
    summary = json.loads((out / "identify.json").read_text())
    assert summary["parameters_file"] == str(out / "parameters.yaml")
    [seg] = summary["segments"]
    assert seg["ok"] and seg["outcome"]["model_kind"] == "refined"
    assert seg["J"] == "inf" or seg["J"] >= 1.0  # inf: cycles of classes far apart
    # again into the same file: the previous one kept beside it
    rc = main(["identify", str(log), "--params", str(prev), "--params-out",
               str(out / "parameters.yaml"), "--no-refine", "--json",
               "--config", str(loopback_config)])
    got = json.loads(capsys.readouterr().out)
    assert rc == 0 and (out / "parameters.yaml.prev").exists()
    assert got["segments"][0]["outcome"]["model_kind"] == "class"
    assert load_parameters(out / "parameters.yaml").roll == loop.core.ident.outcomes[0].class_model


def test_cli_without_stored_parameters_for_the_other_loops_says_so(roll_flight, tmp_path,
                                                                   capsys, loopback_config):
    _, log, _, _ = roll_flight
    rc = main(["identify", str(log), "--config", str(loopback_config), "--no-refine",
               "--params-out", str(tmp_path / "p.yaml")])
    cap = capsys.readouterr()
    assert rc == 1 and not (tmp_path / "p.yaml").exists()
    assert "not identified and no stored parameters" in cap.err and "--params" in cap.err
    assert "Traceback" not in cap.err + cap.out


# ---------------------------------------------------------------------- nothing to identify
def test_a_log_without_relay_segments_is_a_clear_message(tmp_path, capsys):
    loop = RecordingLoop(sim_config(calm=True), {"profile": "loopback"}, keep=False)
    loop.run(3.0)
    log = loop.write(tmp_path / "hover.tlog")
    res = identify_log(log, SETTINGS)
    assert res.segments == [] and res.profile == "loopback" and not res.problems
    rc = main(["identify", str(log), "--out", str(tmp_path / "o")])
    cap = capsys.readouterr()
    assert rc == 1 and "no relay segments found" in cap.err
    assert "Traceback" not in cap.err + cap.out
    assert json.loads((tmp_path / "o" / "identify.json").read_text())["segments"] == []


def test_a_log_cut_during_the_excitation_names_the_loop_and_why(roll_flight, roll_offline,
                                                               tmp_path, capsys):
    _, log, _, _ = roll_flight
    data = log.read_bytes()
    seg = roll_offline.segments[0]
    # cut halfway through the excitation, mid-record
    frac = ((seg.t_start_s + seg.t_end_s) / 2 - roll_offline.first_stamp_s) / (
        seg.t_end_s - roll_offline.first_stamp_s + 2.5)
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(data[:int(len(data) * frac) + 5])
    res = identify_log(cut, SETTINGS)
    [s] = res.segments
    assert not s.ok and "the log ends during the excitation" in s.reason
    assert any("truncated" in p for p in res.problems)
    rc = main(["identify", str(cut), "--no-refine"])
    cap = capsys.readouterr()
    assert rc == 1 and "no loop identified" in cap.err and "Traceback" not in cap.err


def test_corrupt_bytes_are_skipped_and_what_is_whole_is_identified(roll_flight, roll_offline,
                                                                   tmp_path):
    _, log, _, _ = roll_flight
    data = bytearray(log.read_bytes())
    k = len(data) // 20  # in the hover before the test: the segment itself is whole
    data[k:k + 3000] = bytes((i * 37 + 11) % 256 for i in range(3000))
    bad = tmp_path / "corrupt.tlog"
    bad.write_bytes(bytes(data))
    res = identify_log(bad, SETTINGS, refine=False)
    assert any("damaged records skipped" in p for p in res.problems)
    [s] = res.segments
    assert s.ok
    assert s.outcome.class_model == roll_offline.segments[0].outcome.class_model


@pytest.mark.parametrize("content", [b"", b"this is not a tlog at all\n" * 100])
def test_empty_and_garbage_logs_are_clear_messages(tmp_path, capsys, content):
    p = tmp_path / "x.tlog"
    p.write_bytes(content)
    res = identify_log(p, SETTINGS)
    assert res.segments == [] and "no MAVLink record" in res.problems[0]
    rc = main(["identify", str(p)])
    cap = capsys.readouterr()
    assert rc == 1 and "no MAVLink record" in cap.err and "Traceback" not in cap.err


def test_cli_usage_errors_exit_2(tmp_path, capsys):
    assert main(["identify", str(tmp_path / "missing.tlog")]) == 2
    (tmp_path / "a.txt").write_text("x")
    assert main(["identify", str(tmp_path / "a.txt")]) == 2
    assert main(["identify", str(tmp_path / "a.txt"), "--loops", "yaw"]) == 2
    assert main(["identify"]) == 2
    err = capsys.readouterr().err
    assert "does not exist" in err or "is not a file" in err
    assert "--loops" in err and "Traceback" not in err


def test_the_data_route_on_the_service_tlog_finds_the_relay_without_its_markers(
        roll_flight, roll_offline):
    """Relay detection (markers ignored) on the same flight: the roll run found in the motor
    outputs, the flight's class; the class model's acceleration per command K / T_drag and
    delay within 10 % of the flight's (measured: -3.7 % and -4.8 %; the detected run starts
    a few cycles later and its switches are re-timed onto the output samples)."""
    _, log, _, _ = roll_flight
    res = identify_log(log, SETTINGS, segments="data", refine=False)
    [seg] = res.segments
    assert seg.found_by == "relay detection" and seg.loop == "roll" and seg.ok, seg.reason
    live = roll_offline.segments[0].outcome
    m, f = seg.outcome.class_model, live.class_model
    assert seg.outcome.identified.provenance.class_index == \
        live.identified.provenance.class_index
    assert m.K / m.T_drag_s == pytest.approx(f.K / f.T_drag_s, rel=0.1)
    assert m.tau_s == pytest.approx(f.tau_s, rel=0.1)
    flight = roll_offline.segments[0]
    assert flight.t_start_s <= seg.t_start_s < flight.t_end_s
    assert seg.t_end_s == pytest.approx(flight.t_end_s, abs=0.2)


def test_a_rate_loop_behind_ardupilot_round_trips_too(tmp_path):
    """Stock ArduPilot (the simulator's personality): roll through body-rate setpoints, its
    probe segment, the open-loop model fitted from the motor outputs: the same model offline
    (the experiment's configuration comes from the product's ``experiment_config``, as the
    session's)."""
    loop = identified_flight(tmp_path, ("roll",), "ardupilot")
    live = loop.core.ident.outcomes[0]
    assert live.ok and live.injection == "rate", live.reason
    log = loop.write(tmp_path / "ap.tlog")
    res = identify_log(log, service_from_mapping({"profile": "ardupilot"}))
    [seg] = res.segments
    assert seg.ok and seg.injection == "rate" and seg.h == 0.5, seg.reason
    for name in ("K", "T_prop_s", "T_drag_s", "tau_s"):
        assert getattr(seg.outcome.model, name) == pytest.approx(getattr(live.model, name),
                                                                 rel=1e-12)
    assert seg.outcome.observed == live.observed
