"""End to end over real loopback UDP: the daemon against the simulated vehicle (lockstep).

What the vehicle received is read from its own side (its link statistics and, where
recorded, the service's tlog read back with pymavlink).
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from pymavlink import mavutil

from _service_udp import UdpRig

pytestmark = pytest.mark.udp


def test_odometry_reaches_the_vehicle_and_the_tlog_records_both_ways(tmp_path):
    async def main():
        async with UdpRig(record_dir=tmp_path) as rig:
            await rig.run(5.0)
            return rig.ep.stats.as_dict(), rig.service.summary(), rig.ep.world.truth

    vstats, summary, truth = asyncio.run(main())
    n_odo = vstats["rx_by_name"].get("ODOMETRY", 0)
    # filters start after 1 s of IMU (rate measured); 50 Hz from then on
    assert 150 <= n_odo <= 210
    assert vstats["external_positions_applied"] == n_odo
    assert summary["rx_counts"]["HIGHRES_IMU"] >= 4900
    assert summary["health"] == "ok"
    files = sorted(tmp_path.glob("*.tlog"))
    assert files
    mlog = mavutil.mavlink_connection(str(files[0]))
    seen: dict[str, int] = {}
    last = None
    while True:
        m = mlog.recv_match()
        if m is None:
            break
        seen[m.get_type()] = seen.get(m.get_type(), 0) + 1
        if m.get_type() == "ODOMETRY":
            last = m
    assert seen.get("HIGHRES_IMU", 0) >= 4900  # received
    assert seen.get("ODOMETRY", 0) == n_odo  # sent
    assert np.allclose([last.x, last.y, last.z], truth.pos_ned_m, atol=0.02)


def test_random_and_mutated_bytes_do_not_crash_it():
    """10^5 datagrams of garbage and of valid packets with flipped bytes, into the service's
    port while it flies: it keeps estimating and publishing, and counts what it dropped."""
    import random
    import socket

    from pymavlink.dialects.v20 import ardupilotmega as M

    rng = random.Random(7)
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    templates = [
        M.MAVLink_highres_imu_message(1, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 20, 0x3F, 0),
        M.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3),
        M.MAVLink_servo_output_raw_message(1, 0, *([1500] * 8)),
        M.MAVLink_att_pos_mocap_message(1, [1, 0, 0, 0], 0, 0, -1, [float("nan")] + [0] * 20),
        M.MAVLink_timesync_message(0, 5),
        M.MAVLink_command_ack_message(511, 0, 0, 0, 0, 0),
    ]
    packets = [t.pack(mav) for t in templates]

    def junk(i: int) -> bytes:
        if i % 3 == 0:
            return rng.randbytes(rng.randrange(1, 300))
        p = bytearray(rng.choice(packets))
        for _ in range(rng.randrange(1, 4)):
            p[rng.randrange(len(p))] = rng.randrange(256)
        if i % 3 == 2:
            p = p[: rng.randrange(1, len(p))]
        return bytes(p)

    async def main():
        async with UdpRig() as rig:
            await rig.run(2.0)
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setblocking(False)
            sent = 0
            try:
                for i in range(100_000):
                    try:
                        s.sendto(junk(i), ("127.0.0.1", rig.port))
                        sent += 1
                    except BlockingIOError:
                        await asyncio.sleep(0)
                    if i % 200 == 0:
                        await rig.run(0.01)
            finally:
                s.close()
            n0 = rig.ep.stats.as_dict()["rx_by_name"].get("ODOMETRY", 0)
            await rig.run(1.0)
            n1 = rig.ep.stats.as_dict()["rx_by_name"].get("ODOMETRY", 0)
            return sent, rig.service.summary(), n1 - n0

    sent, summary, after = asyncio.run(main())
    assert sent > 90_000
    assert after >= 45  # still publishing at 50 Hz after the storm
    link = summary["link"]
    dropped = sum(v for k, v in link.items() if k in (
        "bad_crc", "malformed", "truncated", "unknown_msgid", "duplicates"))
    assert dropped > 30_000
    assert summary["counters"].get("handler_error", 0) == 0
    assert summary["health"] == "ok"


def _fly_figure_eight(source: str) -> tuple[float, float]:
    """RMS tracking error (m, mean over axes) of the figure-eight on 10 Hz motion capture,
    and of the FC's own position estimate, with the FC's position source ``source``
    (``mocap``: the raw 10 Hz fixes; ``external``: the service's ODOMETRY)."""
    import dataclasses

    from dynest.tools.sim.fc.trajectories import make_trajectory

    from _service_harness import sim_config

    r = dataclasses.replace
    sim = sim_config(seed=5)
    sim = r(sim, mocap=r(sim.mocap, rate_hz=10.0), fc=r(sim.fc, position_source=source),
            trajectory=r(sim.trajectory, name="figure_eight", auto_start=False))

    async def main():
        async with UdpRig(sim) as rig:
            await rig.run(3.0)  # the filters converge in hover
            w = rig.ep.world
            traj = make_trajectory("figure_eight", tuple(sim.trajectory.start_pos_ned_m), 0.0,
                                   config=sim.trajectory)
            assert w.fc.start_trajectory(traj, w.t_us)
            err, est = [], []
            end = w.t_us + int(traj.duration_s * 1e6)
            while w.t_us < end:
                await rig.run(0.01)
                tg = w.fc.targets
                if tg.pos_ned_m is not None:
                    err.append(np.subtract(w.truth.pos_ned_m, tg.pos_ned_m))
                    est.append(np.subtract(w.truth.pos_ned_m, w.position_estimate[0]))
            return np.array(err), np.array(est), rig.ep.world.external_position_active

    err, est, ext = asyncio.run(main())
    assert ext == (source == "external")
    return float(np.sqrt((err**2).mean())), float(np.sqrt((est**2).mean()))


def test_figure_eight_on_10hz_mocap_tracks_as_well_on_the_services_odometry():
    track_raw, _ = _fly_figure_eight("mocap")
    track_dynest, est_dynest = _fly_figure_eight("external")
    # the same vehicle, seed and trajectory: only the FC's position source differs
    assert track_dynest <= 1.02 * track_raw, (track_dynest, track_raw)
    assert est_dynest < 0.01


def test_vision_messages_and_the_acceleration_on_a_second_endpoint():
    """publish.message vision: VISION_POSITION_ESTIMATE + VISION_SPEED_ESTIMATE to the
    vehicle; the filtered acceleration (LOCAL_POSITION_NED_COV) to a second endpoint."""
    from dynest.tools.sim.link.client import MavClient

    async def main():
        sink = MavClient(system_id=1, component_id=50)
        await sink.start()
        try:
            svc = {"publish": {"message": "vision",
                               "accel_endpoint": f"udpout:127.0.0.1:{sink.port}"}}
            async with UdpRig(service=svc) as rig:
                await rig.run(4.0)
                return rig.ep.stats.as_dict(), sink.of_type("LOCAL_POSITION_NED_COV"), \
                    rig.ep.world.truth
        finally:
            sink.close()

    vstats, acc, truth = asyncio.run(main())
    rx = vstats["rx_by_name"]
    assert rx.get("VISION_POSITION_ESTIMATE", 0) >= 100
    assert rx.get("VISION_SPEED_ESTIMATE", 0) == rx["VISION_POSITION_ESTIMATE"]
    assert rx.get("ODOMETRY", 0) == 0 and rx.get("LOCAL_POSITION_NED_COV", 0) == 0
    assert vstats["external_positions_applied"] == rx["VISION_POSITION_ESTIMATE"]
    assert len(acc) >= 100
    a = acc[-1]
    assert np.allclose([a.x, a.y, a.z], truth.pos_ned_m, atol=0.02)
    assert abs(a.az) < 3.0  # inertial acceleration in hover, not specific force (-g)
