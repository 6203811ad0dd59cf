"""Garbage, truncated packets, messages for other systems, NaN setpoints: the vehicle counts
them, ignores them and keeps streaming. (MAVLink1 is counted and accepted with the MAVLink2
checks: test_link_mavlink1.py.)"""

from __future__ import annotations

import asyncio
import math
import random

import pytest
from _sim_harness import Harness

from dynest.tools.sim.link.codec import Decoder, Encoder
from dynest.tools.sim.link.codec import mavlink2 as M

GUIDED = 4
CUSTOM = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def test_decoder_never_raises_and_counts():
    e = Encoder(255, 190)
    d = Decoder()
    hb = e.pack(e.mav.heartbeat_encode(6, 8, 0, 0, 0))
    imu = e.pack(e.mav.highres_imu_encode(1, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F))
    r = d.decode(hb + imu)
    assert len(r.messages) == 2 and r.bad == r.truncated == 0
    assert d.decode(hb[:-3]).truncated == 1
    bad = bytearray(imu)
    bad[12] ^= 0xFF
    assert d.decode(bytes(bad)).bad == 1
    r = d.decode(b"\x00garbage" + hb)
    assert r.bad == 1 and len(r.messages) == 1
    v1 = e.mav.heartbeat_encode(6, 8, 0, 0, 0).pack(e.mav, force_mavlink1=True)
    r = d.decode(v1)
    assert r.mavlink1 == 1 and len(r.messages) == 1
    rng = random.Random(3)
    for _ in range(3000):
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 300)))
        if rng.random() < 0.5:
            data = bytes([0xFD]) + data
        d.decode(data)
    # state is clean after garbage
    assert len(d.decode(hb).messages) == 1


@pytest.mark.udp
def test_hostile_input_does_not_stop_the_vehicle():
    async def main():
        async with Harness() as h:
            await h.run(0.2)
            await h.command(M.MAV_CMD_DO_SET_MODE, CUSTOM, GUIDED)
            rng = random.Random(11)
            enc = Encoder(255, 190)
            good = enc.pack(enc.mav.heartbeat_encode(6, 8, 0, 0, 0))
            nan = float("nan")
            for k in range(100):
                h.send_raw(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 400))))
                h.send_raw(bytes([0xFD]) + bytes(rng.randrange(256) for _ in range(20)))
                h.send_raw(good[: rng.randrange(1, len(good))])  # truncated
                if k % 10 == 0:
                    h.send_raw(b"")
                    # MAVLink1 heartbeat and a MAVLink1 command
                    h.send_raw(enc.mav.heartbeat_encode(6, 8, 0, 0, 0).pack(
                        enc.mav, force_mavlink1=True))
                    # for another system / component: ignored, no ACK
                    h.send(h.mav.command_long_encode(42, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0))
                    h.send(h.mav.command_long_encode(1, 77, 400, 0, 0, 21196, 0, 0, 0, 0, 0))
                    # NaN / inf / zero-quaternion / partial-mask setpoints
                    h.send(h.mav.set_attitude_target_encode(0, 1, 1, 7 | 64, [nan, 0, 0, 0],
                                                            0, 0, 0, 0))
                    h.send(h.mav.set_attitude_target_encode(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0,
                                                            nan))
                    h.send(h.mav.set_attitude_target_encode(0, 1, 1, 7 | 64, [0, 0, 0, 0],
                                                            0, 0, 0, 0))
                    h.send(h.mav.set_attitude_target_encode(0, 1, 1, 128 | 1, [1, 0, 0, 0],
                                                            0, 1.0, 0, 0.5))
                    h.send(h.mav.set_position_target_local_ned_encode(
                        0, 1, 1, 1, 0b110111111000, nan, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0))
                    h.send(h.mav.set_position_target_local_ned_encode(
                        0, 1, 1, 1, 0b110111111011, 0, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0))
                    h.send(h.mav.set_actuator_control_target_encode(
                        0, 0, 1, 1, [math.inf, nan, nan, nan, 0, 0, 0, 0]))
                    h.send(h.mav.odometry_encode(0, 20, 12, nan, 0, 0, [1, 0, 0, 0], 0, 0, 0,
                                                 0, 0, 0, [0] * 21, [0] * 21))
                    h.send(h.mav.command_long_encode(1, 1, 511, 0, nan, nan, 0, 0, 0, 0, 0))
                await h.run(0.005)
            # the NaN SET_MESSAGE_INTERVAL was answered (DENIED), the foreign commands were not
            denied = [a for a in h.acks(511) if a.result == M.MAV_RESULT_DENIED]
            assert len(denied) == 10
            assert not h.acks(400)
            h.client.clear()
            await h.run(0.5)
            st = h.ep.stats
            # still streaming at full rate, still flying, still GUIDED
            assert abs(len(h.client.of_type("HIGHRES_IMU")) - 500) <= 1
            assert h.world.armed and h.world.mode == GUIDED
            z = h.world.truth.pos_ned_m[2]
            assert -2.5 < z < -0.5
            assert st.bad_packets_rx > 100
            assert st.truncated_rx > 50
            assert st.mavlink1_rx >= 10
            assert st.wrong_target_rx == 20
            assert st.invalid_setpoints_rx >= 10 * 7
            assert st.handler_errors == 0

    asyncio.run(main())


@pytest.mark.udp
def test_replies_go_to_the_last_sender_and_peer_none_waits():
    """With no peer configured the vehicle streams to whoever talked to it last."""
    import dataclasses

    from _sim_harness import make_config

    from dynest.tools.sim.link.client import MavClient
    from dynest.tools.sim.link.endpoint import SimEndpoint

    cfg = make_config()
    cfg = dataclasses.replace(cfg, mavlink=dataclasses.replace(cfg.mavlink, peer=""))

    async def main():
        async with MavClient() as c:
            ep = SimEndpoint(cfg, paced=False)
            await ep.start()
            try:
                await ep.advance(0.1)
                await asyncio.sleep(0)
                assert c.datagrams == 0 and ep.destinations == ()
                c.send(c.mav.heartbeat_encode(6, 8, 0, 0, 0), ep.address)
                await ep.advance(0.2)
                for _ in range(3):
                    await asyncio.sleep(0)
                assert c.counts["HIGHRES_IMU"] >= 190
            finally:
                await ep.stop()

    asyncio.run(main())


def test_long_statustext_is_chunked():
    from types import SimpleNamespace

    from dynest.tools.sim.link.telemetry import Telemetry

    tel = Telemetry(SimpleNamespace(t_us=0), Encoder(1, 1), Encoder(1, 158),
                    unix_time_at_boot_us=0)
    text = "x" * 50 + "y" * 30
    pkts = tel.statustexts(4, text)
    msgs = [Decoder().decode(p).messages[0] for p in pkts]
    assert len(msgs) == 2 and {m.id for m in msgs} == {1}
    assert [m.chunk_seq for m in msgs] == [0, 1]
    assert "".join(m.text for m in msgs) == text
    assert len(tel.statustexts(6, "short")) == 1
