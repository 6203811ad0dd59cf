"""Accuracy metrics of an estimate against a reference (the simulator's truth, a log's own
autopilot estimate): RMSE, lag, noise, the paper's tables (used by the benches and by replay).

Alignment: every estimate row is compared with the truth **at the estimate's own timestamp**
(``Estimate.t_us``, the IMU sample it was produced on), linearly interpolated between
physics ticks. That is the time a controller receives the value, so the IMU's latency
(the sample's content is ``imu.latency_s`` older than its stamp) and any lag of the filter
count as error, as they would in closed loop. Comparing with the truth at the sample's
measurement time instead would hide that latency.

Quantities (rows of the paper's Table "Estimates RMSE"):

=========  =====================================================  =================
key        what                                                    unit
=========  =====================================================  =================
pos        ``pos_ned_m`` x, y, z                                  m
vel        ``vel_ned_m_s`` x, y, z                                m/s
acc        ``accel_ned_m_s2`` x, y, z (inertial dv/dt, NED)       m/s^2
angle      roll, pitch of ``q_ned_from_body`` (ZYX Euler)         rad
omega      ``omega_frd_rad_s`` x, y                               rad/s
=========  =====================================================  =================

RMSE is per axis, ``sqrt(mean((x - x_ref)^2))`` over the evaluation window; the headline
figure of a quantity is the mean over its axes. A non-finite estimate makes its RMSE NaN
(it is never silently skipped).

Lag (:func:`lag_ms`): the peak of the cross-correlation of estimate and truth (both under the
same Hann taper),
both detrended and band-passed by the same zero-phase filter (so the pre-processing adds no
relative delay; default 0.1-5 Hz, the band where the manoeuvre has its power), searched over
``+-max_lag_s`` on the uniform IMU grid and refined to a fraction of a sample by a parabola
through the peak and its neighbours. Positive = the estimate lags the truth.

Caveat, measured on the simulator: the IMU's vibration (the lightly damped ~7 Hz body mode
and the rotor lines) leaves error power below 5 Hz that the flight controller feeds back
into real motion, so sensor error and truth are partly coherent in the pass band and the
peak moves by several ms: the raw sensors, a pure 1 ms transport delay, read anywhere from
about -1 to +12 ms per axis. The bench therefore also reports :func:`relative_lags` against
the raw sensors on the same samples, where the common sensor error cancels (a 10 Hz
Butterworth reads its 22-24 ms group delay there). Noise (:func:`noise_rms`): the RMS of
the error after a zero-phase
high-pass at ``highpass_hz``, i.e. the noise-like part of the error without the slow bias
and lag error.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

__all__ = [
    "QUANTITIES",
    "ROWS",
    "roll_pitch",
    "truth_at",
    "rmse",
    "errors",
    "accuracy",
    "lag_ms",
    "lags",
    "relative_lags",
    "noise_rms",
    "format_rmse_table",
    "format_lag_table",
]

QUANTITIES: dict[str, tuple[str, ...]] = {
    "pos": ("x", "y", "z"),
    "vel": ("x", "y", "z"),
    "acc": ("x", "y", "z"),
    "angle": ("roll", "pitch"),
    "omega": ("x", "y"),
}
UNITS = {"pos": "m", "vel": "m/s", "acc": "m/s^2", "angle": "rad", "omega": "rad/s"}
ROWS: tuple[tuple[str, int, str], ...] = tuple(
    (q, i, f"{q} {a}") for q, axes in QUANTITIES.items() for i, a in enumerate(axes)
)


def roll_pitch(q: np.ndarray) -> np.ndarray:
    """ZYX Euler roll and pitch (rad) of quaternions ``(N, 4)`` (w, x, y, z) -> ``(N, 2)``."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    return np.stack([roll, pitch], axis=1)


def _interp_cols(t: np.ndarray, tt: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t, tt, v[:, j]) for j in range(v.shape[1])], axis=1)


def truth_at(rec, t_us: np.ndarray) -> dict[str, np.ndarray]:
    """Truth of ``rec`` (a ScenarioRecord) at ``t_us``, keyed like :data:`QUANTITIES`."""
    t = np.asarray(t_us, dtype=float)
    tt = rec.truth_t_us.astype(float)
    return {
        "pos": _interp_cols(t, tt, rec.truth_pos),
        "vel": _interp_cols(t, tt, rec.truth_vel),
        "acc": _interp_cols(t, tt, rec.truth_accel),
        "angle": _interp_cols(t, tt, roll_pitch(rec.truth_q)),
        "omega": _interp_cols(t, tt, rec.truth_omega[:, :2]),
    }


def estimate_quantities(est) -> dict[str, np.ndarray]:
    """An EstimateArrays' columns keyed like :data:`QUANTITIES`."""
    return {
        "pos": est.pos_ned_m,
        "vel": est.vel_ned_m_s,
        "acc": est.accel_ned_m_s2,
        "angle": roll_pitch(est.q_ned_from_body),
        "omega": est.omega_frd_rad_s[:, :2],
    }


def rmse(x: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Per-column RMSE of ``x`` against ``ref`` (NaN if any value is non-finite)."""
    d = np.asarray(x, dtype=float) - np.asarray(ref, dtype=float)
    if d.ndim == 1:
        d = d[:, None]
    if d.shape[0] == 0:
        return np.full(d.shape[1], np.nan)
    return np.sqrt(np.mean(d * d, axis=0))


def _window(t_us: np.ndarray, t_start_s: float | None, t_end_s: float | None) -> np.ndarray:
    m = np.ones(len(t_us), dtype=bool)
    if t_start_s is not None:
        m &= t_us >= int(round(t_start_s * 1e6))
    if t_end_s is not None:
        m &= t_us <= int(round(t_end_s * 1e6))
    return m


def errors(est, rec, t_start_s: float | None = None, t_end_s: float | None = None):
    """``(times_us, estimate, truth, error)`` dicts over the window (angles wrapped)."""
    m = _window(est.t_us, t_start_s, t_end_s)
    t = est.t_us[m]
    e = {k: v[m] for k, v in estimate_quantities(est).items()}
    r = truth_at(rec, t)
    d = {k: e[k] - r[k] for k in e}
    d["angle"] = (d["angle"] + math.pi) % (2.0 * math.pi) - math.pi
    return t, e, r, d


def accuracy(est, rec, t_start_s: float | None = None, t_end_s: float | None = None) -> dict:
    """Per-axis RMSE and the mean over axes of every quantity, plus the sample count."""
    t, _, _, d = errors(est, rec, t_start_s, t_end_s)
    out: dict = {"samples": int(len(t))}
    for k, v in d.items():
        per_axis = np.sqrt(np.mean(v * v, axis=0)) if len(t) else np.full(v.shape[1], np.nan)
        out[k] = {"per_axis": [float(x) for x in per_axis], "mean": float(np.mean(per_axis))}
    return out


def _zero_phase(x: np.ndarray, rate_hz: float, highpass_hz: float | None,
                lowpass_hz: float | None) -> np.ndarray:
    from scipy.signal import butter, detrend, sosfiltfilt

    y = detrend(np.asarray(x, dtype=float), type="linear")
    if highpass_hz:
        y = sosfiltfilt(butter(2, highpass_hz, btype="high", fs=rate_hz, output="sos"), y)
    if lowpass_hz:
        y = sosfiltfilt(butter(2, lowpass_hz, btype="low", fs=rate_hz, output="sos"), y)
    return y


def lag_ms(
    estimate: np.ndarray,
    truth: np.ndarray,
    rate_hz: float,
    *,
    max_lag_s: float = 0.1,
    highpass_hz: float | None = 0.1,
    lowpass_hz: float | None = 5.0,
) -> float:
    """Lag of ``estimate`` behind ``truth`` (ms, positive = estimate lags), both sampled
    uniformly at ``rate_hz`` (see the module docstring). NaN if the peak is at the edge of
    the search range or a signal is constant or non-finite."""
    x = np.asarray(estimate, dtype=float)
    y = np.asarray(truth, dtype=float)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"need two 1-D signals of equal length, got {x.shape} and {y.shape}")
    m = int(round(max_lag_s * rate_hz))
    n = len(x)
    if m < 1 or n < 4 * m + 3:
        raise ValueError(f"signals of {n} samples are too short for +-{m} samples of lag")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        return math.nan
    x = _zero_phase(x, rate_hz, highpass_hz, lowpass_hz)
    y = _zero_phase(y, rate_hz, highpass_hz, lowpass_hz)
    # Both signals under the same Hann taper, then their full cross-correlation: for two
    # identical signals it is an autocorrelation, exactly symmetric about zero lag; a
    # rectangular or one-sided window instead tilts the broad peak of a slow signal by
    # whole samples.
    from scipy.signal import correlate

    w = np.hanning(n)
    xw, yw = x * w, y * w
    if not np.any(xw) or not np.any(yw):
        return math.nan
    full = correlate(xw, yw, mode="full", method="fft")  # index k + n - 1 <-> lag k
    c = full[n - 1 - m : n + m]
    i = int(np.argmax(c))
    if i == 0 or i == 2 * m:
        return math.nan
    c0, c1, c2 = c[i - 1], c[i], c[i + 1]
    den = c0 - 2.0 * c1 + c2
    frac = 0.5 * (c0 - c2) / den if den < 0.0 else 0.0
    return 1e3 * (i - m + frac) / rate_hz


def lags(est, rec, t_start_s: float | None = None, t_end_s: float | None = None,
         *, min_signal_rms: Mapping[str, float] | None = None, **kw) -> dict:
    """Lag (ms) of each acceleration and rate axis, and the mean over the axes whose truth
    (detrended) has at least ``min_signal_rms`` (m/s^2, rad/s): an axis with no motion has
    no meaningful lag."""
    t, e, r, _ = errors(est, rec, t_start_s, t_end_s)
    thr = {"acc": 0.2, "omega": 0.1, **(min_signal_rms or {})}
    out: dict = {}
    if len(t) < 3:
        return {k: {"per_axis": [], "signal_rms": [], "mean": math.nan} for k in ("acc", "omega")}
    dt_s = float(np.median(np.diff(t))) * 1e-6
    rate = 1.0 / dt_s
    grid = np.arange(t[0], t[-1] + 1, int(round(dt_s * 1e6)))
    for q in ("acc", "omega"):
        per, sig = [], []
        for j in range(e[q].shape[1]):
            xe = np.interp(grid, t, e[q][:, j])
            xr = np.interp(grid, t, r[q][:, j])
            from scipy.signal import detrend

            sig.append(float(np.std(detrend(xr))))
            per.append(lag_ms(xe, xr, rate, **kw))
        used = [v for v, s in zip(per, sig, strict=True) if s >= thr[q] and math.isfinite(v)]
        out[q] = {
            "per_axis": per,
            "signal_rms": sig,
            "mean": float(np.mean(used)) if used else math.nan,
            "axes_used": [QUANTITIES[q][j] for j, s in enumerate(sig) if s >= thr[q]],
        }
    return out


def relative_lags(est, ref, t_start_s: float | None = None, t_end_s: float | None = None,
                  **kw) -> dict:
    """Lag (ms) of ``est`` behind another estimator's output ``ref`` (e.g. the raw sensors)
    on their common timestamps, per acceleration and rate axis. Sensor error common to both
    cancels, so this resolves a filter's own delay far better than the lag against truth
    when the sensor error is coherent with the motion (see the module docstring)."""
    common, ie, ir = np.intersect1d(est.t_us, ref.t_us, return_indices=True)
    m = _window(common, t_start_s, t_end_s)
    ie, ir = ie[m], ir[m]
    if len(ie) < 3:
        return {q: {"per_axis": [], "mean": math.nan} for q in ("acc", "omega")}
    t = common[m]
    dt_s = float(np.median(np.diff(t))) * 1e-6
    grid = np.arange(t[0], t[-1] + 1, int(round(dt_s * 1e6)))
    e, r = estimate_quantities(est), estimate_quantities(ref)
    out = {}
    for q in ("acc", "omega"):
        per = [lag_ms(np.interp(grid, t, e[q][ie, j]), np.interp(grid, t, r[q][ir, j]),
                      1.0 / dt_s, **kw) for j in range(e[q].shape[1])]
        fin = [v for v in per if math.isfinite(v)]
        out[q] = {"per_axis": per, "mean": float(np.mean(fin)) if fin else math.nan}
    return out


def noise_rms(error: np.ndarray, rate_hz: float, highpass_hz: float = 2.0) -> np.ndarray:
    """Per-column RMS of ``error`` after a zero-phase 2nd-order high-pass at ``highpass_hz``."""
    from scipy.signal import butter, sosfiltfilt

    e = np.asarray(error, dtype=float)
    if e.ndim == 1:
        e = e[:, None]
    sos = butter(2, highpass_hz, btype="high", fs=rate_hz, output="sos")
    h = sosfiltfilt(sos, e, axis=0)
    return np.sqrt(np.mean(h * h, axis=0))


def _fmt(v: float) -> str:
    if v is None or not math.isfinite(v):
        return "-"
    return f"{v:.4f}" if abs(v) < 10 else f"{v:.2f}"


def _columns(results: Mapping[str, Mapping[str, Mapping]],
             estimators: Sequence[str] | None) -> tuple[list[tuple[str, str]], list[str]]:
    """Table columns ``(estimator, rate label)`` in first-seen order, and their headers."""
    names = list(estimators or results)
    rates: list[str] = []
    for n in names:
        for r in results[n]:
            if r not in rates:
                rates.append(r)
    cols = [(n, r) for n in names for r in rates]
    return cols, [f"{n} {r}" for n, r in cols]


def format_rmse_table(
    results: Mapping[str, Mapping[str, Mapping]], estimators: Sequence[str] | None = None,
    title: str = "RMSE",
) -> str:
    """The paper's RMSE table: rows p/v/a x,y,z, roll, pitch, omega x,y; one column per
    estimator and position rate. ``results[estimator][rate_label]`` is :func:`accuracy`'s
    dict (rate labels such as ``"300 Hz"``)."""
    cols, head = _columns(results, estimators)
    w0 = max(len(label) + len(UNITS[q]) + 3 for q, _, label in ROWS)
    ws = [max(9, len(h)) for h in head]
    lines = [title, " " * w0 + "  ".join(h.rjust(w) for h, w in zip(head, ws, strict=True))]
    for q, i, label in ROWS:
        cells = []
        for (n, r), w in zip(cols, ws, strict=True):
            acc = results[n].get(r)
            v = acc[q]["per_axis"][i] if acc else math.nan
            cells.append(_fmt(v).rjust(w))
        lines.append(f"{label} [{UNITS[q]}]".ljust(w0) + "  ".join(cells))
    lines.append(" " * w0 + "  ".join("-" * w for w in ws))
    for q in QUANTITIES:
        cells = []
        for (n, r), w in zip(cols, ws, strict=True):
            acc = results[n].get(r)
            cells.append(_fmt(acc[q]["mean"] if acc else math.nan).rjust(w))
        lines.append(f"mean {q} [{UNITS[q]}]".ljust(w0) + "  ".join(cells))
    return "\n".join(lines)


def format_lag_table(results: Mapping[str, Mapping[str, Mapping]],
                     estimators: Sequence[str] | None = None,
                     title: str = "lag [ms] (+ = estimate lags truth)") -> str:
    """Lag (ms) per axis of acceleration and rate; ``results[estimator][rate] = lags()``."""
    cols, head = _columns(results, estimators)
    ws = [max(9, len(h)) for h in head]
    w0 = 16
    lines = [title,
             " " * w0 + "  ".join(h.rjust(w) for h, w in zip(head, ws, strict=True))]
    for q in ("acc", "omega"):
        for i, a in enumerate(QUANTITIES[q]):
            cells = []
            for (n, r), w in zip(cols, ws, strict=True):
                lg = results[n].get(r)
                v = lg[q]["per_axis"][i] if lg else math.nan
                cells.append((_fmt(v) if math.isfinite(v) and abs(v) < 10 else
                              (f"{v:.1f}" if math.isfinite(v) else "-")).rjust(w))
            lines.append(f"{q} {a}".ljust(w0) + "  ".join(cells))
    return "\n".join(lines)
