"""A tlog through the service itself: its codec, :class:`ServiceCore` (the edge decoder, the
FC session, the estimation path, the publisher), on the records' own stamps.

Every record goes to ``ServiceCore.handle`` in file order with ``now`` = its stamp, and
``ServiceCore.poll`` runs every 0.1 s of those stamps, as the daemon does; what the core
would send is kept only where it is an estimate (ODOMETRY, VISION_POSITION_ESTIMATE,
LOCAL_POSITION_NED_COV). Parameter values the log holds (PARAM_VALUE) answer the service's
reads again after an FC reboot, as the autopilot would have. Records sent by the recording
service itself (its system and component ids, ``service.link``) are not fed back: they are
the estimates it published, and replay compares them with its own (:func:`parity`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from dynest.companion.core import ServiceCore
from dynest.companion.errors import DynestError
from dynest.companion.link.base import LinkStats
from dynest.companion.link.codec import Codec
from dynest.companion.link.tlog import TlogScanner, packet_length
from dynest.companion.settings import ServiceSettings
from dynest.filters.config import FilterConfig
from dynest.filters.quat import euler_from_quat
from dynest.identification.parameters import VehicleModel
from dynest.tools.replay.inventory import assess, stream_table
from dynest.tools.replay.result import ReplayResult
from dynest.tools.replay.rows import EstimateRows

__all__ = ["replay_tlog", "parity", "TLOG_FEEDS", "POSITION_PREFERENCE"]

log = logging.getLogger("dynest.replay")

TLOG_FEEDS = {
    "HIGHRES_IMU": "imu", "SCALED_IMU": "imu", "RAW_IMU": "imu",
    "ATTITUDE_QUATERNION": "attitude", "ATTITUDE": "attitude",
    "SERVO_OUTPUT_RAW": "actuators", "ACTUATOR_OUTPUT_STATUS": "actuators",
    "ATT_POS_MOCAP": "position", "VISION_POSITION_ESTIMATE": "position",
    "ODOMETRY": "position", "LOCAL_POSITION_NED": "reference",
    "GPS_RAW_INT": "gps (not a position source of the service)",
    "GLOBAL_POSITION_INT": "reference (global; not used)",
}
# the configured source first if the log has it, else the first of these present
POSITION_PREFERENCE = (("att_pos_mocap", "ATT_POS_MOCAP"),
                       ("vision_position_estimate", "VISION_POSITION_ESTIMATE"),
                       ("odometry", "ODOMETRY"), ("local_position_ned", "LOCAL_POSITION_NED"))
_PUBLISHED = {M.MAVLINK_MSG_ID_ODOMETRY, M.MAVLINK_MSG_ID_VISION_POSITION_ESTIMATE,
              M.MAVLINK_MSG_ID_LOCAL_POSITION_NED_COV}
_PREFIX_BYTES = 4 << 20
_CHUNK = 1 << 20
_POLL_S = 0.1


def _prefix_types(data: bytes, own: tuple[int, int]) -> set[str]:
    """Message names in the first records (no decoding: the headers only), the service's
    own packets left out."""
    names: set[str] = set()
    i, n = 0, len(data)
    while i + 9 <= n:
        ln = packet_length(data, i + 8)
        if ln <= 0 or i + 8 + ln > n:
            i += 1
            continue
        j = i + 8
        if data[j] == M.PROTOCOL_MARKER_V2 and ln >= 12:
            sysid, comp, mid = data[j + 5], data[j + 6], data[j + 7] | (data[j + 8] << 8) | (
                data[j + 9] << 16)
        elif ln >= 8:
            sysid, comp, mid = data[j + 3], data[j + 4], data[j + 5]
        else:
            i += 1
            continue
        cls = M.mavlink_map.get(mid)
        if cls is not None and (sysid, comp) != own:
            names.add(cls.msgname)
        i += 8 + ln
    return names


def _choose_position(configured: str, present: set[str], choice: str) -> str:
    if choice != "auto":
        if choice not in dict(POSITION_PREFERENCE):
            raise DynestError(f"--position {choice!r}: not a position source of a tlog; "
                              f"choose auto or one of {', '.join(dict(POSITION_PREFERENCE))}")
        return choice
    want = dict(POSITION_PREFERENCE).get(configured)
    if want is not None and want in present:
        return configured
    for src, name in POSITION_PREFERENCE:
        if name in present:
            return src
    return configured


def replay_tlog(path: str | Path, settings: ServiceSettings, filters: FilterConfig,
                model: VehicleModel, *, position: str = "auto",
                progress: Callable[[float], None] | None = None) -> ReplayResult:
    """Replay one tlog (module docstring); never raises on the file's content."""
    path = Path(path)
    res = ReplayResult(str(path), "tlog")
    t_wall = time.perf_counter()
    ls = settings.link
    own = (ls.system_id, ls.component_id)
    try:
        f = open(path, "rb")
    except OSError as exc:
        res.ok = False
        res.problems.append(f"cannot read {path}: {exc.strerror or exc}")
        return res
    with f:
        size = max(1, path.stat().st_size)
        head = f.read(_PREFIX_BYTES)
        src = _choose_position(settings.position.source, _prefix_types(head, own), position)
        if src != settings.position.source:
            settings = dataclasses.replace(
                settings, position=dataclasses.replace(settings.position, source=src))
        f.seek(0)
        now = [0.0]
        core = ServiceCore(settings, filters, model=model, load_model=False,
                           clock=lambda: now[0])
        epath = core.path
        epath.fixes = []
        rows = EstimateRows()
        stats = LinkStats()
        codec = Codec(stats, ls.system_id, ls.component_id)
        sc = TlogScanner(codec, stats)
        seen: dict[int, list] = {}  # msgid -> [name, count, first stamp, last stamp]
        recorded: list[Any] = []
        replayed: list[Any] = []
        ref_pos: list[tuple] = []
        ref_att: list[tuple] = []
        last_e = last_params = None
        # the autopilot's parameter values seen so far: after a reboot the service reads
        # them again, and the log holds no answer to a request it never saw
        param_values: dict[str, tuple[float, int]] = {}
        pv_id = M.MAVLINK_MSG_ID_PARAM_VALUE
        own_sys, own_comp = own
        handle = core.handle
        add = rows.add
        published = _PUBLISHED
        # the autopilot's own estimates (the reference) and its parameter values
        reference_ids = {M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_ATTITUDE,
                         M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION}

        def deliver(m: Any) -> None:
            nonlocal last_e, last_params
            t = now[0]
            hdr = m._header
            mid = hdr.msgId
            rec = seen.get(mid)
            if rec is None:
                seen[mid] = [m._type, 1, t, t]
            else:
                rec[1] += 1
                rec[3] = t
            if hdr.srcSystem == own_sys and hdr.srcComponent == own_comp:
                if mid in published:
                    recorded.append(m)
                return
            out = handle(m, t)
            pr = core.params
            if pr is not last_params:
                last_params = pr
                if pr is not None:
                    for k, (v, ty) in param_values.items():
                        pr.on_param_value(k, v, ty)
            e = core.last_estimate
            if e is not last_e:
                last_e = e
                add(e, epath.estimator, core.reset_counter, epath.last_imu)
            if out:
                for _, o in out:
                    if o.id in published:
                        replayed.append(o)
            if mid in reference_ids:
                _reference(core, m, mid, ref_pos, ref_att)
            elif mid == pv_id:
                name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode(
                    errors="replace")
                param_values[name.rstrip("\x00")] = (float(m.param_value), int(m.param_type))

        since = 0
        next_poll = -math.inf
        consume, poll = sc.consume, core.poll
        for stamp in sc.stamps(f, _CHUNK):
            t = stamp * 1e-6
            now[0] = t
            consume(deliver)
            if t >= next_poll or t < next_poll - 2 * _POLL_S:
                next_poll = t + _POLL_S
                poll(t)
            if progress is not None:
                since += 1
                if since >= 20000:
                    since = 0
                    progress(min(1.0, f.tell() / size))
    if progress is not None:
        progress(1.0)

    dec = core.decoder
    res.used = {
        "imu": dec.imu_selector.current if dec else None,
        "attitude": dec.attitude_selector.current if dec else None,
        "actuators": dec.actuator_selector.current if dec else None,
        "position": (dict(POSITION_PREFERENCE).get(src)
                     if core.counters["position_fixes"] else None),
        "reference": "LOCAL_POSITION_NED" if ref_pos else None,
    }
    if src == "local_position_ned" and res.used["position"]:
        res.used["reference"] = None  # the source itself: not a comparison
    counts = Counter({name: n for name, n, _, _ in seen.values()})  # one name per msgid
    first = {name: t0 for name, _, t0, _ in seen.values()}
    last = {name: t1 for name, _, _, t1 in seen.values()}
    res.streams = stream_table(counts, first, last, TLOG_FEEDS)
    res.counters = {**{f"link_{k}": v for k, v in dataclasses.asdict(stats).items()
                       if v and k in ("malformed", "bad_crc", "truncated", "unknown_msgid",
                                      "duplicates", "mavlink1_rx")},
                    **{k: v for k, v in core.counters.items() if v},
                    **{f"decoder_{k}": v for k, v in (dec.rejected.items() if dec else ())},
                    **{f"filters_{k}": v for k, v in epath.rejections().items() if v}}
    if core.fc is None:
        res.problems.append("no flight-controller HEARTBEAT in the log: the service never "
                            "found an autopilot to follow")
    res.reboots = core.counters.get("fc_reboot", 0)
    res.filter_starts = epath.starts
    res.imu_rate_hz = None if epath.rate_hz is None else round(epath.rate_hz, 1)
    if epath.rate_error:
        res.problems.append(epath.rate_error)
    kind = "autopilot" if src == "local_position_ned" else "external"
    missing, degraded, problems = assess(res.used, imu_rate_hz=res.imu_rate_hz,
                                         position_kind=kind)
    res.missing, res.degraded = missing, degraded
    res.problems.extend(problems)
    _finish(res, rows, epath.fixes, ref_pos, ref_att)
    if recorded:
        res.parity = parity(recorded, replayed)
    res.ok = res.estimates > 0
    if not res.ok and not res.problems:
        res.problems.append("no estimate: " + (core.health() if core.fc else "no autopilot"))
    res.wall_s = time.perf_counter() - t_wall
    return res


def _reference(core: ServiceCore, m: Any, mid: int, ref_pos: list, ref_att: list) -> None:
    """The autopilot's own estimate (LOCAL_POSITION_NED, ATTITUDE*) on the FC clock."""
    if core.fc is None or m._header.srcSystem != core.fc.system_id:
        return
    t = core.fc_clock.unwrap_ms(int(m.time_boot_ms)) * 1e-6
    if mid == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
        ref_pos.append((t, m.x, m.y, m.z, m.vx, m.vy, m.vz))
    elif mid == M.MAVLINK_MSG_ID_ATTITUDE:
        ref_att.append((t, m.roll, m.pitch, m.yaw))
    else:
        ref_att.append((t, *euler_from_quat((m.q1, m.q2, m.q3, m.q4))))


def _finish(res: ReplayResult, rows: EstimateRows, fixes, ref_pos: list,
            ref_att: list) -> None:
    """Arrays, counts and the covered duration into ``res``."""
    res.table = rows.table()
    res.estimates = rows.n
    if rows.n > 1:
        dt = np.diff(res.table[:, 0])
        res.duration_s = float(np.sum(dt[(dt > 0) & (dt < 1.0)]))
    res.fixes = (np.array([(s.t_us * 1e-6, *s.pos_ned_m) for s in fixes])
                 if fixes else np.zeros((0, 4)))
    res.reference = reference_table(ref_pos, ref_att)


def reference_table(ref_pos: list, ref_att: list) -> np.ndarray:
    """Positions / velocities with the attitude interpolated to their stamps (or the
    attitude alone when the log has no position estimate)."""
    if ref_pos:
        p = np.array(ref_pos, dtype=float)
        out = np.full((len(p), 10), np.nan)
        out[:, :7] = p
        if len(ref_att) > 1:
            a = np.array(ref_att, dtype=float)
            a = a[np.argsort(a[:, 0], kind="stable")]
            for i in range(3):
                col = np.unwrap(a[:, 1 + i]) if i == 2 else a[:, 1 + i]
                out[:, 7 + i] = np.interp(p[:, 0], a[:, 0], col)
        return out
    if ref_att:
        a = np.array(ref_att, dtype=float)
        out = np.full((len(a), 10), np.nan)
        out[:, 0] = a[:, 0]
        out[:, 7:] = a[:, 1:]
        return out
    return np.zeros((0, 10))


def _odo_values(m: Any) -> np.ndarray:
    return np.array([m.x, m.y, m.z, *m.q, m.vx, m.vy, m.vz, m.rollspeed, m.pitchspeed,
                     m.yawspeed, *m.pose_covariance, *m.velocity_covariance],
                    dtype=np.float32)


def parity(recorded: list[Any], replayed: list[Any]) -> dict[str, Any]:
    """The estimates the recording service published against the replay's, message by
    message (matched on type and ``time_usec``), as float32 on the wire."""
    out: dict[str, Any] = {}
    for mid, name in ((M.MAVLINK_MSG_ID_ODOMETRY, "ODOMETRY"),
                      (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED_COV, "LOCAL_POSITION_NED_COV")):
        rec = {m.time_usec: m for m in recorded if m.id == mid}
        rep = {m.time_usec: m for m in replayed if m.id == mid}
        if not rec and not rep:
            continue
        both = sorted(set(rec) & set(rep))
        worst = 0.0
        reset_diff = 0
        for t in both:
            a, b = rec[t], rep[t]
            if mid == M.MAVLINK_MSG_ID_ODOMETRY:
                va, vb = _odo_values(a), _odo_values(b)
                reset_diff += int(a.reset_counter != b.reset_counter)
            else:
                va = np.array([a.x, a.y, a.z, a.vx, a.vy, a.vz, a.ax, a.ay, a.az, *a.covariance],
                              dtype=np.float32)
                vb = np.array([b.x, b.y, b.z, b.vx, b.vy, b.vz, b.ax, b.ay, b.az, *b.covariance],
                              dtype=np.float32)
            both_nan = np.isnan(va) & np.isnan(vb)
            d = np.where(both_nan, 0.0, np.abs(va.astype(np.float64) - vb))
            worst = max(worst, float(np.nanmax(d)) if d.size else 0.0)
            if not np.all(np.isfinite(d)):
                worst = math.inf
        out[name] = {"recorded": len(rec), "replayed": len(rep), "matched": len(both),
                     "max_abs_diff": worst, "reset_counter_differs": reset_diff}
    return out
