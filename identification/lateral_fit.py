"""Identify a lateral (x / y) loop from its relay record by two fits that need no steady cycles.

The relay on position sees the closed attitude loop in cascade with the FOIPTD of eq.
siso_outer. In gusts the classifier's route (:mod:`~dynest.identification.lateral`) rarely gets
steady cycles: the position is the double integral of the disturbance, so a gust acceleration
``d`` moves it by about ``d P^2 / 2`` per period ``P``, some 15 ``d / (h g)`` times the relay
oscillation's amplitude. The two halves of the cascade are fitted apart instead, from the
streams recorded during the excitation (:class:`~dynest.identification.experiment.
ExperimentRecord`):

1. **Inner loop** (:func:`fit_inner_loop`): commanded tilt (the relay's setpoint, ``trim +
   loop_sign u`` on the relay grid) to the measured tilt of that axis, a first-order lag plus
   delay ``k e^{-tau_i s} / (T_i s + 1)`` (the lateral key set's inner-loop model) with an
   offset and the free response of the initial state. The wind hardly moves the attitude, so
   this half is as clean in gusts as in calm air.
2. **Translation** (:func:`fit_translation`): the measured tilt ``theta`` to the position,
   ``p'' = kappa theta(t - tau_p) - p' / T + d(t)`` (eq. siso_outer: ``kappa = K / T``), with
   the unknown acceleration ``d`` (gusts, the trim's error) piecewise linear with a knot at
   every relay cycle bound. Integrated twice it is linear in ``(p0, v0, kappa, 1/T, d
   knots)`` (the drag term on the measured position); ``tau_p`` on a grid.

How :func:`~dynest.identification.lateral.identify_lateral_fit` uses them. ``K / T`` is
the held-altitude physics, ``g`` (a tilt ``theta`` accelerates ``g tan(theta)`` when the
thrust balances the weight); the fitted ``kappa`` only checks it (refused when its sign is
wrong or a tight fit is off by more than ``max_kappa_mismatch``): in the default gusts its
error was several of its standard errors (the gust is not piecewise linear over a cycle).
``T`` counts as observed only when its relative standard error is at most ``max_rel_se`` and
the drag pole turns the phase at the oscillation by ``min_drag_phase_deg`` (``atan(1 / (W0
T))``) at the top of T's 2-sigma interval; else the gust knots can absorb it (a 2x wrong
``T`` came out "tight" in gusts). Not
observed, the model for control takes ``T = t_unobserved_s`` (the lateral box's slowest
drag, the least the box admits: a controller designed for less drag than the vehicle has
stays stable on it, one designed for more may not; measured J 1.03-1.04 on the presets) and
``K = g T``; the result says so (``observed``), and ``T`` is left to the filters' in-flight
refinement.

No I/O, no wall clock: time is the samples' stamps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares
from scipy.signal import lfilter

from dynest.identification.classifier import IdentificationError

__all__ = [
    "LateralFitConfig",
    "InnerLoopFit",
    "TranslationFit",
    "fit_inner_loop",
    "fit_translation",
]


@dataclass(frozen=True, slots=True)
class LateralFitConfig:
    """Settings of the two fits."""

    dt_s: float = 0.001  # simulation / integration grid
    skip_cycles: int = 1  # relay cycles dropped at the start (the start-up chatter)
    min_cycles: int = 3  # complete cycles needed after the skip
    inner_lag_grid_s: tuple[float, float, int] = (0.01, 1.0, 40)  # log grid: lo, hi, n
    inner_delay_max_s: float = 0.15
    latency_max_s: float = 0.08  # tau_p grid: 0 .. this
    latency_step_s: float = 0.002
    max_rel_se: float = 0.1  # relative standard error above: not observed
    min_drag_phase_deg: float = 15.0  # T seen only if atan(1 / (W0 T)) >= this, too
    max_kappa_mismatch: float = 0.5  # a tight fitted K / T this far off g: refused
    t_unobserved_s: float = 6.0  # T for control when not observed (module docstring)
    max_points: int = 3000  # output samples used per fit at most (evenly thinned)

    def __post_init__(self) -> None:
        for name in ("dt_s", "inner_delay_max_s", "latency_max_s", "latency_step_s",
                     "max_rel_se", "t_unobserved_s", "min_drag_phase_deg",
                     "max_kappa_mismatch"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"lateral fit: {name} must be finite and > 0, got {v!r}")
        lo, hi, n = self.inner_lag_grid_s
        if not (0 < lo < hi and n >= 3):
            raise ValueError("lateral fit: inner_lag_grid_s must be (lo, hi, n), 0 < lo < hi")
        if self.skip_cycles < 0 or self.min_cycles < 2 or self.max_points < 50:
            raise ValueError("lateral fit: skip_cycles >= 0, min_cycles >= 2, max_points >= 50")


@dataclass(frozen=True, slots=True)
class InnerLoopFit:
    """``tilt = offset + gain * e^{-delay s} / (lag s + 1) * command``; standard errors
    relative (gain, lag) or in seconds (delay); ``rms``: residual, rad."""

    gain: float
    lag_s: float
    delay_s: float
    std_errors: dict[str, float] = field(default_factory=dict)
    rms: float = 0.0
    samples: int = 0


@dataclass(frozen=True, slots=True)
class TranslationFit:
    """``p'' = kappa theta(t - latency) - p' / T + d(t)``: ``kappa`` (m/s^2 per rad, signed:
    the loop's ``K / T``), ``inv_t`` (1/s; ``1 / T``); standard errors absolute;
    ``rms``: residual, m; ``knots``: of ``d``; ``disturbance_rms``: of ``d`` (m/s^2)."""

    kappa: float
    inv_t: float
    latency_s: float
    se_kappa: float
    se_inv_t: float
    rms: float
    knots: int
    samples: int
    disturbance_rms: float

    @property
    def kappa_observed_rel_se(self) -> float:
        return abs(self.se_kappa / self.kappa) if self.kappa else math.inf

    @property
    def t_rel_se(self) -> float:
        """Relative standard error of ``T`` (= that of ``1/T``); inf when ``1/T <= 0``."""
        return self.se_inv_t / self.inv_t if self.inv_t > 0 else math.inf


def _thin(idx: NDArray, n: int) -> NDArray:
    if idx.size <= n:
        return idx
    return idx[np.linspace(0, idx.size - 1, n).round().astype(int)]


def _correlation_factor(r: NDArray) -> float:
    """``1 + 2 sum rho_k`` over the residual's leading positive autocorrelations: how many
    samples count as one independent one (the standard errors are inflated by its root)."""
    r = r - r.mean()
    v = float(r @ r)
    if v <= 0:
        return 1.0
    f = 1.0
    for lag in range(1, min(r.size // 4, 400)):
        rho = float(r[:-lag] @ r[lag:]) / v
        if rho <= 0:
            break
        f += 2 * rho
    return f


def _held(t_grid: NDArray, t: NDArray, v: NDArray) -> NDArray:
    """Sample-and-hold of ``(t, v)`` on ``t_grid`` (the newest sample not after each point;
    the first sample before them)."""
    k = np.searchsorted(t, t_grid, side="right") - 1
    return v[np.clip(k, 0, v.size - 1)]


# ------------------------------------------------------------------------- inner loop
def _lag(x: NDArray, lag_s: float, dt: float, x0: float) -> NDArray:
    a = math.exp(-dt / lag_s)
    y, _ = lfilter([1.0 - a], [1.0, -a], x, zi=[a * x0])
    return y


def fit_inner_loop(t_cmd_s: ArrayLike, cmd: ArrayLike, t_out_s: ArrayLike, out: ArrayLike,
                   config: LateralFitConfig = LateralFitConfig()  # noqa: B008
                   ) -> InnerLoopFit:
    """Fit the closed attitude loop (module docstring, 1.) from the commanded tilt, a
    staircase at the stamps ``t_cmd_s`` (held from one to the next), to the measured tilt
    ``(t_out_s, out)`` at its own stamps, over the output samples within the command's
    span."""
    tc = np.asarray(t_cmd_s, dtype=float)
    uc = np.asarray(cmd, dtype=float)
    to = np.asarray(t_out_s, dtype=float)
    yo = np.asarray(out, dtype=float)
    if tc.size < 10 or to.size < 10 or tc.shape != uc.shape or to.shape != yo.shape:
        raise IdentificationError("inner-loop fit: too few command or tilt samples")
    if not (np.all(np.isfinite(uc)) and np.all(np.isfinite(yo))):
        raise IdentificationError("inner-loop fit: non-finite samples")
    dt = config.dt_s
    t0 = tc[0]
    grid = t0 + np.arange(int((tc[-1] - t0) / dt) + 1) * dt
    u = _held(grid, tc, uc)
    sel = _thin(np.nonzero((to >= t0 + config.inner_delay_max_s) & (to <= grid[-1]))[0],
                config.max_points)
    if sel.size < 20:
        raise IdentificationError("inner-loop fit: too few tilt samples in the excitation")
    ts, ys = to[sel], yo[sel]
    u0 = float(u[0])

    def columns(lag_s: float, delay_s: float) -> NDArray:
        x = _lag(u, lag_s, dt, u0)  # from rest at the first command (the settled trim)
        xs = np.interp(ts - delay_s, grid, x, left=u0)
        free = np.exp(-np.clip(ts - t0 - delay_s, 0.0, None) / lag_s)
        return np.column_stack([xs, np.ones_like(xs), free])

    def solve(lag_s: float, delay_s: float) -> tuple[NDArray, NDArray]:
        a = columns(lag_s, delay_s)
        coef, *_ = np.linalg.lstsq(a, ys, rcond=None)
        return coef, ys - a @ coef

    lo, hi, n = config.inner_lag_grid_s
    best = (math.inf, lo, 0.0)
    delays = np.arange(0.0, config.inner_delay_max_s + 1e-12, 0.005)
    for lag_s in np.geomspace(lo, hi, n):
        x = _lag(u, lag_s, dt, u0)
        for d in delays:
            xs = np.interp(ts - d, grid, x, left=u0)
            a = np.column_stack([xs, np.ones_like(xs)])
            coef, *_ = np.linalg.lstsq(a, ys, rcond=None)
            sse = float(np.sum((ys - a @ coef) ** 2))
            if sse < best[0]:
                best = (sse, float(lag_s), float(d))

    def fun(p: NDArray) -> NDArray:
        return solve(math.exp(p[0]), p[1])[1]

    res = least_squares(fun, [math.log(best[1]), best[2]],
                        bounds=([math.log(lo), 0.0], [math.log(hi), config.inner_delay_max_s]),
                        x_scale=[0.1, 0.005], diff_step=[1e-4, 1e-4])
    lag_s, delay_s = math.exp(res.x[0]), float(res.x[1])
    coef, r = solve(lag_s, delay_s)
    # standard errors over (gain, offset, free, log lag, delay), residual correlation counted
    eps = np.array([1e-4, 1e-5])
    jn = np.column_stack([(fun(res.x + e * np.eye(2)[i]) - r) / e for i, e in enumerate(eps)])
    jac = np.column_stack([-columns(lag_s, delay_s), jn])
    dof = max(1, r.size - jac.shape[1])
    s2 = float(r @ r) / dof * _correlation_factor(r)
    try:
        cov = np.linalg.inv(jac.T @ jac) * s2
        se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    except np.linalg.LinAlgError:
        se = np.full(jac.shape[1], math.inf)
    gain = float(coef[0])
    if not (math.isfinite(gain) and gain > 0):
        raise IdentificationError(f"inner-loop fit: the tilt does not follow the command "
                                  f"(gain {gain:.3g})")
    return InnerLoopFit(gain=gain, lag_s=lag_s, delay_s=delay_s,
                        std_errors={"gain": float(se[0]) / gain, "lag_s": float(se[3]),
                                    "delay_s": float(se[4])},
                        rms=float(np.sqrt(np.mean(r ** 2))), samples=int(r.size))


# ------------------------------------------------------------------------ translation
def _cumint(x: NDArray, dt: float) -> NDArray:
    """Running integral (trapezoid) from the first point, same length."""
    out = np.empty_like(x)
    out[0] = 0.0
    np.cumsum(0.5 * (x[1:] + x[:-1]) * dt, out=out[1:])
    return out


def fit_translation(t_tilt_s: ArrayLike, tilt: ArrayLike, t_pos_s: ArrayLike, pos: ArrayLike,
                    bounds_s: ArrayLike,
                    config: LateralFitConfig = LateralFitConfig()  # noqa: B008
                    ) -> TranslationFit:
    """Fit the translation (module docstring, 2.) from the measured tilt ``(t_tilt_s,
    tilt)`` (rad, the axis' tilt with the sign the loop's ``K`` refers to) to the position
    ``(t_pos_s, pos)`` over ``[bounds_s[0], bounds_s[-1]]``; the disturbance's knots are the
    ``bounds_s`` (relay cycle bounds)."""
    tt = np.asarray(t_tilt_s, dtype=float)
    th = np.asarray(tilt, dtype=float)
    tp = np.asarray(t_pos_s, dtype=float)
    ps = np.asarray(pos, dtype=float)
    b = np.asarray(bounds_s, dtype=float)
    if b.size < 3 or tt.size < 10 or tp.size < 10:
        raise IdentificationError("translation fit: too few cycles or samples")
    if not (np.all(np.isfinite(th)) and np.all(np.isfinite(ps))):
        raise IdentificationError("translation fit: non-finite samples")
    dt = config.dt_s
    t0, t1 = float(b[0]), float(b[-1])
    grid = t0 + np.arange(int((t1 - t0) / dt) + 1) * dt
    inside = np.nonzero((tp >= t0) & (tp <= grid[-1]))[0]
    sel = _thin(inside, config.max_points)
    if sel.size < 4 * (b.size + 4):
        raise IdentificationError(f"translation fit: {sel.size} position samples for "
                                  f"{b.size - 1} cycles are too few")
    ts, ys = tp[sel], ps[sel]
    p_grid = np.interp(grid, tp, ps)  # the drag term's position (measured)
    drag = -_cumint(p_grid - p_grid[0], dt)  # -p'/T integrated twice, over 1/T
    # piecewise-linear disturbance: hat functions at the knots, integrated twice
    hats = [np.interp(grid, b, np.eye(b.size)[j]) for j in range(b.size)]
    dcols = [_cumint(_cumint(h, dt), dt) for h in hats]
    fixed = np.column_stack([np.ones_like(grid), grid - t0, drag] + dcols)
    fixed_s = np.column_stack([np.interp(ts, grid, c) for c in fixed.T])

    def solve(lat: float):
        th_g = np.interp(grid - lat, tt, th)
        a_col = np.interp(ts, grid, _cumint(_cumint(th_g, dt), dt))
        a = np.column_stack([a_col, fixed_s])
        coef, *_ = np.linalg.lstsq(a, ys, rcond=None)
        return coef, ys - a @ coef, a

    lats = np.arange(0.0, config.latency_max_s + 1e-12, config.latency_step_s)
    fits = [solve(float(lat)) for lat in lats]
    k = int(np.argmin([float(r @ r) for _, r, _ in fits]))
    coef, r, a = fits[k]
    dof = max(1, r.size - a.shape[1])
    s2 = float(r @ r) / dof * _correlation_factor(r)
    try:
        cov = np.linalg.inv(a.T @ a) * s2
        se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    except np.linalg.LinAlgError:
        se = np.full(a.shape[1], math.inf)
    knots = coef[4:]
    return TranslationFit(kappa=float(coef[0]), inv_t=float(coef[3]),
                          latency_s=float(lats[k]), se_kappa=float(se[0]),
                          se_inv_t=float(se[3]), rms=float(np.sqrt(np.mean(r ** 2))),
                          knots=int(b.size), samples=int(r.size),
                          disturbance_rms=float(np.sqrt(np.mean(knots ** 2))))
