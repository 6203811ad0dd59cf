"""The decoding edge: clocks, fall-back selection, units, the PWM mapping, profiles."""

from __future__ import annotations

import math
import struct

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from dynest.companion.clock import HELD, OK, REBOOT, FcClock, TimeSync, unwrap_u32
from dynest.companion.decode import EdgeDecoder, SourceSelector, quat_from_euler
from dynest.companion.profiles import PROFILES, OutputMap, decode_param_value, profile_for
from dynest.companion.settings import PositionSettings


def _dec(profile="ardupilot", outputs=None, **pos):
    clock = FcClock()
    return EdgeDecoder(PROFILES[profile], outputs or OutputMap.uniform(1000, 2000),
                       PositionSettings(**pos), clock, TimeSync()), clock


def test_unwrap_u32_across_the_wrap():
    ref = (1 << 32) + 5_000  # 71.6 min after boot, just past the wrap
    assert unwrap_u32(3_000, ref) == (1 << 32) + 3_000
    assert unwrap_u32((1 << 32) - 2_000, ref) == (1 << 32) - 2_000
    assert unwrap_u32(7, 100) == 7


def test_servo_time_is_unwrapped_against_the_imu_clock():
    dec, clock = _dec()
    t = (1 << 32) + 10_000
    clock.observe(t, 0.0)
    m = M.MAVLink_servo_output_raw_message(t & 0xFFFFFFFF, 0, 1500, 1500, 1500, 1500,
                                           0, 0, 0, 0)
    s = dec.servo_output_raw(m)
    assert s.t_us == t and s.outputs == (0.5, 0.5, 0.5, 0.5)


def test_fc_clock_holds_a_stray_stamp_and_confirms_a_reboot():
    c = FcClock(confirm=3)
    for t in range(10_000_000, 10_010_000, 1000):
        assert c.observe(t, 0.0) == OK
    assert c.observe(1_000, 0.0) == HELD  # one stray packet from "boot"
    assert c.observe(10_010_000, 0.0) == OK  # the real stream goes on
    assert c.t_us == 10_010_000 and c.reboots == 0 and c.held == 1
    seq = [c.observe(t, 0.0) for t in (2_000, 3_000, 4_000)]  # a real reboot
    assert seq == [HELD, HELD, REBOOT] and c.t_us == 4_000 and c.reboots == 1
    seq = [c.observe(t, 0.0) for t in (20_000_000, 20_001_000, 20_002_000)]  # link gap
    assert seq == [HELD, HELD, OK] and c.reboots == 1


def test_source_selector_prefers_highres_and_falls_back_when_it_stops():
    sel = SourceSelector(("HIGHRES_IMU", "SCALED_IMU"), hold_us=1_000_000)
    assert sel.accept("SCALED_IMU", 0)
    assert sel.accept("HIGHRES_IMU", 1000)
    assert not sel.accept("SCALED_IMU", 2000)  # preferred flowing: never both
    assert not sel.accept("SCALED_IMU", 900_000)
    assert sel.accept("SCALED_IMU", 1_100_000)  # HIGHRES silent for > 1 s


def test_scaled_imu_units_and_attitude_euler():
    dec, _ = _dec()
    m = M.MAVLink_scaled_imu_message(1234, 0, 0, -1000, 100, -200, 5, 0, 0, 0, 0)
    s = dec.scaled_imu(m)
    assert s.t_us == 1_234_000
    assert s.accel_frd_m_s2[2] == pytest.approx(-9.80665)
    assert s.gyro_frd_rad_s == pytest.approx((0.1, -0.2, 0.005))
    a = dec.attitude(M.MAVLink_attitude_message(2000, 0.1, -0.2, 1.0, 0, 0, 0))
    w, x, y, z = a.q_ned_from_body
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    assert roll == pytest.approx(0.1)
    assert quat_from_euler(0, 0, 0) == (1.0, 0.0, 0.0, 0.0)


def test_raw_imu_only_where_the_profile_says_it_is_scaled():
    px4, _ = _dec("px4")
    m = M.MAVLink_raw_imu_message(5, 0, 0, -1000, 0, 0, 0, 0, 0, 0, 0, 0)
    assert px4.raw_imu(m) is None and px4.rejected["raw_imu_unscaled"] == 1
    ap, _ = _dec("ardupilot")
    assert ap.raw_imu(m).accel_frd_m_s2[2] == pytest.approx(-9.80665)


def test_non_finite_imu_is_refused():
    dec, _ = _dec()
    m = M.MAVLink_highres_imu_message(5, float("nan"), 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
                                      0x3F, 0)
    assert dec.highres_imu(m) is None and dec.rejected["imu_non_finite"] == 1


def test_ardupilot_outputs_from_its_parameters():
    p = {"MOT_PWM_MIN": 1100.0, "MOT_PWM_MAX": 1900.0, "SERVO1_FUNCTION": 0.0,
         "SERVO5_FUNCTION": 33.0, "SERVO6_FUNCTION": 34.0, "SERVO7_FUNCTION": 35.0,
         "SERVO8_FUNCTION": 36.0}
    om = PROFILES["ardupilot"].output_map(p, 1000, 2000)
    assert om.channels == (5, 6, 7, 8) and om.pwm_min == (1100.0,) * 4
    assert om.source == "parameters"
    # MOT_PWM_* = 0: the RC3 range, as ArduCopter does
    om = PROFILES["ardupilot"].output_map(
        {"MOT_PWM_MIN": 0.0, "MOT_PWM_MAX": 0.0, "RC3_MIN": 990.0, "RC3_MAX": 2010.0},
        1000, 2000)
    assert om.pwm_min == (990.0,) * 4 and om.channels == (1, 2, 3, 4)
    dec, _ = _dec(outputs=PROFILES["ardupilot"].output_map(p, 1000, 2000))
    m = M.MAVLink_servo_output_raw_message(1, 0, 1000, 1000, 1000, 1000,
                                           1100, 1500, 1900, 1500)
    assert dec.servo_output_raw(m).outputs == pytest.approx((0.0, 0.5, 1.0, 0.5))


def test_px4_int_parameters_are_bytewise():
    raw = struct.unpack("<f", struct.pack("<i", 1100))[0]
    assert decode_param_value(PROFILES["px4"], raw, M.MAV_PARAM_TYPE_INT32) == 1100.0
    assert decode_param_value(PROFILES["ardupilot"], 1100.0, M.MAV_PARAM_TYPE_INT32) == 1100.0
    assert decode_param_value(PROFILES["px4"], 0.5, M.MAV_PARAM_TYPE_REAL32) == 0.5


def test_profile_selection():
    assert profile_for("auto", M.MAV_AUTOPILOT_ARDUPILOTMEGA).name == "ardupilot"
    assert profile_for("auto", M.MAV_AUTOPILOT_PX4).name == "px4"
    assert profile_for("auto", M.MAV_AUTOPILOT_GENERIC).name == "loopback"
    assert profile_for("px4", M.MAV_AUTOPILOT_ARDUPILOTMEGA).name == "px4"


def test_position_clocks_and_std():
    cov = [4e-6] + [0.0] * 5 + [4e-6] + [0.0] * 4 + [4e-6] + [0.0] * 9
    m = M.MAVLink_att_pos_mocap_message(5_000_000, [1, 0, 0, 0], 1.0, 2.0, -3.0, cov)
    dec, clock = _dec(latency_s=0.004)
    s = dec.att_pos_mocap(m, None)
    assert s.t_us == 4_996_000 and s.std_m == pytest.approx(0.002)
    dec, _ = _dec(clock="arrival")
    assert dec.att_pos_mocap(m, 7_000_000).t_us == 7_000_000
    dec, _ = _dec(clock="unix")
    assert dec.att_pos_mocap(m, 0) is None and dec.rejected["position_no_system_time"] == 1
    dec.system_time(M.MAVLink_system_time_message(1_700_000_000_000_000, 2_000))
    m2 = M.MAVLink_att_pos_mocap_message(1_700_000_000_500_000, [1, 0, 0, 0], 0, 0, 0, cov)
    assert dec.att_pos_mocap(m2, 0).t_us == 2_500_000
    dec, _ = _dec(clock="companion")
    assert dec.att_pos_mocap(m, 0) is None  # no TIMESYNC offset yet
    odo = M.MAVLink_odometry_message(1, M.MAV_FRAME_LOCAL_ENU, M.MAV_FRAME_BODY_FRD, 0, 0, 0,
                                     [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, [float("nan")] * 21,
                                     [float("nan")] * 21, 0, 0, 0)
    dec, _ = _dec(source="odometry")
    assert dec.odometry(odo, 0) is None and dec.rejected["position_frame"] == 1


def test_timesync_answers_on_the_fc_clock_and_measures_the_offset():
    ts = TimeSync()
    assert ts.on_timesync(0, 123, 1.0, None) is None  # no FC time yet
    assert ts.on_timesync(0, 123, 1.0, 5_000_000) == 5_000_000_000
    ts1 = ts.request(10.0)
    ts.on_timesync(int(25.0005e9), ts1, 10.001, None)  # FC = companion + 15 s, 1 ms RTT
    assert ts.offset_us == pytest.approx(15e6, abs=1.0)
    assert ts.rtt_us == pytest.approx(1000.0)
    assert ts.to_fc_us(1e6) == pytest.approx(16e6, abs=1.0)
