"""The service core against the simulated vehicle's protocol core, in lockstep (no sockets).

Connection, stream requests, publishing (frames, rate, covariance, reset_counter), the
position-source timeout, a flight-controller reboot, link loss and return, IMU rates from
1 kHz to too slow, and a missing vehicle model.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from _service_harness import CoreLoop, sim_config


def _cov(tri: list[float], n: int = 6) -> np.ndarray:
    c = np.zeros((n, n))
    c[np.triu_indices(n)] = tri
    return c + np.triu(c, 1).T


@pytest.fixture(scope="module")
def hover():
    loop = CoreLoop()
    loop.run(6.0)
    return loop


def test_connects_requests_streams_and_publishes_odometry(hover):
    core = hover.core
    assert core.fc is not None and core.fc.system_id == 1
    intervals = {int(m.param1): m.param2 for m in hover.sent("COMMAND_LONG")
                 if m.command == M.MAV_CMD_SET_MESSAGE_INTERVAL}
    assert intervals[M.MAVLINK_MSG_ID_HIGHRES_IMU] == 1000.0
    assert intervals[M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION] == 4000.0
    assert intervals[M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW] == 1000.0
    assert core.estimator_rate_hz == pytest.approx(1000.0, rel=1e-3)
    od = hover.sent("ODOMETRY")
    assert len(od) > 100
    t = np.array([m.time_usec for m in od])
    assert np.median(np.diff(t)) == pytest.approx(20_000, abs=1000)  # 50 Hz of FC time
    m = od[-1]
    assert (m.frame_id, m.child_frame_id) == (M.MAV_FRAME_LOCAL_FRD, M.MAV_FRAME_BODY_FRD)
    assert m.estimator_type == M.MAV_ESTIMATOR_TYPE_VISION
    assert m.quality > 50 and m.reset_counter == 0
    for tri in (m.pose_covariance, m.velocity_covariance):
        assert np.all(np.linalg.eigvalsh(_cov(list(tri))) > 0.0)
    truth = hover.world.truth
    assert np.allclose([m.x, m.y, m.z], truth.pos_ned_m, atol=0.01)
    # the vehicle fused them (loopback FC takes ODOMETRY LOCAL_FRD / BODY_FRD)
    assert hover.vlink.stats.external_positions_applied == len(od)
    acc = [a for a in hover.sent("LOCAL_POSITION_NED_COV")]
    assert abs(len(acc) - len(od)) <= 1
    c9 = _cov(list(acc[-1].covariance), 9)
    assert np.all(np.linalg.eigvalsh(c9) > 0.0)


def test_heartbeat_and_timesync(hover):
    hb = hover.sent("HEARTBEAT")
    assert len(hb) >= 5
    assert hb[-1].type == M.MAV_TYPE_ONBOARD_CONTROLLER
    assert hb[-1].autopilot == M.MAV_AUTOPILOT_INVALID
    ts = hover.core.timesync
    assert ts.replies >= 3 and ts.offset_us is not None
    # the vehicle's own TIMESYNC requests got answers on the FC clock
    assert ts.requests_answered >= 3


def test_position_timeout_pauses_odometry_and_resumes_with_reset_counter():
    loop = CoreLoop()
    loop.run(5.0)
    n0 = len(loop.sent("ODOMETRY"))
    assert n0 > 50
    loop.vlink.mocap_stream.set_interval(-1)  # motion capture drops out
    loop.run(2.0)
    assert loop.core.position_stale
    assert loop.core.health() == "position source stale"
    paused = loop.sent("ODOMETRY")[n0:]
    # odometry stops within the timeout (0.5 s) of the last fix
    assert 0 < len(paused) <= 0.5 * 50 + 2
    var = [(_cov(list(m.pose_covariance))[0, 0]) for m in paused]
    assert var[-1] > 3 * var[0]  # the covariance grows without fixes
    loop.vlink.mocap_stream.set_interval(0)
    loop.run(1.0)
    back = loop.sent("ODOMETRY")[n0 + len(paused):]
    assert len(back) > 30
    assert {m.reset_counter for m in back} == {1}
    assert not loop.core.position_stale


def test_reboot_resets_filters_and_requests_streams_again():
    loop = CoreLoop()
    loop.run(3.0)
    n_req = len(loop.sent("COMMAND_LONG"))
    loop.reboot()
    loop.run(3.0)
    assert loop.core.counters["fc_reboot"] == 1
    assert len(loop.sent("COMMAND_LONG")) >= n_req + 3
    od = loop.sent("ODOMETRY")
    assert od[-1].reset_counter >= 1
    assert od[-1].time_usec < 3_100_000  # on the new boot's clock
    assert loop.core.estimator is not None


def test_link_loss_and_return():
    loop = CoreLoop(service={"flight_controller": {"heartbeat_timeout_s": 1.0}})
    loop.run(2.0)
    n_req = len(loop.sent("COMMAND_LONG"))
    loop.silence(2.0)
    assert not loop.core.connected
    assert loop.core.health() == "flight controller lost"
    loop.run(2.0)
    assert loop.core.connected
    assert loop.core.counters["fc_lost"] == 1
    assert len(loop.sent("COMMAND_LONG")) >= n_req + 3  # streams requested again
    assert loop.sent("ODOMETRY")[-1].time_usec > 5_500_000


@pytest.mark.parametrize("rate_hz", [400.0, 200.0])
def test_filters_run_at_the_achieved_imu_rate(rate_hz):
    sim = sim_config(physics_rate_hz=2000.0)
    sim = dataclasses.replace(sim, imu=dataclasses.replace(sim.imu, rate_hz=rate_hz))
    loop = CoreLoop(sim, {"streams": {"imu_hz": rate_hz, "actuator_hz": rate_hz}})
    loop.run(3.0)
    assert loop.core.estimator_rate_hz == pytest.approx(rate_hz, rel=0.02)
    od = loop.sent("ODOMETRY")
    assert len(od) > 50
    assert np.allclose([od[-1].x, od[-1].y, od[-1].z], loop.world.truth.pos_ned_m, atol=0.01)


def test_too_slow_imu_is_a_clear_error_not_an_estimate(caplog):
    sim = sim_config()
    sim = dataclasses.replace(sim, imu=dataclasses.replace(sim.imu, rate_hz=50.0))
    loop = CoreLoop(sim, {"streams": {"imu_hz": 50.0}})
    loop.run(2.5)
    assert loop.core.estimator is None
    assert loop.core.health() == "IMU rate too low"
    assert "below service.streams.min_imu_hz" in caplog.text
    assert not loop.sent("ODOMETRY")


def test_without_a_model_it_waits_and_says_so(tmp_path, caplog):
    loop = CoreLoop(service={"parameters_file": str(tmp_path / "none.yaml")}, with_model=False)
    loop.core._try_load_model()
    loop.run(1.5)
    assert loop.core.health() == "no vehicle model (parameters file)"
    assert "no parameters file" in caplog.text
    assert not loop.sent("ODOMETRY")
    assert loop.sent("HEARTBEAT")  # alive, connected, waiting


def test_bad_samples_are_counted_not_fatal(hover):
    core = hover.core
    t = hover.core.fc_clock.t_us + 1000
    bad = M.MAVLink_highres_imu_message(t, float("nan"), 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
                                        0, 0x3F, 0)
    bad._header = M.MAVLink_header(M.MAVLINK_MSG_ID_HIGHRES_IMU, srcSystem=1, srcComponent=1)
    n = core.decoder.rejected["imu_non_finite"]
    assert core.handle(bad) == []
    assert core.decoder.rejected["imu_non_finite"] == n + 1
    assert core.fc_clock.t_us == t - 1000  # a rejected sample never moves the FC clock


def test_quick_ardupilot_reboot_with_its_default_streams_off_is_not_a_dead_end():
    # ArduCopter's SRx_ defaults stream no IMU: after a reboot shorter than the heartbeat
    # timeout only HEARTBEATs come, so the clock never goes back where the service looks
    sim = sim_config()
    sim = dataclasses.replace(sim, mavlink=dataclasses.replace(sim.mavlink,
                                                               personality="ardupilot"))
    loop = CoreLoop(sim, {"profile": "auto"})
    loop.run(3.0)
    n_od = len(loop.sent("ODOMETRY"))
    assert n_od > 50
    loop.vlink.schedule_reboot(down_s=1.0, stay_flying=True)
    loop.run(4.0)
    core = loop.core
    assert core.counters["imu_stream_lost"] == 1
    assert core.counters["fc_reboot"] == 1
    od = loop.sent("ODOMETRY")[n_od:]
    assert len(od) > 30 and od[-1].time_usec < 4_000_000  # on the new boot's clock
    assert core.health() == "ok"


def test_a_fix_stamped_in_the_future_does_not_keep_odometry_alive():
    loop = CoreLoop()
    loop.run(3.0)
    core = loop.core
    # one stray fix from the mocap bridge, stamped 100 s ahead of the FC clock
    t = core.fc_clock.t_us + 100_000_000
    m = M.MAVLink_att_pos_mocap_message(t, [1, 0, 0, 0], 0.0, 0.0, -1.0)
    m._header = M.MAVLink_header(m.get_msgId(), srcSystem=1, srcComponent=158)
    loop.vlink.mocap_stream.set_interval(-1)  # and then the motion capture drops out
    loop.send(core.handle(m))
    n0 = len(loop.sent("ODOMETRY"))
    loop.run(1.5)
    assert core.position_stale and core.health() == "position source stale"
    assert len(loop.sent("ODOMETRY")) - n0 <= 0.5 * 50 + 2
    assert core.counters["position_future"] == 1


def test_nothing_is_published_before_the_first_fix():
    loop = CoreLoop()
    loop.vlink.mocap_stream.set_interval(-1)  # no motion capture yet
    loop.run(2.5)
    core = loop.core
    assert core.estimator is not None and core.counters["publish_no_fix"] > 20
    assert not loop.sent("ODOMETRY") and not loop.sent("LOCAL_POSITION_NED_COV")
    loop.vlink.mocap_stream.set_interval(0)
    loop.run(1.0)
    assert len(loop.sent("ODOMETRY")) > 30 and len(loop.sent("LOCAL_POSITION_NED_COV")) > 30


def test_fixes_on_another_clock_are_refused_then_taken_at_their_arrival(caplog):
    """A motion-capture bridge that stamps on its own clock (3 s ahead of the FC's) while
    ``position.clock`` says ``fc``: refused and counted, then taken at their arrival."""
    loop = CoreLoop()
    loop.vlink.mocap_stream.set_interval(-1)  # the simulator's own bridge is silent
    core = loop.core
    fed = 0
    for _ in range(60):  # 3 s at 20 Hz
        loop.run(0.05)
        fc_now = core.fc_clock.t_us
        if fc_now is None:
            continue
        p = loop.world.truth.pos_ned_m
        m = M.MAVLink_att_pos_mocap_message(fc_now + 3_000_000, [1, 0, 0, 0], *p)
        m._header = M.MAVLink_header(m.get_msgId(), srcSystem=1, srcComponent=158)
        loop.send(core.handle(m))
        fed += 1
    assert core.counters["position_clock_mismatch"] == 10
    assert core.counters["position_future"] == 10
    assert core.decoder.clock_mode == "arrival"
    assert "does not stamp on the flight controller's clock" in caplog.text
    assert core.counters["position_fixes"] == fed - 10
    od = loop.sent("ODOMETRY")
    assert len(od) > 20
    assert np.allclose([od[-1].x, od[-1].y, od[-1].z], loop.world.truth.pos_ned_m, atol=0.02)
