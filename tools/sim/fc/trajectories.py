"""Built-in trajectories for AUTO (absolute NED, time from the trajectory start).

``sample(t_s) -> (pos_ned_m, vel_ned_m_s, acc_ned_m_s2, yaw_rad)`` is defined for every
``t_s``: before 0 it returns the start state, after ``duration_s`` the end state (at rest).

- :class:`Hover`: hold a point.
- :class:`FigureEight`: the paper's aggressive figure-eight (Section V-B): ``x = A_x sin(th)``,
  ``y = A_y sin(2 th)`` around the centre, one lap in ``period_s`` (10 s). The phase
  ``th(t)`` is time-warped: its rate rises from 0 with a smooth-step over ``blend_s`` and
  falls back to 0 over the last ``blend_s``, so the vehicle starts and ends at rest at the
  centre with continuous position, velocity and acceleration. With the defaults (2.5 m x
  1.25 m, 10 s, 1 s blends) the peaks are ~1.75 m/s per axis (2.5 m/s speed at the crossing),
  ~2.4 m/s^2 east on the lobes and ~2.6 m/s^2 on both axes while the phase rate ramps up
  or down (the first and last second).
- :class:`RampZ`: climb (``rate_m_s > 0`` = up) at constant speed for ``duration_s`` with
  ``hold_before_s`` / ``hold_after_s`` holds; the velocity steps, as in the paper's ramp
  test.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

from dynest.tools.sim.samples import Vec3

__all__ = [
    "Trajectory",
    "TrajectorySample",
    "Hover",
    "FigureEight",
    "RampZ",
    "TrajectoryConfig",
    "make_trajectory",
    "TRAJECTORY_NAMES",
]

TrajectorySample = tuple[Vec3, Vec3, Vec3, float]
_ZERO: Vec3 = (0.0, 0.0, 0.0)
TRAJECTORY_NAMES = ("hover", "figure_eight", "ramp_z")


@runtime_checkable
class Trajectory(Protocol):
    @property
    def duration_s(self) -> float: ...

    def sample(self, t_s: float) -> TrajectorySample: ...


def _vec3(name: str, v: Vec3) -> Vec3:
    if len(v) != 3 or not all(math.isfinite(float(c)) for c in v):
        raise ValueError(f"{name} must be 3 finite numbers, got {v!r}")
    return (float(v[0]), float(v[1]), float(v[2]))


@dataclass(frozen=True)
class Hover:
    """Hold ``pos_ned_m`` with heading ``yaw_rad`` for ``hold_s``."""

    pos_ned_m: Vec3
    yaw_rad: float = 0.0
    hold_s: float = 10.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "pos_ned_m", _vec3("pos_ned_m", self.pos_ned_m))
        if not (math.isfinite(self.hold_s) and self.hold_s > 0.0):
            raise ValueError(f"hold_s must be > 0, got {self.hold_s}")

    @property
    def duration_s(self) -> float:
        return self.hold_s

    def sample(self, t_s: float) -> TrajectorySample:
        return self.pos_ned_m, _ZERO, _ZERO, self.yaw_rad


@dataclass(frozen=True)
class FigureEight:
    """Figure-eight around ``center_ned_m`` (see the module docstring).

    ``altitude_m`` (height above the NED origin, positive up), when given, replaces the
    centre's z.
    """

    center_ned_m: Vec3
    amplitude_x_m: float = 2.5
    amplitude_y_m: float = 1.25
    period_s: float = 10.0
    altitude_m: float | None = None
    blend_s: float = 1.0
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        c = _vec3("center_ned_m", self.center_ned_m)
        if self.altitude_m is not None:
            if not math.isfinite(self.altitude_m):
                raise ValueError(f"altitude_m must be finite, got {self.altitude_m}")
            c = (c[0], c[1], -float(self.altitude_m))
        object.__setattr__(self, "center_ned_m", c)
        for name in ("amplitude_x_m", "amplitude_y_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be >= 0, got {v}")
        if not (math.isfinite(self.period_s) and self.period_s > 0.0):
            raise ValueError(f"period_s must be > 0, got {self.period_s}")
        if not (math.isfinite(self.blend_s) and 0.0 <= self.blend_s <= 0.5 * self.period_s):
            raise ValueError(f"blend_s must be in [0, period_s / 2], got {self.blend_s}")

    @property
    def duration_s(self) -> float:
        return self.period_s

    @property
    def phase_rate_rad_s(self) -> float:
        """Cruise phase rate: one lap (2 pi) over the warped period."""
        return 2.0 * math.pi / (self.period_s - self.blend_s)

    def _phase(self, t: float) -> tuple[float, float, float]:
        """Phase, its rate and its second derivative at time ``t`` in [0, period]."""
        w = self.phase_rate_rad_s
        tb = self.blend_s
        big_t = self.period_s
        if tb > 0.0 and t < tb:
            u = t / tb
            return (
                w * tb * (u**3 - 0.5 * u**4),
                w * (3 * u * u - 2 * u**3),
                (w * (6 * u - 6 * u * u) / tb),
            )
        if tb > 0.0 and t > big_t - tb:
            # mirror image of the blend-in, ending at exactly 2 pi
            u = (big_t - t) / tb
            return (
                2.0 * math.pi - w * tb * (u**3 - 0.5 * u**4),
                w * (3 * u * u - 2 * u**3),
                (-w * (6 * u - 6 * u * u) / tb),
            )
        return w * (t - 0.5 * tb), w, 0.0

    def sample(self, t_s: float) -> TrajectorySample:
        t = 0.0 if t_s < 0.0 else (self.period_s if t_s > self.period_s else t_s)
        th, thd, thdd = self._phase(t)
        ax = self.amplitude_x_m
        ay = self.amplitude_y_m
        s1, c1 = math.sin(th), math.cos(th)
        s2, c2 = math.sin(2.0 * th), math.cos(2.0 * th)
        cx, cy, cz = self.center_ned_m
        pos = (cx + ax * s1, cy + ay * s2, cz)
        vel = (ax * c1 * thd, 2.0 * ay * c2 * thd, 0.0)
        acc = (
            ax * (c1 * thdd - s1 * thd * thd),
            2.0 * ay * (c2 * thdd - 2.0 * s2 * thd * thd),
            0.0,
        )
        return pos, vel, acc, self.yaw_rad


@dataclass(frozen=True)
class RampZ:
    """Vertical ramp from ``start_ned_m``: ``rate_m_s`` upwards (positive = climb)."""

    start_ned_m: Vec3
    rate_m_s: float = 0.5
    ramp_s: float = 2.0
    hold_before_s: float = 1.0
    hold_after_s: float = 2.0
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "start_ned_m", _vec3("start_ned_m", self.start_ned_m))
        if not math.isfinite(self.rate_m_s):
            raise ValueError(f"rate_m_s must be finite, got {self.rate_m_s}")
        for name in ("ramp_s", "hold_before_s", "hold_after_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be >= 0, got {v}")
        if self.ramp_s <= 0.0:
            raise ValueError("ramp_s must be > 0")

    @property
    def duration_s(self) -> float:
        return self.hold_before_s + self.ramp_s + self.hold_after_s

    def sample(self, t_s: float) -> TrajectorySample:
        x, y, z0 = self.start_ned_m
        tr = t_s - self.hold_before_s
        if tr <= 0.0:
            return (x, y, z0), _ZERO, _ZERO, self.yaw_rad
        if tr >= self.ramp_s:
            return (x, y, z0 - self.rate_m_s * self.ramp_s), _ZERO, _ZERO, self.yaw_rad
        return (x, y, z0 - self.rate_m_s * tr), (0.0, 0.0, -self.rate_m_s), _ZERO, self.yaw_rad


@dataclass(frozen=True)
class TrajectoryConfig:
    """Parameters of the built-in trajectories (YAML-loadable; ``name`` selects one)."""

    name: Literal["hover", "figure_eight", "ramp_z"] = "figure_eight"
    hover_s: float = 10.0
    amplitude_x_m: float = 2.5
    amplitude_y_m: float = 1.25
    period_s: float = 10.0
    blend_s: float = 1.0
    ramp_rate_m_s: float = 0.5
    ramp_duration_s: float = 2.0
    hold_before_s: float = 1.0
    hold_after_s: float = 2.0

    def __post_init__(self) -> None:
        if self.name not in TRAJECTORY_NAMES:
            raise ValueError(
                f"trajectory name must be one of {TRAJECTORY_NAMES}, got {self.name!r}"
            )
        for name in ("hover_s", "period_s", "ramp_duration_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be > 0, got {v}")
        for name in ("amplitude_x_m", "amplitude_y_m", "blend_s", "hold_before_s", "hold_after_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be >= 0, got {v}")
        if self.blend_s > 0.5 * self.period_s:
            raise ValueError(f"blend_s must be <= period_s / 2, got {self.blend_s}")
        if not math.isfinite(self.ramp_rate_m_s):
            raise ValueError(f"ramp_rate_m_s must be finite, got {self.ramp_rate_m_s}")


def make_trajectory(
    name: str | TrajectoryConfig,
    start_pos: Vec3,
    yaw_rad: float = 0.0,
    config: TrajectoryConfig | None = None,
) -> Trajectory:
    """``"hover"`` | ``"figure_eight"`` | ``"ramp_z"`` starting (at rest) at ``start_pos``.

    ``name`` may also be a :class:`TrajectoryConfig` (its ``name`` selects the shape); the
    figure-eight is centred on ``start_pos`` (it starts at the crossing point).
    """
    if isinstance(name, TrajectoryConfig):
        config = name
        name = config.name
    if name not in TRAJECTORY_NAMES:
        raise ValueError(f"unknown trajectory {name!r}; available: {list(TRAJECTORY_NAMES)}")
    cfg = config or TrajectoryConfig(name=name)  # type: ignore[arg-type]
    start = _vec3("start_pos", start_pos)
    if name == "hover":
        return Hover(start, yaw_rad=yaw_rad, hold_s=cfg.hover_s)
    if name == "figure_eight":
        return FigureEight(
            start,
            amplitude_x_m=cfg.amplitude_x_m,
            amplitude_y_m=cfg.amplitude_y_m,
            period_s=cfg.period_s,
            blend_s=cfg.blend_s,
            yaw_rad=yaw_rad,
        )
    if name == "ramp_z":
        return RampZ(
            start,
            rate_m_s=cfg.ramp_rate_m_s,
            ramp_s=cfg.ramp_duration_s,
            hold_before_s=cfg.hold_before_s,
            hold_after_s=cfg.hold_after_s,
            yaw_rad=yaw_rad,
        )
    raise ValueError(f"unknown trajectory {name!r}; available: {list(TRAJECTORY_NAMES)}")
