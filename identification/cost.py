"""The joint cost ``J`` between processes (DNN-MRFT's relative sensitivity).

Each process is normalised at its own distinguishing MRFT (unit gain and frequency, see
:mod:`~dynest.identification.tuning`), where a class's optimal controller is stored as
normalised gains ``(kc_n, td_n)``. Applying class ``j``'s controller to process ``i``::

    J(i <- j) = Q(C_j, G_i) / Q*(G_i),     Q*(G_i) = min(Q(C_i, G_i), Q(C_j, G_i))
    J(i, j)   = max(J(i <- j), J(j <- i))  >= 1, symmetric, J(i, i) = 1

``Q`` is the unit-step ISE (:func:`~dynest.identification.closed_loop.step_ise`). Taking
``Q*`` as the best of the two known controllers keeps ``J >= 1`` even where the optimiser
of ``C_i`` stopped short of the true optimum (it never helps by more than that optimiser's
tolerance). The paper's percentage is ``100 (J - 1)``; key-process sets ask ``J <= 1.10``.

That normalised ``J`` compares *shapes*: it is blind to the gain and the time scale (each
process is put at unit gain and frequency first, so ``J(2K, K) = 1``). It belongs to the
key-process sets. Judging an identified model against the true process needs the
**honest** ``J`` (:func:`honest_cost`): the identified model's optimal PD *in physical
units* (its own gain and time scale) applied to the true process::

    J_honest(identified, true) = Q(C*_identified, G_true) / Q*(G_true)

(the paper's relative sensitivity, Sec. IV-B, with ``C*_identified`` the identified model's
optimal controller), ``Q*(G_true) = min(Q(C*_true, G_true), Q(C*_identified, G_true))``
as above; ``inf`` when the identified controller destabilises the true process.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dynest.identification.closed_loop import step_ise
from dynest.identification.processes import DiscreteBatch
from dynest.identification.tuning import OptimalPd, TuningConfig, horizon, normalise

__all__ = ["Normalised", "directed_cost", "joint_cost", "joint_cost_matrix", "take",
           "physical_to_normalised", "honest_cost"]


@dataclass(frozen=True)
class Normalised:
    """Processes normalised at the distinguishing MRFT, discretised at the tuning ``dt``,
    with their ISE horizons: what every cost of them needs, computed once per process
    (``take`` gathers rows; each row is computed on its own, so the numbers are those of
    normalising ``process.take(idx)``)."""

    process: object  # the normalised batch
    discrete: DiscreteBatch
    horizon: NDArray[np.float64]

    @classmethod
    def of(cls, process, config: TuningConfig) -> Normalised:
        norm, _, _ = normalise(process, config.beta_distinguishing)
        return cls(norm, DiscreteBatch(norm, config.dt), horizon(norm, config))

    def take(self, idx: ArrayLike) -> Normalised:
        return Normalised(self.process.take(idx), self.discrete.take(idx), self.horizon[idx])


def directed_cost(process, own: OptimalPd, kc_n: NDArray, td_n: NDArray,
                  config: TuningConfig = TuningConfig(),  # noqa: B008
                  prepared: Normalised | None = None) -> NDArray[np.float64]:
    """``J(i <- j)`` for each process ``i`` of ``process`` under the normalised gains given
    (``prepared``: ``Normalised.of(process, config)`` if the caller has it)."""
    n = Normalised.of(process, config) if prepared is None else prepared
    q = step_ise(n.process, kc_n, td_n, config.dt, n.horizon, n.discrete)
    best = np.minimum(own.ise_n, q)
    return q / best


def take(pd: OptimalPd, idx) -> OptimalPd:
    """The optimal controllers of a subset of processes (index array or list)."""
    return OptimalPd(**{k: np.asarray(v)[idx] for k, v in pd.__dict__.items()})


def joint_cost(proc_a, pd_a: OptimalPd, proc_b, pd_b: OptimalPd,
               config: TuningConfig = TuningConfig(),  # noqa: B008
               prepared_a: Normalised | None = None, prepared_b: Normalised | None = None
               ) -> NDArray[np.float64]:
    """Symmetric ``J`` between ``proc_a[k]`` and ``proc_b[k]``, elementwise (pairs)."""
    j_ab = directed_cost(proc_a, pd_a, pd_b.kc_n, pd_b.td_n, config, prepared_a)
    j_ba = directed_cost(proc_b, pd_b, pd_a.kc_n, pd_a.td_n, config, prepared_b)
    return np.maximum(j_ab, j_ba)


def joint_cost_matrix(process, pd: OptimalPd,
                      config: TuningConfig = TuningConfig()) -> NDArray[np.float64]:  # noqa: B008
    """``J`` for every pair of a (small) batch, shape ``(P, P)``."""
    p = len(process)
    i, j = (a.ravel() for a in np.meshgrid(np.arange(p), np.arange(p), indexing="ij"))
    d = directed_cost(process.take(i), take(pd, i), pd.kc_n[j], pd.td_n[j], config)
    d = d.reshape(p, p)
    out = np.maximum(d, d.T)
    np.fill_diagonal(out, 1.0)
    return out


def physical_to_normalised(kc: NDArray, td_s: NDArray, process,
                           config: TuningConfig = TuningConfig()  # noqa: B008
                           ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A physical PD ``(Kc, Td)`` in the units of ``process`` normalised at its own
    distinguishing MRFT (``G_n(s) = G(s W_d) / |G(jW_d)|``): ``kc_n = Kc |G(jW_d)|``,
    ``td_n = Td W_d``, so the loop ``C G`` is unchanged."""
    _, w_d, mag_d = normalise(process, config.beta_distinguishing)
    return np.asarray(kc, dtype=float) * mag_d, np.asarray(td_s, dtype=float) * w_d


def honest_cost(identified_pd: OptimalPd, true_process, true_pd: OptimalPd,
                config: TuningConfig = TuningConfig()  # noqa: B008
                ) -> NDArray[np.float64]:
    """``J(identified[k], true[k])`` with the identified models' optimal PDs in physical
    units (``identified_pd.kc``, ``td_s``) applied to the true processes (module
    docstring); elementwise, ``>= 1``, ``inf`` where the loop is unstable.

    The ISE ratio does not depend on the time unit, so it is computed on the true process
    normalised at its MRFT (the horizon and sample time of its own optimal PD)."""
    kc_n, td_n = physical_to_normalised(identified_pd.kc, identified_pd.td_s, true_process,
                                        config)
    ok = np.isfinite(kc_n) & np.isfinite(td_n) & (kc_n > 0) & (td_n >= 0)
    out = np.full(len(true_process), np.inf)
    if np.any(ok):
        idx = np.nonzero(ok)[0]
        out[idx] = directed_cost(true_process.take(idx), take(true_pd, idx), kc_n[idx],
                                 td_n[idx], config)
    return out
