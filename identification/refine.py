"""Estimation-grade SOIPTD parameters from the recorded steady MRFT cycles.

The class model (:mod:`~dynest.identification.identify`) pins the loop only up to
``J <= 1.10``: right for control, not for the filters, which need ``K`` and ``K / T_drag``
within a few percent (``filters/README.md``). :func:`refine_loop` fits the loop's open-loop
model (paper eqs. siso_attitude, siso_altitude)::

    G(s) = K e^{-tau s} / ((T_prop s + 1)(T_drag s + 1) s)

to the frequency response measured at the oscillation's harmonics (the relay's square wave
carries the odd harmonics 1, 3, 5, ... with amplitude ``1/k``; an asymmetric duty cycle the
even ones too), from input and output over the same steady cycles.

**Harmonics** (:func:`harmonic_response`). Each cycle runs between two ``-h -> +h``
switches; time inside cycle ``c`` is mapped to the phase ``theta = 2 pi (t - t_c) / P_c``,
so that both streams share one phase reference per cycle whatever their sample stamps. On
each stream's own samples (non-uniform, any rate):

* ``hold="zoh"``: the stream is a staircase held from one stamp to the next (the relay
  output on its grid): the Fourier integral of the staircase over each cycle, exact;
* ``hold="samples"``: point samples of a continuous signal (attitude, gyro, motor outputs
  streamed slower than they change): one least-squares fit over all cycles, the harmonics
  shared and, per cycle, an offset and a ramp (the drift a slow disturbance adds; the cycles'
  samples fall at different phases, so a 100 Hz stream still resolves harmonics beyond its
  per-cycle sample count).

``G_k = Y_k / U_k``; its uncertainty (real and imaginary part of ``log G_k``: log magnitude
and phase) is the leave-one-cycle-out jackknife's, floored at ``sigma_floor``. Harmonics are
used while ``|U_k| >= min_input_fraction |U_1|`` and ``k f_0 <= max_fraction_of_rate`` times
the slower stream's sample rate. A stream's known latency (``*_delay_s``: stamp later than the
value) is taken out of the phase.

**Fit**, two stages. (1) :func:`fit_soiptd`: weighted nonlinear least squares on
``log G_model(j k w_0) - log G_k`` (magnitude and phase, each over its sigma) in
``(log K, log T_prop, log T_drag, tau)``: a coarse grid over the time constants with the
best ``log K`` in closed form, then :func:`scipy.optimize.least_squares` from the best grid
points and from the class model. Standard errors from the Jacobian at the optimum,
``cov = (J'J)^-1 max(1, chi2 / dof)`` (relative for ``K`` and the lags, seconds for ``tau``).
(2) :func:`fit_time_domain`, started from (1) and the class model: the SOIPTD simulated
from the recorded input (exact ZOH, fractional delay) plus the nuisance (free response of an
unknown initial state, a piecewise-linear input disturbance with knots at the cycle bounds:
a gust's moment or force) fitted to the output samples by variable projection; the
standard errors from its Jacobian, the residual variance inflated by the residual's
correlation factor. Stage (2) is what the result reports: the harmonic ratios alone are
biased by the cycles' carry-over (a relay with bias compensation is not exactly periodic,
and the drag pole's memory spans cycles), stage (2) models it exactly.
A parameter whose standard error exceeds ``max_rel_se`` (``tau``: ``max_tau_se_s``) is not
observed by these cycles: it is fixed at the class model's value (when given) and the others
refitted, and the result says ``observed: False`` for it (e.g. the lateral drag, whose pole
lies far below the oscillation frequency; left to the filters' in-flight refinement). The
refit's standard errors are conditional on the fixed value: a parameter that moves with a
fixed one (the first fit's regression of one on the other: it would shift by more than its
``max_*_se`` if the prior were off by ``prior_error``; e.g. ``K`` with ``T_drag`` when only
``K / T_drag`` is seen) follows that prior, not the data, and is reported not observed too
(``RefinedLoop.follows`` names what it follows).

No I/O, no wall clock: time is the samples' stamps.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from dynest.companion.errors import InputError
from dynest.identification.parameters import SoiptdModel

__all__ = [
    "PARAMETERS",
    "RefineConfig",
    "HarmonicResponse",
    "SoiptdFit",
    "RefinedLoop",
    "RefineError",
    "cycle_bounds_s",
    "harmonic_response",
    "combine_responses",
    "refine_response",
    "fit_soiptd",
    "fit_time_domain",
    "refine_series",
    "refine_loop",
]

PARAMETERS = ("K", "T_prop_s", "T_drag_s", "tau_s")


class RefineError(InputError):
    """The recorded cycles do not support a refined model (too few cycles or samples)."""


@dataclass(frozen=True, slots=True)
class RefineConfig:
    """Settings of the harmonic analysis and the fit."""

    max_harmonic: int = 7
    min_input_fraction: float = 0.05  # harmonic k used if |U_k| >= this |U_1|
    max_fraction_of_rate: float = 0.3  # k f0 <= this x the slower stream's sample rate
    basis_harmonics: int = 15  # harmonics of the per-stream fit ("samples"), at most
    skip_cycles: int = 1  # cycles of the window dropped at its start (start-up)
    min_cycles: int = 2
    max_cycles: int = 40
    period_tolerance: float = 0.02  # cycles off the median period by more: dropped
    sigma_floor: float = 0.003  # log-magnitude (relative) and phase (rad) floor per harmonic
    max_rel_se: float = 0.1  # relative standard error above: parameter not observed
    max_tau_se_s: float = 0.002  # tau's standard error above: not observed
    # a parameter that would move by more than its max_*_se if a prior the refit holds were
    # off by this much (log units: 0.5 = x1.65; tau in s) follows that prior, not the data
    prior_error: float = 0.5
    prior_error_tau_s: float = 0.002
    tau_max_s: float = 0.2
    grid: int = 14  # per time constant of the start grid (tau: grid + 1)
    starts: int = 3  # best grid points refined (plus the class model)
    sim_dt_s: float = 0.001  # time-domain stage: simulation step
    pre_s: float = 0.3  # ... input simulated before the first cycle (initial state)
    cycles_per_knot: int = 1  # ... input disturbance: piecewise linear, a knot every n cycles
    max_nfev: int = 40  # ... function evaluations per start
    # stage (2), the time-domain output-error fit; False: the harmonic fit alone (for an
    # input that is not the relay's square wave, e.g. the motor outputs behind a closed
    # rate loop, where the per-cycle disturbance knots trade against the lag)
    time_domain: bool = True

    def __post_init__(self) -> None:
        if self.max_harmonic < 1 or self.basis_harmonics < self.max_harmonic:
            raise ValueError("need 1 <= max_harmonic <= basis_harmonics")
        if not 0 < self.max_fraction_of_rate <= 0.5:
            raise ValueError("max_fraction_of_rate must be in (0, 0.5]")
        if self.min_cycles < 2 or self.max_cycles < self.min_cycles or self.skip_cycles < 0:
            raise ValueError("need 2 <= min_cycles <= max_cycles, skip_cycles >= 0")
        for name in ("min_input_fraction", "period_tolerance", "sigma_floor", "max_rel_se",
                     "max_tau_se_s", "tau_max_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        if self.grid < 3 or self.starts < 1:
            raise ValueError("grid >= 3 and starts >= 1 required")
        if not (self.prior_error > 0 and self.prior_error_tau_s > 0):
            raise ValueError("prior_error and prior_error_tau_s must be > 0")


@dataclass(frozen=True)
class HarmonicResponse:
    """Measured ``G(j k w0)`` over the steady cycles."""

    w0_rad_s: float  # fundamental (mean over the cycles)
    harmonics: tuple[int, ...]
    response: NDArray[np.complex128]  # G_k
    sigma_log_mag: NDArray[np.float64]  # std of log |G_k|
    sigma_phase_rad: NDArray[np.float64]  # std of arg G_k
    input_amplitude: NDArray[np.float64]  # |U_k|
    cycles: int
    rate_hz: tuple[float, float]  # input, output stream (median sample rate)
    # explicit frequency of each point (a response combined from several relay segments,
    # :func:`combine_responses`); None: ``w0_rad_s * harmonics``
    frequencies: NDArray[np.float64] | None = None

    @property
    def w_rad_s(self) -> NDArray[np.float64]:
        """The frequency of each point (rad/s)."""
        if self.frequencies is not None:
            return np.asarray(self.frequencies, dtype=float)
        return self.w0_rad_s * np.asarray(self.harmonics, dtype=float)


def combine_responses(parts) -> HarmonicResponse:
    """One response from the responses of several relay segments of one loop (e.g. two
    betas: two fundamentals); ``w0_rad_s`` is the highest fundamental (the delay's bound,
    :func:`_tau_limit`, holds for every segment), ``cycles`` the sum."""
    parts = list(parts)
    if not parts:
        raise RefineError("no response to combine")
    return HarmonicResponse(
        w0_rad_s=max(p.w0_rad_s for p in parts),
        harmonics=tuple(k for p in parts for k in p.harmonics),
        response=np.concatenate([p.response for p in parts]),
        sigma_log_mag=np.concatenate([p.sigma_log_mag for p in parts]),
        sigma_phase_rad=np.concatenate([p.sigma_phase_rad for p in parts]),
        input_amplitude=np.concatenate([p.input_amplitude for p in parts]),
        cycles=sum(p.cycles for p in parts),
        rate_hz=(min(p.rate_hz[0] for p in parts), min(p.rate_hz[1] for p in parts)),
        frequencies=np.concatenate([p.w_rad_s for p in parts]))


@dataclass(frozen=True)
class SoiptdFit:
    """A weighted least-squares SOIPTD fit to a :class:`HarmonicResponse`."""

    model: SoiptdModel
    std_errors: dict[str, float]  # K, T_prop_s, T_drag_s relative; tau_s in s; nan: fixed
    free: tuple[str, ...]  # parameters fitted (the others fixed)
    chi2_reduced: float  # weighted residual per degree of freedom
    residual_rms: float  # unweighted RMS of the complex log residual
    residual_mag: NDArray[np.float64]  # per harmonic: log |G_model / G_k|
    residual_phase_rad: NDArray[np.float64]  # arg G_model - arg G_k
    # correlations of the free parameters' estimates, (a, b) and (b, a)
    correlation: dict[tuple[str, str], float] = field(default_factory=dict)


@dataclass(frozen=True)
class RefinedLoop:
    """Class model (control, ``J``) and refined model (filters) of one loop."""

    class_model: SoiptdModel | None
    model: SoiptdModel  # refined; an unobserved parameter keeps the class value
    observed: dict[str, bool]
    std_errors: dict[str, float]  # of the fit that observed it (nan where not fitted)
    harmonics: tuple[int, ...]
    w0_rad_s: float
    cycles: int
    chi2_reduced: float
    residual_rms: float
    input: str  # which streams: e.g. "relay grid", "motor outputs"
    output: str
    response: HarmonicResponse = field(repr=False)
    # a parameter reported not observed because its estimate moves with a fixed one: the
    # fixed parameter it follows (module docstring)
    follows: dict[str, str] = field(default_factory=dict)

    def to_mapping(self) -> dict:
        """Plain YAML-ready mapping (the parameters file's provenance of the loop)."""
        cm = self.class_model
        return {
            "model": {k: float(v) for k, v in asdict(self.model).items()},
            "class_model": None if cm is None else {k: float(v) for k, v in asdict(cm).items()},
            "observed": dict(self.observed),
            "follows": dict(self.follows),
            "std_errors": {k: (None if not math.isfinite(v) else float(v))
                           for k, v in self.std_errors.items()},
            "harmonics": list(self.harmonics), "w0_rad_s": float(self.w0_rad_s),
            "frequencies_rad_s": [float(w) for w in self.response.w_rad_s],
            "cycles": int(self.cycles), "chi2_reduced": float(self.chi2_reduced),
            "residual_rms": float(self.residual_rms), "input": self.input,
            "output": self.output,
        }


# ---------------------------------------------------------------------------- harmonics
def cycle_bounds_s(t_switch_s: ArrayLike, config: RefineConfig = RefineConfig()  # noqa: B008
                   ) -> NDArray[np.float64]:
    """Cycle boundaries (``-h -> +h`` switch times, s) of the steady cycles: the first
    ``skip_cycles`` dropped, then the cycles whose period is within ``period_tolerance`` of
    the median (a disturbed cycle splits the run: the longest run of good cycles is kept),
    at most ``max_cycles``; returns the boundary times of that run."""
    t = np.asarray(t_switch_s, dtype=float)
    t = t[config.skip_cycles:]
    if t.size < config.min_cycles + 1:
        raise RefineError(f"too few relay cycles to refine: {max(t.size - 1, 0)} after "
                          f"skipping {config.skip_cycles}, need {config.min_cycles}")
    per = np.diff(t)
    good = np.abs(per / np.median(per) - 1) <= config.period_tolerance
    best, start, run_start = (0, 0), None, 0
    for i, g in enumerate(np.append(good, False)):
        if g and start is None:
            start = i
        elif not g and start is not None:
            if i - start > best[1] - best[0]:
                best = (start, i)
            start = None
    run_start, run_stop = best
    n = min(run_stop - run_start, config.max_cycles)
    if n < config.min_cycles:
        raise RefineError(f"too few steady relay cycles to refine: {n} in a row within "
                          f"{config.period_tolerance:.0%} of the median period, need "
                          f"{config.min_cycles}")
    return t[run_start:run_start + n + 1]


def _phase(t: NDArray, bounds: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """Cycle index and phase (rad, ``[0, 2 pi)``) of the stamps inside ``bounds``."""
    c = np.searchsorted(bounds, t, side="right") - 1
    inside = (c >= 0) & (c < bounds.size - 1)
    c = c[inside]
    theta = 2 * np.pi * (t[inside] - bounds[c]) / (bounds[c + 1] - bounds[c])
    return c, theta, inside


def _zoh_coefficients(t: NDArray, v: NDArray, bounds: NDArray, ks: NDArray) -> NDArray:
    """Per cycle and harmonic, ``(2 / P) int v e^{-j k theta} dt`` of the staircase that holds
    ``v[i]`` from ``t[i]`` to ``t[i+1]`` (exact); shape ``(C, K)``."""
    n_c = bounds.size - 1
    out = np.zeros((n_c, ks.size), dtype=complex)
    for c in range(n_c):
        a, b = bounds[c], bounds[c + 1]
        i0 = max(int(np.searchsorted(t, a, side="right")) - 1, 0)
        i1 = int(np.searchsorted(t, b, side="left"))
        if t.size == 0 or t[i0] > a or i1 > t.size:
            raise RefineError("the held input stream does not cover every cycle")
        edges = np.concatenate([[a], t[i0 + 1:i1], [b]])
        vals = v[i0:i0 + edges.size - 1]
        th = 2 * np.pi * (edges - a) / (b - a)
        e = np.exp(-1j * ks[None, :] * th[:, None])
        seg = (e[:-1] - e[1:]) / (1j * ks[None, :])  # int e^{-jk theta} d theta per step
        out[c] = 2.0 / (2 * np.pi) * (vals[:, None] * seg).sum(axis=0)
    return out


def _sample_fit(t: NDArray, c: NDArray, theta: NDArray, v: NDArray, bounds: NDArray, kb: int,
                use: NDArray | None = None) -> NDArray:
    """Least squares over the cycles ``use`` (bool per cycle): shared harmonics ``1..kb``
    in the cycles' phase plus a drift, continuous and piecewise linear in time with knots at
    the cycle boundaries (hat functions; its only periodic part is a constant, so it cannot
    take a harmonic's place, as a per-cycle ramp would: those add up to a periodic
    sawtooth); returns ``X_k = a_k - j b_k``, shape ``(kb,)``."""
    m = np.ones(c.size, dtype=bool) if use is None else use[c]
    t, c, theta, v = t[m], c[m], theta[m], v[m]
    frac = (t - bounds[c]) / (bounds[c + 1] - bounds[c])
    hats = np.zeros((t.size, bounds.size))
    hats[np.arange(t.size), c] = 1.0 - frac
    hats[np.arange(t.size), c + 1] = frac
    hats = hats[:, np.any(hats != 0, axis=0)]
    k = np.arange(1, kb + 1)
    a = np.hstack([hats, np.cos(np.outer(theta, k)), np.sin(np.outer(theta, k))])
    if a.shape[0] < a.shape[1] + 2:
        raise RefineError(f"too few samples ({a.shape[0]}) for {a.shape[1]} coefficients")
    coef, *_ = np.linalg.lstsq(a, v, rcond=None)
    hc = coef[-2 * kb:]
    return hc[:kb] - 1j * hc[kb:]


def _median_rate(t: NDArray) -> float:
    d = np.diff(t)
    d = d[d > 0]
    return float(1.0 / np.median(d)) if d.size else 0.0


def harmonic_response(t_in_s: ArrayLike, u: ArrayLike, t_out_s: ArrayLike, y: ArrayLike,
                      bounds_s: ArrayLike, *, input_hold: str = "samples",
                      input_delay_s: float = 0.0, output_delay_s: float = 0.0,
                      output_derivative: bool = False,
                      config: RefineConfig = RefineConfig()  # noqa: B008
                      ) -> HarmonicResponse:
    """``G(j k w0) = Y_k / U_k`` over the cycles ``bounds_s`` (module docstring).

    ``input_hold``: ``"zoh"`` (staircase held between stamps) or ``"samples"``;
    ``*_delay_s``: stamp minus the true time of each value (latency, taken out);
    ``output_derivative``: ``y`` is the output's rate (a gyro): ``G = Y / (j k w0 U)``."""
    if input_hold not in ("zoh", "samples"):
        raise ValueError(f"input_hold must be 'zoh' or 'samples', got {input_hold!r}")
    bounds = np.asarray(bounds_s, dtype=float)
    ti = np.asarray(t_in_s, dtype=float) - input_delay_s
    to = np.asarray(t_out_s, dtype=float) - output_delay_s
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    for name, tt, vv in (("input", ti, u), ("output", to, y)):
        if tt.shape != vv.shape or tt.ndim != 1:
            raise RefineError(f"{name} stamps and values must be 1-D of one length")
        if not (np.all(np.isfinite(tt)) and np.all(np.isfinite(vv))):
            raise RefineError(f"{name} series has non-finite entries")
        if np.any(np.diff(tt) < 0):
            raise RefineError(f"{name} stamps are not increasing")
    n_c = bounds.size - 1
    if n_c < config.min_cycles:
        raise RefineError(f"{n_c} cycles, need {config.min_cycles}")
    period = float((bounds[-1] - bounds[0]) / n_c)
    f0 = 1.0 / period
    rate_in = _median_rate(ti[(ti >= bounds[0]) & (ti < bounds[-1])])
    rate_out = _median_rate(to[(to >= bounds[0]) & (to < bounds[-1])])
    rate = min(rate_in, rate_out)
    if rate <= 0:
        raise RefineError("a stream has no samples inside the cycles")
    k_rate = int(math.floor(config.max_fraction_of_rate * rate / f0 + 1e-9))
    kmax = min(config.max_harmonic, k_rate)
    if kmax < 1:
        raise RefineError(f"streams too slow ({rate:.0f} Hz) for the oscillation "
                          f"({f0:.1f} Hz)")
    kb_out = max(kmax, min(config.basis_harmonics, int(0.45 * rate_out / f0)))
    ks = np.arange(1, kmax + 1)
    co, tho, ino = _phase(to, bounds)
    yo = y[ino]

    def out_coef(use):
        return _sample_fit(to[ino], co, tho, yo, bounds, kb_out, use)[:kmax]

    if input_hold == "zoh":
        per_cycle = _zoh_coefficients(ti, u, bounds, ks)

        def in_coef(use):
            return per_cycle[use].mean(axis=0)
    else:
        kb_in = max(kmax, min(config.basis_harmonics, int(0.45 * rate_in / f0)))
        ci, thi, ini = _phase(ti, bounds)
        ui = u[ini]

        def in_coef(use):
            return _sample_fit(ti[ini], ci, thi, ui, bounds, kb_in, use)[:kmax]

    every = np.ones(n_c, dtype=bool)
    uk, yk = in_coef(every), out_coef(every)
    jack = []
    for c in range(n_c):
        use = every.copy()
        use[c] = False
        jack.append(np.log(out_coef(use) / in_coef(use)))
    jack = np.array(jack)
    g = yk / uk
    if output_derivative:
        g = g / (1j * ks * 2 * np.pi * f0)
    keep = np.abs(uk) >= config.min_input_fraction * abs(uk[0])
    keep[0] = True
    lg = np.log(g)
    dev = jack - jack.mean(axis=0)
    dev = dev.real + 1j * np.angle(np.exp(1j * dev.imag))
    var = (n_c - 1) / n_c * np.sum(np.abs(dev.real) ** 2, axis=0)
    var_p = (n_c - 1) / n_c * np.sum(dev.imag ** 2, axis=0)
    floor = config.sigma_floor
    del lg
    return HarmonicResponse(
        w0_rad_s=2 * np.pi * f0, harmonics=tuple(int(k) for k in ks[keep]),
        response=g[keep], sigma_log_mag=np.maximum(np.sqrt(var[keep]), floor),
        sigma_phase_rad=np.maximum(np.sqrt(var_p[keep]), floor),
        input_amplitude=np.abs(uk[keep]), cycles=n_c, rate_hz=(rate_in, rate_out))


# ---------------------------------------------------------------------------- the fit
def _log_model(theta: NDArray, w: NDArray) -> NDArray:
    """``log G(jw)`` for ``theta = (log K, log T1, log T2, tau)`` (phase unwrapped)."""
    k, t1, t2 = np.exp(theta[0]), np.exp(theta[1]), np.exp(theta[2])
    tau = theta[3]
    mag = np.log(k) - np.log(w) - 0.5 * np.log1p((w * t1) ** 2) - 0.5 * np.log1p((w * t2) ** 2)
    ph = -np.pi / 2 - np.arctan(w * t1) - np.arctan(w * t2) - w * tau
    return mag + 1j * ph


def _residual(theta: NDArray, w: NDArray, lg: NDArray, sm: NDArray, sp: NDArray) -> NDArray:
    d = _log_model(theta, w) - lg
    ph = np.angle(np.exp(1j * d.imag))  # measured phase is only known modulo 2 pi
    return np.concatenate([d.real / sm, ph / sp])


def _theta(m: SoiptdModel) -> NDArray:
    return np.array([math.log(abs(m.K)), math.log(m.T_prop_s), math.log(m.T_drag_s), m.tau_s])


def _grid_starts(w, lg, sm, sp, cfg: RefineConfig) -> list[NDArray]:
    """Best ``starts`` points of a grid over (T1 <= T2, tau), ``log K`` in closed form."""
    g = cfg.grid
    t1 = np.geomspace(0.003, 1.0, g)
    t2 = np.geomspace(0.02, 10.0, g)
    tau = np.linspace(0.0, cfg.tau_max_s * 0.5, g + 1)
    a, b, c = (x.ravel() for x in np.meshgrid(np.log(t1), np.log(t2), tau, indexing="ij"))
    th = np.stack([np.zeros_like(a), a, b, c], axis=1)
    mag = (-np.log(w)[None] - 0.5 * np.log1p((w[None] * np.exp(a)[:, None]) ** 2)
           - 0.5 * np.log1p((w[None] * np.exp(b)[:, None]) ** 2))
    ph = (-np.pi / 2 - np.arctan(w[None] * np.exp(a)[:, None])
          - np.arctan(w[None] * np.exp(b)[:, None]) - w[None] * c[:, None])
    wm = 1.0 / sm**2
    logk = ((lg.real[None] - mag) * wm[None]).sum(axis=1) / wm.sum()
    rm = (mag + logk[:, None] - lg.real[None]) / sm[None]
    rp = np.angle(np.exp(1j * (ph - lg.imag[None]))) / sp[None]
    cost = (rm**2).sum(axis=1) + (rp**2).sum(axis=1)
    cost = np.where(a <= b, cost, np.inf)
    best = np.argsort(cost)[:cfg.starts]
    th[:, 0] = logk
    return [th[i] for i in best]


def _tau_limit(w0_rad_s: float, config: RefineConfig) -> float:
    """The delay's upper bound: ``tau_max_s``, and at most a quarter of the oscillation's
    period (90 deg at w0), so that the phase cannot wrap a whole period into the delay."""
    lim = config.tau_max_s
    if w0_rad_s > 0:
        lim = min(lim, 0.5 * math.pi / w0_rad_s)
    return lim


def _keep_high_frequency_gain(start: SoiptdModel, fixed: dict[str, float]) -> SoiptdModel:
    """A start with ``T_drag`` fixed elsewhere keeps its ``K / T_drag`` (what the cycles pin
    when the drag pole lies far below them), not its ``K``: a start 100x off in gain stalls
    the fit on its bounds."""
    if "T_drag_s" in fixed and "K" not in fixed and start.T_drag_s > 0:
        t = float(fixed["T_drag_s"])
        return SoiptdModel(start.K * t / start.T_drag_s, start.T_prop_s, t, start.tau_s)
    return start


def fit_soiptd(resp: HarmonicResponse, start: SoiptdModel | None = None, *,
               fixed: dict[str, float] | None = None,
               config: RefineConfig = RefineConfig()  # noqa: B008
               ) -> SoiptdFit:
    """Weighted least-squares SOIPTD fit (module docstring); ``fixed`` holds parameters at
    the given values (names of :data:`PARAMETERS`)."""
    fixed = dict(fixed or {})
    bad = [k for k in fixed if k not in PARAMETERS]
    if bad:
        raise ValueError(f"unknown parameters {bad}; parameters: {PARAMETERS}")
    w = resp.w_rad_s
    lg = np.log(resp.response)
    sm, sp = resp.sigma_log_mag, resp.sigma_phase_rad
    free = [i for i, k in enumerate(PARAMETERS) if k not in fixed]
    if 2 * w.size < len(free):
        raise RefineError(f"{w.size} harmonic(s) cannot determine {len(free)} parameters")
    starts = _grid_starts(w, lg, sm, sp, config)
    if start is not None:
        starts.append(_theta(_keep_high_frequency_gain(start, fixed)))
    base = starts[0].copy()
    for k, v in fixed.items():
        i = PARAMETERS.index(k)
        base[i] = v if k == "tau_s" else math.log(abs(v))
    lo = np.array([-np.inf, math.log(1e-4), math.log(1e-4), 0.0])[free]
    hi = np.array([np.inf, math.log(100.0), math.log(100.0),
                   _tau_limit(resp.w0_rad_s, config)])[free]

    def full(x):
        th = base.copy()
        th[free] = x
        return th

    def fun(x):
        return _residual(full(x), w, lg, sm, sp)

    best = None
    for s in starts:
        x0 = np.clip(np.asarray(s, dtype=float)[free], lo + 1e-9, hi - 1e-9)
        r = least_squares(fun, x0, bounds=(lo, hi), x_scale="jac", method="trf")
        if best is None or r.cost < best.cost:
            best = r
    assert best is not None
    th = full(best.x)
    res = fun(best.x)
    dof = max(res.size - len(free), 1)
    chi2 = float(np.sum(res**2) / dof)
    jac = best.jac
    try:
        cov = np.linalg.pinv(jac.T @ jac) * max(1.0, chi2)
    except np.linalg.LinAlgError:  # pragma: no cover - pinv does not fail on finite input
        cov = np.diag(np.full(len(free), np.inf))
    model, se, corr = _model_and_errors(th, cov, free)
    d = _log_model(th, w) - lg
    dph = np.angle(np.exp(1j * d.imag))
    return SoiptdFit(model=model, std_errors=se,
                     free=tuple(PARAMETERS[i] for i in free), chi2_reduced=chi2,
                     residual_rms=float(np.sqrt(np.mean(d.real**2 + dph**2))),
                     residual_mag=d.real, residual_phase_rad=dph, correlation=corr)


def _model_and_errors(th: NDArray[np.float64], cov: NDArray[np.float64], free: list[int]
                      ) -> tuple[SoiptdModel, dict[str, float], dict[tuple[str, str], float]]:
    """The model of the fitted ``(log K, log T_a, log T_b, tau)``, T_prop the faster pole;
    the standard errors (nan where fixed) and the named correlations of the free
    parameters from their covariance (the two lags' names exchanged with the poles)."""
    t1, t2 = math.exp(th[1]), math.exp(th[2])
    swapped = t1 > t2
    names = [PARAMETERS[i] for i in free]
    if swapped:
        t1, t2 = t2, t1
        ex = {"T_prop_s": "T_drag_s", "T_drag_s": "T_prop_s"}
        names = [ex.get(n, n) for n in names]
    model = SoiptdModel(K=math.exp(th[0]), T_prop_s=t1, T_drag_s=t2, tau_s=float(th[3]))
    d = np.sqrt(np.maximum(np.diag(cov), 0.0))
    se = {k: math.nan for k in PARAMETERS}
    for j, n in enumerate(names):
        se[n] = float(d[j])
    corr: dict[tuple[str, str], float] = {}
    for a in range(len(names)):
        for b in range(len(names)):
            if a != b and 0 < d[a] < np.inf and 0 < d[b] < np.inf and np.isfinite(cov[a, b]):
                corr[(names[a], names[b])] = float(np.clip(cov[a, b] / (d[a] * d[b]), -1, 1))
    return model, se, corr


# ---------------------------------------------------------------------------- time domain
@dataclass(frozen=True)
class _Series:
    """Input on the simulation grid, output samples inside the cycles, the nuisance knots."""

    dt: float
    t0: float
    u: NDArray  # input per grid step (held over [t0 + k dt, t0 + (k+1) dt))
    t_out: NDArray
    y: NDArray
    knots: NDArray  # disturbance knots (cycle boundaries), s
    cycle: NDArray  # cycle index of each output sample
    period_s: float  # mean period of the cycles


def _grid_input(t_in: NDArray, u: NDArray, hold: str, t0: float, n: int, dt: float) -> NDArray:
    """The input on the grid ``t0 + k dt``: the staircase's value at the step's middle
    (``zoh``), or the samples linearly interpolated there (``samples``)."""
    tm = t0 + (np.arange(n) + 0.5) * dt
    if hold == "zoh":
        i = np.clip(np.searchsorted(t_in, tm, side="right") - 1, 0, t_in.size - 1)
        return u[i]
    return np.interp(tm, t_in, u)


def _simulate_columns(theta: NDArray, s: _Series) -> tuple[NDArray, NDArray]:
    """Model output at the output stamps for the input (``(m,)``) and the nuisance columns
    ``(m, q)``: free response (modes 1, e^{-t/T1}, e^{-t/T2}) and the response to each hat
    of a continuous piecewise-linear input disturbance with knots at the cycle bounds."""
    from scipy.signal import lfilter, ss2tf

    from dynest.identification.processes import DiscreteBatch, SoiptdBatch

    k, t1, t2, tau = math.exp(theta[0]), math.exp(theta[1]), math.exp(theta[2]), theta[3]
    d = DiscreteBatch(SoiptdBatch.of(k, t1, t2, max(tau, 0.0)), s.dt)
    c = d.c[0][None, :]
    num_now, den = ss2tf(d.phi[0], d.b_now[0][:, None], c, np.zeros((1, 1)))
    num_prev, _ = ss2tf(d.phi[0], d.b_prev[0][:, None], c, np.zeros((1, 1)))
    b = np.concatenate([num_now[0], [0.0]]) + np.concatenate([[0.0], num_prev[0]])
    b = np.concatenate([np.zeros(int(d.n_delay[0])), b])
    n = s.u.size
    tg = s.t0 + np.arange(n) * s.dt
    kn = s.knots
    hats = np.zeros((n, kn.size))
    for j in range(kn.size):
        left = kn[j - 1] if j > 0 else kn[0] - (kn[1] - kn[0])
        right = kn[j + 1] if j + 1 < kn.size else kn[-1] + (kn[-1] - kn[-2])
        tm = tg + 0.5 * s.dt
        hats[:, j] = np.interp(tm, [left, kn[j], right], [0.0, 1.0, 0.0], left=0.0, right=0.0)
    hats[tg + 0.5 * s.dt < kn[0], 0] = 1.0  # the disturbance before the first knot: held
    cols = lfilter(b, np.atleast_1d(den), np.column_stack([s.u, hats]), axis=0)
    # y[k] is the output at the start of step k
    at = (s.t_out - s.t0) / s.dt
    i = np.clip(np.floor(at).astype(int), 0, n - 2)
    f = (at - i)[:, None]
    sim = cols[i] * (1 - f) + cols[i + 1] * f
    tt = s.t_out - s.t_out[0]
    free = np.column_stack([np.ones_like(tt), np.exp(-tt / t1), np.exp(-tt / t2)])
    return sim[:, 0], np.hstack([free, sim[:, 1:]])


def _projected_residual(theta: NDArray, s: _Series) -> NDArray:
    forced, nuis = _simulate_columns(theta, s)
    r = s.y - forced
    coef, *_ = np.linalg.lstsq(nuis, r, rcond=None)
    return r - nuis @ coef


def _correlation_factor(r: NDArray) -> float:
    """``1 + 2 sum rho_k`` over the residual's positive autocorrelations (lags until the
    first non-positive one): how many samples count as one independent one."""
    r = r - r.mean()
    v = float(r @ r)
    if v <= 0:
        return 1.0
    f = 1.0
    for lag in range(1, min(r.size // 4, 200)):
        rho = float(r[:-lag] @ r[lag:]) / v
        if rho <= 0:
            break
        f += 2 * rho
    return f


def _time_series(t_in, u, t_out, y, bounds, hold: str, dt: float, pre_s: float,
                 per_knot: int = 1) -> _Series:
    t0 = max(bounds[0] - pre_s, float(t_in[0]))
    n = int(math.ceil((bounds[-1] - t0) / dt)) + 2
    ug = _grid_input(t_in, u, hold, t0, n, dt)
    m = (t_out >= bounds[0]) & (t_out <= bounds[-1])
    cyc = np.clip(np.searchsorted(bounds, t_out[m], side="right") - 1, 0, bounds.size - 2)
    knots = bounds[::per_knot]
    if knots[-1] != bounds[-1]:
        knots = np.append(knots, bounds[-1])
    return _Series(dt=dt, t0=t0, u=ug, t_out=t_out[m], y=y[m], knots=knots, cycle=cyc,
                   period_s=float((bounds[-1] - bounds[0]) / (bounds.size - 1)))


def fit_time_domain(series: _Series, starts: list[SoiptdModel], *,
                    fixed: dict[str, float] | None = None,
                    config: RefineConfig = RefineConfig()  # noqa: B008
                    ) -> tuple[SoiptdModel, dict[str, float], float, float,
                               dict[tuple[str, str], float]]:
    """Output-error fit: the SOIPTD driven by the recorded input, plus an unknown initial
    state and a piecewise-linear input disturbance (knots at the cycle bounds; a gust's
    moment or force), matched to the output samples (variable projection: the nuisance is
    linear). Returns the model, standard errors (``cov = (J'J)^-1 s^2``, ``s^2`` the residual
    variance times its correlation factor), the residual RMS, the correlation factor and the
    free parameters' correlations (:attr:`SoiptdFit.correlation`)."""
    fixed = dict(fixed or {})
    free = [i for i, k in enumerate(PARAMETERS) if k not in fixed]
    starts = [_keep_high_frequency_gain(st, fixed) for st in starts]
    lk = math.log(abs(starts[0].K))
    w0 = 2 * math.pi / series.period_s
    lo = np.array([lk - 3.0, math.log(1e-4), math.log(1e-4), 0.0])[free]
    hi = np.array([lk + 3.0, math.log(100.0), math.log(100.0), _tau_limit(w0, config)])[free]
    base = _theta(starts[0])
    for k, v in fixed.items():
        base[PARAMETERS.index(k)] = v if k == "tau_s" else math.log(abs(v))

    def full(x):
        th = base.copy()
        th[free] = x
        return th

    def fun(x):
        return _projected_residual(full(x), series)

    best = None
    for st in starts:
        x0 = np.clip(_theta(st)[free], lo + 1e-9, hi - 1e-9)
        r = least_squares(fun, x0, bounds=(lo, hi), method="trf", diff_step=1e-5,
                          max_nfev=config.max_nfev)
        if best is None or r.cost < best.cost:
            best = r
    assert best is not None
    th = full(best.x)
    res = fun(best.x)
    nuisance = 3 + series.knots.size
    dof = max(res.size - len(free) - nuisance, 1)
    factor = _correlation_factor(res)
    s2 = float(res @ res) / dof * factor
    cov = np.linalg.pinv(best.jac.T @ best.jac) * s2
    model, se, corr = _model_and_errors(th, cov, free)
    return model, se, float(np.sqrt(np.mean(res**2))), factor, corr


#: a time constant this close to the fit's bounds (1e-4 .. 100 s) is where the data left
#: it, not a measurement (its standard error there is meaningless)
_BOUND_MARGIN = 2.0


def _observed(se: dict[str, float], cfg: RefineConfig,
              model: SoiptdModel | None = None, fixed=()) -> dict[str, bool]:
    out = {}
    for k, v in se.items():
        lim = cfg.max_tau_se_s if k == "tau_s" else cfg.max_rel_se
        out[k] = bool(math.isfinite(v) and v <= lim)
    if model is not None:
        for k in ("T_prop_s", "T_drag_s"):
            t = getattr(model, k)
            if k not in fixed and not 1e-4 * _BOUND_MARGIN < t < 100.0 / _BOUND_MARGIN:
                out[k] = False
                if k == "T_drag_s":  # K moves with T_drag there: only K / T_drag is seen
                    out["K"] = False
    return out


def refine_series(t_in_s: ArrayLike, u: ArrayLike, t_out_s: ArrayLike, y: ArrayLike,
                  bounds_s: ArrayLike, class_model: SoiptdModel | None = None, *,
                  input_hold: str = "samples", input_delay_s: float = 0.0,
                  output_delay_s: float = 0.0, output_derivative: bool = False,
                  input_name: str = "input", output_name: str = "output",
                  priors: dict[str, float] | None = None,
                  config: RefineConfig = RefineConfig()  # noqa: B008
                  ) -> RefinedLoop:
    """The refined model from raw input and output series over the cycles ``bounds_s``
    (:func:`harmonic_response`, :func:`fit_soiptd`; an unobserved parameter is fixed at its
    prior and the rest refitted, module docstring). ``class_model``: the identified class
    model (the start, and the prior of every parameter), with ``K > 0`` (the relay's
    positive-gain convention). ``priors``: values for parameters the cycles may not pin where
    there is no class model (e.g. the drag time constant behind a closed rate loop, whose
    relay identifies no open-loop class); a parameter with neither is reported unobserved at
    its fitted value."""
    resp = harmonic_response(t_in_s, u, t_out_s, y, bounds_s, input_hold=input_hold,
                             input_delay_s=input_delay_s, output_delay_s=output_delay_s,
                             output_derivative=output_derivative, config=config)
    if output_derivative or not config.time_domain:  # harmonic stage only
        series = None
    else:
        bounds = np.asarray(bounds_s, dtype=float)
        series = _time_series(np.asarray(t_in_s, float) - input_delay_s, np.asarray(u, float),
                              np.asarray(t_out_s, float) - output_delay_s,
                              np.asarray(y, float), bounds, input_hold, config.sim_dt_s,
                              config.pre_s, config.cycles_per_knot)
    return refine_response(resp, class_model, series=series, input_name=input_name,
                           output_name=output_name, priors=priors, config=config)


def refine_response(resp: HarmonicResponse, class_model: SoiptdModel | None = None, *,
                    series: _Series | None = None, fixed: dict[str, float] | None = None,
                    input_name: str = "input", output_name: str = "output",
                    priors: dict[str, float] | None = None,
                    config: RefineConfig = RefineConfig()  # noqa: B008
                    ) -> RefinedLoop:
    """The refined model from a measured response (:func:`refine_series`' fit): the
    harmonic fit, then (``series`` given) the time-domain one; ``fixed`` parameters are held
    from the start (reported not observed), the others as :func:`refine_series` says."""
    fixed0 = dict(fixed or {})
    bad = [k for k in fixed0 if k not in PARAMETERS]
    if bad:
        raise ValueError(f"unknown parameters {bad}; parameters: {PARAMETERS}")
    fd = fit_soiptd(resp, class_model, fixed=fixed0, config=config)
    starts = [fd.model] + ([class_model] if class_model is not None else [])
    prior = ({k: float(getattr(class_model, k)) for k in PARAMETERS}
             if class_model is not None else {})
    for k, v in (priors or {}).items():
        if k not in PARAMETERS or not (math.isfinite(v) and (v >= 0 if k == "tau_s" else v > 0)):
            raise ValueError(f"prior {k}={v!r}: not a parameter {PARAMETERS} or not positive")
        prior.setdefault(k, float(v))

    def fit(fixed):
        if series is None:
            f = fit_soiptd(resp, class_model, fixed=fixed, config=config)
            return f.model, f.std_errors, f.residual_rms, f.correlation
        m, se_, rms, _, corr_ = fit_time_domain(series, starts, fixed=fixed, config=config)
        return m, se_, rms, corr_

    fixed: dict[str, float] = dict(fixed0)
    model, se, rms, corr0 = fit(fixed)
    se0 = dict(se)
    observed = _observed(se, config, model, fixed)
    for k in fixed:
        observed[k] = False
    while True:
        # fix the worst-determined free parameter that has a prior, refit the rest
        open_ = [k for k in PARAMETERS if k not in fixed and not observed[k] and k in prior]
        if not open_:
            break
        worst = max(open_, key=lambda k: se[k] / (config.max_tau_se_s if k == "tau_s"
                                                  else config.max_rel_se))
        fixed[worst] = prior[worst]
        if len(fixed) == len(PARAMETERS):
            model = SoiptdModel(**fixed)
            break
        model, se_new, rms, _ = fit(fixed)
        now = _observed(se_new, config, model, fixed)
        for k in PARAMETERS:
            if k in fixed:
                observed[k] = False
            else:
                observed[k], se[k] = now[k], se_new[k]
    # a refit's standard errors hold the fixed values as known: what moved with one of them
    # in the first fit now follows it (module docstring)
    follows: dict[str, str] = {}
    for k in PARAMETERS:
        if k in fixed or not observed[k]:
            continue
        lim = config.max_tau_se_s if k == "tau_s" else config.max_rel_se
        for j in fixed:
            if j in fixed0 or not (se0[j] > 0 and math.isfinite(se0[j])):
                continue
            # the first fit's regression of k on j: k's shift for a prior off by
            # prior_error (log units; tau: prior_error_tau_s)
            slope = corr0.get((k, j), 0.0) * se0[k] / se0[j]
            shift = abs(slope) * (config.prior_error_tau_s if j == "tau_s"
                                  else config.prior_error)
            if shift > lim:
                observed[k] = False
                follows[k] = j
                break
    return RefinedLoop(class_model=class_model, model=model, observed=observed,
                       std_errors=se, harmonics=resp.harmonics, w0_rad_s=resp.w0_rad_s,
                       cycles=resp.cycles, chi2_reduced=fd.chi2_reduced,
                       residual_rms=rms, input=input_name, output=output_name,
                       response=resp, follows=follows)


# ---------------------------------------------------------------------------- records
_AXIS = {"roll": 2, "pitch": 3, "altitude": 1}  # command_series column of the loop


def refine_loop(record, class_model: SoiptdModel | None = None, *, source: str = "auto",
                command_delay_s: float = 0.0, window_only: bool = True,
                priors: dict[str, float] | None = None,
                fixed: dict[str, float] | None = None, probe: bool = True,
                config: RefineConfig = RefineConfig()  # noqa: B008
                ) -> RefinedLoop:
    """The refined model of one :class:`~dynest.identification.experiment.ExperimentRecord`.

    ``source`` picks the input: ``"relay"`` the relay output as applied, on the relay grid
    (actuator-override path: the relay drives the mixer command itself; x / y: the tilt
    setpoint); ``"command"`` the unmixed motor outputs of the axis (``command_series``; a
    stock autopilot, where the relay drives a body-rate or thrust setpoint), point samples
    at their stamps (``command_delay_s``: their latency); ``"auto"``: ``"relay"`` for the
    actuator and attitude injections, ``"command"`` otherwise. The output is the recorded
    output series (angle, height, position minus the reference) at its own stamps. The
    cycles are the relay's steady cycles from the record's identification window
    (:func:`cycle_bounds_s`; ``window_only=False``: every cycle of the excitation, the
    start-up skipped). ``priors``: as :func:`refine_series`; ``fixed``: as
    :func:`refine_response`. ``probe`` (source ``"command"``): where the record has a probe
    segment (``probe_switches_s``, another beta: :mod:`~dynest.identification.experiment`)
    with enough cycles, its response joins the classified segment's (two oscillation
    frequencies; the harmonic stage only). The model is in the relay's positive-gain
    convention (``K > 0``; multiply by ``record.loop_sign`` for the loop's)."""
    if source == "auto":
        source = "relay" if record.injection in ("actuator", "attitude") else "command"
    if source not in ("relay", "command"):
        raise ValueError(f"source must be 'auto', 'relay' or 'command', got {source!r}")
    sign = np.asarray(record.sign)
    k0 = int(record.window_start) if window_only else 0
    ups = np.nonzero((sign[k0:-1] < 0) & (sign[k0 + 1:] > 0))[0] + k0 + 1
    t_grid0 = record.t_start_us * 1e-6
    bounds = cycle_bounds_s(t_grid0 + ups * record.dt_s, config)
    out = np.asarray(record.output_series, dtype=float)
    if out.shape[0] < 4:
        raise RefineError("the record has no output series")
    t_out, y = out[:, 0] * 1e-6, out[:, 1]
    if source == "relay":
        t_in = t_grid0 + np.arange(record.u.size) * record.dt_s
        return refine_series(t_in, record.u, t_out, y, bounds, class_model,
                             input_hold="zoh", input_name="relay output (grid)",
                             output_name="output series", priors=priors, config=config)
    if record.loop not in _AXIS:
        raise RefineError(f"no motor-output axis for loop {record.loop!r}")
    cmd = np.asarray(record.command_series, dtype=float)
    if cmd.shape[0] < 4:
        raise RefineError("the record has no motor-output (command) series")
    # applied = trim + loop_sign u: the positive-gain input is loop_sign (command - trim)
    u = record.loop_sign * cmd[:, _AXIS[record.loop]]
    t_in = cmd[:, 0] * 1e-6
    probe_bounds = probe_cycle_bounds_s(record, config) if probe else None
    if probe_bounds is None:
        if fixed:
            resp = harmonic_response(t_in, u, t_out, y, bounds, input_hold="samples",
                                     input_delay_s=command_delay_s, config=config)
            return refine_response(resp, class_model, fixed=fixed, priors=priors,
                                   input_name="motor outputs (unmixed)",
                                   output_name="output series", config=config)
        return refine_series(t_in, u, t_out, y, bounds, class_model,
                             input_hold="samples", input_delay_s=command_delay_s,
                             input_name="motor outputs (unmixed)", output_name="output series",
                             priors=priors, config=config)
    parts = [harmonic_response(t_in, u, t_out, y, b, input_hold="samples",
                               input_delay_s=command_delay_s, config=config)
             for b in (bounds, probe_bounds)]
    return refine_response(combine_responses(parts), class_model, fixed=fixed, priors=priors,
                           input_name="motor outputs (unmixed), two relay segments",
                           output_name="output series", config=config)


def probe_cycle_bounds_s(record, config: RefineConfig = RefineConfig()  # noqa: B008
                         ) -> NDArray[np.float64] | None:
    """The steady cycles of a record's probe segment (:func:`cycle_bounds_s` with the
    probe's start-up skipped, ``ExperimentConfig.probe_skip_cycles`` of the record's
    experiment being at least ``config.skip_cycles``), or None where it has too few."""
    sw = np.asarray(getattr(record, "probe_switches_s", ()), dtype=float)
    if sw.size < config.skip_cycles + config.min_cycles + 1:
        return None
    try:
        return cycle_bounds_s(sw, config)
    except RefineError:
        return None
