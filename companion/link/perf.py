"""Receive cost of a link on this machine: ``python -m dynest.companion.link.perf``.

Sends the service's input mix (HIGHRES_IMU 1 kHz, SERVO_OUTPUT_RAW 1 kHz,
ATTITUDE_QUATERNION 250 Hz, ATT_POS_MOCAP 300 Hz) as datagrams to a ``udpin`` link on
127.0.0.1 and times the link's read path (``recvfrom`` + decode + duplicate check +
counters + callback, optionally a recorder tap) batch by batch, the sender's cost
excluded. Also times the codec alone on the same packets. Reports microseconds per packet
and the share of one core the mix costs.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import socket
import statistics
import tempfile
import time
from typing import Any

from dynest.companion.link.base import mavlink2 as M

__all__ = ["input_mix", "measure_rx_cost"]

MIX_HZ = {"HIGHRES_IMU": 1000, "SERVO_OUTPUT_RAW": 1000, "ATTITUDE_QUATERNION": 250,
          "ATT_POS_MOCAP": 300}


def input_mix(seconds: float = 1.0) -> list[bytes]:
    """Packets of the input mix for ``seconds`` of flight, interleaved by time."""
    fc = M.MAVLink(None, srcSystem=1, srcComponent=1)
    mocap = M.MAVLink(None, srcSystem=1, srcComponent=197)
    events: list[tuple[float, int, Any, Any]] = []
    for k, (name, hz) in enumerate(MIX_HZ.items()):
        for i in range(int(seconds * hz)):
            t_us = int(i * 1e6 / hz)
            if name == "HIGHRES_IMU":
                msg = M.MAVLink_highres_imu_message(
                    t_us, 0.1, -0.2, -9.8, 0.01, 0.02, 0.03, 0, 0, 0, 1013.0, 0, 0, 25.0, 0x3F, 0
                )
            elif name == "SERVO_OUTPUT_RAW":
                msg = M.MAVLink_servo_output_raw_message(
                    t_us & 0xFFFFFFFF, 0, 1500, 1510, 1490, 1505, 0, 0, 0, 0,
                    0, 0, 0, 0, 0, 0, 0, 0,
                )
            elif name == "ATTITUDE_QUATERNION":
                msg = M.MAVLink_attitude_quaternion_message(
                    t_us // 1000, 1.0, 0.01, 0.02, 0.03, 0.1, 0.2, 0.3, [0.0] * 4
                )
            else:
                msg = M.MAVLink_att_pos_mocap_message(
                    t_us, [1.0, 0.0, 0.0, 0.0], 0.5, -0.2, -1.0, [float("nan")] + [0.0] * 20
                )
            events.append((t_us, k, msg, mocap if name == "ATT_POS_MOCAP" else fc))
    events.sort(key=lambda e: (e[0], e[1]))
    out = []
    for _, _, msg, mav in events:
        out.append(msg.pack(mav))
        mav.seq = (mav.seq + 1) & 0xFF
    return out


async def _measure(packets: list[bytes], batch: int, record: bool) -> dict[str, Any]:
    from dynest.companion.link import open_link
    from dynest.companion.recorder import TlogRecorder

    link = open_link("udpin:127.0.0.1:0", system_id=255)
    received = [0]

    def on_message(msg: Any) -> None:
        received[0] += 1

    tmp = tempfile.TemporaryDirectory() if record else None
    rec = TlogRecorder(tmp.name) if tmp is not None else None
    if rec is not None:
        link.taps.append(rec.record)
    await link.start(on_message)
    loop = asyncio.get_running_loop()
    loop.remove_reader(link._sock.fileno())  # read only when timed below
    dest = link.local_address
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    per_packet: list[float] = []
    total_ns = 0
    clock = time.perf_counter_ns
    try:
        for start in range(0, len(packets), batch):
            chunk = packets[start:start + batch]
            for p in chunk:
                tx.sendto(p, dest)
            before = received[0]
            t0 = clock()
            link._on_readable()
            dt = clock() - t0
            got = received[0] - before
            if got != len(chunk):
                raise RuntimeError(f"lost {len(chunk) - got} datagrams on loopback")
            total_ns += dt
            per_packet.append(dt / 1000 / len(chunk))
        stats = link.stats.as_dict()
        # the codec alone on the same bytes (no socket)
        codec = link.codec
        deliver = link._deliver
        t0 = clock()
        for p in packets:
            codec.feed_datagram(p, deliver)
        codec_ns = clock() - t0
    finally:
        tx.close()
        await link.close()
        if rec is not None:
            rec.close()
        if tmp is not None:
            tmp.cleanup()
    rate = sum(MIX_HZ.values())
    median = statistics.median(per_packet)
    return {
        "packets": len(packets),
        "rx_us_per_packet_median": round(median, 2),
        "rx_us_per_packet_mean": round(total_ns / 1000 / len(packets), 2),
        "codec_us_per_packet": round(codec_ns / 1000 / len(packets), 2),
        "mix_packets_per_s": rate,
        "core_share_at_mix_rate": round(median * rate / 1e6, 4),
        "with_recorder": record,
        "stats": stats,  # of the UDP part
    }


def measure_rx_cost(seconds: float = 2.0, *, batch: int = 100, record: bool = False) -> dict:
    """Run the measurement (see the module docstring) in its own event loop."""
    return asyncio.run(_measure(input_mix(seconds), batch, record))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=4.0, help="seconds of the input mix")
    ap.add_argument("--record", action="store_true", help="with a TlogRecorder tap")
    args = ap.parse_args(argv)
    res = measure_rx_cost(args.seconds, record=args.record)
    res.pop("stats")
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
