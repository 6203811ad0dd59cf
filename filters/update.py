"""Scalar sequential measurement update, Joseph form, symmetric and positive definite.

Each measurement axis is fused on its own (sequential processing of uncorrelated
measurement noise, e.g. Bierman, *Factorization Methods for Discrete Sequential
Estimation*, 1977, ch. II): no matrix inverse, ``S`` is a scalar. The covariance update is
the Joseph form (Bucy & Joseph 1968; Brown & Hwang, *Introduction to Random Signals and
Applied Kalman Filtering*, 4th ed., Sec. 4.2, "Joseph form")::

    P+ = (I - K h) P (I - K h)^T + K r K^T

With ``c = P h^T`` and ``S = h c + r`` this expands to ``P - K c^T - c K^T + S K K^T`` =
``P + e e^T - c c^T / S`` where ``e = sqrt(S) K - c / sqrt(S)``. For the optimal gain
``K = c / S`` the term ``e`` is exactly zero, so :func:`fuse` (always the optimal gain)
evaluates the Joseph form as the symmetric rank-one downdate ``P - c c^T / S``: the product
``c_i c_j`` is commutative in IEEE arithmetic, so the result is symmetric to the bit, and
it is positive semi-definite whenever ``S >= r > 0`` (checked). :func:`joseph_general` is
the full form for an arbitrary gain (used by tests and where a gain is modified).
"""

from __future__ import annotations

import numpy as np

from dynest.filters.npcall import dot as _dot

__all__ = ["ScalarFuser", "joseph_general"]


class ScalarFuser:
    """Preallocated work buffers for scalar updates on an ``n``-state covariance."""

    __slots__ = ("c", "k", "outer", "_cc", "_cr")

    def __init__(self, n: int) -> None:
        self.c = np.zeros(n)
        self.k = np.zeros(n)
        self.outer = np.zeros((n, n))
        self._cc = self.c[:, None]
        self._cr = self.c[None, :]

    def prepare_unit(self, P: np.ndarray, i: int, r: float) -> float:
        """Load ``c = P e_i``; return ``S = P_ii + r``."""
        np.copyto(self.c, P[:, i])
        return float(self.c[i]) + r

    def prepare_row(self, P: np.ndarray, h: np.ndarray, r: float) -> float:
        """Load ``c = P h^T``; return ``S = h c + r``."""
        _dot(P, h, out=self.c)
        return float(_dot(h, self.c)) + r

    def fuse(self, P: np.ndarray, x: np.ndarray, innov: float, S: float) -> np.ndarray:
        """Apply the prepared update: ``x += K innov``, ``P -= c c^T / S``; returns ``K``.

        ``S`` must be the value returned by ``prepare_*`` (``> r > 0``).
        """
        k = self.k
        np.multiply(self.c, 1.0 / S, out=k)
        x += k * innov
        o = self.outer
        np.multiply(self._cc, self._cr, out=o)
        o *= 1.0 / S
        P -= o
        return k


def joseph_general(P: np.ndarray, h: np.ndarray, r: float, K: np.ndarray) -> np.ndarray:
    """``(I - K h) P (I - K h)^T + K r K^T`` for any gain ``K`` (new array, symmetrised)."""
    n = P.shape[0]
    A = np.eye(n) - np.outer(K, h)
    out = A @ P @ A.T + r * np.outer(K, K)
    return 0.5 * (out + out.T)
