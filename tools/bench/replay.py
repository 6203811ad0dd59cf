"""``dynest bench replay``: how fast a tlog replays, against real time and against pymavlink.

The log: the simulated vehicle's MAVLink endpoint (``VehicleLink``, the loopback autopilot:
HIGHRES_IMU and SERVO_OUTPUT_RAW at 1 kHz, ATTITUDE_QUATERNION 250 Hz, ATT_POS_MOCAP
300 Hz, every disturbance on: gusts, battery sag, motor mismatch, vibration, latency) flying
the figure-eight for ``duration_s`` (600 s), every packet recorded by the product's
:class:`~dynest.companion.recorder.TlogRecorder` on the simulated clock. It is generated
once and cached (``~/.cache/dynest/replay``), with the vehicle's true parameters
(``params.yaml``) and the simulator's ground truth (``truth.npz``, every tick) beside it:
``dynest replay flight.tlog --params params.yaml --truth truth.npz`` compares against it.

Figures (``--json`` keys):

* ``realtime_factor``: flight seconds per wall second of ``replay_tlog`` (decode, the
  service core, both filters on every IMU sample, the estimate rows); target >= 20;
* ``decode_ratio``: that wall time over the time pymavlink alone takes to decode the same
  file (``mavutil.mavlink_connection(path).recv_match()`` until the end: the floor);
  target <= 2.0;
* ``write_s``: writing the estimate table (CSV) and the summary, apart;
* ``jobs2_speedup``: ``logs`` such logs (hard links of the one file) replayed one after
  the other in this process vs on two worker processes (``dynest replay DIR --jobs 2``'s
  executor), outputs written (CSV, no plots) as the command does;
* ``serial_cpu_s`` / ``jobs2_cpu_s``: the CPU time those two runs took (this process's, the
  workers'), and ``load_serial`` / ``load_jobs2`` the 1-minute load average after each: a
  speed-up below 2 with about equal CPU time means the second core was not free (other
  work on the machine), more CPU time means overhead in the workers;
* ``cpu_count`` and the load average, since the machine's other work slows every figure.
"""

from __future__ import annotations

import dataclasses
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

__all__ = ["run_replay_bench", "print_report", "generate_flight_tlog"]

UNIX0_US = 1_790_000_000_000_000


def _cache_dir(cache: str | None) -> Path:
    return Path(cache) if cache else Path.home() / ".cache" / "dynest" / "replay"


def generate_flight_tlog(duration_s: float, cache: str | None = None,
                         seed: int = 1) -> tuple[Path, Path]:
    """``(tlog, parameters file)`` of the simulated flight (module docstring), cached."""
    from dynest.companion.recorder import TlogRecorder
    from dynest.identification.parameters import VehicleModel, save_parameters
    from dynest.tools.sim.config import SimConfig
    from dynest.tools.sim.link.truth import TruthWriter
    from dynest.tools.sim.link.vehicle_link import VehicleLink
    from dynest.tools.sim.world import World

    d = _cache_dir(cache) / f"flight-{duration_s:g}s-seed{seed}"
    tlog, params = d / "flight.tlog", d / "params.yaml"
    if tlog.is_file() and params.is_file() and (d / "truth.npz").is_file():
        return tlog, params
    tmp = d.with_name(d.name + ".part")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    r = dataclasses.replace
    cfg = SimConfig(seed=seed, time_scale=0.0)
    cfg = r(cfg, truth=r(cfg.truth, enabled=False),
            mocap=r(cfg.mocap, rate_hz=300.0), imu=r(cfg.imu, rate_hz=1000.0),
            trajectory=r(cfg.trajectory, name="figure_eight"))
    world = World(cfg)
    link = VehicleLink(world, cfg.mavlink, unix_time_at_boot_us=UNIX0_US)
    rec = TlogRecorder(tmp, prefix="flight", max_bytes=1 << 40,
                       clock=lambda: (UNIX0_US + world.t_us) * 1e-6)
    truth = TruthWriter(tmp)
    n = int(round(duration_s * 1e6 / world.tick_us))
    record = rec.record
    w = world
    for _ in range(n):
        w.step()
        truth.record(w.truth, w.imu, w.attitude, w.motor_command, w.armed, w.mode, w.mocap)
        for pkt in link.outputs():
            record(pkt, False)
    rec.close()
    truth.close()
    save_parameters(VehicleModel.from_simulator_truth(world.lumped.to_mapping()),
                    tmp / "params.yaml")
    (tmp / rec.files[0].name).rename(tmp / "flight.tlog")
    shutil.rmtree(d, ignore_errors=True)
    tmp.rename(d)
    return tlog, params


def _pymavlink_decode_s(path: Path) -> tuple[float, int]:
    from pymavlink import mavutil

    t0 = time.perf_counter()
    m = mavutil.mavlink_connection(str(path))
    n = 0
    while m.recv_match() is not None:
        n += 1
    m.close()
    return time.perf_counter() - t0, n


def _config(tmp: Path) -> Path:
    p = tmp / "config.yaml"
    p.write_text("service:\n  profile: loopback\n", encoding="utf-8")
    return p


def run_replay_bench(duration_s: float = 600.0, logs: int = 4,
                     cache: str | None = None) -> dict[str, Any]:
    from dynest.tools.replay.executors import ProcessExecutor
    from dynest.tools.replay.output import write_outputs
    from dynest.tools.replay.run import ReplayJob, load_inputs, replay_many
    from dynest.tools.replay.tlog import replay_tlog

    t0 = time.perf_counter()
    tlog, params = generate_flight_tlog(duration_s, cache)
    gen_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory(prefix="dynest-bench-replay-") as td:
        tmp = Path(td)
        cfg = _config(tmp)
        settings, filters, model = load_inputs(str(params), str(cfg))
        decode_s, n_msgs = _pymavlink_decode_s(tlog)
        t1 = time.perf_counter()
        res = replay_tlog(tlog, settings, filters, model)
        replay_s = time.perf_counter() - t1
        t2 = time.perf_counter()
        write_outputs(res, tmp / "one")
        write_s = time.perf_counter() - t2
        folder = tmp / "logs"
        folder.mkdir()
        for k in range(logs):
            os.link(tlog, folder / f"flight{k}.tlog")
        jobs = [ReplayJob(str(folder / f"flight{k}.tlog"), str(tmp / "many" / str(k)),
                          params=str(params), config=str(cfg), plot=False)
                for k in range(logs)]
        t3, c3 = time.perf_counter(), time.process_time()
        one = replay_many(jobs, ProcessExecutor(1))
        serial_s, serial_cpu = time.perf_counter() - t3, time.process_time() - c3
        load_serial = os.getloadavg()[0]
        c4 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t4 = time.perf_counter()
        two = replay_many(jobs, ProcessExecutor(2))
        jobs2_s = time.perf_counter() - t4
        c5 = resource.getrusage(resource.RUSAGE_CHILDREN)
        jobs2_cpu = (c5.ru_utime + c5.ru_stime) - (c4.ru_utime + c4.ru_stime)
        load_jobs2 = os.getloadavg()[0]
    ok = res.ok and all(r["ok"] for r in one + two)
    return {
        "flight_s": round(res.duration_s, 1),
        "log_bytes": tlog.stat().st_size,
        "messages": n_msgs,
        "estimates": res.estimates,
        "imu_rate_hz": res.imu_rate_hz,
        "replay_s": round(replay_s, 2),
        "realtime_factor": round(res.duration_s / replay_s, 2),
        "pymavlink_decode_s": round(decode_s, 2),
        "decode_ratio": round(replay_s / decode_s, 3),
        "write_s": round(write_s, 2),
        "logs": logs,
        "serial_s": round(serial_s, 2),
        "jobs2_s": round(jobs2_s, 2),
        "jobs2_speedup": round(serial_s / jobs2_s, 3),
        "serial_cpu_s": round(serial_cpu, 2),
        "jobs2_cpu_s": round(jobs2_cpu, 2),
        "load_serial": round(load_serial, 2),
        "load_jobs2": round(load_jobs2, 2),
        "ok": ok,
        "generate_s": round(gen_s, 1),
        "cpu_count": os.cpu_count(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "targets": {"realtime_factor": ">= 20", "decode_ratio": "<= 2.0"},
    }


def print_report(r: dict[str, Any]) -> str:
    return "\n".join([
        f"replay bench: {r['flight_s']:.0f} s simulated flight, {r['messages']} messages "
        f"({r['log_bytes'] / 1e6:.0f} MB), IMU {r['imu_rate_hz']} Hz, {r['estimates']} "
        "estimates",
        f"  replay {r['replay_s']:.1f} s: realtime_factor {r['realtime_factor']:.1f} "
        f"(target >= 20)",
        f"  pymavlink alone decodes it in {r['pymavlink_decode_s']:.1f} s: decode_ratio "
        f"{r['decode_ratio']:.2f} (target <= 2.0)",
        f"  writing the estimate table and summary: {r['write_s']:.1f} s",
        f"  {r['logs']} logs: {r['serial_s']:.1f} s in one process, {r['jobs2_s']:.1f} s with "
        f"--jobs 2: jobs2_speedup {r['jobs2_speedup']:.2f} (CPU {r['serial_cpu_s']:.1f} s / "
        f"{r['jobs2_cpu_s']:.1f} s, load {r['load_serial']:.1f} / {r['load_jobs2']:.1f})",
        f"  machine: {r['cpu_count']} CPUs, load average {r['load_average']}"
        + ("" if r["ok"] else "  (A REPLAY FAILED)"),
    ])
