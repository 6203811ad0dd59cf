"""The modified relay feedback test (MRFT), sample driven and batched over loops.

The law (paper eq. eq_mrft_algorithm), on the error ``e = r - y``::

    u = +h  if e >= b1, or (e > -b2 and previous u = +h)
    u = -h  if e <= -b2, or (e < b1 and previous u = -h)
    b1 = -beta e_min,  b2 = beta e_max

``e_max`` (``e_min``) is the extremum of the error reached since the last switch to ``+h``
(``-h``). With ``beta < 0`` the threshold lies on the same side as that extremum, so taking
the running extremum at face value chatters right after a switch. Two guards, as in flight
code:

* peak confirmation: an extremum counts only once ``peak_confirm_samples`` successive
  samples have failed to exceed it (and, optionally, the error has moved back by at least
  ``peak_noise_band``); a later sample beyond it re-opens the search;
* a post-switch hold-off of ``holdoff_s`` during which no switch happens.

Relay bias: with an integrating process the plant input averages to zero over a steady
cycle, so a constant input disturbance ``b`` is balanced by the relay's duty cycle,
``mean(u) = h (N+ - N-) / (N+ + N-) = -b``. Each complete cycle (``-h -> +h`` to the next)
updates the estimate; with ``bias_compensation`` the offset is fed back into the output
(``u = comp +/- h``), which recentres the duty cycle.

Limits: the output is clamped to ``+/- output_limit`` (0 disables) and the test aborts when
``|e|`` leaves ``error_envelope`` (0 disables) or a non-finite error arrives; an aborted loop
outputs 0 and keeps its :data:`ABORT_REASONS` code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dynest.identification.processes import DiscreteBatch

__all__ = [
    "MrftConfig",
    "MrftBatch",
    "Mrft",
    "SwitchEvent",
    "MrftTrace",
    "ABORT_REASONS",
    "simulate_mrft",
    "output_sample_ticks",
]

ABORT_REASONS = ("", "error_envelope", "non_finite_error")
_ENVELOPE, _NON_FINITE = 1, 2


@dataclass(frozen=True, slots=True)
class MrftConfig:
    """MRFT settings; buildable by :func:`dynest.companion.config.from_mapping`."""

    beta: float = -0.73
    h: float = 0.1  # relay amplitude, input units
    peak_confirm_samples: int = 5
    peak_noise_band: float = 0.0  # error units; 0 = samples only
    holdoff_s: float = 0.02
    bias_compensation: bool = False
    bias_gain: float = 1.0  # fraction of a cycle's duty-cycle estimate fed back
    output_limit: float = 0.0  # 0 = no clamp
    error_envelope: float = 0.0  # 0 = no abort

    def __post_init__(self) -> None:
        if not -1.0 < self.beta < 1.0:
            raise ValueError(f"beta must be in (-1, 1), got {self.beta!r}")
        if not self.h > 0:
            raise ValueError(f"h must be > 0, got {self.h!r}")
        if self.peak_confirm_samples < 1:
            raise ValueError("peak_confirm_samples must be >= 1")
        for name in ("peak_noise_band", "holdoff_s", "output_limit", "error_envelope"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0 <= self.bias_gain <= 1:
            raise ValueError(f"bias_gain must be in [0, 1], got {self.bias_gain!r}")


class MrftBatch:
    """``P`` independent relays stepped together: ``step(e) -> u``, all arrays of shape (P,)."""

    def __init__(self, config: MrftConfig, n: int, dt_s: float) -> None:
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
        self.config = config
        self.dt_s = float(dt_s)
        self.n = int(n)
        self._holdoff = int(np.ceil(config.holdoff_s / dt_s - 1e-9))
        self.sign = np.zeros(n, dtype=np.int8)  # 0 = not started
        self.extremum = np.zeros(n)
        self.fails = np.zeros(n, dtype=np.int64)
        self.since_switch = np.zeros(n, dtype=np.int64)
        self.abort = np.zeros(n, dtype=np.int8)
        self.compensation = np.zeros(n)
        self.bias_estimate = np.zeros(n)  # estimated input disturbance, input units
        self.cycles = np.zeros(n, dtype=np.int64)  # completed -h -> +h cycles
        self._n_plus = np.zeros(n, dtype=np.int64)
        self._n_minus = np.zeros(n, dtype=np.int64)
        self._in_cycle = np.zeros(n, dtype=bool)

    def step(self, e: ArrayLike) -> NDArray[np.float64]:
        cfg = self.config
        e = np.broadcast_to(np.asarray(e, dtype=float), (self.n,))
        bad = ~np.isfinite(e)
        self.abort = np.where((self.abort == 0) & bad, _NON_FINITE, self.abort).astype(np.int8)
        if cfg.error_envelope > 0:
            out = (self.abort == 0) & (np.abs(np.where(bad, 0.0, e)) > cfg.error_envelope)
            self.abort = np.where(out, _ENVELOPE, self.abort).astype(np.int8)
        live = self.abort == 0
        e = np.where(bad, 0.0, e)

        start = live & (self.sign == 0)
        self.sign = np.where(start, np.where(e >= 0, 1, -1), self.sign).astype(np.int8)
        self.extremum = np.where(start, e, self.extremum)

        plus = self.sign > 0
        # signed so that "beyond the extremum" is always larger: max for +h, -min for -h
        se = np.where(plus, e, -e)
        sx = np.where(plus, self.extremum, -self.extremum)
        beyond = se > sx
        self.extremum = np.where(beyond & live, e, self.extremum)
        sx = np.maximum(sx, se)
        self.fails = np.where(beyond, 0, self.fails + 1)
        confirmed = (self.fails >= cfg.peak_confirm_samples) & (sx - se >= cfg.peak_noise_band)
        # +h -> -h when e <= -b2 = -beta e_max; -h -> +h when e >= b1 = -beta e_min
        crossed = se <= -cfg.beta * sx
        self.since_switch += 1
        switch = live & ~start & confirmed & crossed & (self.since_switch > self._holdoff)

        n_pl = self._n_plus + (plus & live)
        n_mi = self._n_minus + (~plus & live)
        up = switch & ~plus  # -h -> +h: a cycle boundary
        done = up & self._in_cycle
        if np.any(done):
            mean_rel = cfg.h * (n_pl - n_mi) / np.maximum(n_pl + n_mi, 1)
            self.bias_estimate = np.where(done, -(self.compensation + mean_rel),
                                          self.bias_estimate)
            if cfg.bias_compensation:
                self.compensation = np.where(
                    done, self.compensation + cfg.bias_gain * mean_rel, self.compensation)
            self.cycles += done
        self._in_cycle |= up
        self._n_plus = np.where(up, 0, n_pl)
        self._n_minus = np.where(up, 0, n_mi)

        self.sign = np.where(switch, -self.sign, self.sign).astype(np.int8)
        self.extremum = np.where(switch, e, self.extremum)
        self.fails = np.where(switch, 0, self.fails)
        self.since_switch = np.where(switch, 0, self.since_switch)
        self.last_switch = switch

        u = self.compensation + cfg.h * self.sign
        if cfg.output_limit > 0:
            u = np.clip(u, -cfg.output_limit, cfg.output_limit)
        return np.where(live, u, 0.0)

    @property
    def abort_reasons(self) -> list[str]:
        return [ABORT_REASONS[int(a)] for a in self.abort]


@dataclass(frozen=True, slots=True)
class SwitchEvent:
    index: int  # sample index of the switch
    t_s: float
    to_sign: int  # +1: switched to +h; -1: to -h
    extremum: float  # the confirmed error extremum that set the threshold


@dataclass
class Mrft:
    """One loop's relay, floats in and out, with the switch history."""

    config: MrftConfig
    dt_s: float
    events: list[SwitchEvent] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._core = MrftBatch(self.config, 1, self.dt_s)
        self._k = 0

    def step(self, e: float) -> float:
        ext = float(self._core.extremum[0])
        u = float(self._core.step(e)[0])
        if self._core.last_switch[0]:
            self.events.append(SwitchEvent(self._k, self._k * self.dt_s,
                                           int(self._core.sign[0]), ext))
        self._k += 1
        return u

    @property
    def abort_reason(self) -> str:
        return self._core.abort_reasons[0]

    @property
    def bias_estimate(self) -> float:
        return float(self._core.bias_estimate[0])

    @property
    def cycles(self) -> int:
        return int(self._core.cycles[0])


@dataclass(frozen=True)
class MrftTrace:
    """Traces of a batch run, each ``(P, N)``: measured output, relay output and sign."""

    dt_s: float
    y: NDArray[np.float64]
    u: NDArray[np.float64]
    sign: NDArray[np.int8]
    abort_reasons: list[str]
    bias_estimate: NDArray[np.float64]


def output_sample_ticks(n_samples: int, dt_s: float, output_rate_hz: float,
                        phase: float = 0.0) -> NDArray[np.int64]:
    """Grid ticks at which a stream of ``output_rate_hz`` delivers a new measurement:
    sample ``m`` is taken at ``(m + phase) / output_rate_hz`` and lands on the last grid tick
    at or before that time (``0 <= phase < 1``). Covers ``[0, n_samples)`` and one sample
    beyond it (the ticks after the last sample within are processed with that one)."""
    if not (math.isfinite(output_rate_hz) and 0 < output_rate_hz <= 1.0 / dt_s * (1 + 1e-9)):
        raise ValueError(f"output_rate_hz must be in (0, 1/dt_s], got {output_rate_hz!r}")
    if not 0 <= phase < 1:
        raise ValueError(f"phase must be in [0, 1), got {phase!r}")
    period = 1.0 / (output_rate_hz * dt_s)  # grid ticks per output sample
    m = np.arange(int(math.ceil(n_samples / period)) + 2)
    ticks = np.unique(np.floor((m + phase) * period + 1e-9).astype(np.int64))
    last = int(np.searchsorted(ticks, n_samples - 1))  # first sample at or after the end
    return ticks[:last + 1]


def simulate_mrft(process, config: MrftConfig, dt_s: float, n_samples: int, *,
                  input_bias: ArrayLike = 0.0, noise_std: ArrayLike = 0.0,
                  reference: float = 0.0, rng: np.random.Generator | None = None,
                  output_rate_hz: float | None = None, output_phase: float = 0.0,
                  input_disturbance: ArrayLike | None = None) -> MrftTrace:
    """Run the MRFT in closed loop with a batch of processes (exact discrete simulation).

    ``input_bias`` is a constant disturbance added to the plant input (a trim error);
    ``input_disturbance`` (``(P, n_samples)``, optional) a time-varying one added on top, one
    value per grid tick (a gust's force in input units);
    ``noise_std`` white noise on the measured output (per process or scalar); ``y`` is
    the measured (noisy) output.

    ``output_rate_hz`` (``None``: a measurement every grid tick): the output is measured at
    that rate only (:func:`output_sample_ticks`) and the relay runs as the product's
    fixed-rate relay does (``identification.experiment``, "Fixed-rate relay"): a measurement
    advances every grid tick up to its own with its value, the relay steps each of those
    ticks, and the plant receives the last tick's output from that measurement on (it holds
    until the next one). The recorded ``y`` therefore repeats each measurement over the
    ticks before it, as the experiment's record does.
    """
    sim = DiscreteBatch(process, dt_s)
    p = len(process)
    relay = MrftBatch(config, p, dt_s)
    bias = np.broadcast_to(np.asarray(input_bias, dtype=float), (p,))
    sd = np.broadcast_to(np.asarray(noise_std, dtype=float), (p,))
    if input_disturbance is not None:
        dist = np.asarray(input_disturbance, dtype=float)
        if dist.shape != (p, n_samples):
            raise ValueError(f"input_disturbance must have shape {(p, n_samples)}, "
                             f"got {dist.shape}")
        dist = dist + bias[:, None]
    else:
        dist = None
    noisy = bool(np.any(sd > 0))
    if noisy and rng is None:
        raise ValueError("noise_std > 0 needs an rng (determinism)")
    y = np.empty((p, n_samples))
    u = np.empty((p, n_samples))
    sign = np.empty((p, n_samples), dtype=np.int8)
    if output_rate_hz is None or output_rate_hz * dt_s >= 1.0 - 1e-9:
        noise = rng.standard_normal((p, n_samples)) * sd[:, None] if noisy else None
        for k in range(n_samples):
            yk = sim.output()
            if noise is not None:
                yk = yk + noise[:, k]
            uk = relay.step(reference - yk)
            sim.advance(uk + (bias if dist is None else dist[:, k]))
            y[:, k], u[:, k], sign[:, k] = yk, uk, relay.sign
        return MrftTrace(dt_s, y, u, sign, relay.abort_reasons, relay.bias_estimate.copy())
    ticks = output_sample_ticks(n_samples, dt_s, float(output_rate_hz), output_phase)
    noise = rng.standard_normal((p, ticks.size)) * sd[:, None] if noisy else None
    u_applied = np.zeros(p)
    k = 0  # the plant's tick
    first = 0  # first grid tick not yet processed by the relay
    for m, tick in enumerate(ticks):
        while k < tick:
            sim.advance(u_applied + (bias if dist is None or k >= n_samples else dist[:, k]))
            k += 1
        ym = sim.output()
        if noise is not None:
            ym = ym + noise[:, m]
        e = reference - ym
        for j in range(first, min(int(tick), n_samples - 1) + 1):
            uj = relay.step(e)
            y[:, j], u[:, j], sign[:, j] = ym, uj, relay.sign
            u_applied = uj
        first = int(tick) + 1
    return MrftTrace(dt_s, y, u, sign, relay.abort_reasons, relay.bias_estimate.copy())
