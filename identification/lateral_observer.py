"""Lateral disturbance observer: position, velocity and the unexplained acceleration of one axis.

With the altitude held the thrust balances the weight, so the horizontal acceleration the
attitude produces is known: ``a_tilt = -g b_z,h / b_z,z`` (``b_z = R e_z``, world NED). Along
one world axis ``p'' = a_tilt + d``; ``d`` is what the tilt does not explain: the drag
``-(v - w) / T`` (eq. siso_outer's pole) and, in wind, the gusts. A critically damped
alpha-beta-gamma observer (all three error poles at ``exp(-bw dt)``) on the position samples
estimates ``p, v, d``, predicting between samples with the measured ``a_tilt`` (piecewise
constant from the attitude samples), so any position rate works.

The lateral experiment cancels ``d``'s change on the relay's tilt (``disturbance_ff`` of
:class:`~dynest.identification.experiment.ExperimentConfig`): the gusts that would hold the
relay on one level for seconds are taken off it. Pure: time is the samples' ``t_us``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["LateralObserver", "tilt_acceleration", "abg_gains"]

_G = 9.80665


def tilt_acceleration(q_ned_from_body, axis: int) -> float:
    """Horizontal acceleration (m/s^2, world NED ``axis``: 0 north, 1 east) of the thrust
    when it balances the weight: ``-g b_z[axis] / b_z[2]``, ``b_z = R e_z``."""
    w, x, y, z = q_ned_from_body
    bz = (2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y))
    return -_G * bz[axis] / max(bz[2], 0.5)


def abg_gains(theta: float) -> tuple[float, float, float]:
    """Critically damped alpha-beta-gamma gains (error poles all at ``theta``):
    ``p += a r``, ``v += b r / dt``, ``d += 2 c r / dt^2``."""
    e = 1.0 - theta
    return 1.0 - theta ** 3, 1.5 * e * e * (1.0 + theta), 0.5 * e ** 3


@dataclass(slots=True)
class _State:
    t_us: int
    p: float
    v: float
    d: float


class LateralObserver:
    """Observer of world axis ``axis`` (0 north, 1 east) with bandwidth ``bw_rad_s``."""

    def __init__(self, axis: int, bw_rad_s: float) -> None:
        if axis not in (0, 1) or not (math.isfinite(bw_rad_s) and bw_rad_s > 0):
            raise ValueError("axis must be 0 or 1 and bw_rad_s finite and > 0")
        self.axis = axis
        self.bw_rad_s = float(bw_rad_s)
        self._acc: list[tuple[int, float]] = []  # (t_us, a_tilt) since the last correction
        self._s: _State | None = None

    @property
    def ready(self) -> bool:
        return self._s is not None

    @property
    def disturbance(self) -> float:
        """Estimated unexplained acceleration ``d`` (m/s^2, world axis); 0 before a fix."""
        return 0.0 if self._s is None else self._s.d

    def on_attitude(self, t_us: int, q_ned_from_body) -> None:
        if self._acc and t_us <= self._acc[-1][0]:
            return
        self._acc.append((int(t_us), tilt_acceleration(q_ned_from_body, self.axis)))

    def _a_at(self, t_us: int) -> float:
        for t, a in reversed(self._acc):
            if t <= t_us:
                return a
        return self._acc[0][1] if self._acc else 0.0

    def on_position(self, t_us: int, p_meas: float) -> None:
        """Correct with a position sample (measurement time ``t_us``)."""
        t_us = int(t_us)
        s = self._s
        if s is None:  # at hover the vehicle is not accelerating: d balances the tilt
            self._s = _State(t_us, float(p_meas), 0.0, -self._a_at(t_us))
        elif t_us > s.t_us:
            p, v, d, t = s.p, s.v, s.d, s.t_us
            for tn in [tt for tt, _ in self._acc if t < tt < t_us] + [t_us]:
                h = (tn - t) * 1e-6
                a = self._a_at(t) + d
                p += v * h + 0.5 * a * h * h
                v += a * h
                t = tn
            dt = (t_us - s.t_us) * 1e-6
            ka, kb, kc = abg_gains(math.exp(-self.bw_rad_s * dt))
            r = float(p_meas) - p
            self._s = _State(t_us, p + ka * r, v + kb * r / dt, d + 2.0 * kc * r / (dt * dt))
        else:
            return
        keep = [i for i, (t, _) in enumerate(self._acc) if t <= t_us]
        if keep:  # the history before the correction is spent (keep the one in force)
            del self._acc[:keep[-1]]
