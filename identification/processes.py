"""Process models of DNN-MRFT: SOIPTD and FOIPTD, batched over processes.

::

    SOIPTD  G(s) = K e^{-tau s} / ((T1 s + 1)(T2 s + 1) s)    attitude, altitude
    FOIPTD  G(s) = K e^{-tau s} / ((T s + 1) s)               lateral (outer loop)
    rate    G(s) = K wn^2 e^{-tau s} / ((s^2 + 2 zeta wn s + wn^2) s)
            an autopilot's closed body-rate loop (any damping) times the integrator to the
            angle: the roll / pitch relay through body-rate setpoints

Every class holds *arrays* of parameters (a batch axis, shape ``(P,)``) so that frequency
responses and simulations run for many processes at once (training data, key-process sets).

Discrete simulation is exact for a zero-order-held input: the rational part is discretised
with the matrix exponential (:func:`scipy.linalg.expm`, batched) and the delay
``tau = n dt + eps`` (``0 <= eps < dt``) is split into an integer sample buffer and an exact
fractional part (split ZOH, equivalent to the modified z-transform)::

    x[k+1] = Phi x[k] + Gamma(dt - eps) u[k-n] + Phi(dt - eps) Gamma(eps) u[k-n-1]
    y[k]   = C x[k]

with ``Gamma(s) = int_0^s e^{A r} dr B``. The output is strictly proper, so a feedback law
``u[k] = f(y[k])`` has no algebraic loop.

The lateral loop is a FOIPTD in cascade with the closed inner (attitude) loop;
:class:`CascadeBatch` composes the frequency response (continuous PD, derivative on the
measurement).

Phases are unwrapped and given for the positive-gain process (``|K|``): the relay sign
convention of a loop with ``K < 0`` is the caller's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import expm

from dynest.identification.parameters import FoiptdModel, SoiptdModel

__all__ = [
    "SoiptdBatch",
    "FoiptdBatch",
    "CascadeBatch",
    "RateLoopBatch",
    "RateLoopModel",
    "DiscreteBatch",
    "mrft_point",
    "simulate_open_loop",
]

FloatArray = NDArray[np.float64]


def _arr(x: ArrayLike) -> FloatArray:
    return np.atleast_1d(np.asarray(x, dtype=float))


def _broadcast(*xs: ArrayLike) -> tuple[FloatArray, ...]:
    return tuple(np.array(a) for a in np.broadcast_arrays(*(_arr(x) for x in xs)))


@dataclass(frozen=True)
class SoiptdBatch:
    """A batch of SOIPTD processes; ``T1`` the fast (propulsion), ``T2`` the slow (drag) lag."""

    K: FloatArray  # noqa: N815 - the paper's symbols
    T1: FloatArray  # noqa: N815
    T2: FloatArray  # noqa: N815
    tau: FloatArray

    @classmethod
    def of(cls, K: ArrayLike, T1: ArrayLike, T2: ArrayLike, tau: ArrayLike) -> SoiptdBatch:  # noqa: N803
        k, t1, t2, d = _broadcast(K, T1, T2, tau)
        if np.any(~np.isfinite(k)) or np.any(k == 0):
            raise ValueError("K must be finite and non-zero")
        if np.any(~(t1 > 0)) or np.any(~(t2 > 0)) or np.any(~(d >= 0)):
            raise ValueError("time constants must be > 0 and delays >= 0")
        return cls(k, t1, t2, d)

    @classmethod
    def from_models(cls, models: list[SoiptdModel]) -> SoiptdBatch:
        return cls.of([m.K for m in models], [m.T_prop_s for m in models],
                      [m.T_drag_s for m in models], [m.tau_s for m in models])

    def models(self) -> list[SoiptdModel]:
        return [SoiptdModel(float(k), float(a), float(b), float(d))
                for k, a, b, d in zip(self.K, self.T1, self.T2, self.tau, strict=True)]

    def __len__(self) -> int:
        return self.K.shape[0]

    def frequency_response(self, w_rad_s: ArrayLike) -> NDArray[np.complex128]:
        """``G(jw)``, shape ``(P, W)`` for ``W`` frequencies."""
        s = 1j * _arr(w_rad_s)[None, :]
        k, t1, t2, d = (a[:, None] for a in (self.K, self.T1, self.T2, self.tau))
        return k * np.exp(-d * s) / ((t1 * s + 1) * (t2 * s + 1) * s)

    def phase(self, w_rad_s: ArrayLike) -> FloatArray:
        """Unwrapped phase of ``|K|``-G, rad, shape ``(P, W)``."""
        w = _arr(w_rad_s)[None, :]
        t1, t2, d = (a[:, None] for a in (self.T1, self.T2, self.tau))
        return -np.pi / 2 - np.arctan(w * t1) - np.arctan(w * t2) - w * d

    def state_space(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Delay-free rational part: ``A (P,3,3)``, ``B (P,3)``, ``C (P,3)``; y = x0."""
        p = len(self)
        a = np.zeros((p, 3, 3))
        a[:, 0, 1] = self.K
        a[:, 1, 1] = -1.0 / self.T2
        a[:, 1, 2] = 1.0 / self.T2
        a[:, 2, 2] = -1.0 / self.T1
        b = np.zeros((p, 3))
        b[:, 2] = 1.0 / self.T1
        c = np.zeros((p, 3))
        c[:, 0] = 1.0
        return a, b, c

    def rate_row(self) -> FloatArray:
        """Row ``R`` with ``dy/dt = R x`` (exact output derivative; a state here)."""
        r = np.zeros((len(self), 3))
        r[:, 1] = self.K
        return r

    @property
    def slowest_time_constant(self) -> FloatArray:
        return np.maximum(np.maximum(self.T1, self.T2), self.tau)

    def scaled(self, gain: ArrayLike = 1.0, time: ArrayLike = 1.0) -> SoiptdBatch:
        """``gain * G(s * time)``: the process in a time unit ``1 / time`` (``time = W0``
        puts the MRFT frequency at 1 rad/s), time constants multiplied by ``time``."""
        g, t = _arr(gain), _arr(time)
        return SoiptdBatch.of(self.K * g / t, self.T1 * t, self.T2 * t, self.tau * t)

    def repeat(self, n: int) -> SoiptdBatch:
        """Each process ``n`` times in a row (for grids over processes)."""
        return SoiptdBatch(*(np.repeat(a, n) for a in (self.K, self.T1, self.T2, self.tau)))

    def take(self, idx: ArrayLike) -> SoiptdBatch:
        return SoiptdBatch(*(a[np.asarray(idx)] for a in (self.K, self.T1, self.T2, self.tau)))


@dataclass(frozen=True)
class FoiptdBatch:
    """A batch of FOIPTD processes."""

    K: FloatArray  # noqa: N815
    T: FloatArray  # noqa: N815
    tau: FloatArray

    @classmethod
    def of(cls, K: ArrayLike, T: ArrayLike, tau: ArrayLike) -> FoiptdBatch:  # noqa: N803
        k, t, d = _broadcast(K, T, tau)
        if np.any(~np.isfinite(k)) or np.any(k == 0):
            raise ValueError("K must be finite and non-zero")
        if np.any(~(t > 0)) or np.any(~(d >= 0)):
            raise ValueError("time constants must be > 0 and delays >= 0")
        return cls(k, t, d)

    @classmethod
    def from_models(cls, models: list[FoiptdModel]) -> FoiptdBatch:
        return cls.of([m.K for m in models], [m.T_s for m in models], [m.tau_s for m in models])

    def models(self) -> list[FoiptdModel]:
        return [FoiptdModel(float(k), float(t), float(d))
                for k, t, d in zip(self.K, self.T, self.tau, strict=True)]

    def __len__(self) -> int:
        return self.K.shape[0]

    def frequency_response(self, w_rad_s: ArrayLike) -> NDArray[np.complex128]:
        s = 1j * _arr(w_rad_s)[None, :]
        k, t, d = (a[:, None] for a in (self.K, self.T, self.tau))
        return k * np.exp(-d * s) / ((t * s + 1) * s)

    def phase(self, w_rad_s: ArrayLike) -> FloatArray:
        w = _arr(w_rad_s)[None, :]
        t, d = self.T[:, None], self.tau[:, None]
        return -np.pi / 2 - np.arctan(w * t) - w * d

    def state_space(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        p = len(self)
        a = np.zeros((p, 2, 2))
        a[:, 0, 1] = self.K
        a[:, 1, 1] = -1.0 / self.T
        b = np.zeros((p, 2))
        b[:, 1] = 1.0 / self.T
        c = np.zeros((p, 2))
        c[:, 0] = 1.0
        return a, b, c

    def rate_row(self) -> FloatArray:
        r = np.zeros((len(self), 2))
        r[:, 1] = self.K
        return r

    @property
    def slowest_time_constant(self) -> FloatArray:
        return np.maximum(self.T, self.tau)

    def scaled(self, gain: ArrayLike = 1.0, time: ArrayLike = 1.0) -> FoiptdBatch:
        """``gain * G(s * time)`` (see :meth:`SoiptdBatch.scaled`)."""
        g, t = _arr(gain), _arr(time)
        return FoiptdBatch.of(self.K * g / t, self.T * t, self.tau * t)

    def repeat(self, n: int) -> FoiptdBatch:
        """Each process ``n`` times in a row (for grids over processes)."""
        return FoiptdBatch(*(np.repeat(a, n) for a in (self.K, self.T, self.tau)))

    def take(self, idx: ArrayLike) -> FoiptdBatch:
        return FoiptdBatch(*(a[np.asarray(idx)] for a in (self.K, self.T, self.tau)))


@dataclass(frozen=True, slots=True)
class RateLoopModel:
    """A closed body-rate loop seen from its rate setpoint to the Euler angle::

        G(s) = K wn^2 e^{-tau s} / ((s^2 + 2 zeta wn s + wn^2) s)

    ``K`` the loop's DC gain (1 for a rate loop that tracks its setpoint; the angle per rate
    setpoint integrates it), ``wn`` its natural frequency (rad/s), ``zeta`` its damping
    (below 1: the overshoot of an underdamped loop), ``tau`` the link and loop delays."""

    K: float  # noqa: N815
    wn_rad_s: float
    zeta: float
    tau_s: float

    @property
    def overshoot(self) -> float:
        """Step overshoot of the rate loop (fraction; 0 for ``zeta >= 1``)."""
        z = self.zeta
        return 0.0 if z >= 1 else float(np.exp(-np.pi * z / np.sqrt(1 - z * z)))


@dataclass(frozen=True)
class RateLoopBatch:
    """A batch of :class:`RateLoopModel` processes (the ``rate`` form above)."""

    K: FloatArray  # noqa: N815
    wn: FloatArray
    zeta: FloatArray
    tau: FloatArray

    @classmethod
    def of(cls, K: ArrayLike, wn: ArrayLike, zeta: ArrayLike, tau: ArrayLike  # noqa: N803
           ) -> RateLoopBatch:
        k, w, z, d = _broadcast(K, wn, zeta, tau)
        if np.any(~np.isfinite(k)) or np.any(k == 0):
            raise ValueError("K must be finite and non-zero")
        if np.any(~(w > 0)) or np.any(~(z > 0)) or np.any(~(d >= 0)):
            raise ValueError("wn and zeta must be > 0 and delays >= 0")
        return cls(k, w, z, d)

    @classmethod
    def from_models(cls, models: list[RateLoopModel]) -> RateLoopBatch:
        return cls.of([m.K for m in models], [m.wn_rad_s for m in models],
                      [m.zeta for m in models], [m.tau_s for m in models])

    def models(self) -> list[RateLoopModel]:
        return [RateLoopModel(float(k), float(w), float(z), float(d))
                for k, w, z, d in zip(self.K, self.wn, self.zeta, self.tau, strict=True)]

    def __len__(self) -> int:
        return self.K.shape[0]

    def frequency_response(self, w_rad_s: ArrayLike) -> NDArray[np.complex128]:
        s = 1j * _arr(w_rad_s)[None, :]
        k, wn, z, d = (a[:, None] for a in (self.K, self.wn, self.zeta, self.tau))
        return k * wn ** 2 * np.exp(-d * s) / ((s * s + 2 * z * wn * s + wn ** 2) * s)

    def phase(self, w_rad_s: ArrayLike) -> FloatArray:
        """Unwrapped phase of ``|K|``-G (monotone decreasing in ``w``), rad, ``(P, W)``."""
        w = _arr(w_rad_s)[None, :]
        wn, z, d = (a[:, None] for a in (self.wn, self.zeta, self.tau))
        return -np.pi / 2 - np.arctan2(2 * z * wn * w, wn ** 2 - w ** 2) - w * d

    def state_space(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """States ``[angle, rate, d rate/dt]``; y = x0."""
        p = len(self)
        a = np.zeros((p, 3, 3))
        a[:, 0, 1] = self.K
        a[:, 1, 2] = 1.0
        a[:, 2, 1] = -self.wn ** 2
        a[:, 2, 2] = -2 * self.zeta * self.wn
        b = np.zeros((p, 3))
        b[:, 2] = self.wn ** 2
        c = np.zeros((p, 3))
        c[:, 0] = 1.0
        return a, b, c

    def rate_row(self) -> FloatArray:
        r = np.zeros((len(self), 3))
        r[:, 1] = self.K
        return r

    @property
    def slowest_time_constant(self) -> FloatArray:
        """The envelope's decay time ``1 / (zeta wn)`` (real poles: the slow one), or tau."""
        z = self.zeta
        slow = np.where(z < 1, 1 / (z * self.wn),
                        1 / (self.wn * (z - np.sqrt(np.maximum(z * z - 1, 0.0)))))
        return np.maximum(slow, self.tau)

    def scaled(self, gain: ArrayLike = 1.0, time: ArrayLike = 1.0) -> RateLoopBatch:
        """``gain * G(s * time)`` (see :meth:`SoiptdBatch.scaled`)."""
        g, t = _arr(gain), _arr(time)
        return RateLoopBatch.of(self.K * g / t, self.wn / t, self.zeta, self.tau * t)

    def repeat(self, n: int) -> RateLoopBatch:
        return RateLoopBatch(*(np.repeat(a, n) for a in (self.K, self.wn, self.zeta, self.tau)))

    def take(self, idx: ArrayLike) -> RateLoopBatch:
        return RateLoopBatch(*(a[np.asarray(idx)] for a in (self.K, self.wn, self.zeta, self.tau)))


@dataclass(frozen=True)
class CascadeBatch:
    """Lateral loop: FOIPTD ``outer`` driven by the closed inner loop.

    Inner loop: PD with derivative on the measurement, ``u = Kc (r - y) - Kc Td dy/dt`` on the
    SOIPTD ``inner``; closed-loop ``T_in = Kc G_in / (1 + Kc (1 + Td s) G_in)``. The lateral
    process seen by the outer relay is ``G_out T_in`` (frequency domain, continuous PD).
    """

    inner: SoiptdBatch
    inner_kc: FloatArray
    inner_td_s: FloatArray
    outer: FoiptdBatch

    def __len__(self) -> int:
        return len(self.outer)

    def frequency_response(self, w_rad_s: ArrayLike) -> NDArray[np.complex128]:
        w = _arr(w_rad_s)
        gi = self.inner.frequency_response(w)
        kc, td = self.inner_kc[:, None], self.inner_td_s[:, None]
        t_in = kc * gi / (1 + kc * (1 + td * 1j * w[None, :]) * gi)
        return self.outer.frequency_response(w) * t_in

    def phase(self, w_rad_s: ArrayLike) -> FloatArray:
        """Unwrapped along the frequency axis: pass a fine increasing grid."""
        w = _arr(w_rad_s)
        g = self.frequency_response(w)
        inner = np.unwrap(np.angle(g / self.outer.frequency_response(w)), axis=1)
        return self.outer.phase(w) + inner


def mrft_point(process, beta: ArrayLike, *, w_lo: float = 1e-4, w_hi: float = 1e5,
               iterations: int = 80) -> tuple[FloatArray, FloatArray]:
    """Harmonic balance of the MRFT: ``W0`` with ``arg G(jW0) = -pi + arcsin(beta)``.

    ``beta`` a scalar or one per process. Returns ``(W0_rad_s, |G(jW0)|)`` per process; the
    describing function of the relay gives the amplitude ``a0 = 4 h |G(jW0)| / pi``.
    Bisection on ``log w`` (the phase is monotone for SOIPTD / FOIPTD; a cascade is searched
    on a fine grid of its unwrapped phase); a process that never reaches the phase (FOIPTD
    without delay and ``beta < 0``) gets ``W0 = nan``.
    """
    n = len(process)
    target = -np.pi + np.arcsin(np.broadcast_to(np.asarray(beta, dtype=float), (n,)))
    lo = np.full(n, np.log(w_lo))
    hi = np.full(n, np.log(w_hi))
    if isinstance(process, CascadeBatch):
        grid = np.exp(np.linspace(lo[0], hi[0], 4000))
        ph = process.phase(grid)
        below = ph < target[:, None]
        first = np.where(below.any(axis=1), below.argmax(axis=1), -1)
        w0 = np.full(n, np.nan)
        ok = first > 0
        i = first[ok]
        rows = np.nonzero(ok)[0]
        p0, p1 = ph[rows, i - 1], ph[rows, i]
        lw0, lw1 = np.log(grid[i - 1]), np.log(grid[i])
        w0[ok] = np.exp(lw0 + (target[rows] - p0) / (p1 - p0) * (lw1 - lw0))
    else:
        ok = _diag_phase(process, np.exp(hi)) < target
        for _ in range(iterations):
            mid = 0.5 * (lo + hi)
            above = _diag_phase(process, np.exp(mid)) > target
            lo = np.where(above, mid, lo)
            hi = np.where(above, hi, mid)
        w0 = np.where(ok, np.exp(0.5 * (lo + hi)), np.nan)
    mag = np.full(n, np.nan)
    good = np.isfinite(w0)
    mag[good] = _diag_magnitude(process, w0, good)
    return w0, mag


def _diag_phase(process, w: FloatArray) -> FloatArray:
    """Phase of process ``i`` at its own frequency ``w[i]``."""
    if isinstance(process, SoiptdBatch):
        return (-np.pi / 2 - np.arctan(w * process.T1) - np.arctan(w * process.T2)
                - w * process.tau)
    if isinstance(process, RateLoopBatch):
        wn, z = process.wn, process.zeta
        return -np.pi / 2 - np.arctan2(2 * z * wn * w, wn ** 2 - w ** 2) - w * process.tau
    return -np.pi / 2 - np.arctan(w * process.T) - w * process.tau


def _diag_magnitude(process, w: FloatArray, mask: NDArray[np.bool_]) -> FloatArray:
    """``|G_i(j w_i)|`` for the masked processes."""
    w = w[mask]
    if isinstance(process, SoiptdBatch):
        k, t1, t2 = process.K[mask], process.T1[mask], process.T2[mask]
        return np.abs(k) / (w * np.hypot(1, w * t1) * np.hypot(1, w * t2))
    if isinstance(process, FoiptdBatch):
        return np.abs(process.K[mask]) / (w * np.hypot(1, w * process.T[mask]))
    if isinstance(process, RateLoopBatch):
        k, wn, z = process.K[mask], process.wn[mask], process.zeta[mask]
        return np.abs(k) * wn ** 2 / (w * np.hypot(wn ** 2 - w ** 2, 2 * z * wn * w))
    idx = np.nonzero(mask)[0]
    return np.array([abs(_row(process, i).frequency_response(wi)[0, 0])
                     for i, wi in zip(idx, w, strict=True)])


def _row(process, i: int):
    if isinstance(process, SoiptdBatch):
        return SoiptdBatch(process.K[i:i + 1], process.T1[i:i + 1], process.T2[i:i + 1],
                           process.tau[i:i + 1])
    if isinstance(process, FoiptdBatch):
        return FoiptdBatch(process.K[i:i + 1], process.T[i:i + 1], process.tau[i:i + 1])
    return CascadeBatch(_row(process.inner, i), process.inner_kc[i:i + 1],
                        process.inner_td_s[i:i + 1], _row(process.outer, i))


def _gamma(a: FloatArray, b: FloatArray, s: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``(e^{A s}, int_0^s e^{A r} dr B)`` per process (batched augmented expm)."""
    p, n, _ = a.shape
    m = np.zeros((p, n + 1, n + 1))
    m[:, :n, :n] = a
    m[:, :n, n] = b
    e = expm(m * s[:, None, None])
    return e[:, :n, :n], e[:, :n, n]


class DiscreteBatch:
    """Exact ZOH simulation of a batch of processes with input delay, stepped sample by sample.

    ``output()`` is ``y[k]``; ``advance(u)`` applies ``u[k]`` (held over ``[k dt, (k+1) dt)``)
    and moves to ``k + 1``. State shape ``(P, n)``; delay buffer ``(P, n_delay_max + 2)``.
    """

    def __init__(self, process, dt_s: float) -> None:
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
        a, b, c = process.state_space()
        tau = np.asarray(process.tau, dtype=float)
        self.dt_s = float(dt_s)
        n_int = np.floor(tau / dt_s + 1e-9).astype(int)
        eps = np.clip(tau - n_int * dt_s, 0.0, dt_s)
        eps = np.where(eps < 1e-12 * dt_s, 0.0, eps)
        phi, _ = _gamma(a, b, np.full(len(tau), dt_s))
        phi_late, g_late = _gamma(a, b, dt_s - eps)
        _, g_early = _gamma(a, b, eps)
        self.phi = phi
        self.b_now = g_late                                   # multiplies u[k - n]
        self.b_prev = np.einsum("pij,pj->pi", phi_late, g_early)  # multiplies u[k - n - 1]
        self.c = c
        self.rate = process.rate_row()
        self.n_delay = n_int
        self._len = int(n_int.max()) + 2
        self._rows = np.arange(len(tau))
        self.reset()

    def take(self, idx: ArrayLike) -> DiscreteBatch:
        """The discretisation of ``process.take(idx)`` without recomputing it (the matrix
        exponentials are per process, so gathering them gives the same numbers)."""
        idx = np.asarray(idx)
        out = object.__new__(DiscreteBatch)
        out.dt_s = self.dt_s
        for name in ("phi", "b_now", "b_prev", "c", "rate", "n_delay"):
            setattr(out, name, getattr(self, name)[idx])
        out._len = int(out.n_delay.max()) + 2 if out.n_delay.size else 2
        out._rows = np.arange(out.n_delay.size)
        out.reset()
        return out

    def reset(self, x0: FloatArray | None = None) -> None:
        p, n = self.c.shape
        self.x = np.zeros((p, n)) if x0 is None else np.array(x0, dtype=float)
        self._buf = np.zeros((p, self._len))
        self.k = 0

    def output(self) -> FloatArray:
        return np.einsum("pi,pi->p", self.c, self.x)

    def output_rate(self) -> FloatArray:
        """Exact ``dy/dt`` at the sample instant (the rate a gyro would measure)."""
        return np.einsum("pi,pi->p", self.rate, self.x)

    def advance(self, u: ArrayLike) -> None:
        u = np.broadcast_to(np.asarray(u, dtype=float), (self.x.shape[0],))
        k = self.k
        self._buf[:, k % self._len] = u
        # the buffer is longer than any delay: a not-yet-written slot still holds 0
        u_now = self._buf[self._rows, (k - self.n_delay) % self._len]
        u_prev = self._buf[self._rows, (k - self.n_delay - 1) % self._len]
        self.x = (np.einsum("pij,pj->pi", self.phi, self.x)
                  + self.b_now * u_now[:, None] + self.b_prev * u_prev[:, None])
        self.k = k + 1


def simulate_open_loop(process, u: ArrayLike, dt_s: float) -> FloatArray:
    """Response ``y[k]`` to the held input ``u`` (shape ``(N,)`` or ``(P, N)``); ``(P, N)``."""
    sim = DiscreteBatch(process, dt_s)
    u = np.asarray(u, dtype=float)
    u = np.broadcast_to(u, (len(process), u.shape[-1]))
    y = np.empty(u.shape)
    for k in range(u.shape[1]):
        y[:, k] = sim.output()
        sim.advance(u[:, k])
    return y
