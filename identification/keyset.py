"""Key-process sets: a finite set of classes that covers a box of processes within ``J <= 1.10``.

Paper Sec. IV-B: every process ``d`` of the box ``D`` must have a key process ``d_bar`` with
``J(d_bar, d) <= 1.10`` (:mod:`~dynest.identification.cost`). How the set is built here:

* **Quotient by time scale.** ``J`` is invariant under scaling all time constants by one
  factor (both processes are normalised at their own MRFT frequency), so for the SOIPTD box
  every ray of fixed ratios ``T1 : T2 : tau`` is a single point of ``J``; the classes live
  in the 2-D space of ratios ``(log T1/T2, log tau/T2)``. Radii along a ray (the authors'
  geometric spacing) carry no ``J`` information here: the time scale of an identified
  process comes from the measured period at run time (see ``classifier``). The FOIPTD box
  is the same with the single ratio ``log tau/T``. The lateral box (:class:`LateralBox`)
  is the FOIPTD behind the closed inner (attitude) loop modelled as a first-order lag, which
  makes it SOIPTD-shaped: the same quotient, coordinates ``(log T_i/T, log tau/T_i)``.
* **Greedy cover on a dense sample, verified on fresh random processes.** A dense sample of
  the box is thinned to one process per cell of a fine grid of those coordinates; ``J`` is
  computed for every pair; keys are chosen greedily (the candidate that covers most of the
  still-uncovered sample within ``build_j``, a margin below ``j_max``: greedy set cover is
  within ``ln n`` of the smallest cover and needs no hand-tuned ray geometry, which matters
  because the ISE-optimal loops are aggressive and ``J`` cells are neither round nor of
  one size). Then ``verify_samples`` fresh uniform-random processes of the box are checked;
  a process with no key within ``j_max`` becomes a key itself, and a second fresh set is
  checked (``verify_rounds``). The reported coverage is that of the last fresh set.
* **Distinguishing beta, min-max.** For each candidate ``beta`` the single MRFT tuning rule
  (one phase margin for the whole box) that minimises the worst-case deterioration
  ``Q_rule / Q_opt`` over a coarse sample of the box is found; the ``beta`` with the
  smallest such worst case is the distinguishing one.

Results are cached as ``keyset_<hash>.npz`` plus a human-readable ``.yaml`` summary in a cache
directory; the hash covers the box, the configuration and a format version.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import yaml
from numpy.typing import NDArray

from dynest.identification.cost import Normalised, joint_cost, take
from dynest.identification.processes import DiscreteBatch, FoiptdBatch, RateLoopBatch, SoiptdBatch
from dynest.identification.tuning import OptimalPd, TuningConfig, normalise, optimal_pd, rule_ise

__all__ = [
    "SoiptdBox",
    "FoiptdBox",
    "LateralBox",
    "AltitudeBox",
    "RateBox",
    "KeySetConfig",
    "KeySet",
    "build_keyset",
    "distinguishing_beta",
    "cross_cost",
    "sorted_optimal_pd",
    "shape_optimal_pd",
    "load_keyset",
    "save_keyset",
]

_FORMAT_VERSION = 1


def _check_ranges(box, names: tuple[str, ...]) -> None:
    for name in names:
        lo, hi = getattr(box, name)
        if not 0 < lo <= hi:
            raise ValueError(f"{name} must be 0 < lo <= hi, got {(lo, hi)!r}")


@dataclass(frozen=True, slots=True)
class SoiptdBox:
    """Attitude / altitude box, unit gain. Defaults: the authors' random-test ranges, the
    propulsion lag widened down to 3 ms (small quads: 3-10 ms; the authors' 15 ms refused
    them). ``tau`` 0.5-25 ms covers a small quad's ESC, FC loop and link latency."""

    T1_s: tuple[float, float] = (0.003, 0.3)  # noqa: N815 - propulsion lag
    T2_s: tuple[float, float] = (0.2, 2.0)  # noqa: N815 - drag / body lag
    tau_s: tuple[float, float] = (0.0005, 0.025)
    kind: str = "soiptd"

    def __post_init__(self) -> None:
        _check_ranges(self, ("T1_s", "T2_s", "tau_s"))

    def sample(self, n: int, rng: np.random.Generator, *, log: bool = False) -> SoiptdBatch:
        """``n`` processes drawn uniformly (``log``: log-uniformly), ``T1 <= T2`` (a swap
        leaves the transfer function unchanged)."""
        t1, t2, d = (_draw(rng, r, n, log) for r in (self.T1_s, self.T2_s, self.tau_s))
        a, b = np.minimum(t1, t2), np.maximum(t1, t2)
        return SoiptdBatch.of(1.0, a, b, d)

    @staticmethod
    def coordinates(p: SoiptdBatch) -> NDArray[np.float64]:
        """Time-scale-free coordinates ``(log T1/T2, log tau/T2)``, shape ``(P, 2)``."""
        return np.column_stack([np.log(p.T1 / p.T2), np.log(p.tau / p.T2)])

    @staticmethod
    def table(p: SoiptdBatch) -> dict[str, list[float]]:
        return {"T_prop_s": p.T1.tolist(), "T_drag_s": p.T2.tolist(), "tau_s": p.tau.tolist()}


@dataclass(frozen=True, slots=True)
class FoiptdBox:
    """Lateral (outer-loop) box, unit gain: ``e^{-tau s} / ((T s + 1) s)``.

    The bare FOIPTD, without the closed inner loop: normalised at its MRFT the box is a 1-D
    family in ``tau / T`` and nearly degenerate (``T W >> 1``), so few classes cover it. The
    lateral loop as the relay sees it, behind the closed inner loop, is :class:`LateralBox`.
    """

    T_s: tuple[float, float] = (0.2, 6.0)  # noqa: N815
    tau_s: tuple[float, float] = (0.0005, 0.1)
    kind: str = "foiptd"

    def __post_init__(self) -> None:
        _check_ranges(self, ("T_s", "tau_s"))

    def sample(self, n: int, rng: np.random.Generator, *, log: bool = False) -> FoiptdBatch:
        return FoiptdBatch.of(1.0, _draw(rng, self.T_s, n, log), _draw(rng, self.tau_s, n, log))

    @staticmethod
    def coordinates(p: FoiptdBatch) -> NDArray[np.float64]:
        """Time-scale-free coordinate ``log tau/T`` (second column 0), shape ``(P, 2)``."""
        return np.column_stack([np.log(p.tau / p.T), np.zeros(len(p))])

    @staticmethod
    def table(p: FoiptdBatch) -> dict[str, list[float]]:
        return {"T_s": p.T.tolist(), "tau_s": p.tau.tolist()}


@dataclass(frozen=True, slots=True)
class LateralBox:
    """Lateral (x / y) loop as the relay sees it, unit gain::

        G(s) = e^{-tau s} / ((T_i s + 1)(T s + 1) s)

    The relay drives the tilt-angle setpoint; the autopilot's attitude loop, closed, is
    modelled as a first-order lag ``T_i`` plus an equivalent delay (lumped into ``tau`` with
    the position measurement latency); ``T`` is the translational drag time constant
    (eq. siso_outer). The form is the SOIPTD's, so the processes are
    :class:`~dynest.identification.processes.SoiptdBatch` with ``T1 = T_i`` (``T1_s``) and
    ``T2 = T`` (``T2_s``), kept ``T1 <= T2`` (a swap leaves the transfer function unchanged).

    Ranges: ``T_i`` 0.03-0.4 s (closed attitude loops of real multirotors; the simulated FC's
    pitch loop measures 0.096 s / 0.179 s for its two presets), ``T`` 0.2-6 s, total delay
    0.5-150 ms.
    """

    T1_s: tuple[float, float] = (0.03, 0.4)  # noqa: N815 - closed inner loop lag T_i
    T2_s: tuple[float, float] = (0.2, 6.0)  # noqa: N815 - translational drag T
    tau_s: tuple[float, float] = (0.0005, 0.15)
    kind: str = "lateral"

    def __post_init__(self) -> None:
        _check_ranges(self, ("T1_s", "T2_s", "tau_s"))

    def sample(self, n: int, rng: np.random.Generator, *, log: bool = False) -> SoiptdBatch:
        """``n`` processes drawn uniformly (``log``: log-uniformly); ``T1 = min(T_i, T)``."""
        ti, t, d = (_draw(rng, r, n, log) for r in (self.T1_s, self.T2_s, self.tau_s))
        return SoiptdBatch.of(1.0, np.minimum(ti, t), np.maximum(ti, t), d)

    @staticmethod
    def coordinates(p: SoiptdBatch) -> NDArray[np.float64]:
        """Time-scale-free coordinates ``(log T_i/T, log tau/T_i)``, shape ``(P, 2)``: the MRFT
        oscillates near ``1 / T_i``, so ``tau / T_i`` is the axis ``J`` varies most along."""
        return np.column_stack([np.log(p.T1 / p.T2), np.log(p.tau / p.T1)])

    @staticmethod
    def table(p: SoiptdBatch) -> dict[str, list[float]]:
        return {"T_i_s": p.T1.tolist(), "T_s": p.T2.tolist(), "tau_s": p.tau.tolist()}


@dataclass(frozen=True, slots=True)
class AltitudeBox:
    """Altitude loop box, unit gain: the SOIPTD of eq. siso_altitude,
    ``e^{-tau s} / ((T_prop s + 1)(T_drag s + 1) s)``, over small and heavy multirotors.

    Ranges: ``T_prop`` 3-300 ms (small quads' propulsion is ~5 ms, below the ``soiptd`` box),
    ``T_drag`` (vertical drag, ``T_lambda_z``) 0.2-3 s, total delay 0.5-50 ms (a motion-capture
    height adds its delivery latency: the paper's Table II has 53 ms). Its own key set and
    classifier are identified at a ``beta`` nearer 0 than the attitude's (``KeySetConfig``'s
    ``beta_candidates``): these low-lag loops oscillate at the attitude's ``beta`` with a
    few mm, below motion-capture noise and vertical gusts."""

    T1_s: tuple[float, float] = (0.003, 0.3)  # noqa: N815 - propulsion lag T_prop
    T2_s: tuple[float, float] = (0.2, 3.0)  # noqa: N815 - vertical drag T_drag
    tau_s: tuple[float, float] = (0.0005, 0.05)
    kind: str = "altitude"

    def __post_init__(self) -> None:
        _check_ranges(self, ("T1_s", "T2_s", "tau_s"))

    sample = SoiptdBox.sample
    coordinates = staticmethod(SoiptdBox.coordinates)
    table = staticmethod(SoiptdBox.table)


@dataclass(frozen=True, slots=True)
class RateBox:
    """Roll / pitch through body-rate setpoints: the autopilot's closed rate loop times the
    integrator to the Euler angle, unit DC gain (:class:`~dynest.identification.processes.
    RateLoopBatch`)::

        G(s) = wn^2 e^{-tau s} / ((s^2 + 2 zeta wn s + wn^2) s)

    Ranges: ``wn`` 8-80 rad/s (the closed rate loops of stock ArduPilot / PX4 multirotors,
    roughly 10-60 rad/s; the simulated FC's in ``models/README.md``), ``zeta`` 0.3-1.5
    (underdamped loops with 37 % overshoot down to well-damped ones; ``zeta >= 1`` is the
    real-pole SOIPTD),
    ``tau`` 2-40 ms (the FC's loop, ESC, the attitude stream's latency and the link's).
    Time-scale-free coordinates ``(zeta, log tau wn)``.
    """

    wn_rad_s: tuple[float, float] = (8.0, 80.0)
    zeta: tuple[float, float] = (0.3, 1.5)
    tau_s: tuple[float, float] = (0.002, 0.04)
    kind: str = "rate"

    def __post_init__(self) -> None:
        _check_ranges(self, ("wn_rad_s", "zeta", "tau_s"))

    def sample(self, n: int, rng: np.random.Generator, *, log: bool = False) -> RateLoopBatch:
        w, d = (_draw(rng, r, n, log) for r in (self.wn_rad_s, self.tau_s))
        return RateLoopBatch.of(1.0, w, _draw(rng, self.zeta, n, False), d)

    @staticmethod
    def coordinates(p: RateLoopBatch) -> NDArray[np.float64]:
        """Time-scale-free coordinates ``(zeta, log tau wn)``, shape ``(P, 2)``."""
        return np.column_stack([p.zeta, np.log(p.tau * p.wn)])

    @staticmethod
    def table(p: RateLoopBatch) -> dict[str, list[float]]:
        return {"wn_rad_s": p.wn.tolist(), "zeta": p.zeta.tolist(), "tau_s": p.tau.tolist()}

    def corners(self) -> RateLoopBatch:
        """Every corner of the box (for its range of MRFT periods)."""
        g = np.array(np.meshgrid(self.wn_rad_s, self.zeta, self.tau_s)).reshape(3, -1)
        return RateLoopBatch.of(1.0, g[0], g[1], g[2])


Box = SoiptdBox | FoiptdBox | LateralBox | AltitudeBox | RateBox
_BOXES: dict[str, type] = {"soiptd": SoiptdBox, "foiptd": FoiptdBox, "lateral": LateralBox,
                           "altitude": AltitudeBox, "rate": RateBox}


def _draw(rng: np.random.Generator, bounds: tuple[float, float], n: int, log: bool
          ) -> NDArray[np.float64]:
    lo, hi = bounds
    if log:
        return np.exp(rng.uniform(math.log(lo), math.log(hi), n))
    return rng.uniform(lo, hi, n)


@dataclass(frozen=True, slots=True)
class KeySetConfig:
    """Key-set construction; buildable by ``from_mapping``."""

    j_max: float = 1.10  # the coverage requirement
    build_j: float = 1.07  # greedy cover target on the dense sample (tolerance ~0.03)
    dense_draws: int = 20000  # log-uniform draws before thinning
    grid_cells: int = 20  # thinning grid per coordinate axis
    verify_samples: int = 600  # fresh uniform-random processes per verification round
    verify_rounds: int = 2
    # beta below -0.8 puts the switching threshold within 20 % of the amplitude of the peak,
    # where measurement noise of up to 10 % switches the relay early: not offered
    beta_candidates: tuple[float, ...] = (-0.8, -0.73, -0.65, -0.55, -0.45, -0.3)
    beta_probe_samples: int = 40  # coarse sample of the box for the min-max beta
    seed: int = 0
    tuning: TuningConfig = field(default_factory=TuningConfig)

    def __post_init__(self) -> None:
        if not 1.0 < self.build_j <= self.j_max:
            raise ValueError("need 1 < build_j <= j_max")
        if self.dense_draws < 10 or self.grid_cells < 2 or self.verify_samples < 1:
            raise ValueError("dense_draws >= 10, grid_cells >= 2, verify_samples >= 1")
        if not self.beta_candidates or not all(-1 < b < 1 for b in self.beta_candidates):
            raise ValueError("beta_candidates must be non-empty, each in (-1, 1)")


@dataclass(frozen=True)
class KeySet:
    """Key processes of a box (unit gain, physical representatives) and their controllers."""

    kind: str  # "soiptd" | "foiptd" | "lateral"
    box: Box
    beta: float  # distinguishing beta
    processes: SoiptdBatch | FoiptdBatch
    pd: OptimalPd
    j_keys: NDArray[np.float64]  # J between keys, (K, K)
    coverage: dict  # fractions, counts, J statistics of the last verification
    build_s: float

    def __len__(self) -> int:
        return len(self.processes)

    def summary(self) -> dict:
        return {"kind": self.kind, "classes": len(self), "beta": self.beta,
                "box": _box_mapping(self.box), "coverage": self.coverage,
                "build_s": round(self.build_s, 2)}


def cross_cost(proc_a, pd_a: OptimalPd, proc_b, pd_b: OptimalPd,
               tuning: TuningConfig = TuningConfig(),  # noqa: B008
               chunk: int = 4000) -> NDArray[np.float64]:
    """``J`` between every ``proc_a[i]`` and ``proc_b[j]``, shape ``(A, B)`` (chunked pairs)."""
    na, nb = len(proc_a), len(proc_b)
    i, j = (a.ravel() for a in np.meshgrid(np.arange(na), np.arange(nb), indexing="ij"))
    # normalised and discretised once per process, not once per pair
    prep_a, prep_b = Normalised.of(proc_a, tuning), Normalised.of(proc_b, tuning)
    da, db = prep_a.process.tau, prep_b.process.tau  # normalised delays: the matrix sizes
    order = np.argsort(np.maximum(da[i], db[j]), kind="stable")  # similar buffers together
    out = np.empty(i.size)
    for s in range(0, i.size, chunk):
        sel = order[s:s + chunk]
        ii, jj = i[sel], j[sel]
        out[sel] = joint_cost(proc_a.take(ii), take(pd_a, ii), proc_b.take(jj),
                              take(pd_b, jj), tuning, prep_a.take(ii), prep_b.take(jj))
    return out.reshape(na, nb)


def distinguishing_beta(processes, candidates, tuning: TuningConfig = TuningConfig(),  # noqa: B008
                        pd: OptimalPd | None = None, phase_margins_deg=None
                        ) -> tuple[float, dict[float, float]]:
    """Min-max ``beta``: per candidate, the best single rule's worst ``Q_rule / Q_opt``.

    Returns ``(beta, {beta: worst-case deterioration})``.
    """
    pd = sorted_optimal_pd(processes, tuning) if pd is None else pd
    norm, _, _ = normalise(processes, tuning.beta_distinguishing)
    pms = np.radians(np.arange(5.0, 80.0, 2.5) if phase_margins_deg is None
                     else np.asarray(phase_margins_deg, dtype=float))
    n = len(norm)
    disc = DiscreteBatch(norm, tuning.dt)  # once: shared by every rule of the grid
    worst: dict[float, float] = {}
    for beta in candidates:
        psi = math.asin(beta)
        ok = pms - psi < 0.5 * math.pi - 1e-3
        pm = pms[ok]
        grid = np.repeat(np.arange(n), pm.size)
        q = rule_ise(norm.take(grid), beta, np.tile(pm, n), tuning,
                     disc.take(grid)).reshape(n, pm.size)
        ratio = q / pd.ise_n[:, None]
        worst[float(beta)] = float(np.min(np.max(ratio, axis=0)))
    best = min(worst, key=lambda b: worst[b])
    return best, worst


def _delay_key(processes, beta: float) -> NDArray[np.float64]:
    """Normalised delay (``tau W_d``): the size of a process's closed-loop matrix."""
    norm, _, _ = normalise(processes, beta)
    return np.asarray(norm.tau, dtype=float)


def sorted_optimal_pd(processes, tuning: TuningConfig, chunk: int = 48) -> OptimalPd:
    """:func:`optimal_pd` in chunks of similar delay: a batch pads every loop to its longest
    delay buffer, so one long delay would make the whole batch slow."""
    order = np.argsort(_delay_key(processes, tuning.beta_distinguishing), kind="stable")
    parts = [optimal_pd(processes.take(order[s:s + chunk]), tuning)
             for s in range(0, len(order), chunk)]
    merged = parts[0]
    for p in parts[1:]:
        merged = _concat_pd(merged, p)
    inverse = np.empty_like(order)
    inverse[order] = np.arange(order.size)
    return take(merged, inverse)


def shape_optimal_pd(processes, tuning: TuningConfig, chunk: int = 48) -> OptimalPd:
    """:func:`sorted_optimal_pd` computed once per distinct shape (every parameter but the
    gain ``K``): the normalised controller and cost do not depend on the gain, which only
    scales ``|G(jW_d)|`` and the physical ``kc``. Identified models are key-set classes
    with a recovered gain, so a batch of them holds a few shapes (the benches' J step)."""
    names = [f.name for f in fields(processes) if f.name != "K"]
    shape = np.column_stack([np.asarray(getattr(processes, k), dtype=float) for k in names])
    _, first, inverse = np.unique(shape, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    rep = take(sorted_optimal_pd(processes.take(first), tuning, chunk), inverse)
    ratio = np.abs(np.asarray(processes.K, dtype=float) / np.asarray(processes.K)[first][inverse])
    return replace(rep, kc=rep.kc / ratio, mag_d=rep.mag_d * ratio)


def _thin(coords: NDArray, cells: int, rng: np.random.Generator) -> NDArray[np.int64]:
    """One index per occupied cell of a ``cells x cells`` grid over ``coords``."""
    lo, hi = coords.min(axis=0), coords.max(axis=0)
    span = np.where(hi > lo, hi - lo, 1.0)
    cell = np.minimum(((coords - lo) / span * cells).astype(int), cells - 1)
    key = cell[:, 0] * cells + cell[:, 1]
    order = rng.permutation(len(key))
    _, first = np.unique(key[order], return_index=True)
    return np.sort(order[first])


def _greedy(cover: NDArray[np.bool_]) -> list[int]:
    """Greedy set cover: ``cover[c, s]`` = candidate ``c`` covers sample ``s``."""
    uncovered = np.ones(cover.shape[1], dtype=bool)
    chosen: list[int] = []
    while uncovered.any():
        gain = (cover & uncovered).sum(axis=1)
        c = int(np.argmax(gain))
        if gain[c] == 0:  # cannot happen while cover has a True diagonal
            break
        chosen.append(c)
        uncovered &= ~cover[c]
    return chosen


def _concat(a, b):
    names = [f.name for f in fields(a)]
    return type(a)(*(np.concatenate([getattr(a, n), getattr(b, n)]) for n in names))


def _concat_pd(a: OptimalPd, b: OptimalPd) -> OptimalPd:
    return OptimalPd(**{k: np.concatenate([getattr(a, k), getattr(b, k)])
                        for k in a.__dataclass_fields__})


def build_keyset(box: Box = SoiptdBox(),  # noqa: B008
                 config: KeySetConfig = KeySetConfig(),  # noqa: B008
                 cache_dir: str | Path | None = None,
                 progress: Callable[[str], None] | None = None) -> KeySet:
    """Build (or load from ``cache_dir``) the key-process set of ``box``."""
    path = _cache_file(cache_dir, box, config) if cache_dir is not None else None
    if path is not None and path.exists():
        return load_keyset(path)
    say = progress or (lambda _msg: None)
    t0 = time.perf_counter()
    rng = np.random.default_rng(config.seed)

    probe = box.sample(config.beta_probe_samples, rng, log=True)
    beta, worst = distinguishing_beta(probe, config.beta_candidates, config.tuning)
    say(f"[{box.kind}] distinguishing beta {beta:+.2f} (worst rule deterioration "
        + ", ".join(f"{b:+.2f}: {w:.2f}" for b, w in worst.items()) + ")")
    tuning = replace(config.tuning, beta_distinguishing=beta)

    draws = box.sample(config.dense_draws, rng, log=True)
    dense = draws.take(_thin(box.coordinates(draws), config.grid_cells, rng))
    pd = sorted_optimal_pd(dense, tuning)
    say(f"[{box.kind}] dense sample: {len(dense)} processes, optimal PD done "
        f"({time.perf_counter() - t0:.1f} s)")
    j = cross_cost(dense, pd, dense, pd, tuning)
    chosen = _greedy(j <= config.build_j)
    keys, kpd = dense.take(chosen), take(pd, chosen)
    say(f"[{box.kind}] greedy cover: {len(chosen)} keys within J <= {config.build_j} "
        f"({time.perf_counter() - t0:.1f} s)")

    coverage: dict = {}
    for rnd in range(config.verify_rounds):
        fresh = box.sample(config.verify_samples, rng)
        fpd = sorted_optimal_pd(fresh, tuning)
        best = np.min(cross_cost(fresh, fpd, keys, kpd, tuning), axis=1)
        miss = np.nonzero(best > config.j_max)[0]
        coverage = _coverage(best, config.j_max, rnd)
        say(f"[{box.kind}] verification {rnd + 1}: {coverage['within_fraction']:.3f} of "
            f"{best.size} fresh processes within J <= {config.j_max}, {miss.size} misses")
        if miss.size == 0 or rnd == config.verify_rounds - 1:
            break
        keys, kpd = _concat(keys, fresh.take(miss)), _concat_pd(kpd, take(fpd, miss))
    jk = cross_cost(keys, kpd, keys, kpd, tuning)
    np.fill_diagonal(jk, 1.0)
    out = KeySet(kind=box.kind, box=box, beta=beta, processes=keys, pd=kpd, j_keys=jk,
                 coverage={**coverage, "beta_worst_case": worst}, build_s=time.perf_counter() - t0)
    if path is not None:
        save_keyset(out, path, config)
    return out


def _coverage(best: NDArray, j_max: float, rnd: int) -> dict:
    fin = best[np.isfinite(best)]
    return {"verify_round": rnd + 1, "samples": int(best.size),
            "within": int(np.sum(best <= j_max)),
            "within_fraction": float(np.mean(best <= j_max)),
            "j_nearest_mean": float(fin.mean()) if fin.size else math.inf,
            "j_nearest_max": float(best.max()),
            "j_nearest_p95": float(np.quantile(best, 0.95))}


def _box_mapping(box) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(box).items()}


def _cache_file(cache_dir: str | Path, box, config: KeySetConfig) -> Path:
    text = json.dumps([_FORMAT_VERSION, _box_mapping(box), asdict(config)], sort_keys=True,
                      default=str)
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    return Path(cache_dir) / f"keyset_{box.kind}_{digest}.npz"


def save_keyset(ks: KeySet, path: str | Path, config: KeySetConfig) -> None:
    """Write ``ks`` as :func:`build_keyset` caches it (``.npz`` + ``.yaml`` summary), atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"pd_{k}": getattr(ks.pd, k) for k in ks.pd.__dataclass_fields__}
    p = ks.processes
    arrays |= {f.name: getattr(p, f.name) for f in fields(p)}
    meta = {"format": _FORMAT_VERSION, "kind": ks.kind, "box": _box_mapping(ks.box),
            "beta": ks.beta, "coverage": ks.coverage, "build_s": ks.build_s,
            "config": json.loads(json.dumps(asdict(config), default=str))}
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, j_keys=ks.j_keys, meta=np.array(json.dumps(meta)), **arrays)
    tmp.replace(path)
    summary = ks.summary() | {"classes_table": ks.box.table(p),
                              "kc_n": ks.pd.kc_n.tolist(), "td_n": ks.pd.td_n.tolist()}
    path.with_suffix(".yaml").write_text(yaml.safe_dump(summary, sort_keys=False),
                                         encoding="utf-8")


def load_keyset(path: str | Path) -> KeySet:
    """Read a cached key set (``.npz`` written by :func:`build_keyset`)."""
    with np.load(path) as data:
        meta = json.loads(str(data["meta"]))
        if meta.get("format") != _FORMAT_VERSION:
            raise ValueError(f"{path}: key-set format {meta.get('format')!r}, "
                             f"expected {_FORMAT_VERSION}")
        pd = OptimalPd(**{k[3:]: data[k] for k in data.files if k.startswith("pd_")})
        boxd = {k: (tuple(v) if isinstance(v, list) else v) for k, v in meta["box"].items()}
        if meta.get("kind") not in _BOXES:
            raise ValueError(f"{path}: unknown key-set kind {meta.get('kind')!r}")
        box: Box = _BOXES[meta["kind"]](**boxd)
        if "T1" in data.files:
            proc: SoiptdBatch | FoiptdBatch | RateLoopBatch = SoiptdBatch.of(
                data["K"], data["T1"], data["T2"], data["tau"])
        elif "wn" in data.files:
            proc = RateLoopBatch.of(data["K"], data["wn"], data["zeta"], data["tau"])
        else:
            proc = FoiptdBatch.of(data["K"], data["T"], data["tau"])
        return KeySet(kind=meta["kind"], box=box, beta=float(meta["beta"]), processes=proc,
                      pd=pd, j_keys=data["j_keys"], coverage=meta["coverage"],
                      build_s=float(meta["build_s"]))
