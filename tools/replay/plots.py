"""PNG plots of a replay (the ``plot`` extra: matplotlib, imported only here).

* ``position.png``, ``velocity.png``, ``attitude.png``, ``rate.png``, ``acceleration.png``:
  per axis, the estimate against the raw measurement (position fixes, gyro, accelerometer
  in the body frame) and the reference (the autopilot's own estimate) where the log has it;
* ``innovations.png``: per aiding source, the largest test ratio of each fusion attempt
  (``innov^2 / (gate^2 S)``; the gate is 1), rejected attempts marked;
* ``error_spectra.png``: amplitude spectral density (Welch) of estimate - reference
  (position, velocity) and of estimate - raw gyro (the rate's noise removed by the filters);
  with a truth file, ``truth_error_spectra.png``: of estimate - truth for the acceleration
  (NED) and the body rate, and of raw gyro - truth for comparison.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dynest.companion.errors import DynestError
from dynest.filters.metrics import roll_pitch
from dynest.tools.replay.result import REFERENCE_COLUMNS, ReplayResult
from dynest.tools.replay.rows import COLUMNS, REJECTED, SOURCES

__all__ = ["write_plots"]

_C = {c: i for i, c in enumerate(COLUMNS)}
_R = {c: i for i, c in enumerate(REFERENCE_COLUMNS)}
_MAX_POINTS = 20000


def _plt():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise DynestError("plots need the optional 'plot' extra (matplotlib): pip install "
                          "'dynest[plot]' (or --no-plot)") from exc
    return plt


def _thin(n: int) -> slice:
    return slice(None, None, max(1, n // _MAX_POINTS))


def _axes_plot(plt, path: Path, title: str, t: np.ndarray, est: np.ndarray, labels,
               raw=None, ref=None, unit: str = "") -> None:
    k = est.shape[1]
    fig, axs = plt.subplots(k, 1, figsize=(11, 2.4 * k), sharex=True, squeeze=False)
    s = _thin(len(t))
    for j in range(k):
        ax = axs[j, 0]
        if raw is not None:
            rt, rv = raw
            rs = _thin(len(rt))
            ax.plot(rt[rs], rv[rs, j], ".", ms=1.5, color="0.6", label="raw")
        if ref is not None:
            ft, fv = ref
            if np.any(np.isfinite(fv[:, j])):
                ax.plot(ft, fv[:, j], "-", lw=1.0, color="tab:orange", label="autopilot")
        ax.plot(t[s], est[s, j], "-", lw=0.8, color="tab:blue", label="dynest")
        ax.set_ylabel(f"{labels[j]} [{unit}]")
        ax.grid(alpha=0.3)
    axs[0, 0].legend(loc="upper right", fontsize=8)
    axs[0, 0].set_title(title)
    axs[-1, 0].set_xlabel("flight-controller time [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_plots(res: ReplayResult, out: Path, truth: str | None = None) -> dict[str, str]:
    """Write the plots of ``res`` into ``out`` (``truth``: the simulator's truth.npz);
    returns ``{name: path}``."""
    plt = _plt()
    tab = res.table
    if tab is None or not len(tab):
        return {}
    t = tab[:, 0]
    col = lambda *n: tab[:, [_C[x] for x in n]]  # noqa: E731
    ref = res.reference if res.reference is not None and len(res.reference) else None
    written: dict[str, str] = {}

    def refq(*names):
        return None if ref is None else (ref[:, 0], ref[:, [_R[n] for n in names]])

    fixes = res.fixes if res.fixes is not None and len(res.fixes) else None
    jobs = [
        ("position", "position NED", col("pos_n_m", "pos_e_m", "pos_d_m"), "NED", "m",
         None if fixes is None else (fixes[:, 0], fixes[:, 1:4]),
         refq("pos_n_m", "pos_e_m", "pos_d_m")),
        ("velocity", "velocity NED", col("vel_n_m_s", "vel_e_m_s", "vel_d_m_s"), "NED", "m/s",
         None, refq("vel_n_m_s", "vel_e_m_s", "vel_d_m_s")),
        ("attitude", "roll, pitch", roll_pitch(col("q_w", "q_x", "q_y", "q_z")), "RP", "rad",
         None, refq("roll_rad", "pitch_rad")),
        ("rate", "body rate FRD", col("omega_x_rad_s", "omega_y_rad_s", "omega_z_rad_s"),
         "xyz", "rad/s", (t, col("imu_gyro_x_rad_s", "imu_gyro_y_rad_s", "imu_gyro_z_rad_s")),
         None),
        ("acceleration", "specific force FRD (the accelerometer's quantity)",
         col("sf_x_m_s2", "sf_y_m_s2", "sf_z_m_s2"), "xyz", "m/s^2",
         (t, col("imu_acc_x_m_s2", "imu_acc_y_m_s2", "imu_acc_z_m_s2")), None),
    ]
    for name, title, est, axes, unit, raw, rf in jobs:
        p = out / f"{name}.png"
        labels = {"NED": ("north", "east", "down"), "RP": ("roll", "pitch"),
                  "xyz": ("x", "y", "z")}[axes]
        _axes_plot(plt, p, f"{Path(res.log).name}: {title}", t, est, labels, raw, rf, unit)
        written[name] = str(p)
    # innovations with the gate
    fig, axs = plt.subplots(len(SOURCES), 1, figsize=(11, 2.2 * len(SOURCES)), sharex=True)
    for ax, src in zip(axs, SOURCES, strict=True):
        st = tab[:, _C[f"{src}_status"]]
        r = tab[:, _C[f"{src}_ratio"]]
        att = st > 0
        rej = st == REJECTED
        s = _thin(int(np.count_nonzero(att)))
        ax.semilogy(t[att][s], np.maximum(r[att][s], 1e-6), ".", ms=1.5, label="test ratio")
        if np.any(rej):
            ax.semilogy(t[rej], np.maximum(r[rej], 1e-6), "x", ms=4, color="tab:red",
                        label=f"rejected ({int(np.count_nonzero(rej))})")
        ax.axhline(1.0, color="k", lw=0.8, ls="--", label="gate")
        ax.set_ylabel(src)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=7)
    axs[0].set_title(f"{Path(res.log).name}: innovation test ratios (innov^2 / (gate^2 S))")
    axs[-1].set_xlabel("flight-controller time [s]")
    fig.tight_layout()
    p = out / "innovations.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written["innovations"] = str(p)
    written.update(_spectra(plt, res, out, t, col, ref))
    if truth:
        written.update(_truth_spectra(plt, res, out, t, col, truth))
    return written


def _truth_spectra(plt, res, out: Path, t, col, truth: str) -> dict[str, str]:
    from dynest.tools.replay.compare import load_truth_npz

    rec = load_truth_npz(truth)
    tt = rec.truth_t_us * 1e-6
    inside = (t >= tt[0]) & (t <= tt[-1])
    if np.count_nonzero(inside) < 256:
        return {}
    ti = t[inside]
    fs = 1.0 / float(np.median(np.diff(ti)))
    series = []
    acc = col("acc_n_m_s2", "acc_e_m_s2", "acc_d_m_s2")[inside]
    om = col("omega_x_rad_s", "omega_y_rad_s")[inside]
    gy = col("imu_gyro_x_rad_s", "imu_gyro_y_rad_s")[inside]
    for j, a in enumerate("ned"):
        e = acc[:, j] - np.interp(ti, tt, rec.truth_accel[:, j])
        series.append((f"acc {a} - truth [m/s^2]", *_psd(e, fs)))
    for j, a in enumerate("xy"):
        tw = np.interp(ti, tt, rec.truth_omega[:, j])
        series.append((f"omega {a} - truth [rad/s]", *_psd(om[:, j] - tw, fs)))
        series.append((f"raw gyro {a} - truth [rad/s]", *_psd(gy[:, j] - tw, fs)))
    fig, ax = plt.subplots(figsize=(11, 5))
    for label, f, p in series:
        ax.loglog(f[1:], np.sqrt(p[1:]), lw=0.9, label=label,
                  ls="--" if label.startswith("raw") else "-")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("amplitude spectral density [unit / sqrt(Hz)]")
    ax.set_title(f"{Path(res.log).name}: error spectra against truth")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.tight_layout()
    p = out / "truth_error_spectra.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return {"truth_error_spectra": str(p)}


def _psd(x: np.ndarray, fs: float):
    from scipy.signal import welch

    n = min(len(x), int(fs * 8))
    return welch(x - np.mean(x), fs=fs, nperseg=max(16, n))


def _spectra(plt, res, out: Path, t, col, ref) -> dict[str, str]:
    series = []
    if len(t) > 64:
        dt = float(np.median(np.diff(t)))
        fs = 1.0 / dt if dt > 0 else 0.0
        if fs > 0:
            gyro = col("imu_gyro_x_rad_s", "imu_gyro_y_rad_s")
            om = col("omega_x_rad_s", "omega_y_rad_s")
            for j, a in enumerate("xy"):
                d = om[:, j] - gyro[:, j]
                if np.all(np.isfinite(d)):
                    series.append((f"omega {a} - gyro [rad/s]", *_psd(d, fs)))
    if ref is not None and len(ref) > 64:
        rt = ref[:, 0]
        dtr = float(np.median(np.diff(rt)))
        if dtr > 0:
            inside = (rt >= t[0]) & (rt <= t[-1])
            for _q, names in (("pos", ("pos_n_m", "pos_e_m", "pos_d_m")),
                             ("vel", ("vel_n_m_s", "vel_e_m_s", "vel_d_m_s"))):
                est = col(*names)
                for j, n in enumerate(names):
                    r = ref[inside, _R[n]]
                    if len(r) > 64 and np.all(np.isfinite(r)):
                        e = np.interp(rt[inside], t, est[:, j]) - r
                        series.append((f"{n} - autopilot", *_psd(e, 1.0 / dtr)))
    if not series:
        return {}
    fig, ax = plt.subplots(figsize=(11, 5))
    for label, f, p in series:
        ax.loglog(f[1:], np.sqrt(p[1:]), lw=0.9, label=label)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("amplitude spectral density [unit / sqrt(Hz)]")
    ax.set_title(f"{Path(res.log).name}: error spectra")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.tight_layout()
    p = out / "error_spectra.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return {"error_spectra": str(p)}
