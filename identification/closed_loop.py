"""Unit-step ISE of a PD loop, exact for the sampled-data system, batched.

Controller (derivative on the measurement)::

    u[k] = Kc (r - y[k]) - Kc Td dy/dt[k]

sampled every ``dt`` and held (ZOH) into the process with its delay (split ZOH, as in
:class:`~dynest.identification.processes.DiscreteBatch`). ``dy/dt`` is the exact output
rate, a state of these models (what a gyro or a velocity estimate gives), so no numerical
differentiation enters the cost.

For a unit step ``r = 1`` the loop is autonomous in the deviation ``z = x - x_ss``
(``x_ss``: output 1, everything else 0, since the process integrates). With the closed-loop
matrix ``A`` over ``[x, u[k-1], ..., u[k-L]]`` the cost::

    Q = dt * sum_{k < N} e[k]^2 = dt * z0' (sum_{k < N} A'^k C'C A^k) z0

is summed exactly by doubling (``P <- P + M' P M``, ``M <- M M``), ``log2 N`` batched
matrix products, so a long horizon costs almost nothing. ``N`` is the first power of two
with ``N dt >= horizon``. An unstable loop (spectral radius >= 1) has ``Q = inf``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dynest.identification.processes import DiscreteBatch

__all__ = ["closed_loop_matrix", "step_ise", "simulate_step"]


def closed_loop_matrix(process, kc: ArrayLike, td: ArrayLike, dt_s: float,
                       discrete: DiscreteBatch | None = None
                       ) -> tuple[NDArray[np.float64], NDArray[np.float64], DiscreteBatch]:
    """Closed-loop ``A (P, m, m)`` and output row ``C (P, m)`` in deviation coordinates.

    ``discrete``: ``DiscreteBatch(process, dt_s)`` if the caller has it already (a grid of
    gains over the same processes: :meth:`DiscreteBatch.take` of one discretisation)."""
    d = DiscreteBatch(process, dt_s) if discrete is None else discrete
    if d.dt_s != dt_s:
        raise ValueError(f"discrete was made at dt {d.dt_s!r}, not {dt_s!r}")
    if d.c.shape[0] != len(process):
        raise ValueError(f"discrete has {d.c.shape[0]} processes, not {len(process)}")
    p, nx = d.c.shape
    kc = np.broadcast_to(np.asarray(kc, dtype=float), (p,))
    td = np.broadcast_to(np.asarray(td, dtype=float), (p,))
    gain = kc[:, None] * (d.c + td[:, None] * d.rate)  # u[k] = -gain z[k]
    n = d.n_delay
    slots = int(n.max()) + 1  # buffer u[k-1] .. u[k-slots]
    m = nx + slots
    a = np.zeros((p, m, m))
    rows = np.arange(p)
    a[:, :nx, :nx] = d.phi
    zero = n == 0
    a[zero, :nx, :nx] -= d.b_now[zero, :, None] * gain[zero, None, :]
    pos = ~zero
    a[rows[pos], :nx, nx + n[pos] - 1] += d.b_now[pos]  # u[k-n] sits in slot n
    a[rows, :nx, nx + n] += d.b_prev  # u[k-n-1] in slot n+1
    a[:, nx, :nx] = -gain  # new slot 1 = u[k]
    for j in range(1, slots):
        a[:, nx + j, nx + j - 1] = 1.0
    c = np.zeros((p, m))
    c[:, :nx] = d.c
    return a, c, d


def step_ise(process, kc: ArrayLike, td: ArrayLike, dt_s: float, horizon_s: ArrayLike,
             discrete: DiscreteBatch | None = None) -> NDArray[np.float64]:
    """ISE of the unit-step response, ``int (1 - y)^2 dt`` (rectangle rule), per process
    (``discrete``: see :func:`closed_loop_matrix`)."""
    a, c, d = closed_loop_matrix(process, kc, td, dt_s, discrete)
    p = a.shape[0]
    horizon = np.broadcast_to(np.asarray(horizon_s, dtype=float), (p,))
    steps = int(np.max(np.ceil(np.log2(np.maximum(horizon / dt_s, 2.0)))))
    q = np.full(p, np.inf)
    rho = np.max(np.abs(np.linalg.eigvals(a)), axis=1)
    stable = rho < 1.0 - 1e-12
    if not np.any(stable):
        return q
    m_ = a[stable]
    cs = c[stable]
    pm = cs[:, :, None] * cs[:, None, :]
    with np.errstate(over="ignore", invalid="ignore"):
        for _ in range(steps):
            pm = pm + np.swapaxes(m_, 1, 2) @ pm @ m_
            m_ = m_ @ m_
    val = dt_s * pm[:, 0, 0]  # z0 = -e_0 (y starts at 0, settles at 1): z0' P z0
    q[stable] = np.where(np.isfinite(val), val, np.inf)
    return q


def simulate_step(process, kc: ArrayLike, td: ArrayLike, dt_s: float, n_samples: int
                  ) -> NDArray[np.float64]:
    """Unit-step response ``y[k]`` of the same sampled PD loop, by plain simulation."""
    d = DiscreteBatch(process, dt_s)
    p = d.c.shape[0]
    kc = np.broadcast_to(np.asarray(kc, dtype=float), (p,))
    td = np.broadcast_to(np.asarray(td, dtype=float), (p,))
    y = np.empty((p, n_samples))
    for k in range(n_samples):
        y[:, k] = d.output()
        d.advance(kc * (1.0 - y[:, k]) - kc * td * d.output_rate())
    return y
