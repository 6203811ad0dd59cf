"""Which streams a log holds, which role each fills, and what is missing or degraded.

Roles: ``imu`` (required), ``attitude``, ``actuators`` (the motor outputs, the models'
inputs), ``position`` (one source, chosen by preference), ``reference`` (the autopilot's own
estimate, compared against, never fused unless it is the only position source).
"""

from __future__ import annotations

from collections.abc import Mapping

__all__ = ["assess", "stream_table"]

_WHAT_IF_MISSING = {
    "attitude": "no attitude from the autopilot: the RDEKF orientation runs on the gyro "
                "alone from level (roll / pitch drift slowly, yaw is not observed)",
    "actuators": "no motor outputs: the models run without their inputs (collective held "
                 "at the hover guess, differential commands zero), so the estimates lose "
                 "the model's lag-free prediction and lean on the IMU",
    "position": "no position source: position and velocity are dead-reckoned from the "
                "IMU and drift; rates and acceleration are still estimated",
    "reference": "no autopilot estimate in the log: nothing to compare against",
}


def stream_table(counts: Mapping[str, int], first: Mapping[str, float],
                 last: Mapping[str, float], feeds: Mapping[str, str]) -> dict[str, dict]:
    """``{name: {count, rate_hz, feeds}}`` from counts and first / last stamps (s)."""
    out = {}
    for name in sorted(counts):
        n = counts[name]
        span = last.get(name, 0.0) - first.get(name, 0.0)
        out[name] = {"count": int(n),
                     "rate_hz": round((n - 1) / span, 1) if n > 1 and span > 0 else None,
                     "feeds": feeds.get(name)}
    return out


def assess(used: Mapping[str, str | None], *, imu_rate_hz: float | None = None,
           position_kind: str | None = None, orientation_from_imu: bool = False,
           ) -> tuple[list[str], list[str], list[str]]:
    """``(missing, degraded, problems)`` for the roles a log fills (``used``: role ->
    stream name or None). ``position_kind``: ``external`` (motion capture / vision),
    ``gps`` or ``autopilot`` (its own estimate as the source)."""
    missing, degraded, problems = [], [], []
    if not used.get("imu"):
        missing.append("imu")
        problems.append("no IMU stream in the log: nothing to estimate (the filters tick "
                        "on IMU samples)")
    for role in ("attitude", "actuators", "position", "reference"):
        if not used.get(role):
            missing.append(role)
            if role == "attitude" and orientation_from_imu:
                continue
            degraded.append(_WHAT_IF_MISSING[role])
    if used.get("position"):
        if position_kind == "gps":
            degraded.append(f"position from GPS ({used['position']}): metre-level fixes at "
                            "5-10 Hz, so position and velocity are only as good as GPS; "
                            "rates and acceleration are unaffected")
        elif position_kind == "autopilot":
            degraded.append(f"position from the autopilot's own estimate "
                            f"({used['position']}): a comparison against it is circular")
    if imu_rate_hz is not None and imu_rate_hz < 200.0:
        degraded.append(f"IMU at {imu_rate_hz:.0f} Hz: below the 200 Hz the models are "
                        "tuned for, expect more lag and noise")
    return missing, degraded, problems
