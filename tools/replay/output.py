"""Files a replay writes: the estimate table (CSV, or Parquet where pyarrow is installed
and asked for), the reference the log carried, and the summary (text and JSON)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from dynest.companion.errors import DynestError
from dynest.tools.replay.result import REFERENCE_COLUMNS, ReplayResult
from dynest.tools.replay.rows import COLUMNS

__all__ = ["write_table", "write_outputs", "format_summary", "TABLE_FORMATS"]

TABLE_FORMATS = ("csv", "parquet")
_INT_COLUMNS = frozenset(c for c in COLUMNS if c.endswith("_status") or c == "reset_counter")


def write_table(path: Path, table: np.ndarray, columns: tuple[str, ...], fmt: str) -> Path:
    """``table`` under ``path`` (suffix from ``fmt``); returns the file written."""
    if fmt == "parquet":
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError as exc:
            raise DynestError("--format parquet needs pyarrow: pip install pyarrow "
                              "(or use --format csv)") from exc
        out = path.with_suffix(".parquet")
        cols = {c: (table[:, i].astype(np.int8) if c in _INT_COLUMNS else table[:, i])
                for i, c in enumerate(columns)}
        pq.write_table(pa.table(cols), out)
        return out
    out = path.with_suffix(".csv")
    fields = ["%d" if c in _INT_COLUMNS else "%.9g" for c in columns]
    row_fmt = ",".join(fields) + "\n"
    with open(out, "w", encoding="ascii") as f:
        f.write(",".join(columns) + "\n")
        for start in range(0, len(table), 20000):
            chunk = table[start:start + 20000]
            # integers are stored as floats: -1 marks none (never occurs for these columns)
            f.write("".join(row_fmt % r for r in map(tuple, chunk.tolist())))
    return out


def _json_default(v: Any):
    if isinstance(v, float | np.floating):
        return None if not math.isfinite(v) else float(v)
    if isinstance(v, np.integer):
        return int(v)
    return str(v)


def _clean(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def write_outputs(res: ReplayResult, out_dir: Path, fmt: str = "csv") -> None:
    """estimates.(csv|parquet), reference.csv (if any), summary.json, summary.txt."""
    out_dir.mkdir(parents=True, exist_ok=True)
    if res.table is not None and len(res.table):
        res.outputs["estimates"] = str(write_table(out_dir / "estimates", res.table, COLUMNS,
                                                   fmt))
    if res.reference is not None and len(res.reference):
        res.outputs["reference"] = str(write_table(out_dir / "reference", res.reference,
                                                   REFERENCE_COLUMNS, "csv"))
    (out_dir / "summary.txt").write_text(format_summary(res), encoding="utf-8")
    res.outputs["summary"] = str(out_dir / "summary.json")
    (out_dir / "summary.json").write_text(
        json.dumps(_clean(res.summary()), indent=2, default=_json_default) + "\n",
        encoding="utf-8")


def format_summary(res: ReplayResult) -> str:
    """The human-readable summary of one replay."""
    L = [f"replay of {res.log} ({res.format}): "
         + ("ok" if res.ok else "NOTHING ESTIMATED")]
    rf = res.realtime_factor
    L.append(f"  {res.estimates} estimates over {res.duration_s:.1f} s of flight-controller "
             f"time in {res.wall_s:.2f} s" + (f" ({rf:.1f}x real time)" if rf else "")
             + (f"; IMU {res.imu_rate_hz:g} Hz" if res.imu_rate_hz else "")
             + f"; filters started {res.filter_starts}x, FC reboots {res.reboots}")
    L.extend(f"  problem: {p}" for p in res.problems)
    L.append("  streams used: " + ", ".join(f"{k} {v or '-'}" for k, v in res.used.items()))
    if res.missing:
        L.append("  missing: " + ", ".join(res.missing))
    L.extend(f"  degraded: {d}" for d in res.degraded)
    if res.streams:
        L.append("  streams in the log (count, rate on the "
                 + ("recording's clock" if res.format == "tlog" else "flight controller's clock")
                 + ", role):")
        for name, s in res.streams.items():
            rate = f"{s['rate_hz']:g} Hz" if s.get("rate_hz") else ""
            L.append(f"    {name:<26} {s['count']:>9} {rate:>10}  {s.get('feeds') or ''}")
    if res.counters:
        L.append("  counters: " + ", ".join(f"{k}={v}" for k, v in sorted(res.counters.items())))
    if res.parity:
        for name, p in res.parity.items():
            L.append(f"  parity {name}: {p['matched']} of {p['recorded']} recorded matched by "
                     f"time, max |diff| {p['max_abs_diff']:.3g}")
    if res.comparison and res.comparison.get("text"):
        L.append(res.comparison["text"])
    for k, v in res.outputs.items():
        L.append(f"  wrote {k}: {v}")
    return "\n".join(L) + "\n"
