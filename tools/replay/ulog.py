"""A PX4 ULog (``.ulg``) through the service's estimation path (the ``ulog`` extra: pyulog).

pyulog reads the topics; :mod:`dynest.companion.decode_ulog` makes the samples; they are
merged by time (stable: the IMU before the others at equal stamps) and run through
:class:`~dynest.tools.replay.samples.SampleRunner`. The motors are mapped from the log's
initial parameters (``PWM_MAIN_FUNCn``, ``PWM_MAIN_MINn/MAXn``, as the service reads them).
Position source, by preference: vehicle_visual_odometry, sensor_gps (or
vehicle_gps_position), vehicle_local_position (the EKF2 output, last resort).
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np

from dynest.companion import decode_ulog as du
from dynest.companion.errors import DynestError
from dynest.companion.profiles import PROFILES
from dynest.companion.settings import ServiceSettings
from dynest.filters.config import FilterConfig
from dynest.identification.parameters import VehicleModel
from dynest.tools.replay.inventory import assess, stream_table
from dynest.tools.replay.result import ReplayResult
from dynest.tools.replay.samples import SampleRunner
from dynest.tools.replay.tlog import _finish

__all__ = ["replay_ulog", "ULOG_POSITIONS", "load_pyulog"]

ULOG_POSITIONS = ("vehicle_visual_odometry", "sensor_gps", "vehicle_gps_position",
                  "vehicle_local_position")
_KIND_ORDER = {"imu": 0, "outputs": 1, "attitude": 2, "position": 3}


def load_pyulog():
    try:
        from pyulog import ULog
    except ImportError as exc:
        raise DynestError("replaying a PX4 .ulg needs the optional 'ulog' extra (pyulog): "
                          "pip install 'dynest[ulog]'") from exc
    return ULog


def replay_ulog(path: str | Path, settings: ServiceSettings, filters: FilterConfig,
                model: VehicleModel | None, *, position: str = "auto",
                progress: Callable[[float], None] | None = None,
                runner: Callable[..., SampleRunner] = SampleRunner) -> ReplayResult:
    """Replay one ULog; ``runner(settings, filters, model)`` takes the decoded samples
    (``dynest identify`` passes one that keeps them)."""
    ULog = load_pyulog()
    path = Path(path)
    if position != "auto" and position not in ULOG_POSITIONS:
        raise DynestError(f"--position {position!r}: not a position source of a ULog; "
                          f"choose auto or one of {', '.join(ULOG_POSITIONS)}")
    res = ReplayResult(str(path), "ulog")
    t_wall = time.perf_counter()
    try:
        ulog = ULog(str(path), list(du.ULOG_TOPICS))
    except Exception as exc:  # noqa: BLE001 - any reader failure is the file's fault
        res.ok = False
        res.problems.append(f"{path}: not a readable ULog ({type(exc).__name__}: {exc})")
        return res
    if getattr(ulog, "file_corruption", False):
        res.problems.append("the ULog is corrupt or truncated: pyulog read what it could")
    topics = {}
    for d in ulog.data_list:
        if d.multi_id == 0 and d.name not in topics:
            topics[d.name] = d.data
    counts, first, last = {}, {}, {}
    for name, d in topics.items():
        t = np.asarray(d.get("timestamp", []))
        counts[name] = int(t.size)
        if t.size:
            first[name], last[name] = float(t[0]) * 1e-6, float(t[-1]) * 1e-6
    res.streams = stream_table(counts, first, last, du.ULOG_TOPICS)
    s = settings
    params = {k: float(v) for k, v in getattr(ulog, "initial_parameters", {}).items()}
    om = PROFILES["px4"].output_map(params, s.pwm_min_us, s.pwm_max_us)
    if om.source != "parameters" and "actuator_outputs" in topics:
        res.degraded.append(f"motor PWM range not in the log's parameters (PWM_MAIN_MINn / "
                            f"MAXn): {s.pwm_min_us:g}..{s.pwm_max_us:g} us assumed")
    ps = s.position
    lat_us = int(round(ps.latency_s * 1e6))
    rej: Counter[str] = Counter()
    src = position if position != "auto" else next(
        (p for p in ULOG_POSITIONS if counts.get(p)), None)
    streams = []
    if "sensor_combined" in topics:
        streams.append(("imu", *du.imu_samples(topics["sensor_combined"], rej)))
    if "vehicle_attitude" in topics:
        streams.append(("attitude", *du.attitude_samples(topics["vehicle_attitude"], rej)))
    if "actuator_outputs" in topics:
        streams.append(("outputs", *du.output_samples(topics["actuator_outputs"], om, rej)))
    if src in topics:
        d = topics[src]
        if src == "vehicle_visual_odometry":
            t, smp = du.odometry_samples(d, rej, latency_us=lat_us, std_m=ps.std_m)
        elif src == "vehicle_local_position":
            t, smp = du.local_position_samples(d, rej, latency_us=lat_us, std_m=ps.std_m)
        else:
            t, smp = du.gps_samples(d, rej, latency_us=lat_us, std_m=ps.std_m,
                                    origin=du.ekf_origin(topics.get("vehicle_local_position")))
        streams.append(("position", t, smp))
    run = runner(s, filters, model)
    sinks = {"imu": run.imu, "outputs": run.outputs, "attitude": run.attitude,
             "position": run.position}
    if streams:
        t_all = np.concatenate([t for _, t, _ in streams])
        kind = np.concatenate([np.full(len(t), _KIND_ORDER[k]) for k, t, _ in streams])
        order = np.lexsort((kind, t_all))
        flat = [(sinks[k], smp) for k, _, smps in streams for smp in smps]
        total = len(order)
        for i, j in enumerate(order.tolist()):
            sink, smp = flat[j]
            sink(smp)
            if progress is not None and i % 20000 == 0:
                progress(i / max(1, total))
    if progress is not None:
        progress(1.0)
    refs = []
    if src != "vehicle_local_position":
        refs = du.reference_samples(topics.get("vehicle_local_position"),
                                    topics.get("vehicle_attitude"))
    res.used = {"imu": "sensor_combined" if counts.get("sensor_combined") else None,
                "attitude": "vehicle_attitude" if counts.get("vehicle_attitude") else None,
                "actuators": "actuator_outputs" if counts.get("actuator_outputs") else None,
                "position": src if run.counters["position_fixes"] else None,
                "reference": "vehicle_local_position" if refs else None}
    p = run.path
    res.filter_starts = p.starts
    res.reboots = run.counters.get("fc_reboot", 0)
    res.imu_rate_hz = None if p.rate_hz is None else round(p.rate_hz, 1)
    if p.rate_error:
        res.problems.append(p.rate_error)
    kind_name = {"sensor_gps": "gps", "vehicle_gps_position": "gps",
                 "vehicle_local_position": "autopilot"}.get(src or "", "external")
    missing, degraded, problems = assess(res.used, imu_rate_hz=res.imu_rate_hz,
                                         position_kind=kind_name)
    res.missing, res.degraded = missing, res.degraded + degraded
    res.problems.extend(problems)
    res.counters.update({k: v for k, v in run.counters.items() if v})
    res.counters.update({f"decoder_{k}": v for k, v in rej.items() if v})
    res.counters.update({f"filters_{k}": v for k, v in p.rejections().items() if v})
    _finish(res, run.rows, p.fixes,
            [(x.t_us * 1e-6, *x.pos_ned_m, *x.vel_ned_m_s) for x in refs],
            [(x.t_us * 1e-6, *x.rpy_rad) for x in refs])
    res.ok = res.estimates > 0
    if not res.ok and not res.problems:
        res.problems.append("no estimate: the filters never started (see the counters)")
    res.wall_s = time.perf_counter() - t_wall
    return res
