"""Motion capture (OptiTrack class): pose at its own rate, white noise, fixed latency.

Measurement instants lie on the simulated clock, independent of the tick that calls
:meth:`Mocap.update`: instant ``k`` is ``t_k = phase_us + round(k * 1e6 / rate_hz)`` us.
The pose at ``t_k`` is interpolated between the two truths bracketing it (linear position,
normalised-lerp attitude), noise is added (position: white, per axis, ``noise_std_m``;
attitude: a body-frame rotation vector with per-axis std ``attitude_noise_std_rad``) and
the sample is delivered ``latency_s`` later, stamped ``t_us = t_k + latency_us`` (exact,
even when that falls between ticks) and ``t_measured_us = t_k``. A sample is dropped with
probability ``dropout_probability`` (independent per sample). ``stamp_jitter_std_s``
(0 by default) makes the stamp ``t_measured_us`` differ from the instant the pose was taken
by white Gaussian noise (clipped to +-3 std, to less than half the period and to the
latency, so stamps stay in order and before delivery): the camera-to-clock jitter of a real
system, an error the product cannot see. Its draws come from a child generator spawned only
when it is on, so the other streams are unchanged. Down-sampling, e.g. to a
10 Hz RTK/UWB-like position source, is ``rate_hz = 10``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from dynest.tools.sim.samples import MocapSample, VehicleTruth

__all__ = ["MocapConfig", "Mocap"]

_BLOCK = 256


@dataclass(frozen=True)
class MocapConfig:
    """Motion-capture parameters (SI units)."""

    enabled: bool = True
    rate_hz: float = 300.0
    latency_s: float = 0.004  # delivery time minus measurement time
    noise_std_m: float = 0.0003  # per axis
    attitude_noise_std_rad: float = 0.001  # per body axis (rotation vector)
    dropout_probability: float = 0.0  # per sample
    phase_s: float = 0.0  # first measurement instant after t = 0, in [0, 1 / rate_hz)
    stamp_jitter_std_s: float = 0.0  # stamp minus the true instant, white (module docstring)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and 0.1 <= self.rate_hz <= 10_000.0):
            raise ValueError(f"mocap.rate_hz must be in [0.1, 10000], got {self.rate_hz}")
        if not (math.isfinite(self.latency_s) and 0.0 <= self.latency_s <= 1.0):
            raise ValueError(f"mocap.latency_s must be in [0, 1] s, got {self.latency_s}")
        for name in ("noise_std_m", "attitude_noise_std_rad"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"mocap.{name} must be in [0, 1], got {v}")
        if not 0.0 <= self.dropout_probability < 1.0:
            raise ValueError(
                f"mocap.dropout_probability must be in [0, 1), got {self.dropout_probability}"
            )
        j = self.stamp_jitter_std_s
        if not (math.isfinite(j) and 0.0 <= j <= 0.01):
            raise ValueError(f"mocap.stamp_jitter_std_s must be in [0, 0.01] s, got {j}")
        if not 0.0 <= self.phase_s < 1.0 / self.rate_hz:
            raise ValueError(
                f"mocap.phase_s must be in [0, 1/rate_hz = {1.0 / self.rate_hz:g}) s, "
                f"got {self.phase_s}"
            )


class Mocap:
    """``Mocap(config, rng).update(truth) -> MocapSample | None``, called every tick.

    Returns the sample whose delivery time has been reached during this call, else None.
    At most one sample is returned per call: if several fall due (a rate above the tick
    rate), the newest is returned and the older ones are counted in ``superseded``.
    """

    def __init__(self, config: MocapConfig, rng: np.random.Generator):
        self.config = config
        self._rng = rng
        self._lat_us = int(round(config.latency_s * 1e6))
        self._phase_us = int(round(config.phase_s * 1e6))
        self._period_us = 1e6 / config.rate_hz
        self._k: int | None = None
        self._next_us = 0
        self._prev: VehicleTruth | None = None
        self._pending: deque[MocapSample] = deque()
        self._noise: list[list[float]] = []
        self._uniform: list[float] = []
        self._j = _BLOCK
        self.dropped = 0
        self.superseded = 0
        j = config.stamp_jitter_std_s
        self._jitter_rng = rng.spawn(1)[0] if j > 0.0 else None
        self._jitter_us = j * 1e6
        self._jitter_max_us = min(3.0 * j * 1e6, 0.5 * self._period_us - 1.0,
                                  float(self._lat_us))
        self._jitter: list[float] = []

    def _instant(self, k: int) -> int:
        return self._phase_us + int(round(k * self._period_us))

    def _refill(self) -> None:
        c = self.config
        scale = np.array([c.noise_std_m] * 3 + [c.attitude_noise_std_rad] * 3)
        self._noise = (self._rng.standard_normal((_BLOCK, 6)) * scale).tolist()
        self._uniform = self._rng.random(_BLOCK).tolist()
        if self._jitter_rng is not None:
            lim = max(0.0, self._jitter_max_us)
            self._jitter = np.clip(self._jitter_rng.standard_normal(_BLOCK) * self._jitter_us,
                                   -lim, lim).round().tolist()
        self._j = 0

    def _measure(self, tm: int, prev: VehicleTruth | None, cur: VehicleTruth) -> None:
        if self._j >= _BLOCK:
            self._refill()
        n = self._noise[self._j]
        drop = self._uniform[self._j] < self.config.dropout_probability
        stamp = tm + int(self._jitter[self._j]) if self._jitter_rng is not None else tm
        self._j += 1
        if drop:
            self.dropped += 1
            return
        p1, q1 = cur.pos_ned_m, cur.q_ned_from_body
        if prev is None or tm >= cur.t_us or prev.t_us >= cur.t_us:
            px, py, pz = p1
            qw, qx, qy, qz = q1
        else:
            u = max(0.0, (tm - prev.t_us) / (cur.t_us - prev.t_us))
            v = 1.0 - u
            p0, q0 = prev.pos_ned_m, prev.q_ned_from_body
            px, py, pz = v * p0[0] + u * p1[0], v * p0[1] + u * p1[1], v * p0[2] + u * p1[2]
            if q0[0] * q1[0] + q0[1] * q1[1] + q0[2] * q1[2] + q0[3] * q1[3] < 0.0:
                u = -u
            qw = v * q0[0] + u * q1[0]
            qx = v * q0[1] + u * q1[1]
            qy = v * q0[2] + u * q1[2]
            qz = v * q0[3] + u * q1[3]
        # body-frame attitude noise: q * (1, dtheta / 2), then normalise (quat_mul and
        # quat_normalize of dynest.tools.sim.quat inlined on the per-sample path)
        hx, hy, hz = 0.5 * n[3], 0.5 * n[4], 0.5 * n[5]
        w = qw - qx * hx - qy * hy - qz * hz
        x = qx + qw * hx + qy * hz - qz * hy
        y = qy + qw * hy - qx * hz + qz * hx
        z = qz + qw * hz + qx * hy - qy * hx
        norm = math.sqrt(w * w + x * x + y * y + z * z)
        if w < 0.0:
            norm = -norm
        self._pending.append(
            MocapSample(
                t_us=tm + self._lat_us,
                t_measured_us=stamp,
                pos_ned_m=(px + n[0], py + n[1], pz + n[2]),
                q_ned_from_body=(w / norm, x / norm, y / norm, z / norm),
            )
        )

    def update(self, truth: VehicleTruth) -> MocapSample | None:
        """Advance to ``truth.t_us``; return the sample delivered now, if any."""
        if not self.config.enabled:
            return None
        t = truth.t_us
        if self._k is None:  # first call: the schedule starts at the first instant >= t
            k = max(0, int(math.ceil((t - self._phase_us) / self._period_us)))
            while k > 0 and self._instant(k - 1) >= t:
                k -= 1
            while self._instant(k) < t:
                k += 1
            self._k = k
            self._next_us = self._instant(k)
        prev = self._prev
        while self._next_us <= t:
            self._measure(self._next_us, prev, truth)
            self._k += 1
            self._next_us = self._instant(self._k)
        if prev is None or t >= prev.t_us:
            self._prev = truth
        out = None
        pending = self._pending
        while pending and pending[0].t_us <= t:
            if out is not None:
                self.superseded += 1
            out = pending.popleft()
        return out
