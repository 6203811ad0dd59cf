"""Training data: simulated MRFT cycles of random processes of a box, labelled by ``J``.

Numpy only (no torch). For one key-process set:

1. processes: half uniform over the box, half near a random key process (each time constant
   times ``exp(N(0, near_key_spread))`` and a common log-uniform time scale, clipped to the
   box), all unit gain;
2. labels: the optimal PD of every process and ``J`` to every key process
   (:func:`~dynest.identification.keyset.cross_cost`): the class of a process is its nearest
   key by ``J``, and the whole ``J`` row is kept for soft targets and the J-accuracy;
3. cycles: the batched MRFT (:func:`~dynest.identification.relay.simulate_mrft`) on each
   process, scaled to a describing-function amplitude of 1 (the loop is linear and the
   features amplitude-normalised, so the drawn ``K`` and ``h`` only set units), with a
   constant input bias ``|b| <= bias_max h`` (two-sided; the relay's bias compensation on),
   white measurement noise (two-sided, ``2 sigma`` up to ``noise_max`` of the amplitude),
   optionally a gust (``gust_max``: a first-order random input disturbance), the
   relay's peak band at ``peak_band`` of the amplitude, a sample-rate error (the loop
   runs at ``dt (1 + jitter)`` while the features are computed with the nominal ``dt``), and
   an output stream slower than the relay's grid: the output is measured at a rate of the
   ``output_rate_hz`` range (``rate_groups`` rates, geometric) and held onto the grid as the
   product's fixed-rate relay holds it (:func:`~dynest.identification.relay.simulate_mrft`,
   ``output_rate_hz``; ArduPilot streams the attitude at 200-250 Hz, position sources come
   at 10-120 Hz). A
   run whose steady period is off the ideal MRFT period by more than ``period_check`` (the
   relay locked onto a noise-driven chatter cycle) is dropped, never labelled;
4. features: :func:`~dynest.identification.cycles.detect_steady_cycle` and
   ``cycles_per_run`` successive steady cycles, each through
   :func:`~dynest.identification.cycles.network_input` (the run-time path exactly).

Processes are split into training and held-out sets (by process, never by cycle).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from dynest.identification.cycles import (
    CycleConfig,
    CycleError,
    SteadyCycle,
    detect_steady_cycle,
    network_input,
    up_switches,
)
from dynest.identification.keyset import (
    AltitudeBox,
    FoiptdBox,
    KeySet,
    LateralBox,
    RateBox,
    SoiptdBox,
    cross_cost,
    sorted_optimal_pd,
)
from dynest.identification.processes import FoiptdBatch, RateLoopBatch, SoiptdBatch, mrft_point
from dynest.identification.relay import MrftConfig, simulate_mrft
from dynest.identification.tuning import TuningConfig

__all__ = ["DataConfig", "CycleSet", "default_features", "draw_processes", "generate"]


def default_features() -> CycleConfig:
    """The classifier's input: 2 x 200 samples over one steady cycle; tolerances that noise
    of 10 % of the amplitude still passes."""
    return CycleConfig(steady_cycles=2, period_tolerance=0.08, amplitude_tolerance=0.15,
                       skip_cycles=4, length=200, per_cycle=True)


@dataclass(frozen=True)
class DataConfig:
    """Data generation; every range is drawn uniformly unless said otherwise."""

    processes: int = 8000  # per box, training + held out
    holdout_fraction: float = 0.2
    near_key_fraction: float = 0.5
    near_key_spread: float = 0.25  # log-normal sigma per time constant around a key
    gain_range: tuple[float, float] = (10.0, 500.0)  # log-uniform
    h_range: tuple[float, float] = (0.04, 0.1)
    bias_max: float = 0.5  # |input bias| <= bias_max * h
    # 2 sigma of the output noise, fraction of the amplitude. 0.10 (the original's) is not
    # reachable: see `peak_band`; at 0.04 the shape information survives (held-out metrics)
    noise_max: float = 0.02
    # the relay's peak_noise_band as a fraction of the oscillation amplitude. Without it the
    # MRFT under output noise locks onto a hold-off-driven chatter cycle (period ~ 2 holdoff):
    # 78 % of runs at 2 % noise; 0.2 keeps all runs at the MRFT period up to sigma = 2 %
    peak_band: float = 0.1
    # drop runs whose period is off the ideal MRFT's by more. The sampled relay's own lag
    # (one sample, peak confirmation, peak band) lengthens the fastest box processes' period
    # (T_prop 3 ms, tau 0.5 ms: 19 ms ideal) by up to ~1.4x at 1 kHz: those runs are what
    # the product records and stay in; a chatter cycle (~2 hold-offs) of a slow one does not
    period_check: float = 0.5
    dt_s: float = 0.001  # nominal sample time of the relay loop
    jitter: float = 0.02  # true sample time within dt (1 +/- jitter)
    jitter_groups: int = 4
    # output stream rate (Hz): ``rate_groups`` rates spaced geometrically over the range
    # (the top one the grid rate itself), each run measured at one, with a random phase
    output_rate_hz: tuple[float, float] = (100.0, 1000.0)
    rate_groups: int = 6
    # a gust: a low-pass (first-order) random input disturbance, its std uniform in
    # [0, gust_max] h per process, its time constant log-uniform over gust_periods MRFT
    # periods (0: none, the other boxes' default; drawn only when > 0, so their data keep
    # their seeds' numbers)
    gust_max: float = 0.0
    gust_periods: tuple[float, float] = (1.0, 8.0)
    cycles_per_run: int = 3  # steady cycles taken from each simulated run
    chunk: int = 500  # processes simulated together
    seed: int = 0
    features: CycleConfig = field(default_factory=default_features)
    # beta replaced by the key set's. Bias compensation on: an uncompensated duty cycle of
    # up to +/-0.5 h changes the cycle shape far more than the classes do
    # Hold-off 10 ms, peak confirmation 3 samples (flight code: 20 ms, 5): a 20 ms hold-off
    # bounds the period at ~40 ms and 5 samples at 1 kHz are ~90 deg of a 20 ms cycle, so the
    # fast propulsion of small quads (MRFT periods 20-50 ms) would not oscillate at the MRFT
    # phase; noise chatter is held off by the peak band (``peak_band``) instead
    relay: MrftConfig = field(default_factory=lambda: MrftConfig(
        bias_compensation=True, holdoff_s=0.01, peak_confirm_samples=3))

    def __post_init__(self) -> None:
        if self.processes < 2 or not 0 < self.holdout_fraction < 1:
            raise ValueError("processes >= 2 and 0 < holdout_fraction < 1 required")
        if not (0 <= self.bias_max < 1 and 0 <= self.noise_max < 1 and 0 <= self.jitter < 0.5):
            raise ValueError("bias_max, noise_max in [0, 1), jitter in [0, 0.5) required")
        if not (0 <= self.gust_max < 1 and 0 < self.gust_periods[0] <= self.gust_periods[1]):
            raise ValueError("gust_max in [0, 1) and 0 < gust_periods[0] <= gust_periods[1] "
                             "required")
        lo, hi = self.output_rate_hz
        if not (0 < lo <= hi <= 1.0 / self.dt_s * (1 + 1e-9)) or self.rate_groups < 1:
            raise ValueError("need 0 < output_rate_hz[0] <= output_rate_hz[1] <= 1 / dt_s and "
                             "rate_groups >= 1")

    def output_rates(self) -> NDArray[np.float64]:
        """The output stream rates of the training runs (Hz), fastest last."""
        lo, hi = self.output_rate_hz
        return np.geomspace(lo, hi, self.rate_groups) if self.rate_groups > 1 else np.array([hi])


@dataclass(frozen=True)
class CycleSet:
    """Features ``x (M, 2, L)`` of ``M`` cycles from ``N`` processes, with ``J (N, K)``."""

    x: NDArray[np.float32]
    process: NDArray[np.int64]  # which process each cycle came from
    period_s: NDArray[np.float64]  # measured period of each cycle (nominal sample time)
    output_rate_hz: NDArray[np.float64]  # the output stream rate of each cycle's run
    j: NDArray[np.float64]  # J of every process to every key
    holdout: NDArray[np.bool_]  # per process
    processes: SoiptdBatch | FoiptdBatch | RateLoopBatch  # unit gain
    gain: NDArray[np.float64]  # per process
    failed: int  # runs that gave no steady cycle (dropped)
    seconds: float

    @property
    def label(self) -> NDArray[np.int64]:
        """Nearest key by ``J``, per cycle."""
        return np.argmin(self.j, axis=1)[self.process]

    def split(self, holdout: bool) -> NDArray[np.int64]:
        """Indices of the training (``False``) or held-out (``True``) cycles."""
        return np.nonzero(self.holdout[self.process] == holdout)[0]


def draw_processes(keys: KeySet, n: int, rng: np.random.Generator, cfg: DataConfig):
    """``n`` unit-gain processes of the key set's box, half uniform, half near keys."""
    box = keys.box
    n_near = int(round(cfg.near_key_fraction * n))
    uniform = box.sample(n - n_near, rng)
    pick = rng.integers(0, len(keys), n_near)
    scale = np.exp(rng.uniform(-math.log(3.0), math.log(3.0), n_near))
    kp = keys.processes.take(pick)

    def jiggle(t: NDArray, bounds: tuple[float, float]) -> NDArray:
        return np.clip(t * scale * np.exp(rng.normal(0.0, cfg.near_key_spread, n_near)),
                       *bounds)

    # lateral: SOIPTD-shaped, T1 = T_i, T2 = T; altitude: the SOIPTD over its own box
    if isinstance(box, SoiptdBox | LateralBox | AltitudeBox):
        t1, t2 = jiggle(kp.T1, box.T1_s), jiggle(kp.T2, box.T2_s)
        near = SoiptdBatch.of(1.0, np.minimum(t1, t2), np.maximum(t1, t2),
                              jiggle(kp.tau, box.tau_s))
        return SoiptdBatch(*(np.concatenate([getattr(uniform, a), getattr(near, a)])
                             for a in ("K", "T1", "T2", "tau")))
    if isinstance(box, RateBox):  # wn is a rate (1 / time): the scale divides it
        w = np.clip(kp.wn / scale * np.exp(rng.normal(0.0, cfg.near_key_spread, n_near)),
                    *box.wn_rad_s)
        z = np.clip(kp.zeta * np.exp(rng.normal(0.0, cfg.near_key_spread, n_near)), *box.zeta)
        near = RateLoopBatch.of(1.0, w, z, jiggle(kp.tau, box.tau_s))
        return RateLoopBatch(*(np.concatenate([getattr(uniform, a), getattr(near, a)])
                               for a in ("K", "wn", "zeta", "tau")))
    assert isinstance(box, FoiptdBox)
    near = FoiptdBatch.of(1.0, jiggle(kp.T, box.T_s), jiggle(kp.tau, box.tau_s))
    return FoiptdBatch(*(np.concatenate([getattr(uniform, a), getattr(near, a)])
                         for a in ("K", "T", "tau")))


def _with_gain(p, gain: NDArray):
    if isinstance(p, SoiptdBatch):
        return SoiptdBatch.of(gain, p.T1, p.T2, p.tau)
    if isinstance(p, RateLoopBatch):
        return RateLoopBatch.of(gain, p.wn, p.zeta, p.tau)
    return FoiptdBatch.of(gain, p.T, p.tau)


def steady_cycles(y: NDArray, sign: NDArray, dt_s: float, cfg: CycleConfig, count: int
                  ) -> list[SteadyCycle]:
    """The first steady cycle and up to ``count - 1`` complete cycles after it."""
    first = detect_steady_cycle(y, sign, dt_s, cfg)
    up = up_switches(sign)
    k0 = int(np.searchsorted(up, first.start))
    out = [first]
    for k in range(k0 + 1, min(k0 + count, len(up) - 1)):
        a, b = int(up[k]), int(up[k + 1])
        seg = y[a:b]
        out.append(SteadyCycle(
            start=a, stop=b, period_s=(b - a) * dt_s, amplitude=float(0.5 * np.ptp(seg)),
            centre=float(0.5 * (seg.max() + seg.min())), cycles_to_steady=k + 1,
            seconds_to_steady=b * dt_s, periods_s=first.periods_s, amplitudes=first.amplitudes))
    return out


def generate(keys: KeySet, cfg: DataConfig = DataConfig(),  # noqa: B008
             tuning: TuningConfig | None = None,
             progress: Callable[[str], None] | None = None) -> CycleSet:
    """Simulated, labelled MRFT cycles for the key set ``keys`` (deterministic for a seed)."""
    say = progress or (lambda _msg: None)
    t0 = time.perf_counter()
    rng = np.random.default_rng(cfg.seed)
    tuning = tuning or TuningConfig(beta_distinguishing=keys.beta)
    procs = draw_processes(keys, cfg.processes, rng, cfg)
    n = len(procs)
    pd = sorted_optimal_pd(procs, tuning)
    j = cross_cost(procs, pd, keys.processes, keys.pd, tuning)
    say(f"[{keys.kind}] {n} processes labelled by J ({time.perf_counter() - t0:.1f} s)")

    gain = np.exp(rng.uniform(*np.log(cfg.gain_range), n))
    h = rng.uniform(*cfg.h_range, n)
    bias = rng.uniform(-cfg.bias_max, cfg.bias_max, n) * h
    noise_frac = rng.uniform(0.0, cfg.noise_max, n) / 2.0  # sigma
    n_jit = max(cfg.jitter_groups, 1)
    rates = cfg.output_rates()
    group = rng.integers(0, n_jit * rates.size, n)  # (jitter, output rate) pairs
    jit = rng.uniform(-cfg.jitter, cfg.jitter, n_jit)
    phase = rng.uniform(0.0, 1.0, n_jit * rates.size)  # output samples vs the grid
    relay = MrftConfig(**{**_fields(cfg.relay), "beta": keys.beta, "h": 1.0,
                          "peak_noise_band": cfg.peak_band})
    w0, mag = mrft_point(procs, keys.beta)
    period = 2 * np.pi / w0
    # the loop is linear and the features are amplitude-normalised, so (K, h) only set the
    # scale: simulate at unit relay amplitude with the gain that gives a describing-function
    # amplitude of 1, which makes the relay's peak band and the noise fractions of it
    phys_h = _with_gain(procs, np.pi / (4.0 * mag))
    gusty = cfg.gust_max > 0
    if gusty:
        gust_std = rng.uniform(0.0, cfg.gust_max, n)  # fraction of h (h = 1 here)
        gust_tc = period * np.exp(rng.uniform(*np.log(cfg.gust_periods), n))
    a_df = np.ones(n)
    need = cfg.features.skip_cycles + cfg.features.steady_cycles + cfg.cycles_per_run + 4
    order = np.lexsort((period, group))
    xs: list[NDArray] = []
    owner: list[int] = []
    periods: list[float] = []
    run_rates: list[float] = []
    failed = 0
    done = 0
    for g in np.unique(group):
        members = order[group[order] == g]
        dt_true = cfg.dt_s * (1.0 + jit[g % n_jit])
        rate = float(rates[g // n_jit])
        held = rate * cfg.dt_s < 1.0 - 1e-9
        for s in range(0, members.size, cfg.chunk):
            idx = members[s:s + cfg.chunk]
            # a held output lengthens the period (up to ~2 output samples of extra lag)
            cycle_s = 1.3 * period[idx].max() + (4.0 / rate if held else 0.0)
            n_samples = int(math.ceil(need * cycle_s / dt_true))
            gust = (_gusts(gust_std[idx], gust_tc[idx], dt_true, n_samples, rng) if gusty
                    else None)
            trace = simulate_mrft(phys_h.take(idx), relay, dt_true, n_samples,
                                  input_bias=bias[idx] / h[idx],
                                  noise_std=noise_frac[idx] * a_df[idx], rng=rng,
                                  output_rate_hz=rate if held else None,
                                  output_phase=float(phase[g]), input_disturbance=gust)
            for row, p in enumerate(idx):
                try:
                    cyc = steady_cycles(trace.y[row], trace.sign[row], cfg.dt_s, cfg.features,
                                        cfg.cycles_per_run)
                    ratio = cyc[0].period_s * (1.0 + jit[g % n_jit]) / period[p]
                    if abs(ratio - 1.0) > cfg.period_check:
                        raise CycleError(f"period {ratio:.2f} x the MRFT's (relay chatter)")
                    feats = [network_input(trace.y[row], trace.u[row], cfg.dt_s, c, 1.0,
                                           cfg.features) for c in cyc]
                except CycleError:
                    failed += 1
                    continue
                xs.extend(feats)
                owner.extend([int(p)] * len(feats))
                periods.extend(c.period_s for c in cyc)
                run_rates.extend([rate] * len(feats))
            done += idx.size
            say(f"[{keys.kind}] simulated {done}/{n} runs, {len(xs)} cycles, {failed} failed "
                f"({time.perf_counter() - t0:.1f} s)")
    holdout = np.zeros(n, dtype=bool)
    holdout[rng.permutation(n)[: int(round(cfg.holdout_fraction * n))]] = True
    return CycleSet(x=np.asarray(xs, dtype=np.float32), process=np.asarray(owner, dtype=np.int64),
                    period_s=np.asarray(periods, dtype=float),
                    output_rate_hz=np.asarray(run_rates, dtype=float),
                    j=j, holdout=holdout, processes=procs, gain=gain, failed=failed,
                    seconds=time.perf_counter() - t0)


def _gusts(std: NDArray, tc_s: NDArray, dt_s: float, n_samples: int,
           rng: np.random.Generator) -> NDArray[np.float64]:
    """Stationary first-order (AR(1)) random sequences, ``(P, n_samples)``, std ``std``,
    time constant ``tc_s``: the wind's gust model seen as an input disturbance."""
    from scipy.signal import lfilter

    w = rng.standard_normal((std.size, n_samples + 1))
    out = np.empty((std.size, n_samples))
    for r in range(std.size):
        a = math.exp(-dt_s / tc_s[r])
        seq, _ = lfilter([math.sqrt(1.0 - a * a)], [1.0, -a], w[r, 1:], zi=[a * w[r, 0]])
        out[r] = std[r] * seq
    return out


def _fields(cfg) -> dict:
    return {f: getattr(cfg, f) for f in cfg.__dataclass_fields__}
