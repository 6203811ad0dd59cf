"""Scenario scripts: every event kind does what it says, on the simulated clock."""

from __future__ import annotations

import asyncio
import json

import pytest
from _sim_harness import Harness, make_config, with_personality

from dynest.companion.errors import ConfigError
from dynest.tools.sim.link.codec import mavlink2 as M
from dynest.tools.sim.scenario import Scenario, load_scenario, shipped_scenarios

pytestmark = pytest.mark.udp


def sc(*events):
    return Scenario.from_mapping({"events": list(events)})


def run(events, seconds, check, *, personality="loopback", out_dir=None, **kw):
    async def main():
        cfg = with_personality(make_config(calm=True, **kw), personality)
        async with Harness(cfg, scenario=sc(*events), out_dir=out_dir) as h:
            await check(h)

    asyncio.run(main())


def times(h, name, comp=1):
    return [m._timestamp for m in h.client.of_type(name, src_component=comp)]


def test_yaml_errors_name_the_event_and_key():
    with pytest.raises(ConfigError, match=r"events\[1\]\.duration_s: required"):
        sc({"at_s": 0, "kind": "disarm"}, {"at_s": 1, "kind": "mocap_dropout"})
    with pytest.raises(ConfigError, match=r"events\[0\]: unknown kind"):
        sc({"at_s": 0, "kind": "explode"})
    with pytest.raises(ConfigError, match=r"events\[0\]\.motor: expected 1\.\.4"):
        sc({"at_s": 0, "kind": "motor_loss", "motor": 7, "thrust_fraction": 0.5})
    with pytest.raises(ConfigError, match=r"events\[0\]: unknown key\(s\) \['durtion_s'\]"):
        sc({"at_s": 0, "kind": "gust", "velocity_ned_m_s": [1, 0, 0], "durtion_s": 1})


def test_shipped_scenarios_load():
    names = set(shipped_scenarios())
    assert {"mocap_loss", "fc_reboot", "heartbeat_loss", "link_faults", "imu_rate",
            "gust_motor_loss"} <= names
    for name in names:
        assert load_scenario(name).events


def test_heartbeat_loss_only_heartbeat_then_whole_link():
    async def check(h):
        await h.run(3.0)
        hb = [m for m in h.client.of_type("HEARTBEAT", src_component=1)]
        assert len(hb) == 2  # t = 0 and 1 s; 2 s is muted
        assert h.client.counts["HIGHRES_IMU"] > 2900  # streams go on
        n = len(h.client.messages)
        await h.run(0.1)  # link cut from 3.0 to 3.5 s: nothing out, input lost
        h.command_long(M.MAV_CMD_REQUEST_MESSAGE, 0)
        await h.run(0.3)
        assert h.ep.stats.rx_suppressed == 1
        assert len(h.client.messages) == n
        await h.run(0.2)
        assert len(h.client.messages) > n
        assert h.ep.event_counts["scenario"] == 4

    run([{"at_s": 1.5, "kind": "heartbeat_loss", "scope": "heartbeat", "duration_s": 1.0},
         {"at_s": 3.0, "kind": "heartbeat_loss", "duration_s": 0.5}], 4.3, check)


def test_mode_change_and_disarm():
    async def check(h):
        await h.run(0.6)
        assert h.world.mode == 17  # BRAKE
        mc = [e for e in h.ep.events if e.kind == "mode_change"]
        assert mc[0].detail == {"from": "LOITER", "to": "BRAKE", "by": "scenario"}
        await h.run(0.5)
        assert not h.world.armed
        hb = await h.heartbeat_now()
        assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED

    run([{"at_s": 0.5, "kind": "mode_change", "mode": "BRAKE"},
         {"at_s": 1.0, "kind": "disarm"}], 1.1, check)


def test_stream_rate_and_imu_rate():
    async def check(h):
        await h.run(1.0)
        n_att = h.client.counts["ATTITUDE_QUATERNION"]
        n_imu = h.client.counts["HIGHRES_IMU"]
        await h.run(1.0)
        assert h.client.counts["ATTITUDE_QUATERNION"] - n_att <= 21  # 20 Hz from t = 0.5
        assert 195 <= h.client.counts["HIGHRES_IMU"] - n_imu <= 201  # IMU at 200 Hz
        imu = h.client.of_type("HIGHRES_IMU")[-10:]
        steps = {b.time_usec - a.time_usec for a, b in zip(imu, imu[1:], strict=False)}
        assert steps == {5000}
        assert h.world.imu_rate_hz == 200.0

    run([{"at_s": 0.5, "kind": "stream_rate", "message": "ATTITUDE_QUATERNION", "rate_hz": 20},
         {"at_s": 0.5, "kind": "imu_rate", "rate_hz": 200}], 2.0, check)


def test_mocap_dropout_and_return():
    async def check(h):
        await h.run(1.0)
        n = h.client.counts["ATT_POS_MOCAP"]
        await h.run(1.0)  # dropout 1.0 .. 2.0 s
        assert h.client.counts["ATT_POS_MOCAP"] == n
        await h.run(0.5)
        assert h.client.counts["ATT_POS_MOCAP"] - n > 100  # back at 300 Hz
        ev = [e.detail["phase"] for e in h.ep.events if e.kind == "scenario"]
        assert ev == ["start", "end"]

    run([{"at_s": 1.0, "kind": "mocap_dropout", "duration_s": 1.0}], 2.5, check)


def test_reboot_restarts_boot_time_sequence_and_streams_and_disarms():
    async def check(h):
        await h.run(0.5)
        ack = await h.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 10000)  # ATTITUDE 100 Hz
        assert ack.result == M.MAV_RESULT_ACCEPTED
        await h.run(1.0)
        assert h.client.counts["ATTITUDE"] >= 40
        n_att = h.client.counts["ATTITUDE"]
        await h.run(1.0)  # reboot at 1.0 s, silent until 1.5 s
        imu = [m.time_usec for m in h.client.of_type("HIGHRES_IMU")]
        k = next(i for i in range(1, len(imu)) if imu[i] < imu[i - 1])
        assert imu[k - 1] > 990_000 and imu[k] < 5_000  # boot time from 0
        hb = [m for m in h.client.of_type("HEARTBEAT", src_component=1)][-1]
        assert hb.get_seq() < 200 and not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        assert h.client.counts["ATTITUDE"] == n_att  # the requested stream is gone
        assert not h.world.armed and h.world.truth.pos_ned_m[2] > -1.5 + 0.3  # falling
        assert [e.kind for e in h.ep.events if e.kind == "reboot"] == ["reboot"]

    run([{"at_s": 1.0, "kind": "reboot", "down_s": 0.5}], 2.0, check)


def test_reboot_stay_flying():
    async def check(h):
        await h.run(2.5)
        assert h.world.armed and h.world.mode == 5
        assert abs(h.world.truth.pos_ned_m[2] + 1.5) < 0.3

    run([{"at_s": 1.0, "kind": "reboot", "down_s": 0.5, "stay_flying": True}], 2.5, check)


def test_link_faults_duplicate_reorder_delay_garbage():
    async def check(h):
        await h.run(0.5)
        st = h.ep.faults.counts()
        assert st["out"]["duplicated"] > 10 and st["out"]["garbage"] > 10
        assert st["out"]["reordered"] > 10 and st["out"]["delayed"] == 0
        seqs = [m.get_seq() for m in h.client.of_type("HIGHRES_IMU")]
        assert any(b == a for a, b in zip(seqs, seqs[1:], strict=False))  # duplicates
        ap = [m.get_seq() for m in h.client.messages if m.get_srcComponent() == 1]
        assert any((b - a) % 256 > 128 for a, b in zip(ap, ap[1:], strict=False))  # reordered
        assert h.client.bad > 0  # garbage reached the client's parser
        await h.run(0.6)  # delay 0.1 s of every datagram from t = 0.5 s
        assert h.ep.faults.counts()["out"]["delayed"] > 100
        # input garbage: the vehicle counts and survives it
        await h.run(0.1)
        assert h.ep.stats.ticks == 1200

    run([{"at_s": 0.0, "kind": "link_fault", "duration_s": 0.5, "direction": "out",
          "duplicate": 0.05, "reorder": 0.05, "garbage": 0.05},
         {"at_s": 0.5, "kind": "link_fault", "duration_s": 0.5, "delay_s": 0.1}], 1.2, check)


def test_incoming_delay_shifts_arrival_and_garbage_is_counted():
    async def check(h):
        await h.run(0.1)
        h.send(h.mav.vision_position_estimate_encode(h.world.t_us, 0, 0, -1.5, 0, 0, 0))
        t_sent = h.world.t_us
        await h.run(0.2)
        ev = [e for e in h.ep.events if e.kind == "external_position_fused"]
        assert len(ev) == 1 and ev[0].t_us - t_sent == pytest.approx(50_000, abs=6_000)
        for _ in range(50):
            h.send(h.mav.vision_position_estimate_encode(h.world.t_us, 0, 0, -1.5, 0, 0, 0))
            await h.run(0.01)
        assert h.ep.faults.counts()["in"]["garbage"] > 5
        assert h.ep.stats.bad_packets_rx + h.ep.stats.truncated_rx > 0

    run([{"at_s": 0.0, "kind": "link_fault", "duration_s": 0.3, "direction": "in",
          "delay_s": 0.05},
         {"at_s": 0.3, "kind": "link_fault", "duration_s": 1.0, "direction": "in",
          "garbage": 0.5}], 1.0, check)


def test_gust_and_motor_loss_disturb_the_vehicle():
    async def check(h):
        await h.run(1.5)
        assert h.world.truth.wind_ned_m_s[0] == pytest.approx(5.0)
        assert h.world.truth.pos_ned_m[0] > 0.05  # blown north before the FC catches it
        await h.run(1.5)
        assert h.world.truth.wind_ned_m_s[0] == pytest.approx(0.0)
        u = h.world.motor_command
        assert u[0] > max(u[1], u[2], u[3]) + 0.02  # motor 1 works harder at 60 % thrust
        assert abs(h.world.truth.pos_ned_m[2] + 1.5) < 0.3  # still flying

    run([{"at_s": 0.5, "kind": "gust", "velocity_ned_m_s": [5, 0, 0], "duration_s": 1.5},
         {"at_s": 2.0, "kind": "motor_loss", "motor": 1, "thrust_fraction": 0.6}], 3.0, check)


def test_events_jsonl_beside_the_truth(tmp_path):
    async def check(h):
        await h.run(0.6)

    run([{"at_s": 0.2, "kind": "param_set", "name": "SIM_SP_TIMEOUT", "value": 0.3},
         {"at_s": 0.4, "kind": "mode_change", "mode": "BRAKE"}], 0.6, check,
        out_dir=tmp_path, personality="loopback")
    lines = [json.loads(x) for x in (tmp_path / "events.jsonl").read_text().splitlines()]
    kinds = [x["kind"] for x in lines]
    assert kinds.count("scenario") == 2 and "param_set" in kinds and "mode_change" in kinds
    assert (tmp_path / "truth.npz").exists()


def test_dynest_sim_runs_a_shipped_scenario_with_a_personality(tmp_path, capsys):
    """The command line: --scenario NAME --personality px4; the vehicle's record says so."""
    import json

    import yaml

    from dynest.tools.cli import main

    rc = main(["sim", "--scenario", "mocap_loss", "--personality", "px4", "--duration", "3",
               "--time-scale", "0", "--peer", "", "--out", str(tmp_path)])
    assert rc == 0
    events = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    scen = [e for e in events if e["kind"] == "scenario"]
    assert scen and scen[0]["t_us"] == 2_000_000
    meta = yaml.safe_load((tmp_path / "truth.yaml").read_text())
    assert meta["sim"]["mavlink"]["personality"] == "px4"
