"""ServiceCore edge cases driven message by message (no simulator): garbage from the link,
clock resets, senders that are not who they seem to be."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from dynest.companion.core import ServiceCore
from dynest.companion.settings import service_from_mapping
from dynest.filters.config import FilterConfig
from dynest.identification.parameters import VehicleModel
from dynest.tools.sim.config import SimConfig
from dynest.tools.sim.world import World


@pytest.fixture(scope="module")
def model() -> VehicleModel:
    world = World(SimConfig(time_scale=0.0, seed=3))
    return VehicleModel.from_simulator_truth(world.lumped.to_mapping())


def _from(m, sys_id: int = 1, comp: int = 1):
    m._header = M.MAVLink_header(m.get_msgId(), srcSystem=sys_id, srcComponent=comp)
    return m


def _hb(autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA, mav_type=M.MAV_TYPE_QUADROTOR, sys_id=1):
    return _from(M.MAVLink_heartbeat_message(mav_type, autopilot, 0, 0, M.MAV_STATE_ACTIVE, 3),
                 sys_id)


def _imu(t_us: int):
    return _from(M.MAVLink_highres_imu_message(t_us, 0.0, 0.0, -9.80665, 0.0, 0.0, 0.0,
                                               0, 0, 0, 0, 0, 0, 0, 0x3F, 0))


def _core(model=None, **service) -> ServiceCore:
    s = service_from_mapping({"profile": "loopback",
                              "parameters_file": "/nonexistent/parameters.yaml", **service})
    return ServiceCore(s, FilterConfig(), model=model, load_model=False, clock=lambda: 0.0)


@pytest.mark.parametrize("profile,bad", [
    ("ardupilot", {"MOT_PWM_MIN": 1000.0, "MOT_PWM_MAX": math.inf}),
    ("ardupilot", {"MOT_PWM_MIN": 0.0, "MOT_PWM_MAX": 0.0, "RC3_MIN": 1100.0,
                   "RC3_MAX": math.inf}),
    ("px4", {"PWM_MAIN_MIN1": 1000.0, "PWM_MAIN_MAX1": math.inf}),
])
def test_garbage_pwm_parameters_fall_back_instead_of_killing_poll(profile, bad):
    core = _core(profile=profile)
    ap = M.MAV_AUTOPILOT_PX4 if profile == "px4" else M.MAV_AUTOPILOT_ARDUPILOTMEGA
    core.handle(_hb(ap), 0.0)
    for name in core.fc.profile.pwm_parameters:
        v = bad.get(name, 0.0)
        core.handle(_from(M.MAVLink_param_value_message(
            name.encode(), v, M.MAV_PARAM_TYPE_REAL32, 100, 0)), 0.1)
    core.poll(0.2)  # raised ValueError out of the daemon's periodic task
    assert core.outputs_ready
    om = core.decoder.outputs
    assert om.source == "configured" and (om.pwm_min[0], om.pwm_max[0]) == (1000.0, 2000.0)


def _timesync_round(core: ServiceCore, now: float, fc_us_at_now: int, rtt_s: float) -> None:
    """Our TIMESYNC request at ``now``, the FC's answer ``rtt_s`` later."""
    reqs = [m for _, m in core.poll(now) if m.get_type() == "TIMESYNC"]
    assert reqs, "no TIMESYNC request"
    tc1 = (fc_us_at_now + int(rtt_s * 0.5e6)) * 1000
    core.handle(_from(M.MAVLink_timesync_message(tc1, reqs[0].ts1)), now + rtt_s)


def test_fc_reboot_forgets_the_timesync_offset_of_the_old_boot(model):
    core = _core(model, position={"clock": "companion"})
    core.handle(_hb(M.MAV_AUTOPILOT_GENERIC), 10.0)
    # old boot: FC time 100 s at companion 10 s (offset +90 s), fast round trips
    for k in range(5):
        now = 10.0 + k * 1.0
        for i in range(1000):
            core.handle(_imu(100_000_000 + int((now - 10.0) * 1e6) + i * 1000), now + i * 1e-3)
        _timesync_round(core, now + 1.0, 100_000_000 + int((now + 1.0 - 10.0) * 1e6), 0.002)
    assert core.timesync.offset_us == pytest.approx(90e6, abs=2e3)
    # reboot: FC time 0.5 s at companion 20 s (offset -19.5 s); slower round trips
    for i in range(20):
        core.handle(_imu(500_000 + i * 1000), 20.0 + i * 1e-3)
    assert core.counters["fc_reboot"] == 1
    _timesync_round(core, 21.5, 2_000_000, 0.005)
    assert core.timesync.offset_us == pytest.approx(-19.5e6, abs=5e3)


def test_local_position_ned_of_another_system_is_foreign_not_a_handler_error():
    core = _core(position={"source": "local_position_ned"})
    core.handle(_hb(M.MAV_AUTOPILOT_GENERIC), 0.0)
    lp = M.MAVLink_local_position_ned_message(1000, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0)
    assert core.handle(_from(lp, sys_id=2), 0.01) == []
    assert core.counters["handler_error"] == 0
    assert core.counters["foreign_system"] == 1
    assert core.counters["position_fixes"] == 0


def test_the_sample_that_rebuilds_the_filters_goes_to_the_new_ones(model):
    core = _core(model, streams={"rate_window_s": 0.5})
    core.handle(_hb(M.MAV_AUTOPILOT_GENERIC), 0.0)
    t, est0, rebuilt = 1_000_000, None, None
    for i in range(4000):
        t += 1000 if i < 1000 else 2500  # 1 kHz, then 400 Hz: rebuilt after two windows
        core.handle(_imu(t), t * 1e-6)
        if est0 is None:
            est0 = core.estimator
        elif core.estimator is not est0:
            rebuilt = core.estimator
            break
    assert rebuilt is not None and core.estimator_rate_hz == pytest.approx(400.0, rel=0.01)
    # the old filters were dropped before this sample: it went to (and is published from)
    # the new ones, whose reset_counter step marks the discontinuity
    assert rebuilt.estimate is not None and rebuilt.estimate.t_us == t
    assert core.last_estimate is rebuilt.estimate


def test_ardupilot_motors_on_outputs_9_to_12_are_found():
    # SERVO_OUTPUT_RAW carries outputs 1..16 and ArduCopter may put its motors on any of them
    params = {"MOT_PWM_MIN": 1100.0, "MOT_PWM_MAX": 1900.0,
              **{f"SERVO{n}_FUNCTION": 0.0 for n in range(1, 17)},
              **{f"SERVO{8 + k}_FUNCTION": 32.0 + k for k in range(1, 5)}}
    core = _core(profile="ardupilot")
    core.handle(_hb(), 0.0)
    now = 0.0
    for _ in range(10):
        now += 0.5
        for _, m in core.poll(now):
            if m.get_type() == "PARAM_REQUEST_READ":
                name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
                if name in params:
                    core.handle(_from(M.MAVLink_param_value_message(
                        name.encode(), params[name], M.MAV_PARAM_TYPE_INT16, 900, 0)), now)
    assert core.outputs_ready
    assert core.decoder.outputs.channels == (9, 10, 11, 12)
    assert core.decoder.outputs.pwm_min[0] == 1100.0


def test_ekf_origin_is_sent_until_ardupilot_answers():
    core = _core(profile="ardupilot")
    core.handle(_hb(), 0.0)
    sent = []
    for k in range(1, 1201):  # 2 min of 10 Hz polls without an answer
        now = 0.1 * k
        core.handle(_hb(), now)  # the FC is there
        sent += [m for _, m in core.poll(now) if m.get_type() == "SET_GPS_GLOBAL_ORIGIN"]
    # 10 tries 2 s apart, then on at a slower pace (ArduPilot's EKF may not take it yet)
    assert 15 <= len(sent) < 30 and sent[-1].target_system == 1
    core.handle(_from(M.MAVLink_gps_global_origin_message(0, 0, 0, 0)), 120.1)
    assert core.origin_confirmed
    assert not [m for _, m in core.poll(200.0) if m.get_type() == "SET_GPS_GLOBAL_ORIGIN"]
