"""Commands over MAVLink: every command is ACKed with the right result; modes and arming
act on the emulated FC and show in HEARTBEAT."""

from __future__ import annotations

import asyncio

import pytest
from _sim_harness import Harness

from dynest.tools.sim.link.codec import mavlink2 as M

pytestmark = pytest.mark.udp

GUIDED, LOITER, BRAKE, ALT_HOLD = 4, 5, 17, 2
CUSTOM = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def test_mode_commands_acked_and_applied():
    async def main():
        async with Harness() as h:
            await h.run(0.2)
            ack = await h.command(M.MAV_CMD_DO_SET_MODE, CUSTOM, GUIDED)
            assert ack.result == M.MAV_RESULT_ACCEPTED
            assert (await h.heartbeat_now()).custom_mode == GUIDED
            hb = await h.heartbeat_now()
            assert hb.base_mode & M.MAV_MODE_FLAG_GUIDED_ENABLED
            # unknown custom mode: FAILED, mode unchanged
            ack = await h.command(M.MAV_CMD_DO_SET_MODE, CUSTOM, 99)
            assert ack.result == M.MAV_RESULT_FAILED
            assert h.world.mode == GUIDED
            # base mode without the custom flag: not supported
            ack = await h.command(M.MAV_CMD_DO_SET_MODE, 0, LOITER)
            assert ack.result == M.MAV_RESULT_UNSUPPORTED
            # SET_MODE message: ACKed with command = 11, like ArduPilot
            h.send(h.mav.set_mode_encode(1, CUSTOM, BRAKE))
            await h.run(0.01)
            acks = h.acks(11)
            assert acks and acks[-1].result == M.MAV_RESULT_ACCEPTED
            assert (await h.heartbeat_now()).custom_mode == BRAKE
            # COMMAND_INT works as well
            h.send(h.mav.command_int_encode(1, 1, 0, M.MAV_CMD_DO_SET_MODE, 0, 0, CUSTOM,
                                            ALT_HOLD, 0, 0, 0, 0, 0))
            await h.run(0.01)
            assert h.acks(M.MAV_CMD_DO_SET_MODE)[-1].result == M.MAV_RESULT_ACCEPTED
            assert h.world.mode == ALT_HOLD

    asyncio.run(main())


def test_arm_disarm_results_and_ground():
    async def main():
        async with Harness() as h:
            await h.run(0.2)
            # arming an armed vehicle is accepted (ArduPilot)
            ack = await h.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            assert ack.result == M.MAV_RESULT_ACCEPTED
            # disarm in flight without force: refused, with a STATUSTEXT
            ack = await h.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
            assert ack.result == M.MAV_RESULT_FAILED
            assert h.world.armed
            texts = [m.text for m in h.client.of_type("STATUSTEXT")]
            assert any("Disarm refused" in t for t in texts)
            # forced disarm (param2 = 21196): accepted, motors to 1000 us, vehicle falls
            ack = await h.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)
            assert ack.result == M.MAV_RESULT_ACCEPTED
            hb = await h.heartbeat_now()
            assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
            assert hb.system_status == M.MAV_STATE_STANDBY
            s = h.last("SERVO_OUTPUT_RAW")
            assert (s.servo1_raw, s.servo2_raw, s.servo3_raw, s.servo4_raw) == (1000,) * 4
            await h.run(1.5)
            w = h.world
            assert w.on_ground
            assert w.truth.pos_ned_m[2] == pytest.approx(0.0)
            assert w.truth.vel_ned_m_s == (0.0, 0.0, 0.0)
            # resting on the ground the IMU reads 1 g up
            imu = h.last("HIGHRES_IMU")
            assert imu.zacc == pytest.approx(-9.81, abs=0.3)
            # arm again on the ground (pre-arm checks pass when level): accepted
            ack = await h.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            assert ack.result == M.MAV_RESULT_ACCEPTED
            assert h.world.armed
            # bad param1
            ack = await h.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0.5)
            assert ack.result == M.MAV_RESULT_DENIED

    asyncio.run(main())


def test_unknown_command_unsupported_and_mocap_component():
    async def main():
        async with Harness() as h:
            await h.run(0.05)
            ack = await h.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5)
            assert ack.result == M.MAV_RESULT_UNSUPPORTED
            ack = await h.command(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1)
            assert ack.result == M.MAV_RESULT_UNSUPPORTED
            # a command to the mocap bridge is answered by the mocap component
            ack = await h.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target_component=158)
            assert ack.result == M.MAV_RESULT_UNSUPPORTED
            assert ack.get_srcComponent() == 158
            assert h.ep.stats.commands_unsupported == 3

    asyncio.run(main())
