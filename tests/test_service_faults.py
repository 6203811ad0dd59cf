"""The daemon through the loopback vehicle's scripted faults, over real UDP (lockstep).

Each shipped scenario: the service keeps running, says what happened (log, counters) and
recovers; what the vehicle fused is read from the vehicle's own event record.
"""

from __future__ import annotations

import asyncio
import logging

import numpy as np
import pytest

from dynest.tools.sim.scenario import load_scenario

from _service_udp import UdpRig

pytestmark = pytest.mark.udp

FAST = {"streams": {"rate_window_s": 0.5}}


def _run(scenario: str, seconds: float, service: dict | None = None, sim=None, **kw):
    async def main():
        async with UdpRig(sim, service={**FAST, **(service or {})},
                          scenario=load_scenario(scenario), **kw) as rig:
            await rig.run(seconds)
            return rig

    return asyncio.run(main())


def test_mocap_loss_pauses_odometry_and_resumes_with_reset_counter(caplog):
    caplog.set_level(logging.INFO, "dynest.service")
    rig = _run("mocap_loss", 9.0)  # mocap gone from 2 s to 7 s
    odo = rig.fused()
    t = np.array([e.t_us for e in odo]) * 1e-6
    rc = np.array([e.detail["reset_counter"] for e in odo])
    assert ((t > 2.6) & (t < 7.0)).sum() == 0  # stopped within the 0.5 s timeout
    assert ((t > 2.0) & (t <= 2.6)).sum() >= 20  # coasting before that
    assert (rc[t < 2.0] == 0).all() and (rc[t > 7.1] == 1).all()
    assert (t > 7.1).sum() >= 80  # back at 50 Hz
    assert "position source stale" in caplog.text and "position source back" in caplog.text
    assert rig.core.health() == "ok"


def test_fc_reboot_resets_the_filters_and_requests_streams_again(caplog):
    rig = _run("fc_reboot", 7.0)  # reboot at 3 s, 1 s down, boot time from 0
    core = rig.core
    assert core.counters["fc_reboot"] == 1
    assert "rebooted" in caplog.text
    cmds = [e for e in rig.ep.events if e.kind == "command"
            and e.detail.get("command") == 511 and e.t_us > 3_000_000]
    assert len(cmds) >= 3  # IMU, attitude, actuators requested again after the reboot
    odo = rig.fused()
    after = [e for e in odo if e.t_us > 4_000_000]
    assert len(after) >= 50
    assert after[-1].detail["time_usec"] < 3_100_000  # on the new boot clock
    assert after[-1].detail["reset_counter"] >= 1
    assert core.health() == "ok"
    e = core.last_estimate
    assert np.allclose(e.pos_ned_m, rig.ep.world.truth.pos_ned_m, atol=0.02)


def test_heartbeat_loss_and_link_cut_reconnect(caplog):
    # 2-5 s: heartbeat only (streams flow); 7-9 s: the whole link cut
    rig = _run("heartbeat_loss", 11.0, {"flight_controller": {"heartbeat_timeout_s": 1.5}})
    core = rig.core
    assert core.counters["fc_heartbeat_missing"] == 1
    assert core.counters["fc_lost"] == 1 and core.counters["connections"] == 2
    assert "no HEARTBEAT" in caplog.text and "flight controller lost" in caplog.text
    odo = rig.fused()
    t = np.array([e.t_us for e in odo]) * 1e-6
    assert ((t > 2.5) & (t < 5.0)).sum() >= 100  # streams flowed: odometry went on
    assert ((t > 7.1) & (t < 9.0)).sum() == 0
    assert (t > 9.5).sum() >= 50 and core.health() == "ok"


def test_link_faults_are_counted_and_survived():
    rig = _run("link_faults", 9.5)
    s = rig.service.summary()
    link = s["link"]
    assert link["duplicates"] > 100  # 20 % duplicated for 2 s
    assert link["bad_crc"] + link["malformed"] + link["truncated"] > 10  # garbage
    rej = s["filter_rejections"]
    assert rej.get("imu_backwards", 0) + rej.get("imu_duplicate", 0) > 10  # reordered
    assert s["counters"].get("handler_error", 0) == 0
    odo = rig.fused()
    t = np.array([e.t_us for e in odo]) * 1e-6
    assert (t > 8.5).sum() >= 40 and rig.core.health() == "ok"


def test_imu_rate_changes_rebuild_the_filters_at_the_achieved_rate(caplog):
    rig = _run("imu_rate", 8.0)  # 1000 -> 400 (2 s) -> 200 (4 s) -> 1000 Hz (6 s)
    assert caplog.text.count("IMU rate changed") == 3
    assert rig.core.estimator_rate_hz == pytest.approx(1000.0, rel=0.02)
    odo = rig.fused()
    t = np.array([e.t_us for e in odo]) * 1e-6
    for lo, hi in ((2.5, 4.0), (4.6, 6.0), (6.6, 8.0)):
        assert ((t > lo) & (t < hi)).sum() >= 0.8 * 50 * (hi - lo)
    assert odo[-1].detail["reset_counter"] == 3


def test_gust_and_motor_loss_keep_the_estimate_healthy():
    rig = _run("gust_motor_loss", 8.0)
    assert rig.core.health() == "ok"
    odo = rig.fused()
    assert len(odo) >= 0.9 * 50 * 7.0
    e = rig.core.last_estimate
    truth = rig.ep.world.truth
    assert np.allclose(e.pos_ned_m, truth.pos_ned_m, atol=0.01)


def test_ardupilot_reboot_comes_back_with_its_streams_off_and_they_are_requested_again(caplog):
    """ArduPilot reboots with every stream off (its SRx_ defaults): the service sees the FC
    speak without IMU, requests the streams again, then sees the reboot on the IMU's clock."""
    import dataclasses

    from _service_harness import sim_config

    sim = sim_config()
    sim = dataclasses.replace(sim, mavlink=dataclasses.replace(sim.mavlink,
                                                               personality="ardupilot"))
    rig = _run("fc_reboot", 10.0, {"profile": "auto"}, sim=sim)
    core = rig.core
    assert core.counters["imu_stream_lost"] >= 1
    assert core.counters["fc_reboot"] == 1
    assert "requesting its streams again" in caplog.text
    after = [e for e in rig.fused() if e.t_us > 7_000_000]
    assert len(after) >= 100 and after[-1].detail["reset_counter"] >= 1
    assert core.health() == "ok"
