"""An ArduPilot DataFlash log (``.bin``) through the service's estimation path.

pymavlink's ``DFReader_binary`` (what ``mavutil.mavlink_connection`` opens for a ``.bin``)
reads the records; :class:`~dynest.companion.decode_dataflash.DataFlashDecoder` makes the
samples; :class:`~dynest.tools.replay.samples.SampleRunner` runs the filters, in the log's
record order. The motors are mapped from the log's PARM records (``SERVOn_FUNCTION``,
``MOT_PWM_MIN/MAX``, as the service reads them from the autopilot). Position source, by
preference: VISP (vision / motion capture), GPS, XKF1 (the EKF's own estimate, last resort).
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from dynest.companion.decode_dataflash import DATAFLASH_MESSAGES, DataFlashDecoder
from dynest.companion.errors import DynestError
from dynest.companion.profiles import PROFILES
from dynest.companion.settings import ServiceSettings
from dynest.filters.config import FilterConfig
from dynest.identification.parameters import VehicleModel
from dynest.tools.replay.inventory import assess, stream_table
from dynest.tools.replay.result import ReplayResult
from dynest.tools.replay.samples import SampleRunner
from dynest.tools.replay.tlog import _finish

__all__ = ["replay_dataflash", "DATAFLASH_POSITIONS"]

DATAFLASH_POSITIONS = ("VISP", "GPS", "XKF1")


def _open(path: Path):
    """DFReader on ``path``, its chatter captured (Python's prints and the C indexer's, which
    writes to file descriptor 2), and whether its index covers the whole file."""
    from pymavlink.DFReader import DFReader_binary

    err = io.StringIO()
    with tempfile.TemporaryFile() as cap, contextlib.redirect_stderr(err), \
            contextlib.redirect_stdout(err):
        sys.stderr.flush()
        saved = os.dup(2)
        try:
            os.dup2(cap.fileno(), 2)
            r = DFReader_binary(str(path))
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        cap.seek(0)
        noise = err.getvalue() + cap.read().decode(errors="replace")
    covered = sum(r.counts[t] * f.len for t, f in r.formats.items()
                  if 0 <= t < len(r.counts))
    return r, noise, r.data_len - covered


def replay_dataflash(path: str | Path, settings: ServiceSettings, filters: FilterConfig,
                     model: VehicleModel | None, *, position: str = "auto",
                     progress: Callable[[float], None] | None = None,
                     runner: Callable[..., SampleRunner] = SampleRunner) -> ReplayResult:
    """Replay one DataFlash log; ``runner(settings, filters, model)`` takes the decoded
    samples (``dynest identify`` passes one that keeps them)."""
    path = Path(path)
    if position != "auto" and position not in DATAFLASH_POSITIONS:
        raise DynestError(f"--position {position!r}: not a position source of a DataFlash "
                          f"log; choose auto or one of {', '.join(DATAFLASH_POSITIONS)}")
    res = ReplayResult(str(path), "dataflash")
    t_wall = time.perf_counter()
    try:
        r, noise, lost = _open(path)
    except Exception as exc:  # noqa: BLE001 - any reader failure is the file's fault
        res.ok = False
        res.problems.append(f"{path}: not a readable DataFlash log ({type(exc).__name__}: "
                            f"{exc})")
        return res
    tmp = None
    if lost > 528 or "unknown msg type" in noise or "bad header" in noise:
        # DFReader stops indexing at a record of an unknown type: resynchronise past the
        # damage ourselves and read the records that frame well
        clean, skipped = resync_dataflash(path.read_bytes())
        if len(clean) <= 89 * 2:  # not even an FMT record and one more
            _close(r)
            res.ok = False
            res.problems.append(f"{path}: no DataFlash records frame in it: not a "
                                "DataFlash log, or damaged beyond use")
            return res
        _close(r)
        tmp = tempfile.NamedTemporaryFile(suffix=".bin", delete=False)
        tmp.write(clean)
        tmp.close()
        try:
            r, _, _ = _open(Path(tmp.name))
        except Exception as exc:  # noqa: BLE001
            os.unlink(tmp.name)
            res.ok = False
            res.problems.append(f"the log is corrupt and could not be resynchronised "
                                f"({type(exc).__name__}: {exc})")
            return res
        res.counters["dataflash_bytes_skipped"] = skipped
    try:
        return _replay(r, res, settings, filters, model, position, progress, t_wall, runner)
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp.name)


def resync_dataflash(data: bytes) -> tuple[bytes, int]:
    """The records of a damaged DataFlash log that frame well (header, a type defined by an
    FMT record before it, the next record's header where the length says), and the number
    of bytes skipped. Values inside a record have no checksum: they pass as they are."""
    lengths = {0x80: 89}
    out = bytearray()
    i, n, skipped = 0, len(data), 0
    while i + 3 <= n:
        if data[i] == 0xA3 and data[i + 1] == 0x95:
            ln = lengths.get(data[i + 2])
            j = i + (ln or 0)
            if ln is not None and j <= n and (j + 2 > n or (data[j] == 0xA3
                                                              and data[j + 1] == 0x95)):
                if data[i + 2] == 0x80 and i + 5 <= n:
                    lengths[data[i + 3]] = data[i + 4]
                out += data[i:j]
                i = j
                continue
        i += 1
        skipped += 1
    return bytes(out), skipped + (n - i)


def _replay(r, res, settings, filters, model, position, progress, t_wall,
            runner=SampleRunner) -> ReplayResult:
    counts = {name: r.counts[i] for name, i in r.name_to_id.items() if r.counts[i]}
    present = set(counts)
    # the motors from the log's parameters
    params: dict[str, float] = {}
    with contextlib.suppress(Exception):
        while (m := r.recv_match(type="PARM")) is not None:
            params[str(m.Name)] = float(m.Value)
        r.rewind()
    s = settings
    om = PROFILES["ardupilot"].output_map(params, s.pwm_min_us, s.pwm_max_us)
    if om.source != "parameters" and "RCOU" in present:
        res.degraded.append(f"motor PWM range not in the log's parameters (MOT_PWM_MIN/MAX): "
                            f"{s.pwm_min_us:g}..{s.pwm_max_us:g} us assumed "
                            "(service.pwm_min_us / pwm_max_us)")
    ps = s.position
    dec = DataFlashDecoder(om, latency_s=ps.latency_s, std_m=ps.std_m)
    run = runner(s, filters, model)
    imu_name = "IMU" if "IMU" in present else ("GYR" if {"GYR", "ACC"} <= present else None)
    src = position if position != "auto" else next(
        (p for p in DATAFLASH_POSITIONS if p in present), None)
    wanted = ["ATT", "RCOU", "XKF1"]
    if imu_name == "IMU":
        wanted.append("IMU")
    elif imu_name == "GYR":
        wanted += ["GYR", "ACC"]
    if src == "GPS":
        wanted += ["GPS", "GPA", "ORGN"]
    elif src is not None:
        wanted.append(src)
    handlers = {
        "IMU": lambda m: _feed(dec.imu(m), run.imu),
        "GYR": lambda m: _feed(dec.gyr(m), run.imu),
        "ACC": dec.acc,
        "ATT": lambda m: _feed(dec.attitude(m), run.attitude),
        "RCOU": lambda m: _feed(dec.rcou(m), run.outputs),
        "VISP": lambda m: _feed(dec.visp(m), run.position),
        "GPS": lambda m: _feed(dec.gps(m), run.position),
        "GPA": dec.gpa, "ORGN": dec.orgn,
    }
    if src == "XKF1":
        handlers["XKF1"] = lambda m: _feed(_as_fix(dec.xkf1(m), ps.std_m), run.position)
    else:
        handlers["XKF1"] = lambda m: _feed(dec.xkf1(m), run.reference)
    total = max(1, sum(counts.get(w, 0) for w in wanted))
    first: dict[str, float] = {}
    last: dict[str, float] = {}
    chatter = io.StringIO()  # DFReader prints "bad msg at offset ..." per bad record
    try:
        with contextlib.redirect_stdout(chatter), contextlib.redirect_stderr(chatter):
            _read(r, wanted, handlers, first, last, progress, total)
    except _ReadError as exc:
        res.problems.append(str(exc))
    bad = chatter.getvalue().count("bad msg")
    if bad:
        res.counters["dataflash_bad_records"] = bad
    if progress is not None:
        progress(1.0)
    res.streams = stream_table(counts, first, last, DATAFLASH_MESSAGES)
    res.used = {"imu": imu_name, "attitude": "ATT" if "ATT" in present else None,
                "actuators": "RCOU" if "RCOU" in present else None,
                "position": src if run.counters["position_fixes"] else None,
                "reference": "XKF1" if ("XKF1" in present and src != "XKF1") else None}
    p = run.path
    res.filter_starts = p.starts
    res.reboots = run.counters.get("fc_reboot", 0)
    res.imu_rate_hz = None if p.rate_hz is None else round(p.rate_hz, 1)
    if p.rate_error:
        res.problems.append(p.rate_error)
    kind = {"GPS": "gps", "XKF1": "autopilot"}.get(src or "", "external")
    missing, degraded, problems = assess(res.used, imu_rate_hz=res.imu_rate_hz,
                                         position_kind=kind)
    res.missing, res.degraded = missing, res.degraded + degraded
    res.problems.extend(problems)
    res.counters.update({k: v for k, v in run.counters.items() if v})
    res.counters.update({f"decoder_{k}": v for k, v in dec.rejected.items() if v})
    res.counters.update({f"filters_{k}": v for k, v in p.rejections().items() if v})
    refs = [(x.t_us * 1e-6, *x.pos_ned_m, *x.vel_ned_m_s) for x in run.references]
    atts = [(x.t_us * 1e-6, *x.rpy_rad) for x in run.references]
    _finish(res, run.rows, p.fixes, refs, atts)
    res.ok = res.estimates > 0
    if not res.ok and not res.problems:
        res.problems.append("no estimate: the filters never started (see the counters)")
    res.wall_s = time.perf_counter() - t_wall
    _close(r)
    return res


def _close(r) -> None:
    """DFReader's close stops at the first failure (an mmap still exported by its
    indexer): close each part on its own."""
    for part in (getattr(r, "data_map", None), getattr(r, "filehandle", None)):
        with contextlib.suppress(Exception):
            part.close()


class _ReadError(Exception):
    pass


def _read(r, wanted, handlers, first, last, progress, total) -> None:
    n = 0
    try:
        while (m := r.recv_match(type=wanted)) is not None:
            name = m.get_type()
            h = handlers.get(name)
            if h is not None:
                h(m)
            t = getattr(m, "TimeUS", None)
            if t is not None:
                if name not in first:
                    first[name] = t * 1e-6
                last[name] = t * 1e-6
            n += 1
            if progress is not None and n % 20000 == 0:
                progress(min(1.0, n / total))
    except Exception as exc:  # noqa: BLE001 - a corrupt record ends the read, not the replay
        raise _ReadError(f"the log could not be read past record {n} of the used streams "
                         f"({type(exc).__name__}: {exc}): what came before was used") from exc


def _feed(sample, sink) -> None:
    if sample is not None:
        sink(sample)


def _as_fix(ref, std_m):
    from dynest.companion.samples import PositionSample

    return None if ref is None else PositionSample(ref.t_us, ref.pos_ned_m, std_m)

