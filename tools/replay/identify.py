"""``dynest identify LOG``: the relay segments of a flight log identified offline with the
product's classifier and refinement (issue 12, item 4).

A tlog goes through the service itself, as replay does (:mod:`dynest.tools.replay.tlog`):
its codec, :class:`~dynest.companion.core.ServiceCore` (the edge decoder, the FC clock,
reboots, fix plausibility) on the records' stamps, with :class:`SessionTap` in the place of
the identification session: it takes every decoded sample the session would have been given
during an experiment and hands it, with the service's own texts, to the product's
:class:`~dynest.companion.identify_log.ServiceSegments`. Where the log holds no service
markers (a relay test run by something else), :mod:`dynest.identification.relay_segments`
looks for relay-like segments in the data instead.

DataFlash ``.bin`` and ULog ``.ulg`` logs go through their decoders
(``companion/decode_dataflash.py``, ``companion/decode_ulog.py``) to the same data-driven
detection. Nothing here raises on a log's content: problems are listed in the result.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as M

from dynest.companion.core import ServiceCore
from dynest.companion.errors import DynestError
from dynest.companion.identify_log import (
    LogSegment,
    SampleSeries,
    ServiceSegments,
    TextAssembler,
    cycle_j,
    data_segments,
)
from dynest.companion.link.base import LinkStats
from dynest.companion.link.codec import Codec
from dynest.companion.link.tlog import TlogScanner
from dynest.companion.results import write_identified
from dynest.companion.settings import ServiceSettings
from dynest.filters.config import FilterConfig
from dynest.identification.parameters import VehicleModel
from dynest.tools.replay.samples import SampleRunner

__all__ = ["SessionTap", "IdentifyResult", "identify_tlog", "identify_log", "SUFFIXES",
           "chosen_segments", "write_parameters_file", "format_report"]

SUFFIXES = (".tlog", ".bin", ".ulg")
_CHUNK = 1 << 20
_POLL_S = 0.1


class SessionTap:
    """Stands in for :class:`~dynest.companion.identify_session.IdentificationSession` in a
    replayed :class:`ServiceCore`: its ``state`` is ``experiment`` so that the core hands
    over IMU, motor-output commands and thrust targets as it does while an experiment runs;
    every sample goes to ``sink(now, sample)``; nothing is ever sent."""

    state = "experiment"
    active = False

    def __init__(self, sink: Callable[[float, Any], None]) -> None:
        self.sink = sink

    def on_sample(self, now: float, s: Any) -> list[Any]:
        self.sink(now, s)
        return []

    def on_fc_message(self, now: float) -> None:
        return None

    def _nothing(self, *_a: Any, **_k: Any) -> list[Any]:
        return []

    on_heartbeat = on_param_value = on_command_ack = poll = restore_pending = _nothing
    shutdown = flush = take_jobs = _nothing

    def request(self, now: float, source: str = "") -> tuple[bool, str]:
        return False, "replaying a log"

    abort = request

    def status(self) -> dict[str, Any]:
        return {"state": "replay"}


@dataclass
class IdentifyResult:
    """What ``identify`` found in one log."""

    path: str
    format: str
    segments: list[LogSegment] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    streams: dict[str, int] = field(default_factory=dict)
    markers: int = 0
    profile: str | None = None
    system_id: int | None = None
    first_stamp_s: float | None = None
    wall_s: float = 0.0

    @property
    def identified(self) -> list[LogSegment]:
        return [s for s in self.segments if s.ok]

    def summary(self) -> dict[str, Any]:
        return {"log": self.path, "format": self.format, "profile": self.profile,
                "system_id": self.system_id, "service_markers": self.markers,
                "segments": [s.summary() for s in self.segments],
                "identified": sorted({s.loop for s in self.identified}),
                "problems": list(self.problems), "streams": dict(self.streams),
                "wall_s": round(self.wall_s, 3)}


SEGMENT_SOURCES = ("auto", "markers", "data")


def identify_tlog(path: str | Path, settings: ServiceSettings, *, refine: bool | None = None,
                  segments: str = "auto",
                  progress: Callable[[float], None] | None = None) -> IdentifyResult:
    """The relay segments of one tlog, identified (module docstring). ``segments``: ``auto``
    (the service's markers where the log has them, else relay detection in the data),
    ``markers`` or ``data`` only."""
    path = Path(path)
    res = IdentifyResult(str(path), "tlog")
    t_wall = time.perf_counter()
    ls = settings.link
    own = (ls.system_id, ls.component_id)
    try:
        f = open(path, "rb")
    except OSError as exc:
        res.problems.append(f"cannot read {path}: {exc.strerror or exc}")
        return res
    now = [0.0]
    # no model: no filters run (identification needs the samples only)
    core = ServiceCore(settings, FilterConfig(), model=None, load_model=False,
                       clock=lambda: now[0], watch_model=False)
    runner = ServiceSegments(settings.identification,
                             position_stale_s=settings.position.stale_timeout_s, refine=refine)
    series = SampleSeries() if segments != "markers" else None

    def sink(t: float, s: Any) -> None:
        if segments != "data":
            runner.on_sample(t, s)
        if series is not None:
            series.on_sample(t, s)

    tap = SessionTap(sink)
    texts = TextAssembler()
    counts: Counter[str] = Counter()
    foreign_texts: Counter[str] = Counter()
    param_values: dict[str, tuple[float, int]] = {}
    state: dict[str, Any] = {"params": None, "next_poll": -math.inf}
    stats = LinkStats()
    codec = Codec(stats, ls.system_id, ls.component_id)
    sc = TlogScanner(codec, stats)
    pv_id = M.MAVLINK_MSG_ID_PARAM_VALUE

    def deliver(m: Any) -> None:
        t = now[0]
        counts[m._type] += 1
        hdr = m._header
        # STATUSTEXT's own field ``id`` (the chunk id) hides the message id attribute
        is_text = m._type == "STATUSTEXT"
        if (hdr.srcSystem, hdr.srcComponent) == own:
            if is_text:
                text = m.text if isinstance(m.text, str) else m.text.decode(errors="replace")
                for tt, full in texts.feed(t, text, int(getattr(m, "id", 0) or 0)):
                    runner.on_text(tt, full)
            return
        if is_text:
            text = m.text if isinstance(m.text, str) else m.text.decode(errors="replace")
            if text.startswith("dynest: "):
                foreign_texts[f"{hdr.srcSystem}/{hdr.srcComponent}"] += 1
        core.handle(m, t)
        if core.ident is not None and core.ident is not tap:
            core.ident = tap  # the session the core made at discovery: replaced by the tap
            runner.profile = core.fc.profile if core.fc else None
        pr = core.params
        if pr is not state["params"]:  # after a reboot the service reads them again
            state["params"] = pr
            if pr is not None:
                for k, (v, ty) in param_values.items():
                    pr.on_param_value(k, v, ty)
        elif m.id == pv_id:
            name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode(
                errors="replace")
            param_values[name.rstrip("\x00")] = (float(m.param_value), int(m.param_type))

    with f:
        size = max(1, path.stat().st_size)
        since = 0
        for stamp in sc.stamps(f, _CHUNK):
            t = stamp * 1e-6
            if res.first_stamp_s is None:
                res.first_stamp_s = t
            now[0] = t
            sc.consume(deliver)
            if t >= state["next_poll"] or t < state["next_poll"] - 2 * _POLL_S:
                state["next_poll"] = t + _POLL_S
                core.poll(t)
            since += 1
            if progress is not None and since >= 20000:
                since = 0
                progress(min(1.0, f.tell() / size))
    for tt, full in texts.flush():
        runner.on_text(tt, full)
    res.segments = list(runner.finish()) if segments != "data" else []
    res.markers = len(runner.markers)
    do_refine = settings.identification.refine if refine is None else refine
    if series is not None and (segments == "data" or not res.markers):
        res.segments = _detect(res, series, do_refine)
    res.streams = dict(counts)
    if core.fc is not None:
        res.profile, res.system_id = core.fc.profile.name, core.fc.system_id
    _tlog_problems(res, stats, counts, foreign_texts, sc.records)
    if progress is not None:
        progress(1.0)
    res.wall_s = time.perf_counter() - t_wall
    return res


def _tlog_problems(res: IdentifyResult, stats: LinkStats, counts: Counter[str],
                   foreign_texts: Counter[str], records: int) -> None:
    if records == 0:
        res.problems.append("the log holds no MAVLink record (empty, or not a tlog)")
        return
    if stats.malformed or stats.truncated:
        res.problems.append(f"damaged records skipped: {stats.malformed} corrupt stretch(es), "
                            f"{stats.truncated} truncated record(s)")
    if res.profile is None:
        res.problems.append("no flight-controller HEARTBEAT in the log: no autopilot to "
                            "decode the streams of")
    if not res.markers and foreign_texts:
        who = ", ".join(sorted(foreign_texts))
        res.problems.append(f"dynest texts came from {who}, not from the configured service "
                            "ids (service.link.system_id / component_id): pass the run's "
                            "--config")
    if res.profile is not None:
        from dynest.companion.profiles import PROFILES

        prof = PROFILES.get(res.profile)
        inj = {s.injection for s in res.segments if s.found_by == "service markers"}
        override = getattr(prof, "actuator_override", None)
        if override is not None and inj and (("actuator" in inj) != bool(override)):
            res.problems.append(
                f"the service injected {', '.join(sorted(inj))} in this flight, which the "
                f"{res.profile} profile does not: the run used another profile (service."
                "profile); the decoding follows the configured one: pass the run's --config")
    for need, names in (("attitude", ("ATTITUDE_QUATERNION", "ATTITUDE")),
                        ("actuator outputs", ("SERVO_OUTPUT_RAW", "ACTUATOR_OUTPUT_STATUS")),
                        ("IMU", ("HIGHRES_IMU", "SCALED_IMU", "RAW_IMU"))):
        if not any(counts.get(n) for n in names):
            res.problems.append(f"no {need} in the log ({' / '.join(names)})")


def _detect(res: IdentifyResult, series: SampleSeries, refine: bool) -> list[LogSegment]:
    """Relay detection; a failure on the log's data is a problem of the result, not a
    traceback."""
    try:
        return data_segments(series, refine=refine)
    except Exception as exc:  # noqa: BLE001 - a log must never crash the tool
        res.problems.append(f"relay detection failed on this log's data: {exc!r}")
        return []


class _KeepingRunner(SampleRunner):
    """The replay's sample runner without a model (no filters run), every sample also into
    a :class:`SampleSeries` on one clock across the FC's reboots (each boot's stamps moved
    past the last one's)."""

    def __init__(self, settings: ServiceSettings, filters: FilterConfig, model: Any,
                 series: SampleSeries) -> None:
        super().__init__(settings, filters, None)
        self.series = series
        self.offset_us = 0
        self._last_us = 0

    def _keep(self, s: Any) -> None:
        t = s.t_us + self.offset_us
        self._last_us = max(self._last_us, t)
        self.series.on_sample(t * 1e-6, s, self.offset_us)

    def imu(self, s: Any) -> None:
        reboots = self.counters["fc_reboot"]
        super().imu(s)
        if self.counters["fc_reboot"] != reboots:
            self.offset_us = self._last_us + 1_000_000 - s.t_us
        self._keep(s)

    def outputs(self, s: Any) -> None:
        self._keep(self.path.command(s))

    def attitude(self, s: Any) -> None:
        self._keep(s)

    def position(self, s: Any) -> None:
        self.counters["position_fixes"] += 1
        self._keep(s)


def identify_samples_log(path: Path, settings: ServiceSettings, kind: str, *,
                         refine: bool | None = None,
                         progress: Callable[[float], None] | None = None) -> IdentifyResult:
    """A DataFlash (``kind`` dataflash) or ULog (ulog) log through its replay decoder to the
    data route (these logs hold no service markers)."""
    res = IdentifyResult(str(path), kind)
    t_wall = time.perf_counter()
    series = SampleSeries()
    holder: list[_KeepingRunner] = []

    def runner(s: ServiceSettings, f: FilterConfig, m: Any) -> _KeepingRunner:
        holder.append(_KeepingRunner(s, f, m, series))
        return holder[-1]

    try:
        if kind == "dataflash":
            from dynest.tools.replay.dataflash import replay_dataflash as replay
        else:
            from dynest.tools.replay.ulog import replay_ulog as replay
        rep = replay(path, settings, FilterConfig(), None, progress=progress, runner=runner)
    except DynestError as exc:  # the ulog extra missing
        res.problems.append(str(exc))
        return res
    res.problems.extend(p for p in rep.problems if not p.startswith("no estimate"))
    res.streams = {name: int(row.get("count", 0)) for name, row in rep.streams.items()}
    res.profile = "ardupilot" if kind == "dataflash" else "px4"
    if holder and holder[0].counters.get("fc_reboot"):
        res.problems.append(f"the autopilot rebooted {holder[0].counters['fc_reboot']} "
                            "time(s) in the log: each boot's segments are on one clock here")
    if series.att or series.cmd or series.pos:
        res.first_stamp_s = min(a[0] for a in (series.att, series.cmd, series.pos) if a)
    for need, arr, what in (("attitude", series.att, "ATT / vehicle_attitude"),
                            ("actuator outputs", series.cmd, "RCOU / actuator_outputs")):
        if not arr:
            res.problems.append(f"no {need} in the log ({what}): no relay can be seen")
    do_refine = settings.identification.refine if refine is None else refine
    res.segments = _detect(res, series, do_refine)
    res.wall_s = time.perf_counter() - t_wall
    return res


def identify_log(path: str | Path, settings: ServiceSettings, *, refine: bool | None = None,
                 segments: str = "auto",
                 progress: Callable[[float], None] | None = None) -> IdentifyResult:
    """Dispatch on the suffix (:data:`SUFFIXES`); never raises on the file's content."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".tlog":
        return identify_tlog(p, settings, refine=refine, segments=segments, progress=progress)
    if suffix in (".bin", ".ulg"):
        kind = "dataflash" if suffix == ".bin" else "ulog"
        if segments == "markers":
            res = IdentifyResult(str(p), kind)
            res.problems.append(f"a {kind} log holds no dynest markers (the service records "
                                "tlogs): use --segments auto or data")
            return res
        return identify_samples_log(p, settings, kind, refine=refine, progress=progress)
    res = IdentifyResult(str(p), suffix.lstrip(".") or "unknown")
    res.problems.append(f"{p.name}: not a log identify reads (the suffix must be one of "
                        f"{', '.join(SUFFIXES)})")
    return res


# ---------------------------------------------------------------------------- results
def chosen_segments(res: IdentifyResult, loops: tuple[str, ...] | None = None
                    ) -> dict[str, LogSegment]:
    """Per loop, the last identified segment (a loop identified twice: the later run)."""
    out: dict[str, LogSegment] = {}
    for seg in res.segments:
        if seg.ok and (loops is None or seg.loop in loops):
            out[seg.loop] = seg
    return out


def _span(res: IdentifyResult, seg: LogSegment) -> str:
    t0 = res.first_stamp_s or 0.0
    end = "end" if math.isnan(seg.t_end_s) else f"{seg.t_end_s - t0:.2f}"
    return f"{seg.t_start_s - t0:.2f}-{end}"


def write_parameters_file(res: IdentifyResult, chosen: dict[str, LogSegment],
                          prev: VehicleModel | None, path: str | Path) -> Path:
    """The chosen loops' models (the others from ``prev``) through the service's writer
    (:func:`~dynest.companion.results.write_identified`: atomic, ``.prev`` kept), with the
    log and each segment's times as provenance, dated by the log's own stamp of the first
    segment (a tlog's stamps are Unix time). ConfigError / ParametersFileRefused / OSError
    propagate (the caller says them)."""
    name = Path(res.path).name
    notes = {}
    for lp, seg in chosen.items():
        fc = (f", FC clock {seg.fc_start_us * 1e-6:.3f}-{seg.fc_end_us * 1e-6:.3f} s"
              if seg.fc_start_us is not None and seg.fc_end_us is not None else "")
        notes[lp] = (f"offline from log {name}, segment {_span(res, seg)} s into the log"
                     f"{fc}, found by {seg.found_by}")
    t = min(s.t_start_s for s in chosen.values())
    if not (math.isfinite(t) and t > 1e9):  # not Unix time (a boot-relative log clock)
        t = time.time()
    profile = res.profile if res.profile in ("loopback", "ardupilot", "px4") else None
    outcomes = [chosen[lp].outcome for lp in chosen]
    written, _ = write_identified(outcomes, prev, path, unix_time_s=t,
                                  vehicle_system_id=res.system_id, autopilot_profile=profile,
                                  origin=f"identified offline from {name}",
                                  loop_notes=notes)
    return written


def _model_cells(seg: LogSegment) -> tuple[str, str]:
    o = seg.outcome
    m = getattr(o, "model", None)
    if m is None:
        return "-", "-"
    obs = o.observed or {}
    cells = []
    for k in m.__slots__:
        mark = "" if obs.get(k, True) else "*"
        cells.append(f"{k}={float(getattr(m, k)):.4g}{mark}")
    return ("refined" if o.refined is not None else "class"), " ".join(cells)


def format_report(res: IdentifyResult, chosen: dict[str, LogSegment],
                  params_file: str = "", write_error: str = "") -> str:
    """The per-loop table and what was written (text)."""
    lines = [f"log: {res.path} ({res.format}"
             + (f", autopilot profile {res.profile}" if res.profile else "") + ")"]
    lines.extend(f"problem: {p}" for p in res.problems)
    if not res.segments:
        lines.append("no relay segments found")
    else:
        lines.append(f"{'loop':<9}{'found by':<17}{'span s':<14}{'cycles':>6} {'class':>5} "
                     f"{'J':>6}  {'model':<8}parameters / reason")
        for seg in res.segments:
            o = seg.outcome
            pv = getattr(getattr(o, "identified", None), "provenance", None)
            ci = getattr(pv, "class_index", None)
            j = cycle_j(o)
            kind, params = _model_cells(seg)
            tail = params if seg.ok else f"not identified: {seg.reason}"
            if seg.ok and chosen.get(seg.loop) is not seg:
                tail += " (superseded by a later segment)"
            cls = "-" if ci is None or ci < 0 else str(ci)
            lines.append(f"{seg.loop:<9}{seg.found_by:<17}{_span(res, seg):<14}"
                         f"{(o.cycles if o else 0):>6} {cls:>5} "
                         f"{('-' if j is None else f'{j:.2f}'):>6}  {kind if seg.ok else '-':<8}"
                         f"{tail}")
        lines.append("* not observed by the relay (a stand-in; the filters refine it in flight)")
    if params_file:
        lines.append(f"parameters written to {params_file} (loops: "
                     f"{', '.join(sorted(chosen))})")
    if write_error:
        lines.append(f"parameters not written: {write_error}")
    return "\n".join(lines) + "\n"
