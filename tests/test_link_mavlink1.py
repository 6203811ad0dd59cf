"""MAVLink1 from a GCS is accepted, like ArduPilot, and goes through exactly the checks a
MAVLink2 packet goes through: target system / component, the FC's arming checks. The same
sequence of commands is sent once as MAVLink1 and once as MAVLink2; the outcomes must be
identical, and be what the MAVLink2 contract says."""

from __future__ import annotations

import asyncio

import pytest
from _sim_harness import GCS_COMP, GCS_SYS, Harness
from pymavlink.dialects.v10 import ardupilotmega as mavlink1

from dynest.tools.sim.link.codec import Decoder
from dynest.tools.sim.link.codec import mavlink2 as M

pytestmark = pytest.mark.udp

ARM_DISARM = M.MAV_CMD_COMPONENT_ARM_DISARM
FORCE = 21196.0
GUIDED, LOITER = 4, 5
CUSTOM = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def _packer(version: int):
    """A GCS (255/190) packing COMMAND_LONG / SET_MODE as MAVLink ``version``."""
    if version == 1:
        mav = mavlink1.MAVLink(None, srcSystem=GCS_SYS, srcComponent=GCS_COMP)
    else:
        mav = M.MAVLink(None, srcSystem=GCS_SYS, srcComponent=GCS_COMP)

    def command(target_system: int, target_component: int, cmd: int, *params: float) -> bytes:
        p = [*params] + [0.0] * (7 - len(params))
        return mav.command_long_encode(target_system, target_component, cmd, 0, *p).pack(mav)

    def set_mode(target_system: int, custom_mode: int) -> bytes:
        return mav.set_mode_encode(target_system, CUSTOM, custom_mode).pack(mav)

    return command, set_mode


def test_the_packets_really_are_mavlink1():
    command, set_mode = _packer(1)
    for pkt in (command(1, 1, ARM_DISARM, 0.0, FORCE), set_mode(1, GUIDED)):
        assert pkt[0] == 0xFE
        r = Decoder().decode(pkt)
        assert r.mavlink1 == 1 and len(r.messages) == 1 and r.bad == 0


async def _flight(version: int) -> list:
    """Commands to a vehicle in flight; returns what each one did."""
    command, set_mode = _packer(version)
    outcomes = []
    async with Harness() as h:
        await h.run(0.3)
        assert h.world.armed and not h.world.on_ground

        async def send(pkt: bytes, what: str) -> None:
            n_acks = len(h.acks())
            h.send_raw(pkt)
            await h.run(0.02)
            acks = [(a.command, a.result) for a in h.acks()[n_acks:]]
            outcomes.append((what, acks, h.world.armed, h.world.mode))

        # a force-disarm for another system / another component: dropped, no ACK
        await send(command(42, 1, ARM_DISARM, 0.0, FORCE), "force disarm, system 42")
        await send(command(1, 77, ARM_DISARM, 0.0, FORCE), "force disarm, component 77")
        await send(set_mode(42, LOITER), "SET_MODE for system 42")
        # a plain disarm in flight: refused by the FC's in-air check, FAILED
        await send(command(1, 1, ARM_DISARM, 0.0), "disarm in flight")
        await send(command(0, 0, ARM_DISARM, 0.0), "disarm in flight, broadcast")
        # a bad param1 is DENIED
        await send(command(1, 1, ARM_DISARM, 0.5), "arm with param1 0.5")
        # mode changes are checked and applied
        await send(command(1, 1, M.MAV_CMD_DO_SET_MODE, CUSTOM, GUIDED), "DO_SET_MODE GUIDED")
        await send(command(1, 1, M.MAV_CMD_DO_SET_MODE, CUSTOM, 99), "DO_SET_MODE 99")
        await send(set_mode(1, LOITER), "SET_MODE LOITER")
        texts = [m.text for m in h.client.of_type("STATUSTEXT")]
        assert any("Disarm refused" in t for t in texts)
        # force (param2 21196) is the emergency stop: it disarms in flight, as in ArduPilot
        await send(command(1, 1, ARM_DISARM, 0.0, FORCE), "force disarm")
        st = h.ep.stats
        outcomes.append(("counters", st.wrong_target_rx, st.commands_rx, st.handler_errors))
        mavlink1_rx = st.mavlink1_rx
    return outcomes, mavlink1_rx


def test_mavlink1_commands_are_checked_exactly_like_mavlink2():
    v1, n1 = asyncio.run(_flight(1))
    v2, n2 = asyncio.run(_flight(2))
    assert (n1, n2) == (10, 0)  # every MAVLink1 packet counted in mavlink1_rx
    assert v1 == v2
    A, F, D = M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_FAILED, M.MAV_RESULT_DENIED
    SET_MODE = M.MAVLINK_MSG_ID_SET_MODE
    assert v1 == [
        ("force disarm, system 42", [], True, LOITER),
        ("force disarm, component 77", [], True, LOITER),
        ("SET_MODE for system 42", [], True, LOITER),
        ("disarm in flight", [(ARM_DISARM, F)], True, LOITER),
        ("disarm in flight, broadcast", [(ARM_DISARM, F)], True, LOITER),
        ("arm with param1 0.5", [(ARM_DISARM, D)], True, LOITER),
        ("DO_SET_MODE GUIDED", [(M.MAV_CMD_DO_SET_MODE, A)], True, GUIDED),
        ("DO_SET_MODE 99", [(M.MAV_CMD_DO_SET_MODE, F)], True, GUIDED),
        ("SET_MODE LOITER", [(SET_MODE, A)], True, LOITER),
        ("force disarm", [(ARM_DISARM, A)], False, LOITER),
        ("counters", 3, 7, 0),
    ]
