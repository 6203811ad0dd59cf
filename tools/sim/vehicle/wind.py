"""Wind: mean plus first-order Gauss-Markov gusts per NED axis (see ``WindConfig``).

Normal draws come from the vehicle's own generator in fixed blocks, so the per-tick cost is
a list lookup; the sequence depends only on the seed and the number of ticks.
"""

from __future__ import annotations

import math

import numpy as np

from dynest.tools.sim.vehicle.config import WindConfig

__all__ = ["Wind"]

_BLOCK = 3 * 512


class Wind:
    """Seeded wind field at the vehicle; ``update(dt_s)`` once per physics tick."""

    def __init__(self, config: WindConfig, rng: np.random.Generator) -> None:
        self._config = config
        self._rng = rng
        self._enabled = config.enabled
        self._mean = config.mean_ned_m_s if config.enabled else (0.0, 0.0, 0.0)
        self._std = config.gust_std_m_s
        self._tc = config.gust_time_constant_s
        self._buf: list[float] = []
        self._i = 0
        self._phi_dt = -1.0
        self._phi = 0.0
        self._gain = (0.0, 0.0, 0.0)
        self._gust = [0.0, 0.0, 0.0]
        self.ned_m_s: tuple[float, float, float] = self._mean
        self._extra = (0.0, 0.0, 0.0)  # scripted gust on top (scenario ``gust``)
        self.reset()

    def _normal(self) -> float:
        if self._i >= len(self._buf):
            self._buf = self._rng.standard_normal(_BLOCK).tolist()
            self._i = 0
        x = self._buf[self._i]
        self._i += 1
        return x

    def reset(self) -> None:
        """Draw the gust state from its stationary distribution."""
        if not self._enabled:
            self._gust = [0.0, 0.0, 0.0]
        else:
            self._gust = [s * self._normal() for s in self._std]
        self._compose()

    def _compose(self) -> None:
        g = self._gust
        m = self._mean
        e = self._extra
        self.ned_m_s = (m[0] + g[0] + e[0], m[1] + g[1] + e[1], m[2] + g[2] + e[2])

    def set_extra(self, ned_m_s: tuple[float, float, float]) -> None:
        """A scripted gust (NED m/s) added to the mean and the random gusts until changed."""
        self._extra = (float(ned_m_s[0]), float(ned_m_s[1]), float(ned_m_s[2]))
        self._compose()

    def update(self, dt_s: float) -> None:
        if not self._enabled:
            return
        if dt_s != self._phi_dt:
            self._phi_dt = dt_s
            self._phi = phi = math.exp(-dt_s / self._tc)
            k = math.sqrt(max(0.0, 1.0 - phi * phi))
            self._gain = (self._std[0] * k, self._std[1] * k, self._std[2] * k)
        phi = self._phi
        g = self._gust
        k = self._gain
        g[0] = phi * g[0] + k[0] * self._normal()
        g[1] = phi * g[1] + k[1] * self._normal()
        g[2] = phi * g[2] + k[2] * self._normal()
        m = self._mean
        e = self._extra
        self.ned_m_s = (m[0] + g[0] + e[0], m[1] + g[1] + e[1], m[2] + g[2] + e[2])
