"""The daemon (``Service`` with its real UDP link) against the simulated vehicle's UDP endpoint,
both in the test's event loop, the vehicle in lockstep.

The service's clock is the simulated time and its periodic work is driven on it (every
``poll_s`` of simulated time, from :meth:`UdpRig.run`), so what the service does depends on
the simulation, not on how loaded the machine is. Datagrams cross real loopback sockets.
"""

from __future__ import annotations

import asyncio
import dataclasses
from pathlib import Path
from typing import Any

from dynest.companion.core import ServiceCore
from dynest.companion.service import Service
from dynest.companion.settings import service_from_mapping
from dynest.filters.config import FilterConfig
from dynest.identification.parameters import VehicleModel
from dynest.tools.sim.config import SimConfig
from dynest.tools.sim.link.endpoint import SimEndpoint
from dynest.tools.sim.world import sim_lumped_parameters

from _service_harness import sim_config


class UdpRig:
    """``async with UdpRig(sim_cfg, service={...}) as rig: await rig.run(5.0)``."""

    def __init__(self, sim: SimConfig | None = None, service: dict | None = None, *,
                 filters: FilterConfig | None = None, record_dir: Path | None = None,
                 with_model: bool = True, poll_s: float = 0.1, **endpoint_kw: Any) -> None:
        self.sim_cfg = sim or sim_config()
        self.ep: SimEndpoint | None = None
        svc = {"link": {"endpoint": "udpin:127.0.0.1:0"}, "profile": "loopback",
               "record": {"enabled": False}, "status_interval_s": 1e6,
               "control": {"enabled": False}}
        for k, v in (service or {}).items():
            svc[k] = {**svc[k], **v} if isinstance(v, dict) and isinstance(svc.get(k), dict) \
                else v
        self.settings = service_from_mapping(svc)
        self.filters = filters or FilterConfig()
        model = None
        if with_model:
            lumped, _ = sim_lumped_parameters(self.sim_cfg)
            model = VehicleModel.from_simulator_truth(lumped.to_mapping())
        self.core = ServiceCore(self.settings, self.filters, model=model, load_model=False,
                                clock=self.now)
        recorder = None
        if record_dir is not None:
            from dynest.companion.recorder import TlogRecorder

            recorder = TlogRecorder(record_dir)
        self.service = Service(self.settings, self.filters, core=self.core, clock=self.now,
                               recorder=recorder, poll_interval_s=None)
        self.poll_s = poll_s
        self._endpoint_kw = endpoint_kw
        self._task: asyncio.Task | None = None
        self._next_poll = 0.0

    def now(self) -> float:
        return 0.0 if self.ep is None else self.ep.world.t_us * 1e-6

    async def __aenter__(self) -> UdpRig:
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

    async def run(self, seconds: float) -> None:
        """Advance the vehicle ``seconds`` in lockstep, the service polled on its time."""
        ep = self.ep
        assert ep is not None
        end = ep.world.t_us + int(round(seconds * 1e6))
        step = 0.005
        while ep.world.t_us < end:
            await ep.advance(min(step, (end - ep.world.t_us) * 1e-6), batch_ticks=5)
            if self.now() >= self._next_poll:
                self._next_poll = self.now() + self.poll_s
                self.service.poll_once()
            for _ in range(2):
                await asyncio.sleep(0)

    def fused(self, message: str = "ODOMETRY") -> list[Any]:
        """The vehicle's record of fused external positions of ``message``."""
        assert self.ep is not None
        return [e for e in self.ep.events if e.kind == "external_position_fused"
                and e.detail.get("message") == message]
