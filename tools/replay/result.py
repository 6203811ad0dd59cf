"""What one replay produced: the estimate rows and what the summary says about the log."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["ReplayResult", "REFERENCE_COLUMNS"]

# the autopilot's own estimate as replay collects it: t_s, pos NED, vel NED, roll pitch yaw
REFERENCE_COLUMNS = ("t_s", "pos_n_m", "pos_e_m", "pos_d_m", "vel_n_m_s", "vel_e_m_s",
                     "vel_d_m_s", "roll_rad", "pitch_rad", "yaw_rad")


@dataclass
class ReplayResult:
    """One log's replay. ``table`` holds :data:`~dynest.tools.replay.rows.COLUMNS`; ``fixes``
    the position fixes handed to the filters (t_s, n, e, d); ``reference`` the autopilot's
    own estimate (:data:`REFERENCE_COLUMNS`, NaN where the log lacks a field)."""

    log: str
    format: str
    ok: bool = True
    problems: list[str] = field(default_factory=list)  # why less (or nothing) was estimated
    streams: dict[str, dict[str, Any]] = field(default_factory=dict)
    used: dict[str, str | None] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)
    degraded: list[str] = field(default_factory=list)
    counters: dict[str, int] = field(default_factory=dict)
    filter_starts: int = 0
    reboots: int = 0
    imu_rate_hz: float | None = None
    estimates: int = 0
    duration_s: float = 0.0  # FC time covered by the estimates (sum over boots)
    wall_s: float = 0.0
    parity: dict[str, Any] | None = None
    comparison: dict[str, Any] | None = None
    outputs: dict[str, str] = field(default_factory=dict)  # files written
    table: np.ndarray | None = None
    fixes: np.ndarray | None = None
    reference: np.ndarray | None = None

    @property
    def realtime_factor(self) -> float | None:
        return self.duration_s / self.wall_s if self.wall_s > 0 and self.duration_s else None

    def summary(self) -> dict[str, Any]:
        """The JSON summary (no arrays)."""
        rf = self.realtime_factor
        return {
            "log": self.log, "format": self.format, "ok": self.ok, "problems": self.problems,
            "streams": self.streams, "used": self.used, "missing": self.missing,
            "degraded": self.degraded, "counters": dict(sorted(self.counters.items())),
            "filter_starts": self.filter_starts, "reboots": self.reboots,
            "imu_rate_hz": self.imu_rate_hz, "estimates": self.estimates,
            "duration_s": round(self.duration_s, 3), "wall_s": round(self.wall_s, 3),
            "realtime_factor": None if rf is None else round(rf, 2),
            "parity": self.parity, "comparison": self.comparison, "outputs": self.outputs,
        }
