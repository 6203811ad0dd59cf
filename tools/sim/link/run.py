"""Entry points of the simulated vehicle: blocking :func:`run_sim` (the CLI) and the async
:class:`SimEndpoint` (tests, benches, the demo)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import sys
import time
from pathlib import Path

from dynest.tools.sim.link.endpoint import SimEndpoint

__all__ = ["run_sim", "run_sim_async", "SimEndpoint"]

log = logging.getLogger(__name__)


async def run_sim_async(
    cfg, *, duration_s: float | None = None, out_dir: Path | None = None,
    stop: asyncio.Event | None = None, announce: bool = True, scenario=None,
) -> SimEndpoint:
    """Run until ``duration_s`` of simulated time, ``stop`` is set, or SIGINT/SIGTERM."""
    ep = SimEndpoint(cfg, out_dir=out_dir, duration_s=duration_s, scenario=scenario)
    stop = stop or asyncio.Event()
    loop = asyncio.get_running_loop()
    installed = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
            installed.append(sig)
        except (NotImplementedError, RuntimeError, ValueError):  # not the main thread
            pass
    await ep.start()
    try:
        if announce:
            host, port = ep.address
            peer = cfg.mavlink.peer or "(none: replies to the last sender)"
            scale = "as fast as possible" if cfg.time_scale == 0 else f"x{cfg.time_scale:g}"
            print(
                f"dynest sim: {cfg.vehicle.name}, seed {cfg.seed}, {scale}; MAVLink2 on "
                f"udp {host}:{port} (system {cfg.mavlink.system_id}, autopilot component "
                f"{cfg.mavlink.autopilot_component_id}, mocap component "
                f"{cfg.mavlink.mocap_component_id}) -> {peer}",
                file=sys.stderr, flush=True,
            )
            print(f"dynest sim: personality {cfg.mavlink.personality}", file=sys.stderr,
                  flush=True)
            if scenario is not None:
                print(f"dynest sim: scenario {scenario.name or '(unnamed)'}: "
                      f"{len(scenario.events)} events", file=sys.stderr, flush=True)
            for msg in ep.world.boot_messages:
                print(f"dynest sim: {msg}", file=sys.stderr, flush=True)
        done = asyncio.ensure_future(ep.wait_done())
        stopped = asyncio.ensure_future(stop.wait())
        try:
            await asyncio.wait({done, stopped}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for f in (done, stopped):
                f.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await f
    finally:
        await ep.stop()
        for sig in installed:
            loop.remove_signal_handler(sig)
    return ep


def run_sim(cfg, *, duration_s: float | None = None, out_dir: Path | None = None,
            scenario=None) -> int:
    """Run the simulated vehicle (blocking). ``duration_s``: simulated seconds (None = until
    SIGINT/SIGTERM). Writes the ground truth on exit when enabled. Returns the exit code."""
    t0 = time.perf_counter()
    ep = asyncio.run(
        run_sim_async(cfg, duration_s=duration_s, out_dir=out_dir, scenario=scenario)
    )
    wall = time.perf_counter() - t0
    st = ep.stats
    sim_s = ep.world.t_us * 1e-6
    where = f"; ground truth in {ep.out_dir}" if ep.truth_writer is not None else ""
    print(
        f"dynest sim: stopped at t = {sim_s:.3f} s sim ({wall:.2f} s wall), "
        f"{st.datagrams_tx} datagrams sent, {st.datagrams_rx} received "
        f"({st.bad_packets_rx} bad, {st.wrong_target_rx} wrong target){where}",
        file=sys.stderr, flush=True,
    )
    if ep.event_counts:
        counts = ", ".join(f"{k} {v}" for k, v in sorted(ep.event_counts.items()))
        print(f"dynest sim: vehicle events: {counts}", file=sys.stderr, flush=True)
    return 0
