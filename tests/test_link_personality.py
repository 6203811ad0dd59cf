"""Personalities: each ArduPilot / PX4 difference a companion depends on, and the parameter
protocol changing the behaviour it guards (lockstep, simulated time only)."""

from __future__ import annotations

import asyncio
import math
import struct

import pytest
from _sim_harness import Harness, make_config, param_set, with_personality

from dynest.tools.sim.link.codec import mavlink2 as M
from dynest.tools.sim.link.personality import px4_custom_mode

pytestmark = pytest.mark.udp

CUSTOM = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
NAN21 = [float("nan")] + [0.0] * 20
OFFBOARD = px4_custom_mode(6)
POSCTL = px4_custom_mode(3)


def cfg_of(name: str, **kw):
    return with_personality(make_config(calm=True, **kw), name)


def odometry(h, frame, child, est=M.MAV_ESTIMATOR_TYPE_VISION, quality=100):
    tr = h.world.truth
    p, q = tr.pos_ned_m, tr.q_ned_from_body
    return h.mav.odometry_encode(h.world.t_us, frame, child, p[0], p[1], p[2], list(q),
                                 0, 0, 0, 0, 0, 0, NAN21, NAN21, 0, est, quality)


def kinds(h, kind):
    return [e for e in h.ep.events if e.kind == kind]


def test_heartbeats_and_mode_numbering():
    async def main():
        for name, autopilot, mode in (
            ("loopback", M.MAV_AUTOPILOT_ARDUPILOTMEGA, 5),
            ("ardupilot", M.MAV_AUTOPILOT_ARDUPILOTMEGA, 5),
            ("px4", M.MAV_AUTOPILOT_PX4, POSCTL),
        ):
            async with Harness(cfg_of(name)) as h:
                await h.run(0.05)
                hb = await h.heartbeat_now()
                assert (hb.autopilot, hb.custom_mode) == (autopilot, mode), name

    asyncio.run(main())


def test_default_streams_differ():
    async def main():
        counts = {}
        for name in ("loopback", "ardupilot", "px4"):
            async with Harness(cfg_of(name)) as h:
                await h.run(1.0)
                counts[name] = dict(h.client.counts)
        assert counts["loopback"]["HIGHRES_IMU"] > 900
        # ArduCopter: every SRx_ group defaults to 0; HIGHRES_IMU only on request
        assert "HIGHRES_IMU" not in counts["ardupilot"]
        assert "ATTITUDE" not in counts["ardupilot"]
        assert counts["ardupilot"]["HEARTBEAT"] >= 1
        # PX4 Onboard mode: HIGHRES_IMU 50 Hz, ATTITUDE 100 Hz, ATTITUDE_QUATERNION 50 Hz
        assert 45 <= counts["px4"]["HIGHRES_IMU"] <= 51
        assert 95 <= counts["px4"]["ATTITUDE"] <= 101
        assert 45 <= counts["px4"]["ATTITUDE_QUATERNION"] <= 51

    asyncio.run(main())


def test_ardupilot_stream_rates_sr_params_and_loop_rate_cap():
    async def main():
        async with Harness(cfg_of("ardupilot")) as h:
            await h.run(0.05)
            param_set(h, "SR0_EXTRA1", 10, M.MAV_PARAM_TYPE_INT16)
            await h.run(1.0)
            assert 9 <= h.client.counts["ATTITUDE"] <= 11
            # REQUEST_DATA_STREAM sets the SRx_ parameter
            h.send(h.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_RC_CHANNELS, 20, 1))
            await h.run(1.0)
            assert h.ep.params.get("SR0_RC_CHAN") == 20
            assert 18 <= h.client.counts["SERVO_OUTPUT_RAW"] <= 21
            # SET_MESSAGE_INTERVAL: 200 Hz fine at SCHED_LOOP_RATE 400, 400 Hz refused
            ack = await h.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 105, 5000)
            assert ack.result == M.MAV_RESULT_ACCEPTED
            ack = await h.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 31, 2500)
            assert ack.result == M.MAV_RESULT_DENIED
            n = h.client.counts["HIGHRES_IMU"]
            await h.run(1.0)
            assert 195 <= h.client.counts["HIGHRES_IMU"] - n <= 201
            assert h.world.imu_rate_hz == 400.0  # SCHED_LOOP_RATE: the IMU / loop rate

    asyncio.run(main())


def test_param_protocol_encodings():
    async def main():
        async with Harness(cfg_of("ardupilot")) as h:
            await h.run(0.02)
            h.send(h.mav.param_request_list_encode(1, 1))
            await h.run(0.02)
            vals = {m.param_id: m for m in h.client.of_type("PARAM_VALUE")}
            assert len(vals) == len(h.ep.params) == vals["GUID_TIMEOUT"].param_count
            assert vals["GUID_TIMEOUT"].param_value == pytest.approx(3.0)
            assert vals["SCHED_LOOP_RATE"].param_value == 400.0  # ints as float values
            assert vals["SCHED_LOOP_RATE"].param_type == M.MAV_PARAM_TYPE_INT16
        async with Harness(cfg_of("px4")) as h:
            await h.run(0.02)
            h.send(h.mav.param_request_read_encode(1, 1, b"MAV_0_MODE", -1))
            h.send(h.mav.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1))
            await h.run(0.02)
            vals = {m.param_id: m for m in h.client.of_type("PARAM_VALUE")}
            raw = struct.unpack("<i", struct.pack("<f", vals["MAV_0_MODE"].param_value))[0]
            assert raw == 2  # PX4: INT32 bytewise in the float field
            assert vals["COM_OF_LOSS_T"].param_value == pytest.approx(1.0)
            # PARAM_SET bytewise, answered with PARAM_VALUE, recorded
            bw = struct.unpack("<f", struct.pack("<i", 5))[0]
            param_set(h, "COM_OBL_RC_ACT", bw, M.MAV_PARAM_TYPE_INT32)
            await h.run(0.02)
            assert h.ep.params.get("COM_OBL_RC_ACT") == 5
            ev = kinds(h, "param_set")[-1]
            assert ev.detail == {"name": "COM_OBL_RC_ACT", "old": 0.0, "new": 5.0}
            assert h.client.of_type("PARAM_VALUE")[-1].param_id == "COM_OBL_RC_ACT"

    asyncio.run(main())


def test_ardupilot_odometry_frames_and_viso_type():
    async def main():
        cfg = cfg_of("ardupilot")
        async with Harness(cfg) as h:
            await h.run(0.05)
            h.send(odometry(h, M.MAV_FRAME_LOCAL_FRD, M.MAV_FRAME_BODY_FRD))
            h.send(odometry(h, M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_FRD))  # dropped
            await h.run(0.02)
            fused = kinds(h, "external_position_fused")
            dropped = kinds(h, "external_position_dropped")
            assert len(fused) == 1 and fused[0].detail["frame_id"] == M.MAV_FRAME_LOCAL_FRD
            assert fused[0].detail["arrival_t_us"] == fused[0].t_us
            assert len(dropped) == 1
            assert "LOCAL_FRD (20) / BODY_FRD (12)" in dropped[0].detail["reason"]
            texts = [m.text for m in h.client.of_type("STATUSTEXT")]
            assert any("ODOMETRY dropped" in t for t in texts)
            param_set(h, "VISO_TYPE", 0, M.MAV_PARAM_TYPE_INT8)
            await h.run(0.02)
            h.send(odometry(h, M.MAV_FRAME_LOCAL_FRD, M.MAV_FRAME_BODY_FRD))
            h.send(h.mav.vision_position_estimate_encode(h.world.t_us, 0, 0, -1.5, 0, 0, 0))
            await h.run(0.02)
            reasons = [e.detail["reason"] for e in kinds(h, "external_position_dropped")[1:]]
            assert len(reasons) == 2 and all("VISO_TYPE 0" in r for r in reasons)

    asyncio.run(main())


def test_px4_odometry_estimator_type():
    async def main():
        async with Harness(cfg_of("px4")) as h:
            await h.run(0.05)
            for est in (M.MAV_ESTIMATOR_TYPE_VISION, M.MAV_ESTIMATOR_TYPE_VIO,
                        M.MAV_ESTIMATOR_TYPE_MOCAP, M.MAV_ESTIMATOR_TYPE_GPS):
                h.send(odometry(h, M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_FRD, est))
            await h.run(0.02)
            assert [e.detail["estimator_type"] for e in kinds(h, "external_position_fused")] == [
                M.MAV_ESTIMATOR_TYPE_VISION, M.MAV_ESTIMATOR_TYPE_VIO]
            dropped = kinds(h, "external_position_dropped")
            assert "vehicle_mocap_odometry" in dropped[0].detail["reason"]
            assert "unsupported" in dropped[1].detail["reason"]
            param_set(h, "EKF2_EV_CTRL", struct.unpack("<f", struct.pack("<i", 0))[0],
                      M.MAV_PARAM_TYPE_INT32)
            await h.run(0.02)
            h.send(odometry(h, M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_FRD))
            await h.run(0.02)
            assert "EKF2_EV_CTRL" in kinds(h, "external_position_dropped")[-1].detail["reason"]

    asyncio.run(main())


def _att(h, thrust, tm=1 | 2 | 4):
    return h.mav.set_attitude_target_encode(0, 1, 1, tm, [1, 0, 0, 0], 0, 0, 0, thrust)


def test_ardupilot_guided_thrust_meaning_and_guid_timeout():
    async def main():
        async with Harness(cfg_of("ardupilot")) as h:
            await h.run(0.1)
            ack = await h.command(M.MAV_CMD_DO_SET_MODE, CUSTOM, 20)  # GUIDED_NOGPS
            assert ack.result == M.MAV_RESULT_ACCEPTED
            assert (await h.heartbeat_now()).custom_mode == 20
            z0 = h.world.truth.pos_ned_m[2]
            for _ in range(50):  # thrust 0.7 without GUID_OPTIONS bit 3 = climb 1 m/s
                h.send(_att(h, 0.7))
                await h.run(0.02)
            climbed = z0 - h.world.truth.pos_ned_m[2]
            assert 0.5 < climbed < 1.3
            taken = kinds(h, "setpoint_taken")
            assert taken and taken[-1].detail["mode"] == "GUIDED_NOGPS"
            # position targets are refused in GUIDED_NOGPS, with a reason
            h.send(h.mav.set_position_target_local_ned_encode(
                0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0xDF8, 0, 0, -2, 0, 0, 0, 0, 0, 0, 0, 0))
            await h.run(0.02)
            assert "GUIDED_NOGPS" in kinds(h, "setpoint_refused")[-1].detail["reason"]
            # GUID_TIMEOUT: the last setpoint is held for GUID_TIMEOUT, then level, in GUIDED
            param_set(h, "GUID_TIMEOUT", 0.5, M.MAV_PARAM_TYPE_REAL32)
            await h.run(0.02)
            assert h.world.fc.setpoint_timeout_s == pytest.approx(0.5)
            await h.run(0.7)
            assert (await h.heartbeat_now()).custom_mode == 20  # still GUIDED_NOGPS
            assert any("setpoint timeout" in e.detail["reason"] for e in kinds(h, "failsafe"))
            # GUID_OPTIONS bit 3: thrust is collective thrust
            param_set(h, "GUID_OPTIONS", 8, M.MAV_PARAM_TYPE_INT32)
            await h.run(0.02)
            h.send(_att(h, 0.42))
            await h.run(0.02)
            assert h.world.fc.targets.thrust == pytest.approx(0.42, abs=0.01)
            # no actuator-level control on ArduPilot
            h.send(h.mav.set_actuator_control_target_encode(0, 0, 1, 1, [0.1] + [0.0] * 7))
            await h.run(0.02)
            assert "not supported" in kinds(h, "setpoint_refused")[-1].detail["reason"]

    asyncio.run(main())


def test_px4_offboard_needs_a_setpoint_stream_then_fails_safe():
    async def main():
        async with Harness(cfg_of("px4")) as h:
            await h.run(0.1)
            ack = await h.command(M.MAV_CMD_DO_SET_MODE, CUSTOM, 6)  # OFFBOARD, no stream
            assert ack.result == M.MAV_RESULT_TEMPORARILY_REJECTED
            for _ in range(5):  # 10 Hz of setpoints before switching
                h.send(_att(h, 0.5, tm=1 | 2 | 4))  # PX4: the collective always given
                await h.run(0.1)
            reason = kinds(h, "setpoint_refused")[-1].detail["reason"]
            assert reason.startswith("not in OFFBOARD")
            ack = await h.command(M.MAV_CMD_DO_SET_MODE, CUSTOM, 6)
            assert ack.result == M.MAV_RESULT_ACCEPTED
            assert (await h.heartbeat_now()).custom_mode == OFFBOARD
            # stream stops: failsafe after COM_OF_LOSS_T (1 s) -> POSCTL (COM_OBL_RC_ACT 0)
            await h.run(0.8)
            assert (await h.heartbeat_now()).custom_mode == OFFBOARD
            await h.run(0.4)
            assert (await h.heartbeat_now()).custom_mode == POSCTL
            mc = kinds(h, "mode_change")
            assert [(e.detail["to"], e.detail["by"]) for e in mc] == [
                ("OFFBOARD", "command"), ("POSCTL", "failsafe")]
            # COM_OF_LOSS_T is effective when set
            param_set(h, "COM_OF_LOSS_T", 0.3, M.MAV_PARAM_TYPE_REAL32)
            await h.run(0.02)
            assert h.world.fc.setpoint_timeout_s == pytest.approx(0.3)
            # SET_ACTUATOR_CONTROL_TARGET does not exist on PX4 >= 1.14
            h.send(h.mav.set_actuator_control_target_encode(0, 0, 1, 1, [0.1] + [0.0] * 7))
            await h.run(0.02)
            assert "not supported" in kinds(h, "setpoint_refused")[-1].detail["reason"]

    asyncio.run(main())


def test_pwm_range_parameters_change_servo_output_raw():
    async def main():
        async with Harness(cfg_of("ardupilot")) as h:
            await h.run(0.02)
            param_set(h, "MOT_PWM_MIN", 1100, M.MAV_PARAM_TYPE_INT16)
            param_set(h, "MOT_PWM_MAX", 1900, M.MAV_PARAM_TYPE_INT16)
            param_set(h, "SR0_RC_CHAN", 10, M.MAV_PARAM_TYPE_INT16)
            await h.run(0.3)
            u = h.world.motor_command[0]
            assert h.world.motor_pwm_us[0] == int(1100 + 800 * u + 0.5)
            raws = [m.servo1_raw for m in h.client.of_type("SERVO_OUTPUT_RAW")]
            assert len(raws) >= 2 and all(1100 < r < 1900 for r in raws)

    asyncio.run(main())


def test_loopback_keeps_actuator_control_and_a_small_param_table():
    async def main():
        async with Harness(cfg_of("loopback")) as h:
            await h.run(0.05)
            h.send(h.mav.param_request_list_encode(1, 1))
            await h.run(0.02)
            names = {m.param_id for m in h.client.of_type("PARAM_VALUE")}
            assert {"SIM_SP_TIMEOUT", "SIM_PWM_MIN", "SIM_PWM_MAX"} <= names
            param_set(h, "SIM_SP_TIMEOUT", 0.2, M.MAV_PARAM_TYPE_REAL32)
            await h.run(0.02)
            assert h.world.fc.setpoint_timeout_s == pytest.approx(0.2)
            await h.command(M.MAV_CMD_DO_SET_MODE, CUSTOM, 4)
            nan = math.nan
            h.send(h.mav.set_actuator_control_target_encode(
                0, 0, 1, 1, [0.02, nan, nan, nan, 0, 0, 0, 0]))
            await h.run(0.02)
            taken = kinds(h, "setpoint_taken")[-1]
            assert taken.detail["message"] == "SET_ACTUATOR_CONTROL_TARGET"

    asyncio.run(main())
