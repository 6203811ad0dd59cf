"""Test harness for the simulated vehicle's MAVLink endpoint (not collected by pytest).

The sim runs unpaced (``paced=False``) and the test drives it in lockstep from the same
event loop with :meth:`Harness.run` (simulated seconds), so results depend on simulated time
only, never on how loaded the machine is. The client is a real UDP socket on 127.0.0.1; the
sim's peer is set to it.
"""

from __future__ import annotations

import asyncio
import dataclasses
from typing import Any

from dynest.tools.sim.config import SimConfig
from dynest.tools.sim.link.client import MavClient
from dynest.tools.sim.link.codec import mavlink2 as M
from dynest.tools.sim.link.endpoint import SimEndpoint
from dynest.tools.sim.quat import quat_to_euler

GCS_SYS = 255
GCS_COMP = 190
MOCAP_COMP = 158


def make_config(*, calm: bool = False, **overrides: Any) -> SimConfig:
    """Lockstep, no truth files, fixed SYSTEM_TIME epoch; ``calm`` switches the wind off."""
    cfg = SimConfig(time_scale=0.0, seed=overrides.pop("seed", 7))
    cfg = dataclasses.replace(
        cfg,
        truth=dataclasses.replace(cfg.truth, enabled=False),
        mavlink=dataclasses.replace(cfg.mavlink, unix_time_at_boot_us=1_700_000_000_000_000),
    )
    if calm:
        v = cfg.vehicle
        cfg = dataclasses.replace(
            cfg, vehicle=dataclasses.replace(v, wind=dataclasses.replace(v.wind, enabled=False))
        )
    return dataclasses.replace(cfg, **overrides) if overrides else cfg


class Harness:
    def __init__(self, cfg: SimConfig | None = None, *, out_dir=None, keep: bool = True,
                 scenario=None) -> None:
        self.cfg = cfg or make_config()
        self.scenario = scenario
        self.client = MavClient(system_id=GCS_SYS, component_id=GCS_COMP, keep=keep)
        self.out_dir = out_dir
        self.ep: SimEndpoint | None = None

    async def __aenter__(self) -> Harness:
        await self.client.start()
        cfg = dataclasses.replace(
            self.cfg, mavlink=dataclasses.replace(self.cfg.mavlink, peer=self.client.address)
        )
        self.ep = SimEndpoint(cfg, paced=False, out_dir=self.out_dir, scenario=self.scenario)
        await self.ep.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        assert self.ep is not None
        await self.ep.stop()
        self.client.close()

    @property
    def addr(self) -> tuple[str, int]:
        assert self.ep is not None
        return self.ep.address

    @property
    def world(self):
        assert self.ep is not None
        return self.ep.world

    @property
    def mav(self):
        return self.client.mav

    async def run(self, sim_seconds: float) -> None:
        assert self.ep is not None
        await self.ep.advance(sim_seconds)
        for _ in range(3):  # let the client drain the last batch
            await asyncio.sleep(0)

    def send(self, msg: Any) -> None:
        self.client.send(msg, self.addr)

    def send_raw(self, data: bytes) -> None:
        self.client.send_raw(data, self.addr)

    def command_long(self, command: int, *params: float, target_component: int = 1) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(self.mav.command_long_encode(1, target_component, command, 0, *p))

    async def command(self, command: int, *params: float, target_component: int = 1,
                      settle_s: float = 0.01) -> Any:
        """Send COMMAND_LONG, run the sim a little, return the matching COMMAND_ACK."""
        before = len(self.acks(command))
        self.command_long(command, *params, target_component=target_component)
        await self.run(settle_s)
        acks = self.acks(command)
        assert len(acks) > before, f"no COMMAND_ACK for command {command}"
        return acks[-1]

    def acks(self, command: int | None = None) -> list[Any]:
        return [
            m for m in self.client.of_type("COMMAND_ACK")
            if command is None or m.command == command
        ]

    def last(self, name: str, *, src_component: int | None = None) -> Any:
        msgs = self.client.of_type(name, src_component=src_component)
        assert msgs, f"no {name} received"
        return msgs[-1]

    async def heartbeat_now(self) -> Any:
        """The autopilot's HEARTBEAT, requested now (MAV_CMD_REQUEST_MESSAGE)."""
        n = len(self.client.of_type("HEARTBEAT", src_component=1))
        await self.command(M.MAV_CMD_REQUEST_MESSAGE, 0)
        hbs = self.client.of_type("HEARTBEAT", src_component=1)
        assert len(hbs) > n
        return hbs[-1]


def with_personality(cfg: SimConfig, name: str) -> SimConfig:
    return dataclasses.replace(cfg, mavlink=dataclasses.replace(cfg.mavlink, personality=name))


def param_set(h: Harness, name: str, value: float, ptype: int) -> None:
    h.send(h.mav.param_set_encode(1, 1, name.encode(), value, ptype))


def att_roll(msg: Any) -> float:
    return quat_to_euler((msg.q1, msg.q2, msg.q3, msg.q4))[0]
