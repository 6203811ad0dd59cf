"""The daemon (``Service`` with its real UDP link) against the simulated vehicle's UDP endpoint,
both in the test's event loop, the vehicle in lockstep: ``tools/bench/flight_rig.FlightRig``
with the tests' defaults.

The service's clock is the simulated time and its periodic work is driven on it (every
``poll_s`` of simulated time, from :meth:`UdpRig.run`), so what the service does depends on
the simulation, not on how loaded the machine is. Datagrams cross real loopback sockets.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dynest.filters.config import FilterConfig
from dynest.identification.parameters import VehicleModel
from dynest.tools.bench.flight_rig import FlightRig
from dynest.tools.sim.config import SimConfig
from dynest.tools.sim.world import sim_lumped_parameters

from _service_harness import sim_config


class UdpRig(FlightRig):
    """``async with UdpRig(sim_cfg, service={...}) as rig: await rig.run(5.0)``: the flight
    rig with the tests' defaults (the loopback profile, the simulator's true parameters,
    5-tick lockstep batches)."""

    def __init__(self, sim: SimConfig | None = None, service: dict | None = None, *,
                 filters: FilterConfig | None = None, record_dir: Path | None = None,
                 with_model: bool = True, poll_s: float = 0.1, **endpoint_kw: Any) -> None:
        sim = sim or sim_config()
        model = None
        if with_model:
            lumped, _ = sim_lumped_parameters(sim)
            model = VehicleModel.from_simulator_truth(lumped.to_mapping())
        recorder = None
        if record_dir is not None:
            from dynest.companion.recorder import TlogRecorder

            recorder = TlogRecorder(record_dir)
        super().__init__(sim, {"profile": "loopback", **(service or {})}, model=model,
                         filters=filters, poll_s=poll_s, batch_ticks=5, load_model=False,
                         recorder=recorder, **endpoint_kw)
