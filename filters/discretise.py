"""Exact discretisation of linear time-invariant blocks (computed once per parameter set).

``x' = A x + B u + G w`` with ``u`` held over the step and ``w`` white of PSD ``Qc``:

- transition and input: ``expm([[A, B], [0, 0]] dt) = [[Phi, Gamma], [0, I]]``;
- process noise (Van Loan, "Computing integrals involving the matrix exponential", IEEE
  TAC 1978): ``expm([[-A, G Qc G^T], [0, A^T]] dt) = [[., M12], [0, M22]]``,
  ``Qd = M22^T M12`` (symmetrised).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import numpy as np
from scipy.linalg import expm

__all__ = ["zoh", "van_loan", "StepCache"]

T = TypeVar("T")


class StepCache(dict[int, T]):
    """Discretisations keyed by step size (us), built on first use: the nominal IMU step
    plus the few others a jittery or gapped stream brings. Cleared past ``max_entries`` so
    a stream with ever-new steps cannot grow it without bound."""

    max_entries = 16

    def get_or_build(self, dt_us: int, build: Callable[[float], T]) -> T:
        """The entry for ``dt_us``; ``build(dt_s)`` makes it when missing."""
        entry = self.get(dt_us)
        if entry is None:
            if len(self) > self.max_entries:
                self.clear()
            entry = self[dt_us] = build(dt_us * 1e-6)
        return entry


def zoh(A: np.ndarray, B: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """``(Phi, Gamma)`` of the zero-order-hold discretisation."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    E = expm(M * dt_s)
    return E[:n, :n].copy(), E[:n, n:].copy()


def van_loan(A: np.ndarray, Qc: np.ndarray, dt_s: float) -> np.ndarray:
    """Discrete process-noise covariance of ``x' = A x + w``, ``E[w w^T] = Qc delta``."""
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A
    M[:n, n:] = Qc
    M[n:, n:] = A.T
    E = expm(M * dt_s)
    Q = E[n:, n:].T @ E[:n, n:]
    return 0.5 * (Q + Q.T)
