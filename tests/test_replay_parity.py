"""Record / replay parity: a flight of ``dynest run`` (the daemon over real loopback UDP
against the simulated vehicle, its tlog recorder on) replayed from its own tlog publishes
exactly the estimates the service published live.

Given the service's recording, when ``dynest replay`` runs it through the same codec, core and
filters on the records' stamps, then every ODOMETRY and LOCAL_POSITION_NED_COV the service
sent is matched by one of the replay's with the same ``time_usec`` and the same float32 values
(tolerance 1e-6, found bit-identical), and none is extra; and the replay's last estimate is the
live core's last estimate.
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from _service_udp import UdpRig
from dynest.tools.replay.tlog import replay_tlog

pytestmark = pytest.mark.udp


def test_replaying_the_service_tlog_reproduces_what_it_published(tmp_path):
    async def main():
        async with UdpRig(record_dir=tmp_path) as rig:
            await rig.run(5.0)
            return rig

    rig = asyncio.run(main())
    live = rig.core
    n_odo = rig.ep.stats.as_dict()["rx_by_name"]["ODOMETRY"]
    files = sorted(tmp_path.glob("*.tlog"))
    assert len(files) == 1
    res = replay_tlog(files[0], rig.settings, rig.filters, live.model)
    assert res.ok and not res.problems
    odo = res.parity["ODOMETRY"]
    cov = res.parity["LOCAL_POSITION_NED_COV"]
    assert odo["recorded"] == n_odo >= 150
    assert odo["replayed"] == odo["matched"] == odo["recorded"]
    assert cov["replayed"] == cov["matched"] == cov["recorded"] >= 150
    assert odo["max_abs_diff"] <= 1e-6 and cov["max_abs_diff"] <= 1e-6
    assert odo["reset_counter_differs"] == 0
    # the estimate the live core last made is the replay's last row
    e = live.last_estimate
    last = res.table[-1]
    assert last[0] == pytest.approx(e.t_us * 1e-6, abs=1e-9)
    assert np.array_equal(last[10:13], e.pos_ned_m) and np.array_equal(last[1:5],
                                                                       e.q_ned_from_body)
