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
