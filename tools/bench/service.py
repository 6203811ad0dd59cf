"""``dynest bench service``: the daemon against the simulated vehicle over real UDP.

The service runs as it is deployed, ``dynest run`` in its own process (its CPU is that
process's, read from ``/proc/PID/stat``), listening on a loopback UDP port; the simulated
vehicle runs in this process, paced in real time (``time_scale`` 1, woken every 0.5 ms so it
sends each sample about when a flight controller would), streaming HIGHRES_IMU and
SERVO_OUTPUT_RAW at the IMU rate, ATTITUDE_QUATERNION at 250 Hz and motion capture at
300 Hz, every simulator disturbance on (wind gusts, battery sag, motor mismatch,
vibration, sensor latency). The vehicle stamps the arrival of every ODOMETRY on its own
clock (the wall-clock arrival mapped through the pacing anchor), so

    latency = arrival on the vehicle's clock - ODOMETRY.time_usec

where ``time_usec`` is the measurement time of the newest IMU sample the estimate used
(arrival from the kernel's receive stamp). It includes the IMU's own latency
(``sim.imu.latency_s``, 1 ms: the sample is measured before it is sent), reported as
``sensor_latency_ms``, and the simulator's own pacing delay: its physics ticks run in
batches, so a tick's packets leave after the tick's time (measured per
tick, ``sim_pacing_lag_*``). ``latency_without_sim_lag_*`` subtracts, per estimate, the
pacing delay of the very IMU packet it used: what a flight controller that sends each
sample when its stream is due sees. ``latency_after_send_*``: from that IMU packet leaving
the vehicle to the ODOMETRY arriving back (the link, the service, the way back).
Runs at 1 kHz and at 400 Hz IMU (a 400 Hz stream sampled from the 1 kHz loop, 2 / 3 ms
steps, as ArduPilot's).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

__all__ = ["bench_service", "format_report"]

_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _CLK_TCK


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _udp_drops(port: int) -> int | None:
    """Kernel drops of the UDP socket bound to ``port`` (``/proc/net/udp``'s last column)."""
    try:
        with open("/proc/net/udp") as f:
            next(f)
            for line in f:
                parts = line.split()
                if int(parts[1].split(":")[1], 16) == port:
                    return int(parts[-1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def _sim_config(imu_hz: float, mocap_hz: float, seed: int, service_port: int):
    from dynest.tools.sim.config import SimConfig

    r = dataclasses.replace
    cfg = SimConfig(seed=seed, time_scale=1.0, batch_s=0.0005)
    streams = r(cfg.mavlink.streams, highres_imu_hz=imu_hz, servo_output_raw_hz=imu_hz,
                attitude_quaternion_hz=250.0)
    return r(cfg, imu=r(cfg.imu, rate_hz=imu_hz), mocap=r(cfg.mocap, rate_hz=mocap_hz),
             mavlink=r(cfg.mavlink, peer=f"127.0.0.1:{service_port}", streams=streams),
             truth=r(cfg.truth, enabled=False))


def _write_service_files(tmp: Path, sim_cfg, port: int, imu_hz: float) -> tuple[Path, Path]:
    from dynest.identification.parameters import VehicleModel, save_parameters
    from dynest.tools.sim.world import sim_lumped_parameters

    lumped, _ = sim_lumped_parameters(sim_cfg)
    params = tmp / "parameters.yaml"
    save_parameters(VehicleModel.from_simulator_truth(lumped.to_mapping()), params)
    cfg = {
        "service": {
            "link": {"endpoint": f"udpin:127.0.0.1:{port}"},
            "profile": "loopback",
            "streams": {"imu_hz": imu_hz},
            "parameters_file": str(params),
            "record": {"enabled": True, "directory": str(tmp / "tlogs")},
            "control": {"socket": str(tmp / "dynest.sock")},
            "status_interval_s": 5.0,
        }
    }
    path = tmp / "config.yaml"
    path.write_text(yaml.safe_dump(cfg), encoding="utf-8")
    return path, params


async def _fly(sim_cfg, warmup_s: float, duration_s: float, pid: int, port: int
               ) -> dict[str, Any]:
    """The paced vehicle for ``warmup_s + duration_s``; CPU and RSS of ``pid`` over the
    measured part, and the vehicle's events of that part."""
    from dynest.tools.sim.link.endpoint import SimEndpoint

    ep = SimEndpoint(sim_cfg, duration_s=warmup_s + duration_s)
    await ep.start()
    try:
        warm = asyncio.Event()

        async def watch() -> None:
            while ep.t_us < warmup_s * 1e6 and not ep.done:  # noqa: ASYNC110 - sim time
                await asyncio.sleep(0.02)
            warm.set()

        task = asyncio.create_task(watch())
        await warm.wait()
        await task
        m0 = (_cpu_s(pid), time.perf_counter(), _rss_mb(pid), len(ep.events))
        ep.imu_sends.clear()
        await ep.wait_done()
        m1 = (_cpu_s(pid), time.perf_counter(), _rss_mb(pid))
        return {"ep": ep, "cpu": (m1[0] - m0[0]) / (m1[1] - m0[1]), "rss": (m0[2], m1[2]),
                "imu_sends": {t: (tick, sent) for t, tick, sent in ep.imu_sends},
                "events": list(ep.events)[m0[3]:], "drops": _udp_drops(port)}
    finally:
        await ep.stop()


def _wait_listening(port: int, proc: subprocess.Popen, log_path: Path) -> None:
    """Until the service's UDP port is bound (or it exits: its log is the error)."""
    for _ in range(600):
        if proc.poll() is not None:
            raise RuntimeError(f"dynest run exited with {proc.returncode}: "
                               f"{log_path.read_text()[-2000:]}")
        if _udp_drops(port) is not None:
            return
        time.sleep(0.05)
    raise RuntimeError("dynest run did not bind its port within 30 s")


def _run_once(imu_hz: float, duration_s: float, seed: int, mocap_hz: float,
              warmup_s: float) -> dict[str, Any]:
    port = _free_udp_port()
    sim_cfg = _sim_config(imu_hz, mocap_hz, seed, port)
    with tempfile.TemporaryDirectory(prefix="dynest-bench-service-") as tmpd:
        tmp = Path(tmpd)
        cfg_path, _ = _write_service_files(tmp, sim_cfg, port, imu_hz)
        stats_path = tmp / "stats.json"
        log_path = tmp / "service.log"
        env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1",
                   OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
        with open(log_path, "w") as log_f:
            proc = subprocess.Popen(
                [sys.executable, "-m", "dynest.tools.cli", "run", "--config", str(cfg_path),
                 "--stats-out", str(stats_path)],
                stdout=log_f, stderr=subprocess.STDOUT, env=env, cwd=tmp)
        try:
            _wait_listening(port, proc, log_path)
            fly = asyncio.run(_fly(sim_cfg, warmup_s, duration_s, proc.pid, port))
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:  # pragma: no cover
                proc.kill()
                proc.wait()
        stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
        log_tail = log_path.read_text().splitlines()[-3:]
    ep, events = fly["ep"], fly["events"]
    odo = [e for e in events if e.kind == "external_position_fused"
           and e.detail.get("message") == "ODOMETRY"]
    lat = np.array([(e.detail["arrival_t_us"] - e.detail["time_usec"]) * 1e-3 for e in odo])
    sensor_ms = sim_cfg.imu.latency_s * 1e3
    # per estimate, the IMU sample it used: the tick that sent it and when it really left
    # (the simulator's pacing runs ticks in batches: a tick's packets leave after its time)
    sends = fly["imu_sends"]
    used = [sends.get(e.detail["time_usec"]) for e in odo]
    pacing = np.array([(s[1] - s[0]) * 1e-3 for s in used if s is not None])
    lat_fc = np.array([v - (s[1] - s[0]) * 1e-3 for v, s in zip(lat, used, strict=True)
                       if s is not None])
    after_send = np.array([(e.detail["arrival_t_us"] - s[1]) * 1e-3
                           for e, s in zip(odo, used, strict=True) if s is not None])
    matched = len(lat_fc)
    sent_imu = ep.stats.tx_counts.get((sim_cfg.mavlink.autopilot_component_id, 105), 0)
    rx_imu = stats.get("rx_counts", {}).get("HIGHRES_IMU")
    dropped = None if rx_imu is None else int(sent_imu - rx_imu)

    def pct(a, q):
        return float(np.percentile(a, q)) if a.size else None

    return {
        "imu_hz": imu_hz,
        "mocap_hz": mocap_hz,
        "duration_s": duration_s,
        "latency_p50_ms": pct(lat, 50),
        "latency_p99_ms": pct(lat, 99),
        "latency_max_ms": float(lat.max()) if lat.size else None,
        "sensor_latency_ms": sensor_ms,
        # the simulated vehicle's own pacing delay (packets leave after their tick's time);
        # a flight controller sends each sample as it is taken
        "sim_pacing_lag_p50_ms": pct(pacing, 50),
        "sim_pacing_lag_p99_ms": pct(pacing, 99),
        # from the IMU packet leaving the vehicle to the ODOMETRY arriving back: the link,
        # the service and the way back (what dynest adds)
        "latency_after_send_p50_ms": pct(after_send, 50),
        "latency_after_send_p99_ms": pct(after_send, 99),
        "latency_without_sim_lag_p50_ms": pct(lat_fc, 50),
        "latency_without_sim_lag_p99_ms": pct(lat_fc, 99),
        "cpu_fraction": fly["cpu"],
        "published_hz": len(odo) / duration_s,
        "odometry_received": len(odo),
        "odometry_matched_to_imu_sends": matched,
        "dropped_messages": dropped,
        "imu_sent": int(sent_imu),
        "imu_received": rx_imu,
        "kernel_udp_drops": fly["drops"],
        "rss_mb_start": fly["rss"][0],
        "rss_mb_end": fly["rss"][1],
        "pacing_slips": int(ep.stats.pacing_slips),
        "service_reset_counter": stats.get("reset_counter"),
        "service_tick_us_p50": stats.get("tick_us_p50"),
        "service_tick_us_p99": stats.get("tick_us_p99"),
        "service_log_tail": log_tail,
    }


def bench_service(*, duration_s: float = 60.0, imu_rates: tuple[float, ...] = (1000.0, 400.0),
                  seed: int = 1, mocap_hz: float = 300.0, warmup_s: float = 4.0
                  ) -> dict[str, Any]:
    """One JSON-ready dict: the first IMU rate's figures at the top level, every rate under
    ``imu_<rate>hz``."""
    runs = {}
    for rate in imu_rates:
        runs[f"imu_{int(rate)}hz"] = _run_once(rate, duration_s, seed, mocap_hz, warmup_s)
    first = runs[f"imu_{int(imu_rates[0])}hz"]
    out: dict[str, Any] = {k: v for k, v in first.items() if k != "service_log_tail"}
    out.update(runs)
    out["targets"] = {"latency_p99_ms": 2.0, "cpu_fraction": 0.20}
    out["disturbances"] = "all simulator disturbances on (wind gusts, battery sag, motor " \
                          "mismatch, blade flapping, vibration, sensor latency)"
    out["machine"] = {"python": platform.python_version(), "cpus": os.cpu_count(),
                      "load_avg": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}
    return out


def format_report(r: dict[str, Any]) -> str:
    lines = ["dynest bench service: dynest run vs the simulated vehicle over loopback UDP, "
             "disturbances on", ""]
    lines.append(f"{'IMU':>6} {'lat p50':>8} {'lat p99':>8} {'w/o sim lag p99':>16} "
                 f"{'after send':>12} {'cpu':>6} {'odom Hz':>8} {'dropped':>8} {'RSS MB':>12}")
    for k, v in r.items():
        if not k.startswith("imu_") or not isinstance(v, dict):
            continue

        def f(x, fmt="{:.2f}"):
            return "-" if x is None else fmt.format(x)
        lines.append(
            f"{int(v['imu_hz']):>5}Hz {f(v['latency_p50_ms']):>8} {f(v['latency_p99_ms']):>8} "
            f"{f(v['latency_without_sim_lag_p99_ms']):>16} {f(v['latency_after_send_p99_ms']):>12} "
            f"{f(v['cpu_fraction'], '{:.3f}'):>6} "
            f"{f(v['published_hz'], '{:.1f}'):>8} {f(v['dropped_messages'], '{}'):>8} "
            f"{f(v['rss_mb_start'], '{:.0f}')}->{f(v['rss_mb_end'], '{:.0f}'):<6}")
    lines.append("")
    lines.append("targets: latency_p99_ms <= 2 (includes the IMU's own 1 ms latency), "
                 "cpu_fraction <= 0.20")
    lines.append("w/o sim lag: less the simulated vehicle's own delay in sending the sample "
                 "(its real-time pacing; a flight controller sends each sample as taken)")
    return "\n".join(lines)


if __name__ == "__main__":  # pragma: no cover
    with contextlib.suppress(KeyboardInterrupt):
        print(format_report(bench_service(duration_s=float(sys.argv[1]) if len(sys.argv) > 1
                                          else 60.0)))
