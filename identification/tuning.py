"""MRFT tuning rules and the optimal PD controller of a process.

Tuning rule (a PD from one MRFT at ``beta``, amplitude ``a0``, period ``T0``)::

    psi = arcsin(beta)
    c3  = tan(phi_m - psi) / (2 pi)          Td = c3 T0
    c1  = 1 / sqrt(1 + 4 pi^2 c3^2)          Kc = c1 4 h / (pi a0)

By harmonic balance (``pi a0 / (4 h) = |G(jW0)|``, ``arg G(jW0) = -pi + psi``) the loop then
crosses over at ``W0`` with phase margin ``phi_m``.

The optimal PD of a process minimises the ISE of a unit step (derivative on the measurement,
:mod:`~dynest.identification.closed_loop`) over ``(beta, phi_m)``: a coarse grid, then
refined grids around the best point. Everything is computed on the process *normalised at
the distinguishing MRFT*: gain ``1 / |G(jW_d)|`` and time unit ``1 / W_d``, so that the
MRFT at ``beta_d`` oscillates at 1 rad/s with unit magnitude. Normalised gains
``(kc_n, td_n)`` are what a class stores: on a process measured at ``(a0, W0)`` with the
distinguishing relay they give ``Kc = kc_n 4h / (pi a0)``, ``Td = td_n / W0``.
Normalisation uses the harmonic-balance point (describing function), not a simulated
oscillation.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dynest.identification.closed_loop import step_ise
from dynest.identification.processes import DiscreteBatch, FoiptdBatch, SoiptdBatch, mrft_point

__all__ = [
    "TuningConfig",
    "OptimalPd",
    "tuning_constants",
    "pd_from_mrft",
    "normalise",
    "rule_gains",
    "optimal_pd",
    "rule_ise",
    "horizon",
]

_CACHE_VERSION = 1


def tuning_constants(beta: ArrayLike, phase_margin_rad: ArrayLike
                     ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(c1, c3)`` of the MRFT PD rule for ``beta`` and phase margin ``phi_m``."""
    psi = np.arcsin(np.asarray(beta, dtype=float))
    c3 = np.tan(np.asarray(phase_margin_rad, dtype=float) - psi) / (2 * np.pi)
    c1 = 1.0 / np.sqrt(1.0 + 4 * np.pi**2 * c3**2)
    return c1, c3


def pd_from_mrft(h: float, a0: ArrayLike, period_s: ArrayLike, c1: ArrayLike, c3: ArrayLike
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(Kc, Td)`` from a measured MRFT oscillation (amplitude ``a0``, period ``T0``)."""
    kc = np.asarray(c1) * 4 * h / (np.pi * np.asarray(a0, dtype=float))
    return kc, np.asarray(c3) * np.asarray(period_s, dtype=float)


@dataclass(frozen=True, slots=True)
class TuningConfig:
    """Optimal-PD search; buildable by ``from_mapping``."""

    beta_distinguishing: float = -0.73
    samples_per_period: int = 100  # of the distinguishing oscillation (sampled PD)
    horizon_factor: float = 30.0  # ISE horizon, times the slowest open-loop time constant
    horizon_min_periods: float = 20.0  # ... and at least this many MRFT periods
    beta_min: float = -0.95
    beta_max: float = 0.6
    phase_margin_min_deg: float = 2.0
    phase_margin_max_deg: float = 85.0
    grid: int = 11  # coarse grid points per axis
    refine_grid: int = 5
    refine_rounds: int = 4

    def __post_init__(self) -> None:
        if not -1 < self.beta_min < self.beta_max < 1:
            raise ValueError("need -1 < beta_min < beta_max < 1")
        if not -1 < self.beta_distinguishing < 1:
            raise ValueError("beta_distinguishing must be in (-1, 1)")
        if not 0 < self.phase_margin_min_deg < self.phase_margin_max_deg < 90:
            raise ValueError("need 0 < phase_margin_min_deg < phase_margin_max_deg < 90")
        if self.samples_per_period < 8 or self.grid < 3 or self.refine_grid < 3:
            raise ValueError("samples_per_period >= 8, grid >= 3, refine_grid >= 3 required")
        if not (self.horizon_factor > 0 and self.horizon_min_periods > 0):
            raise ValueError("horizons must be > 0")

    @property
    def dt(self) -> float:
        """Sample time in the normalised time unit (MRFT period = 2 pi)."""
        return 2 * math.pi / self.samples_per_period


def normalise(process, beta: float):
    """``(normalised process, W_d, |G(jW_d)|)``: unit gain and frequency at the MRFT."""
    w, mag = mrft_point(process, beta)
    if not np.all(np.isfinite(w)):
        raise ValueError(f"some processes never reach the MRFT phase for beta={beta}")
    return process.scaled(gain=1.0 / mag, time=w), w, mag


def rule_gains(normalised, beta: ArrayLike, phase_margin_rad: ArrayLike
               ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(Kc, Td)`` of the tuning rule on (normalised) processes, from harmonic balance."""
    w, mag = mrft_point(normalised, beta)
    c1, c3 = tuning_constants(beta, phase_margin_rad)
    return c1 / mag, c3 * 2 * np.pi / w


def horizon(normalised, cfg: TuningConfig) -> NDArray[np.float64]:
    """ISE horizon per normalised process (normalised time)."""
    return np.maximum(cfg.horizon_factor * normalised.slowest_time_constant,
                      cfg.horizon_min_periods * 2 * np.pi)


def rule_ise(normalised, beta: ArrayLike, phase_margin_rad: ArrayLike, cfg: TuningConfig,
             discrete: DiscreteBatch | None = None) -> NDArray[np.float64]:
    """ISE of each normalised process under the tuning rule ``(beta, phi_m)``
    (``discrete``: ``DiscreteBatch(normalised, cfg.dt)`` if the caller has it)."""
    kc, td = rule_gains(normalised, beta, phase_margin_rad)
    return step_ise(normalised, kc, td, cfg.dt, horizon(normalised, cfg), discrete)


@dataclass(frozen=True)
class OptimalPd:
    """Optimal PD per process (arrays of shape (P,))."""

    beta: NDArray[np.float64]
    phase_margin_rad: NDArray[np.float64]
    kc_n: NDArray[np.float64]  # normalised at the distinguishing MRFT
    td_n: NDArray[np.float64]
    ise_n: NDArray[np.float64]  # normalised-time ISE of the unit step
    kc: NDArray[np.float64]  # physical units of the process
    td_s: NDArray[np.float64]
    w_d_rad_s: NDArray[np.float64]  # distinguishing MRFT frequency (harmonic balance)
    mag_d: NDArray[np.float64]  # |G(jW_d)|


def _search(norm, cfg: TuningConfig) -> tuple[NDArray, NDArray, NDArray]:
    p = len(norm)
    lo_b, hi_b = cfg.beta_min, cfg.beta_max
    lo_m, hi_m = math.radians(cfg.phase_margin_min_deg), math.radians(cfg.phase_margin_max_deg)
    centre_b = np.full(p, 0.5 * (lo_b + hi_b))
    centre_m = np.full(p, 0.5 * (lo_m + hi_m))
    half_b, half_m = 0.5 * (hi_b - lo_b), 0.5 * (hi_m - lo_m)
    best_q = np.full(p, np.inf)
    best_b, best_m = centre_b.copy(), centre_m.copy()
    disc = DiscreteBatch(norm, cfg.dt)  # once: every grid point shares its process's
    for rnd in range(cfg.refine_rounds + 1):
        g = cfg.grid if rnd == 0 else cfg.refine_grid
        off = np.linspace(-1, 1, g)
        ob, om = (a.ravel() for a in np.meshgrid(off, off, indexing="ij"))
        b = np.clip(centre_b[:, None] + half_b * ob[None, :], lo_b, hi_b)
        m = np.clip(centre_m[:, None] + half_m * om[None, :], lo_m, hi_m)
        # the rule needs 0 < phi_m - psi < pi/2 (a positive, finite derivative time)
        m = np.minimum(m, np.arcsin(b) + 0.5 * np.pi - 1e-3)
        grid = np.repeat(np.arange(p), ob.size)
        q = rule_ise(norm.take(grid), b.ravel(), m.ravel(), cfg,
                     disc.take(grid)).reshape(p, -1)
        i = np.argmin(q, axis=1)
        qi = q[np.arange(p), i]
        better = qi < best_q
        best_q = np.where(better, qi, best_q)
        best_b = np.where(better, b[np.arange(p), i], best_b)
        best_m = np.where(better, m[np.arange(p), i], best_m)
        centre_b, centre_m = best_b, best_m
        shrink = 2.0 / (g - 1) * (1.5 if rnd == 0 else 1.0)  # next grid: +/- one spacing
        half_b, half_m = half_b * shrink, half_m * shrink
    return best_b, best_m, best_q


def _cache_path(cache_dir: str | Path, process, cfg: TuningConfig) -> Path:
    h = hashlib.sha256()
    h.update(f"{_CACHE_VERSION}{type(process).__name__}{sorted(asdict(cfg).items())}".encode())
    for name in ("K", "T1", "T2", "T", "tau"):
        if hasattr(process, name):
            h.update(np.ascontiguousarray(getattr(process, name), dtype=float).tobytes())
    return Path(cache_dir) / f"optimal_pd_{h.hexdigest()[:20]}.npz"


def optimal_pd(process: SoiptdBatch | FoiptdBatch, config: TuningConfig = TuningConfig(),  # noqa: B008
               cache_dir: str | Path | None = None) -> OptimalPd:
    """Optimal PD per process (grid + refinement over ``(beta, phi_m)``), optionally cached.

    ``cache_dir``: results are stored in (and read back from) an ``.npz`` named by a hash of
    the processes and the configuration.
    """
    path = _cache_path(cache_dir, process, config) if cache_dir is not None else None
    if path is not None and path.exists():
        with np.load(path) as data:
            return OptimalPd(**{k: data[k] for k in data.files})
    norm, w_d, mag_d = normalise(process, config.beta_distinguishing)
    beta, pm, q = _search(norm, config)
    kc_n, td_n = rule_gains(norm, beta, pm)
    out = OptimalPd(beta=beta, phase_margin_rad=pm, kc_n=kc_n, td_n=td_n, ise_n=q,
                    kc=kc_n / mag_d, td_s=td_n / w_d, w_d_rad_s=w_d, mag_d=mag_d)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, **asdict(out))
        tmp.replace(path)
    return out
