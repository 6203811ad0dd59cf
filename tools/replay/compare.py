"""Replayed estimates against a reference and against truth: RMSE and lag in the paper's
layout (:mod:`dynest.filters.metrics`).

* **reference**: the log's own autopilot estimate (LOCAL_POSITION_NED + ATTITUDE, XKF1,
  vehicle_local_position + vehicle_attitude), or a CSV the user names (``--reference``,
  a ``t_s`` column and any of :data:`~dynest.tools.replay.result.REFERENCE_COLUMNS`, on the
  flight controller's clock). Position, velocity, roll and pitch.
* **truth**: the simulator's ``truth.npz`` (``t_us`` on the simulated boot clock, the
  flight controller's): every quantity of the paper's table, and the acceleration and rate
  lags.

Each estimate is compared at its own timestamp with the other side interpolated there
(never extrapolated); the first ``skip_s`` after each discontinuity of the estimates (the
filters' start, a rebuild, a position reset: ``reset_counter`` moves) are left out.
"""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from dynest.companion.errors import DynestError
from dynest.filters import metrics
from dynest.tools.replay.result import REFERENCE_COLUMNS, ReplayResult
from dynest.tools.replay.rows import COLUMNS

__all__ = ["compare", "estimate_arrays", "load_reference_csv", "load_truth_npz"]

_C = {c: i for i, c in enumerate(COLUMNS)}
_REF_Q = {"pos": ("pos_n_m", "pos_e_m", "pos_d_m"), "vel": ("vel_n_m_s", "vel_e_m_s",
                                                             "vel_d_m_s"),
          "angle": ("roll_rad", "pitch_rad")}


def estimate_arrays(table: np.ndarray) -> SimpleNamespace:
    """The estimate table as the metrics' estimate record."""
    def cols(*names):
        return table[:, [_C[n] for n in names]]

    return SimpleNamespace(
        t_us=np.round(table[:, 0] * 1e6).astype(np.int64),
        pos_ned_m=cols("pos_n_m", "pos_e_m", "pos_d_m"),
        vel_ned_m_s=cols("vel_n_m_s", "vel_e_m_s", "vel_d_m_s"),
        accel_ned_m_s2=cols("acc_n_m_s2", "acc_e_m_s2", "acc_d_m_s2"),
        q_ned_from_body=cols("q_w", "q_x", "q_y", "q_z"),
        omega_frd_rad_s=cols("omega_x_rad_s", "omega_y_rad_s", "omega_z_rad_s"))


def load_truth_npz(path: str | Path) -> SimpleNamespace:
    """The simulator's truth.npz as the metrics' truth record (DynestError if unusable)."""
    try:
        with np.load(path) as z:
            return SimpleNamespace(
                truth_t_us=np.asarray(z["t_us"], np.int64), truth_pos=z["pos_ned_m"],
                truth_vel=z["vel_ned_m_s"], truth_accel=z["accel_ned_m_s2"],
                truth_q=z["q_ned_from_body"], truth_omega=z["omega_frd_rad_s"])
    except (OSError, KeyError, ValueError) as exc:
        raise DynestError(f"--truth {path}: not a simulator truth.npz ({exc})") from exc


def load_reference_csv(path: str | Path) -> np.ndarray:
    """A reference CSV as :data:`REFERENCE_COLUMNS` (absent columns NaN)."""
    try:
        with open(path, encoding="utf-8") as f:
            head = f.readline().strip().split(",")
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise DynestError(f"--reference {path}: cannot read it as CSV ({exc})") from exc
    if "t_s" not in head or data.shape[1] != len(head):
        raise DynestError(f"--reference {path}: needs a header with t_s and any of "
                          f"{', '.join(REFERENCE_COLUMNS[1:])}")
    out = np.full((len(data), len(REFERENCE_COLUMNS)), np.nan)
    for j, c in enumerate(REFERENCE_COLUMNS):
        if c in head:
            out[:, j] = data[:, head.index(c)]
    return out


def _window(table: np.ndarray, skip_s: float) -> np.ndarray:
    """Rows after the first ``skip_s`` of each filter start (reset_counter changes)."""
    t = table[:, 0]
    rc = table[:, _C["reset_counter"]]
    start = np.r_[True, (np.diff(rc) != 0) | (np.diff(t) < 0)]
    idx = np.maximum.accumulate(np.where(start, np.arange(len(t)), 0))
    return t - t[idx] >= skip_s


def _lag(est: np.ndarray, ref: np.ndarray, t: np.ndarray) -> float:
    """Lag (ms) on a uniform grid at the reference's own rate (NaN if too short)."""
    if len(t) < 20:
        return math.nan
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        return math.nan
    grid = np.arange(t[0], t[-1], dt)
    rate = 1.0 / dt
    try:
        return metrics.lag_ms(np.interp(grid, t, est), np.interp(grid, t, ref), rate,
                              max_lag_s=max(0.1, 5 * dt), lowpass_hz=min(5.0, 0.4 * rate))
    except ValueError:
        return math.nan


def _against_reference(table: np.ndarray, ref: np.ndarray, keep: np.ndarray) -> dict:
    est = estimate_arrays(table)
    rp = metrics.roll_pitch(est.q_ned_from_body)
    ev = {"pos": est.pos_ned_m, "vel": est.vel_ned_m_s, "angle": rp}
    rt = ref[:, 0]
    order = np.argsort(rt, kind="stable")
    ref, rt = ref[order], rt[order]
    t = table[:, 0]
    inside = keep & (t >= rt[0]) & (t <= rt[-1]) if len(rt) else keep & False
    out: dict[str, Any] = {"samples": int(np.count_nonzero(inside))}
    rmse, lag = {}, {}
    for q, names in _REF_Q.items():
        cols = [REFERENCE_COLUMNS.index(n) for n in names]
        r = ref[:, cols]
        if not len(r) or not np.all(np.isfinite(r)) or not np.any(inside):
            continue
        ri = np.stack([np.interp(t[inside], rt, r[:, j]) for j in range(r.shape[1])], axis=1)
        d = ev[q][inside] - ri
        if q == "angle":
            d = (d + math.pi) % (2.0 * math.pi) - math.pi
        per = np.sqrt(np.mean(d * d, axis=0))
        rmse[q] = {"per_axis": per.tolist(), "mean": float(np.mean(per))}
        # lag on the reference's own stamps: the estimate interpolated there
        sel = (rt >= t[inside][0]) & (rt <= t[inside][-1])
        lag[q] = [_lag(np.interp(rt[sel], t[inside], ev[q][inside, j]), r[sel, j], rt[sel])
                  for j in range(r.shape[1])]
    out.update(metrics_table(rmse), lag_ms=lag)
    return out


def metrics_table(rmse: dict) -> dict:
    """``{"rmse": {q: mean}, "per_axis": {q: [...]}}`` from per-quantity RMSE dicts."""
    return {"rmse": {q: v["mean"] for q, v in rmse.items()},
            "per_axis": {q: v["per_axis"] for q, v in rmse.items()}}


def _as_accuracy(per_axis: dict) -> dict:
    """Per-axis RMSE in :func:`metrics.accuracy`'s shape (absent quantities NaN)."""
    out = {}
    for q, axes in metrics.QUANTITIES.items():
        v = per_axis.get(q, [math.nan] * len(axes))
        out[q] = {"per_axis": list(v), "mean": float(np.mean(v)) if v else math.nan}
    return out


def compare(res: ReplayResult, *, truth: str | None = None, reference: str | None = None,
            skip_s: float = 2.0) -> dict[str, Any]:
    """RMSE / lag of ``res``'s estimates against the reference and truth (module doc);
    ``text`` holds the tables as printed."""
    table = res.table
    out: dict[str, Any] = {"skip_s": skip_s}
    if table is None or len(table) < 2:
        out["text"] = "  comparison: no estimates"
        return out
    keep = _window(table, skip_s)
    tables: dict[str, dict] = {}
    lags: dict[str, dict] = {}
    # the log's own autopilot estimate, unless it is the position source (circular)
    ref = (load_reference_csv(reference) if reference
           else res.reference if res.used.get("reference") else None)
    if ref is not None and len(ref):
        name = str(reference) if reference else (res.used.get("reference") or "autopilot")
        r = _against_reference(table, ref, keep)
        r["source"] = name
        out["reference"] = r
        tables[f"vs {name}"] = {"": _as_accuracy(r["per_axis"])}
    if truth:
        rec = load_truth_npz(truth)
        est = estimate_arrays(table)
        t0 = float(table[keep, 0][0]) if np.any(keep) else None
        acc = metrics.accuracy(est, rec, t_start_s=t0)
        try:
            lg = metrics.lags(est, rec, t_start_s=t0)
        except ValueError:
            lg = {}
        out["truth"] = {"source": str(truth), "samples": acc["samples"],
                        "rmse": {q: acc[q]["mean"] for q in metrics.QUANTITIES},
                        "per_axis": {q: acc[q]["per_axis"] for q in metrics.QUANTITIES},
                        "lag_ms": {q: v.get("per_axis") for q, v in lg.items()}}
        tables["vs truth"] = {"": acc}
        if lg:
            lags["vs truth"] = {"": lg}
    text = []
    if tables:
        text.append(metrics.format_rmse_table(tables, title="  RMSE of the replayed "
                                                            "estimates"))
    if lags:
        text.append(metrics.format_lag_table(lags))
    if "reference" in out:
        lr = out["reference"]["lag_ms"]
        text.append("  lag behind the reference [ms] (+ = estimate lags): " + "; ".join(
            f"{q} " + " ".join("-" if not math.isfinite(v) else f"{v:.1f}" for v in vals)
            for q, vals in lr.items()))
    out["text"] = "\n".join(text)
    return out
