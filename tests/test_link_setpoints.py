"""Setpoints over MAVLink move the vehicle; when they stop the FC falls back to LOITER."""

from __future__ import annotations

import asyncio
import math

import pytest
from _sim_harness import Harness, att_roll, make_config

from dynest.tools.sim.link.codec import mavlink2 as M
from dynest.tools.sim.quat import quat_from_euler

pytestmark = pytest.mark.udp

GUIDED, LOITER = 4, 5
CUSTOM = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
ATT_IGNORE_RATES_THRUST = 1 | 2 | 4 | 64  # attitude only, FC keeps its altitude hold


async def _guided(h: Harness) -> None:
    await h.run(0.2)
    ack = await h.command(M.MAV_CMD_DO_SET_MODE, CUSTOM, GUIDED)
    assert ack.result == M.MAV_RESULT_ACCEPTED


def test_attitude_target_rolls_the_vehicle_then_loiter_after_timeout():
    async def main():
        async with Harness(make_config(calm=True)) as h:
            await _guided(h)
            q = quat_from_euler(math.radians(10.0), 0.0, 0.0)
            for _ in range(50):  # 1 s at 50 Hz
                h.send(h.mav.set_attitude_target_encode(
                    0, 1, 1, ATT_IGNORE_RATES_THRUST, q, 0, 0, 0, 0))
                await h.run(0.02)
            rolls = [att_roll(m) for m in h.client.of_type("ATTITUDE_QUATERNION")[-50:]]
            assert math.degrees(sum(rolls) / len(rolls)) == pytest.approx(10.0, abs=1.5)
            assert h.ep.stats.setpoints_applied == 50
            # setpoints stop: still GUIDED after 0.3 s, LOITER once 0.5 s have passed
            await h.run(0.3)
            assert (await h.heartbeat_now()).custom_mode == GUIDED
            await h.run(0.3)
            hb = await h.heartbeat_now()
            assert hb.custom_mode == LOITER
            texts = [m.text for m in h.client.of_type("STATUSTEXT")]
            assert any("setpoint timeout" in t for t in texts)
            # it brakes, comes back and levels out
            await h.run(2.5)
            assert abs(math.degrees(att_roll(h.last("ATTITUDE_QUATERNION")))) < 3.0

    asyncio.run(main())


def test_body_rate_setpoint_rolls():
    async def main():
        async with Harness(make_config(calm=True)) as h:
            await _guided(h)
            start = att_roll(h.last("ATTITUDE_QUATERNION"))
            for _ in range(10):  # 0.2 s of 0.5 rad/s roll rate, thrust = hold via FC
                h.send(h.mav.set_attitude_target_encode(
                    0, 1, 1, 128 | 64, [1, 0, 0, 0], 0.5, 0.0, 0.0, 0))
                await h.run(0.02)
            roll = math.degrees(att_roll(h.last("ATTITUDE_QUATERNION")) - start)
            assert 3.0 < roll < 8.0  # ~0.1 rad minus the spin-up

    asyncio.run(main())


def test_actuator_control_roll_torque_rolls():
    async def main():
        async with Harness(make_config(calm=True)) as h:
            await _guided(h)
            nan = float("nan")
            start = att_roll(h.last("ATTITUDE_QUATERNION"))
            for _ in range(8):  # 0.16 s of an open-loop roll torque, other axes to the FC
                h.send(h.mav.set_actuator_control_target_encode(
                    0, 0, 1, 1, [0.05, nan, nan, nan, 0, 0, 0, 0]))
                await h.run(0.02)
            roll = att_roll(h.last("ATTITUDE_QUATERNION"))
            assert math.degrees(roll - start) > 5.0
            assert h.last("ATTITUDE_QUATERNION").rollspeed > 1.0
            # the servo outputs show the differential: right motors (1, 4) below left (2, 3)
            s = h.last("SERVO_OUTPUT_RAW")
            assert s.servo2_raw + s.servo3_raw > s.servo1_raw + s.servo4_raw + 100

    asyncio.run(main())


def test_position_target_moves_the_vehicle():
    async def main():
        async with Harness() as h:
            await _guided(h)
            x0, y0, z0 = h.world.truth.pos_ned_m
            mask = 0b110111111000  # position only (ignore vel, acc, yaw, yaw rate)
            for _ in range(150):  # 3 s at 50 Hz
                h.send(h.mav.set_position_target_local_ned_encode(
                    0, 1, 1, M.MAV_FRAME_LOCAL_NED, mask, x0, y0, z0 - 1.0,
                    0, 0, 0, 0, 0, 0, 0, 0))
                await h.run(0.02)
            lp = h.last("LOCAL_POSITION_NED")
            assert lp.z == pytest.approx(z0 - 1.0, abs=0.25)
            assert h.world.truth.pos_ned_m[2] == pytest.approx(z0 - 1.0, abs=0.25)
            # other frames are not supported (counted, ignored)
            h.send(h.mav.set_position_target_local_ned_encode(
                0, 1, 1, M.MAV_FRAME_BODY_NED, mask, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
            await h.run(0.02)
            assert h.ep.stats.unsupported_frame_rx == 1

    asyncio.run(main())


def test_setpoints_outside_guided_are_ignored_by_the_fc():
    async def main():
        async with Harness() as h:
            await h.run(0.2)
            q = quat_from_euler(math.radians(20.0), 0.0, 0.0)
            for _ in range(20):
                h.send(h.mav.set_attitude_target_encode(
                    0, 1, 1, ATT_IGNORE_RATES_THRUST, q, 0, 0, 0, 0))
                await h.run(0.02)
            assert abs(math.degrees(att_roll(h.last("ATTITUDE_QUATERNION")))) < 5.0
            assert h.world.mode == LOITER

    asyncio.run(main())


def test_external_position_reaches_the_fc():
    import dataclasses

    cfg = make_config()
    cfg = dataclasses.replace(cfg, fc=dataclasses.replace(cfg.fc, position_source="external"))

    async def main():
        async with Harness(cfg) as h:
            await h.run(0.1)
            for k in range(25):  # ODOMETRY at 50 Hz from the true pose
                tr = h.world.truth
                p, q = tr.pos_ned_m, tr.q_ned_from_body
                nan = float("nan")
                h.send(h.mav.odometry_encode(
                    h.world.t_us, M.MAV_FRAME_LOCAL_FRD, M.MAV_FRAME_BODY_FRD, p[0], p[1], p[2],
                    list(q), 0, 0, 0, 0, 0, 0, [nan] + [0] * 20, [nan] + [0] * 20, 0,
                    M.MAV_ESTIMATOR_TYPE_VISION, 100))
                if k % 2:
                    h.send(h.mav.vision_position_estimate_encode(
                        h.world.t_us, p[0], p[1], p[2], 0.0, 0.0, 0.0))
                await h.run(0.02)
            st = h.ep.stats
            assert st.external_positions_applied == 25 + 12
            assert h.world.external_position_active
            await h.command(M.MAV_CMD_REQUEST_MESSAGE, 1)
            ss = h.last("SYS_STATUS")
            assert ss.onboard_control_sensors_present & M.MAV_SYS_STATUS_SENSOR_VISION_POSITION
            # a frame ArduPilot drops is dropped here too
            h.send(h.mav.odometry_encode(
                0, M.MAV_FRAME_BODY_FRD, M.MAV_FRAME_BODY_FRD, 0, 0, 0, [1, 0, 0, 0],
                0, 0, 0, 0, 0, 0, [0] * 21, [0] * 21))
            await h.run(0.02)
            assert st.unsupported_frame_rx == 1

    asyncio.run(main())
