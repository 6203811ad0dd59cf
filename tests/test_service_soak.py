"""A 10-minute simulated flight through the service core: memory and queues stay bounded.

At a stock ArduPilot's stream rates (IMU and motor outputs at 200 Hz, attitude 50 Hz, motion
capture 50 Hz; physics at 200 Hz so ten minutes take seconds), the service's resident memory
and every internal queue are compared between minute 2 and minute 10.
"""

from __future__ import annotations

import dataclasses
import gc

from _service_harness import CoreLoop, sim_config


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise AssertionError("no VmRSS")


def _sizes(core) -> dict[str, int]:
    est = core.estimator
    return {
        "imu_rate": len(core.imu_rate._t),
        "pending_fixes": len(est._pending),
        "rot_delay": len(est._rot_cmd),
        "thr_delay": len(est._thr_cmd),
        "status_texts": len(core.fc_status_texts),
        "rx_kinds": len(core.rx_counts),
        "counters": len(core.counters),
        "rejections": len(est.rejections),
        "timesync": len(core.timesync._pending),
    }


def test_ten_minutes_of_flight_keep_memory_and_queues_bounded():
    r = dataclasses.replace
    sim = sim_config()
    s = sim.mavlink.streams
    sim = r(sim, physics_rate_hz=200.0, imu=r(sim.imu, rate_hz=200.0),
            mocap=r(sim.mocap, rate_hz=50.0),
            mavlink=r(sim.mavlink, streams=r(s, highres_imu_hz=200.0, attitude_quaternion_hz=50.0)))
    loop = CoreLoop(sim, {"streams": {"imu_hz": 200.0, "attitude_hz": 50.0}}, keep=False)
    loop.run(120.0)
    gc.collect()
    rss2, sizes2 = _rss_mb(), _sizes(loop.core)
    loop.run(480.0)
    gc.collect()
    rss10, sizes10 = _rss_mb(), _sizes(loop.core)
    core = loop.core
    assert core.health() == "ok" and core.reset_counter == 0
    assert core.published["ODOMETRY"] > 0.95 * 50 * (600 - 2)
    for k, v in sizes10.items():
        assert v <= max(2 * sizes2[k], sizes2[k] + 8), (k, sizes2[k], v)
    growth = rss10 - rss2
    print(f"RSS {rss2:.1f} MB at 2 min, {rss10:.1f} MB at 10 min: {growth:+.1f} MB")
    assert growth < 10.0
