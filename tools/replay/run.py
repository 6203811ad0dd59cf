"""``dynest replay``: one log or a folder of logs, through the service's path, to files.

:func:`replay_log` picks the reader by the file's content (DataFlash and ULog by their magic
bytes, otherwise by the ``.tlog`` suffix), runs it and writes the outputs
(:mod:`.output`, :mod:`.compare`, :mod:`.plots`). :func:`replay_many` runs a list of jobs on
an :class:`~dynest.tools.replay.executors.Executor` (processes, or a Dask cluster) and
returns one summary row per log; a log that fails never stops the others.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dynest.companion.errors import ConfigError, DynestError

__all__ = ["ReplayJob", "replay_log", "run_job", "replay_many", "detect_format",
           "find_logs", "LOG_SUFFIXES", "load_inputs", "format_table"]

LOG_SUFFIXES = (".tlog", ".bin", ".ulg")


@dataclass(frozen=True)
class ReplayJob:
    """One log to replay (everything a worker process needs, picklable)."""

    log: str
    out: str
    params: str | None = None
    config: str | None = None
    position: str = "auto"
    table_format: str = "csv"
    plot: bool = True
    truth: str | None = None
    reference: str | None = None
    progress: bool = False


def detect_format(path: Path) -> str:
    """``tlog``, ``dataflash`` or ``ulog`` (DynestError naming the file otherwise)."""
    try:
        with open(path, "rb") as f:
            head = f.read(8)
    except OSError as exc:
        raise DynestError(f"cannot read {path}: {exc.strerror or exc}") from exc
    if head[:4] == b"ULog":
        return "ulog"
    if head[:2] == b"\xa3\x95":
        return "dataflash"
    if path.suffix.lower() == ".tlog" or not head:
        return "tlog"
    if path.suffix.lower() in (".bin", ".ulg"):
        return "dataflash" if path.suffix.lower() == ".bin" else "ulog"
    raise DynestError(f"{path}: not a log replay reads (.tlog, DataFlash .bin, PX4 .ulg)")


def find_logs(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.suffix.lower() in LOG_SUFFIXES
                  and p.is_file())


def load_inputs(params: str | None, config: str | None):
    """``(service settings, filter config, vehicle model)``; DynestError naming the file."""
    from dynest.companion.settings import load_service_config
    from dynest.identification.parameters import load_parameters

    settings, filters = load_service_config(config)
    p = Path(params) if params else Path(settings.parameters_file)
    if not p.is_file():
        raise DynestError(
            f"no parameters file at {p}: replay runs the filters on a vehicle model; give "
            "one with --params FILE (identified in flight, or `dynest sim lumped --write "
            "FILE` for the simulator)")
    try:
        model = load_parameters(p)
    except (ConfigError, OSError, ValueError) as exc:
        raise DynestError(f"parameters file {p}: {exc}") from exc
    return settings, filters, model


def _progress_bar(label: str) -> Callable[[float], None]:
    """A one-line progress bar on stderr (only on a terminal)."""
    state = {"last": -1}
    stream = sys.stderr  # bound now: a reader's chatter may be redirected meanwhile
    tty = stream.isatty()

    def show(frac: float) -> None:
        pct = int(frac * 100)
        if not tty or pct == state["last"]:
            return
        state["last"] = pct
        n = pct // 4
        stream.write(f"\r{label} [{'#' * n}{'.' * (25 - n)}] {pct:3d}%")
        if pct >= 100:
            stream.write("\n")
        stream.flush()

    return show


def replay_log(job: ReplayJob, inputs: tuple | None = None):
    """Replay ``job.log`` and write its outputs into ``job.out``; returns the ReplayResult.
    Bad content is reported in the result; a missing model or file is a DynestError."""
    from dynest.tools.replay.output import write_outputs

    path = Path(job.log)
    if job.table_format == "parquet":  # before the work, not after it
        try:
            import pyarrow.parquet  # noqa: F401
        except ImportError as exc:
            raise DynestError("--format parquet needs pyarrow: pip install 'dynest[parquet]' "
                              "(or use --format csv)") from exc
    settings, filters, model = inputs or load_inputs(job.params, job.config)
    fmt = detect_format(path)
    prog = _progress_bar(path.name) if job.progress else None
    if fmt == "tlog":
        from dynest.tools.replay.tlog import replay_tlog as fn
    elif fmt == "dataflash":
        from dynest.tools.replay.dataflash import replay_dataflash as fn
    else:
        from dynest.tools.replay.ulog import replay_ulog as fn
    res = fn(path, settings, filters, model, position=job.position, progress=prog)
    out = Path(job.out)
    if job.truth or job.reference or res.used.get("reference"):
        from dynest.tools.replay.compare import compare

        res.comparison = compare(res, truth=job.truth, reference=job.reference)
    out.mkdir(parents=True, exist_ok=True)
    if job.plot and res.estimates:
        from dynest.tools.replay.plots import write_plots

        try:
            res.outputs.update(write_plots(res, out, truth=job.truth))
        except DynestError as exc:  # the plot extra missing: say so, keep the rest
            res.degraded.append(str(exc))
    write_outputs(res, out, job.table_format)
    return res


def run_job(job: ReplayJob) -> dict[str, Any]:
    """A worker's job: replay one log, return its JSON summary (errors included, never
    raised: one bad log must not stop a fleet's replay)."""
    try:
        res = replay_log(job)
    except DynestError as exc:
        return {"log": job.log, "ok": False, "problems": [str(exc)], "estimates": 0}
    except Exception as exc:  # noqa: BLE001 - a bug on one log is reported, not fatal
        return {"log": job.log, "ok": False, "estimates": 0,
                "problems": [f"replay failed: {type(exc).__name__}: {exc}"]}
    return res.summary()


def replay_many(jobs: Sequence[ReplayJob], executor) -> list[dict[str, Any]]:
    """Every job on ``executor``, summaries in the jobs' order."""
    return list(executor.map(run_job, list(jobs)))


def _g(v: float | None) -> str:
    return "-" if v is None else f"{v:g}"


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    """The summary table across logs."""
    head = (f"{'log':<36} {'fmt':<9} {'ok':<3} {'est':>8} {'dur s':>7} {'x rt':>6} "
            f"{'imu Hz':>6} {'position':<24} {'pos RMSE m':>10}  missing / problems")
    out = [head, "-" * len(head)]
    for r in rows:
        cmp = r.get("comparison") or {}
        rm = cmp.get("reference", {}).get("rmse", {}).get("pos") if cmp else None
        rt = r.get("realtime_factor")
        note = ", ".join(r.get("missing") or [])
        if r.get("problems"):
            note = (note + "; " if note else "") + "; ".join(r["problems"])
        out.append(
            f"{Path(r['log']).name[:36]:<36} {r.get('format', '?'):<9} "
            f"{'yes' if r.get('ok') else 'NO':<3} {r.get('estimates', 0):>8} "
            f"{r.get('duration_s', 0.0):>7.1f} {f'{rt:.1f}' if rt else '-':>6} "
            f"{_g(r.get('imu_rate_hz')):>6} "
            f"{str((r.get('used') or {}).get('position') or '-'):<24} "
            f"{f'{rm:.3g}' if rm is not None else '-':>10}  {note}")
    return "\n".join(out) + "\n"
