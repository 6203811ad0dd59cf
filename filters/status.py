"""One status record per aiding source (after PX4's ``EstimatorAidSource{1,2,3}d``).

:func:`fill_status` is the one helper that fills it: per axis the observation, its variance,
the innovation (observation - prediction), the innovation variance ``S`` and the test
ratio ``innov^2 / (gate^2 S)``. A ratio above 1 or any non-finite value marks the sample
``rejected``: the attitude and the position then fuse no axis, as EKF2 does for multi-axis
sources; the gyro and the accelerometer fall back to per-axis sequential updates (each
axis gated on its own), ``rejected`` if any axis was. ``fused`` is set by the caller after
an update actually ran, with ``time_last_fuse_us``.

``consecutive_rejected`` / ``time_first_rejected_us`` describe the current streak of
rejected samples (reset by a passing one); a source that resets its state after a long
streak (the TDEKF position, see :mod:`dynest.filters.translational.position`) counts it in
``reset_counter`` with ``time_last_reset_us`` and ``reset_reason`` (the product publishes the
counter as ODOMETRY ``reset_counter``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["AidSourceStatus", "fill_status", "mark_fused", "test_ratio"]


@dataclass(slots=True)
class AidSourceStatus:
    """Latest fusion attempt of one measurement source (tuples: one entry per axis)."""

    name: str
    timestamp_us: int = 0
    observation: tuple[float, ...] = ()
    observation_variance: tuple[float, ...] = ()
    innovation: tuple[float, ...] = ()
    innovation_variance: tuple[float, ...] = ()
    test_ratio: tuple[float, ...] = ()
    rejected: bool = False
    fused: bool = False
    time_last_fuse_us: int | None = None
    n_fused: int = 0
    n_rejected: int = 0
    consecutive_rejected: int = 0
    time_first_rejected_us: int | None = None
    reset_counter: int = 0
    time_last_reset_us: int | None = None
    reset_reason: str | None = None


def test_ratio(innov: float, innov_var: float, gate: float) -> float:
    """``innov^2 / (gate^2 S)``; inf for a non-positive ``S``, NaN stays NaN (rejects)."""
    return innov * innov / (gate * gate * innov_var) if innov_var > 0.0 else math.inf


def fill_status(
    st: AidSourceStatus,
    t_us: int,
    obs: tuple[float, ...],
    obs_var: tuple[float, ...],
    innov: tuple[float, ...],
    innov_var: tuple[float, ...],
    gate: float,
) -> bool:
    """Fill ``st`` for one attempt; return True when the sample passes the gate."""
    ratios = []
    ok = True
    g2 = gate * gate
    for v, s in zip(innov, innov_var, strict=True):
        r = v * v / (g2 * s) if s > 0.0 else math.inf
        if not r <= 1.0:  # NaN compares False: rejects
            ok = False
        ratios.append(r)
    st.timestamp_us = t_us
    st.observation = obs
    st.observation_variance = obs_var
    st.innovation = innov
    st.innovation_variance = innov_var
    st.test_ratio = tuple(ratios)
    st.rejected = not ok
    st.fused = False
    if ok:
        st.consecutive_rejected = 0
    else:
        st.n_rejected += 1
        if not st.consecutive_rejected:
            st.time_first_rejected_us = t_us
        st.consecutive_rejected += 1
    return ok


def mark_fused(st: AidSourceStatus, t_us: int) -> None:
    st.fused = True
    st.time_last_fuse_us = t_us
    st.n_fused += 1
