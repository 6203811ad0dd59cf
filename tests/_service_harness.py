"""The service core against the simulated vehicle's protocol core, in lockstep, no sockets.

The simulator's :class:`VehicleLink` (bytes in, bytes out) and the product's
:class:`ServiceCore` (messages in, messages out) exchange real MAVLink2 packets every physics
tick; the service's clock is the simulated time, so a run is a pure function of the seed.
Tests that need the real sockets and the asyncio daemon use the UDP harness instead.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as M

from dynest.companion.core import ServiceCore
from dynest.companion.settings import ServiceSettings, service_from_mapping
from dynest.filters.config import FilterConfig
from dynest.identification.parameters import VehicleModel
from dynest.tools.sim.config import SimConfig
from dynest.tools.sim.link.vehicle_link import VehicleLink
from dynest.tools.sim.world import World


def sim_config(*, seed: int = 3, calm: bool = False, **changes: Any) -> SimConfig:
    cfg = SimConfig(time_scale=0.0, seed=seed)
    cfg = dataclasses.replace(cfg, truth=dataclasses.replace(cfg.truth, enabled=False),
                              mavlink=dataclasses.replace(cfg.mavlink,
                                                          unix_time_at_boot_us=1_700_000_000_000_000))
    if calm:
        v = cfg.vehicle
        cfg = dataclasses.replace(cfg, vehicle=dataclasses.replace(
            v, wind=dataclasses.replace(v.wind, enabled=False)))
    return dataclasses.replace(cfg, **changes) if changes else cfg


def true_model(world: World) -> VehicleModel:
    return VehicleModel.from_simulator_truth(world.lumped.to_mapping())


class CoreLoop:
    """World + VehicleLink + ServiceCore exchanging packets every tick."""

    def __init__(self, sim: SimConfig | None = None, service: ServiceSettings | dict | None = None,
                 filters: FilterConfig | None = None, *, model: VehicleModel | None = None,
                 with_model: bool = True, keep: bool = True) -> None:
        self.sim_cfg = sim or sim_config()
        self.world = World(self.sim_cfg)
        self.vlink = VehicleLink(self.world, self.sim_cfg.mavlink,
                                 unix_time_at_boot_us=1_700_000_000_000_000)
        self._offset_s = 0.0
        self._last_now = 0.0
        if service is None or isinstance(service, dict):
            # the simulated vehicle is the loopback autopilot (its own profile)
            service = service_from_mapping({"profile": "loopback", **(service or {})})
        self.settings = service
        if model is None and with_model:
            model = true_model(self.world)
        self.core = ServiceCore(service, filters or FilterConfig(), model=model,
                                load_model=False, clock=self.now)
        self.enc = M.MAVLink(None, srcSystem=service.link.system_id,
                             srcComponent=service.link.component_id)
        self.parser = M.MAVLink(None)
        self.parser.robust_parsing = True
        self.keep = keep
        self.sent_count = 0
        self.to_vehicle: list[Any] = []  # every message the service sent to the FC
        self.sent_at: list[float] = []  # the service's clock when each of them was sent
        self.accel_out: list[Any] = []
        self._next_poll = 0.0

    def now(self) -> float:
        """The service's monotonic clock: simulated time, continuous across reboots."""
        self._last_now = self.world.t_us * 1e-6
        return self._offset_s + self._last_now

    def _parse(self, pkt: bytes) -> list[Any]:
        p = self.parser
        p.buf = bytearray()
        p.buf_index = 0
        p.expected_length = M.HEADER_LEN_V1 + 2
        return [m for m in (p.parse_buffer(pkt) or []) if not isinstance(m, M.MAVLink_bad_data)]

    def deliver(self, pkts: list[bytes]) -> None:
        for pkt in pkts:
            for m in self._parse(pkt):
                self.send(self.core.handle(m))

    def send(self, out) -> None:
        for dest, msg in out:
            if dest != "fc":
                self.accel_out.append(msg)
                continue
            self.sent_count += 1
            if self.keep:
                self.to_vehicle.append(msg)
                self.sent_at.append(self._offset_s + self.world.t_us * 1e-6)
            replies, _ = self.vlink.receive(msg.pack(self.enc))
            self.deliver(replies)

    def run(self, seconds: float) -> None:
        n = int(round(seconds * 1e6 / self.world.tick_us))
        for _ in range(n):
            self.world.step()
            self.deliver(self.vlink.outputs())
            if self.world.t_us * 1e-6 >= self._next_poll:
                self._next_poll = self.world.t_us * 1e-6 + 0.1
                self.send(self.core.poll())
                self.run_jobs()

    #: background jobs (refinements) are held here instead of run, when not None: a test
    #: releases them with ``run_held_jobs`` (the daemon runs them in a worker meanwhile)
    held_jobs: list | None = None

    def run_jobs(self) -> None:
        """The identification's jobs, inline (the daemon runs them off its event loop)."""
        ident = self.core.ident
        if ident is None:
            return
        for job in ident.take_jobs():
            if job.background and self.held_jobs is not None:
                self.held_jobs.append(job)
                continue
            self.send(self.core.to_fc(ident.job_done(self.now(), job.id, job.fn())))

    def run_held_jobs(self) -> None:
        ident = self.core.ident
        jobs, self.held_jobs = self.held_jobs or [], []
        for job in jobs:
            self.send(self.core.to_fc(ident.job_done(self.now(), job.id, job.fn())))

    def sent(self, name: str) -> list[Any]:
        return [m for m in self.to_vehicle if m.get_type() == name]

    def reboot(self) -> None:
        """Emulate a flight-controller reboot: a new boot (clock from 0), same vehicle."""
        self.world = World(self.sim_cfg)
        self.vlink = VehicleLink(self.world, self.sim_cfg.mavlink,
                                 unix_time_at_boot_us=1_700_000_000_000_000)
        self._offset_s = self._offset_s + self._last_now
        self._next_poll = 0.0

    def silence(self, seconds: float) -> None:
        """The link is cut: the vehicle flies on, nothing reaches the service."""
        n = int(round(seconds * 1e6 / self.world.tick_us))
        for _ in range(n):
            self.world.step()
            self.vlink.outputs()
            if self.world.t_us * 1e-6 >= self._next_poll:
                self._next_poll = self.world.t_us * 1e-6 + 0.1
                self.core.poll()  # what it sends is lost too
