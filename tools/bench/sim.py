"""Benchmark of the simulated vehicle: simulated seconds per wall second, all streams on.

:func:`bench_sim` runs the MAVLink endpoint unpaced, in lockstep (``time_scale = 0``, as
fast as possible, whatever ``sim.time_scale`` or ``--time-scale`` say: a paced run would only
measure the pacing) with every stream at its configured rate, streaming over real loopback
UDP to a sink socket opened here (which drains and counts every datagram in the same event
loop, so the cost of streaming is real), and reports the unpaced realtime factor
(``realtime_factor_unpaced``: simulated seconds per wall second; the configured time scale is
reported beside it as ``configured_time_scale``, not used). Separately it times the
physics + sensors + FC tick alone (``World.step``) on a fresh world of the same seed.
Ground-truth recording is off (it is file I/O, not part of the vehicle); disturbances are as
configured (the defaults are all on) and reported under ``disturbances``.
"""

from __future__ import annotations

import asyncio
import dataclasses
import os
import platform
import statistics
import time
from typing import Any

__all__ = ["bench_sim", "format_report"]


async def _run_endpoint(cfg, duration_s: float) -> dict[str, Any]:
    from dynest.tools.sim.link.client import MavClient
    from dynest.tools.sim.link.endpoint import SimEndpoint

    sink = MavClient(keep=False, decode=False)
    await sink.start()
    try:
        run_cfg = dataclasses.replace(
            cfg,
            time_scale=0.0,
            mavlink=dataclasses.replace(cfg.mavlink, peer=sink.address),
            truth=dataclasses.replace(cfg.truth, enabled=False),
        )
        ep = SimEndpoint(run_cfg, duration_s=duration_s, unix_time_at_boot_us=0)
        await ep.start()
        t0 = time.perf_counter()
        try:
            await ep.wait_done()
            wall = time.perf_counter() - t0
            for _ in range(20):  # let the sink drain what is still queued
                await asyncio.sleep(0.001)
        finally:
            await ep.stop()
        return {
            "wall": wall,
            "sim": ep.world.t_us * 1e-6,
            "ticks": ep.stats.ticks,
            "stats": ep.stats,
            "sink_datagrams": sink.datagrams,
            "sink_bytes": sink.bytes,
            "disturbances": ep.world.disturbances(),
        }
    finally:
        sink.close()


def _time_ticks(cfg, n_ticks: int) -> list[float]:
    from dynest.tools.sim.world import World

    w = World(cfg)
    step = w.step
    clock = time.perf_counter_ns
    out = []
    for _ in range(n_ticks):
        t0 = clock()
        step()
        out.append((clock() - t0) * 1e-3)
    return out


def bench_sim(cfg, duration_s: float = 10.0) -> dict[str, Any]:
    """Run the benchmark (see the module docstring); returns a JSON-ready dict."""
    if not duration_s > 0.0:
        raise ValueError(f"duration_s must be > 0, got {duration_s!r}")
    r = asyncio.run(_run_endpoint(cfg, duration_s))
    st = r["stats"]
    sim_s = r["sim"]
    wall = r["wall"]
    tick_samples = _time_ticks(cfg, max(1000, min(int(duration_s * cfg.physics_rate_hz), 5000)))
    tick_samples.sort()
    per_message = {
        name: {"count": n, "rate_hz": round(n / sim_s, 3) if sim_s > 0 else 0.0}
        for name, n in st.tx_by_name().items()
    }
    messages = st.messages_tx
    wall_per_tick_us = wall / max(1, r["ticks"]) * 1e6
    tick_median = statistics.median(tick_samples)
    return {
        "realtime_factor_unpaced": round(sim_s / wall, 3) if wall > 0 else None,
        "configured_time_scale": float(cfg.time_scale),
        "sim_seconds": round(sim_s, 6),
        "wall_seconds": round(wall, 4),
        "ticks": r["ticks"],
        "physics_rate_hz": float(cfg.physics_rate_hz),
        "messages_sent": messages,
        "messages_per_sim_second": round(messages / sim_s, 1) if sim_s > 0 else 0.0,
        "datagrams_sent": st.datagrams_tx,
        "bytes_sent": st.bytes_tx,
        "tx_dropped": st.tx_dropped,
        "sink_datagrams_received": r["sink_datagrams"],
        "sink_bytes_received": r["sink_bytes"],
        "per_message": per_message,
        "tick_us_median": round(tick_median, 2),
        "tick_us_p90": round(tick_samples[int(0.9 * (len(tick_samples) - 1))], 2),
        "tick_us_p99": round(tick_samples[int(0.99 * (len(tick_samples) - 1))], 2),
        "wall_us_per_tick": round(wall_per_tick_us, 2),
        "link_us_per_tick": round(max(0.0, wall_per_tick_us - tick_median), 2),
        "preset": cfg.vehicle.name,
        "seed": cfg.seed,
        "truth_recording": False,
        "disturbances": r["disturbances"],
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
    }


def format_report(result: dict[str, Any]) -> str:
    """Human-readable summary of :func:`bench_sim`'s dict."""
    rtf = result["realtime_factor_unpaced"]
    lines = [
        f"realtime factor      {'n/a' if rtf is None else f'{rtf:.2f}'}x unpaced  "
        f"({result['sim_seconds']:.2f} s simulated in {result['wall_seconds']:.2f} s wall)",
        f"tick (world.step)    median {result['tick_us_median']:.1f} us, "
        f"p90 {result['tick_us_p90']:.1f} us, p99 {result['tick_us_p99']:.1f} us",
        f"per tick, all in     {result['wall_us_per_tick']:.1f} us "
        f"(link + I/O ~{result['link_us_per_tick']:.1f} us)",
        f"messages             {result['messages_sent']} "
        f"({result['messages_per_sim_second']:.0f} per simulated second), "
        f"{result['datagrams_sent']} datagrams, {result['bytes_sent']} bytes; sink received "
        f"{result['sink_datagrams_received']}, dropped {result['tx_dropped']}",
    ]
    for name, m in result["per_message"].items():
        lines.append(f"  {name:<22} {m['count']:>8}  {m['rate_hz']:>9.2f} Hz")
    d = result["disturbances"]
    on = [k for k in ("battery_sag", "blade_flapping", "gyroscopic", "imu_vibration") if d.get(k)]
    if d.get("wind", {}).get("enabled"):
        on.insert(0, "wind")
    if d.get("motor_mismatch_std"):
        on.append(f"motor mismatch {d['motor_mismatch_std']:g}")
    lines.append(f"disturbances         {', '.join(on) if on else 'none'}")
    lines.append(f"preset {result['preset']}, seed {result['seed']}, "
                 f"physics {result['physics_rate_hz']:g} Hz, Python {result['python']}, "
                 f"{result['cpus']} CPUs")
    return "\n".join(lines)
