"""The service (``Service``, its real UDP link) and the simulated vehicle (``SimEndpoint``) in one
event loop, the vehicle in lockstep: what ``dynest demo`` and ``dynest bench identify-flight``
fly.

The service's clock is the simulated time and its periodic work runs every ``poll_s`` of it,
so a run depends on the seed, not on how loaded the machine is; the datagrams cross real
loopback sockets, and the vehicle streams what a link streams (its personality's rates: the
service asks for them as it would of a real autopilot). The identification's jobs run inline
(the vehicle waits for them, as simulated time stands still).
"""

from __future__ import annotations

import asyncio
import dataclasses
from typing import Any

from dynest.companion.core import ServiceCore
from dynest.companion.service import Service
from dynest.companion.settings import service_from_mapping
from dynest.filters.config import FilterConfig
from dynest.identification.parameters import VehicleModel
from dynest.tools.sim.config import SimConfig
from dynest.tools.sim.link.endpoint import SimEndpoint

__all__ = ["FlightRig", "rig_sim_config"]


def rig_sim_config(*, preset: str = "small_1kg", personality: str = "loopback", seed: int = 0,
                   calm: bool = False, mocap_hz: float | None = None,
                   position_source: str = "mocap") -> SimConfig:
    """The simulator's default world (every disturbance on; ``calm``: wind off, diagnosis
    only), unpaced, no truth files."""
    r = dataclasses.replace
    cfg = SimConfig(seed=seed, time_scale=0.0)
    v = r(cfg.vehicle, preset=preset)
    if calm:
        v = r(v, wind=r(v.wind, enabled=False))
    cfg = r(cfg, vehicle=v, truth=r(cfg.truth, enabled=False),
            mavlink=r(cfg.mavlink, personality=personality),
            fc=r(cfg.fc, position_source=position_source))
    if mocap_hz is not None:
        cfg = r(cfg, mocap=r(cfg.mocap, rate_hz=float(mocap_hz)))
    return cfg


class FlightRig:
    """``async with FlightRig(sim_cfg, service={...}) as rig: await rig.run(5.0)``."""

    def __init__(self, sim: SimConfig, service: dict | None = None, *,
                 model: VehicleModel | None = None, filters: FilterConfig | None = None,
                 poll_s: float = 0.1, batch_ticks: int = 1, load_model: bool | None = None,
                 recorder: Any = None, **endpoint_kw: Any) -> None:
        """``model``: the vehicle model (None: the service loads its parameters file, unless
        ``load_model`` is False); ``recorder``: a tlog recorder for the service;
        ``endpoint_kw``: extra :class:`SimEndpoint` arguments."""
        self.sim_cfg = sim
        self.ep: SimEndpoint | None = None
        svc: dict[str, Any] = {"link": {"endpoint": "udpin:127.0.0.1:0"},
                               "profile": sim.mavlink.personality,
                               "record": {"enabled": False}, "status_interval_s": 1e6,
                               "control": {"enabled": False}}
        for k, v in (service or {}).items():
            svc[k] = {**svc[k], **v} if isinstance(v, dict) and isinstance(svc.get(k), dict) \
                else v
        self.settings = service_from_mapping(svc)
        self.filters = filters or FilterConfig()
        self.core = ServiceCore(self.settings, self.filters, model=model,
                                load_model=model is None if load_model is None else load_model,
                                clock=self.now)
        self.service = Service(self.settings, self.filters, core=self.core, clock=self.now,
                               recorder=recorder, poll_interval_s=None)
        self._endpoint_kw = endpoint_kw
        self.poll_s = poll_s
        # physics ticks between the service's turns: what it sends reaches the vehicle at
        # the next batch (1: within a tick, as over a companion's UDP link; 5 is faster
        # to simulate but adds up to 5 ms of actuation latency to every relay switch)
        self.batch_ticks = int(batch_ticks)
        self._task: asyncio.Task | None = None
        self._next_poll = 0.0
        self.port: int | None = None

    def now(self) -> float:
        return 0.0 if self.ep is None else self.ep.world.t_us * 1e-6

    @property
    def world(self):
        assert self.ep is not None
        return self.ep.world

    async def __aenter__(self) -> FlightRig:
        self._task = asyncio.create_task(self.service.run())
        for _ in range(3000):
            await asyncio.sleep(0.01)
            try:
                port = self.service.link.local_address[1]
                break
            except Exception:  # noqa: BLE001 - not bound yet
                continue
        else:  # pragma: no cover
            raise RuntimeError("service link did not open")
        cfg = dataclasses.replace(self.sim_cfg, mavlink=dataclasses.replace(
            self.sim_cfg.mavlink, peer=f"127.0.0.1:{port}"))
        self.port = port
        self.ep = SimEndpoint(cfg, paced=False, **self._endpoint_kw)
        await self.ep.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.service.stop()
        if self._task is not None:
            await asyncio.wait_for(self._task, 60)
        if self.ep is not None:
            await self.ep.stop()

    def fused(self, message: str = "ODOMETRY") -> list[Any]:
        """The vehicle's record of fused external positions of ``message``."""
        assert self.ep is not None
        return [e for e in self.ep.events if e.kind == "external_position_fused"
                and e.detail.get("message") == message]

    async def run(self, seconds: float, until=None) -> None:
        """Advance the vehicle ``seconds`` (or until ``until()``) in lockstep."""
        ep = self.ep
        assert ep is not None
        end = ep.world.t_us + int(round(seconds * 1e6))
        step = 0.005
        while ep.world.t_us < end:
            await ep.advance(min(step, (end - ep.world.t_us) * 1e-6),
                             batch_ticks=self.batch_ticks)
            if self.now() >= self._next_poll:
                self._next_poll = self.now() + self.poll_s
                self.service.poll_once()
                if until is not None and until():
                    return
            for _ in range(2):
                await asyncio.sleep(0)
