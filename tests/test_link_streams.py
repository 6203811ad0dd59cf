"""The simulated vehicle streams every message at its configured rate (measured in sim time
from the messages' own timestamps) and obeys MAV_CMD_SET_MESSAGE_INTERVAL."""

from __future__ import annotations

import asyncio

import pytest
from _sim_harness import MOCAP_COMP, Harness, make_config

from dynest.tools.sim.link.codec import mavlink2 as M

pytestmark = pytest.mark.udp


def _in_window(values, lo, hi):
    return sum(1 for v in values if lo <= v < hi)


def test_every_stream_at_its_rate():
    async def main():
        async with Harness() as h:
            await h.run(2.0)
            c = h.client
            imu = [m.time_usec for m in c.of_type("HIGHRES_IMU", src_component=1)]
            servo = [m.time_usec for m in c.of_type("SERVO_OUTPUT_RAW", src_component=1)]
            attq = [m.time_boot_ms * 1000 for m in c.of_type("ATTITUDE_QUATERNION")]
            mocap = [m.time_usec for m in c.of_type("ATT_POS_MOCAP", src_component=MOCAP_COMP)]
            lpos = [m.time_boot_ms * 1000 for m in c.of_type("LOCAL_POSITION_NED")]
            systime = c.of_type("SYSTEM_TIME")
            hb_ap = c.of_type("HEARTBEAT", src_component=1)
            hb_mocap = c.of_type("HEARTBEAT", src_component=MOCAP_COMP)
            # one simulated second in the middle of the run
            lo, hi = 500_000, 1_500_000
            assert _in_window(imu, lo, hi) == 1000
            assert _in_window(servo, lo, hi) == 1000
            assert _in_window(attq, lo, hi) == 250
            assert abs(_in_window(mocap, lo, hi) - 300) <= 1
            assert _in_window(lpos, lo, hi) == 50
            assert 2 <= len(systime) <= 3 and 2 <= len(hb_ap) <= 3
            assert 2 <= len(hb_mocap) <= 3
            assert not c.of_type("ATT_POS_MOCAP", src_component=1)  # only from the bridge
            # timestamps: strictly increasing IMU sample times on the 1 ms grid
            assert all(b - a == 1000 for a, b in zip(imu, imu[1:], strict=False))
            # HIGHRES_IMU content: accel + gyro + temperature, ~1 g up while hovering
            m = c.of_type("HIGHRES_IMU")[-1]
            assert m.fields_updated == 0x103F
            assert -11.0 < m.zacc < -8.5
            # SYSTEM_TIME: epoch at boot + sim time
            st = systime[-1]
            assert st.time_unix_usec == 1_700_000_000_000_000 + st.time_boot_ms * 1000
            # HEARTBEAT: quadrotor, ArduPilot, armed, LOITER
            hb = hb_ap[-1]
            assert hb.type == M.MAV_TYPE_QUADROTOR
            assert hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
            assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
            assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            assert hb.custom_mode == 5
            assert hb.system_status == M.MAV_STATE_ACTIVE
            assert hb_mocap[-1].autopilot == M.MAV_AUTOPILOT_INVALID
            # SERVO_OUTPUT_RAW: four motors near hover, the rest unused
            s = c.of_type("SERVO_OUTPUT_RAW")[-1]
            assert all(1200 < p < 1800 for p in (s.servo1_raw, s.servo2_raw, s.servo3_raw,
                                                  s.servo4_raw))
            assert s.servo5_raw == 0
            # battery telemetry
            b = h.last("BATTERY_STATUS")
            assert 10_000 < b.voltages[0] < 17_000 and b.voltages[1] == 65535
            ss = h.last("SYS_STATUS")
            assert abs(ss.voltage_battery - b.voltages[0]) < 50
            assert h.ep.stats.tx_dropped == 0

    asyncio.run(main())


def test_all_messages_are_mavlink2_with_our_ids():
    async def main():
        async with Harness() as h:
            await h.run(0.3)
            msgs = h.client.messages
            assert msgs
            for m in msgs:
                assert m.get_msgbuf()[0] == 0xFD  # MAVLink2 framing
                assert m.get_srcSystem() == 1
                assert m.get_srcComponent() in (1, MOCAP_COMP)
            # sequence numbers per component increase by one (no loss on loopback)
            for comp in (1, MOCAP_COMP):
                seqs = [m.get_seq() for m in msgs if m.get_srcComponent() == comp]
                assert all((b - a) % 256 == 1 for a, b in zip(seqs, seqs[1:], strict=False))

    asyncio.run(main())


def test_set_message_interval_changes_rate_and_is_acked():
    async def main():
        async with Harness() as h:
            await h.run(0.2)
            # HIGHRES_IMU to 200 Hz
            ack = await h.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 105, 5000)
            assert ack.result == M.MAV_RESULT_ACCEPTED
            assert ack.target_system == 255 and ack.target_component == 190
            h.client.clear()
            await h.run(1.0)
            imu = [m.time_usec for m in h.client.of_type("HIGHRES_IMU")]
            assert abs(len(imu) - 200) <= 1
            assert all(b - a == 5000 for a, b in zip(imu, imu[1:], strict=False))
            # GET_MESSAGE_INTERVAL reports it
            ack = await h.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, 105)
            assert ack.result == M.MAV_RESULT_ACCEPTED
            mi = h.last("MESSAGE_INTERVAL")
            assert (mi.message_id, mi.interval_us) == (105, 5000)
            # -1 disables, 0 restores the default
            ack = await h.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 105, -1)
            assert ack.result == M.MAV_RESULT_ACCEPTED
            h.client.clear()
            await h.run(0.2)
            assert not h.client.of_type("HIGHRES_IMU")
            await h.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 105, 0)
            h.client.clear()
            await h.run(0.5)
            assert abs(len(h.client.of_type("HIGHRES_IMU")) - 500) <= 2
            # ATTITUDE (off by default) on at 50 Hz; ATT_POS_MOCAP decimated to 100 Hz
            await h.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 20000)
            ack = await h.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 138, 10000)
            assert ack.result == M.MAV_RESULT_ACCEPTED
            h.client.clear()
            await h.run(1.0)
            assert abs(len(h.client.of_type("ATTITUDE")) - 50) <= 1
            assert abs(len(h.client.of_type("ATT_POS_MOCAP")) - 100) <= 2
            # a message the vehicle cannot stream: FAILED
            ack = await h.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000)
            assert ack.result == M.MAV_RESULT_FAILED
            # faster than the physics: clamped to one per tick
            await h.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 31, 100)
            h.client.clear()
            await h.run(0.2)
            assert abs(len(h.client.of_type("ATTITUDE_QUATERNION")) - 200) <= 1

    asyncio.run(main())


def test_request_message_and_capabilities():
    async def main():
        async with Harness() as h:
            await h.run(0.05)
            ack = await h.command(M.MAV_CMD_REQUEST_MESSAGE, 148)
            assert ack.result == M.MAV_RESULT_ACCEPTED
            av = h.last("AUTOPILOT_VERSION")
            assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            ack = await h.command(M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
            assert ack.result == M.MAV_RESULT_ACCEPTED
            ack = await h.command(M.MAV_CMD_REQUEST_MESSAGE, 147)
            assert ack.result == M.MAV_RESULT_ACCEPTED
            ack = await h.command(M.MAV_CMD_REQUEST_MESSAGE, 12345)
            assert ack.result == M.MAV_RESULT_FAILED

    asyncio.run(main())


def test_timesync_answered_and_requested():
    async def main():
        async with Harness() as h:
            await h.run(0.1)
            t_before = h.world.t_us
            h.send(h.mav.timesync_encode(0, 123456789))
            await h.run(0.01)
            replies = [m for m in h.client.of_type("TIMESYNC") if m.ts1 == 123456789]
            assert len(replies) == 1
            tc1 = replies[0].tc1
            assert t_before * 1000 <= tc1 <= h.world.t_us * 1000  # sim time in ns
            # our own requests (tc1 = 0, ts1 = sim ns) at 1 Hz: answer one, the sim measures RTT
            await h.run(1.0)
            reqs = [m for m in h.client.of_type("TIMESYNC") if m.tc1 == 0]
            assert reqs
            h.send(h.mav.timesync_encode(999, reqs[-1].ts1))
            await h.run(0.01)
            st = h.ep.stats
            assert st.timesync_responses_rx == 1
            assert st.timesync_rtt_us_last is not None and st.timesync_rtt_us_last >= 0

    asyncio.run(main())


def test_servo_output_raw_uses_imu_rate_by_default_and_can_be_set():
    cfg = make_config()
    streams = cfg.mavlink.streams
    import dataclasses

    cfg2 = dataclasses.replace(
        cfg,
        mavlink=dataclasses.replace(
            cfg.mavlink,
            streams=dataclasses.replace(streams, highres_imu_hz=500.0, servo_output_raw_hz=None,
                                        attitude_quaternion_hz=0.0),
        ),
    )

    async def main():
        async with Harness(cfg2) as h:
            await h.run(1.0)
            assert abs(len(h.client.of_type("SERVO_OUTPUT_RAW")) - 500) <= 1
            assert abs(len(h.client.of_type("HIGHRES_IMU")) - 500) <= 1
            assert not h.client.of_type("ATTITUDE_QUATERNION")

    asyncio.run(main())


def test_imu_slower_than_the_stream_is_not_duplicated():
    import dataclasses

    cfg = make_config()
    cfg = dataclasses.replace(
        cfg,
        imu=dataclasses.replace(cfg.imu, rate_hz=500.0),
        attitude_estimator=dataclasses.replace(cfg.attitude_estimator, sample_rate_hz=500.0),
    )

    async def main():
        async with Harness(cfg) as h:
            await h.run(1.0)
            t = [m.time_usec for m in h.client.of_type("HIGHRES_IMU")]
            assert abs(len(t) - 500) <= 1 and len(set(t)) == len(t)
            # stamped with the measurement time (1 ms latency): after the boot sample
            # (t = 0, delivered at 1 ms... the 2 ms tick), every 2 ms
            assert all(b - a == 2000 for a, b in zip(t[1:], t[2:], strict=False))
            # the servo outputs still come at their own (1 kHz) rate
            assert abs(len(h.client.of_type("SERVO_OUTPUT_RAW")) - 1000) <= 1

    asyncio.run(main())
