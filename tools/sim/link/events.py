"""The vehicle-side record: what the simulated autopilot received and did with it.

Every decision a companion service might want to check from the vehicle's side is one
:class:`VehicleEvent` ``(t_us, kind, detail)`` in :class:`EventLog` (a bounded deque, the
last ``maxlen`` events) with a per-kind counter, and a line of ``events.jsonl`` beside the
ground truth when truth is written. ``t_us`` is simulated boot time of the *world* (the
clock of ``truth.npz``, which does not restart when the FC reboots).

=========================== ==================================================================
kind                        detail
=========================== ==================================================================
external_position_fused     message, time_usec, frame_id, child_frame_id, estimator_type,
                            arrival_t_us, mavlink1
external_position_dropped   message, reason (frame ids, estimator type, VISO_TYPE 0,
                            EKF2_EV_CTRL 0, quality, non-finite, ...), arrival_t_us
setpoint_taken              message, mode, (type_mask)
setpoint_refused            message, reason
command                     command (id), name, result (MAV_RESULT name), reason
mode_change                 from, to (the personality's mode names), by: command / scenario /
                            failsafe / reboot
param_set                   name, old, new
scenario                    event (kind), at_s, params; ``phase`` start / end for durations
failsafe                    reason
reboot                      stay_flying
=========================== ==================================================================
"""

from __future__ import annotations

import json
from collections import deque
from pathlib import Path
from typing import Any, NamedTuple

__all__ = ["VehicleEvent", "EventLog", "EVENT_KINDS"]

EVENT_KINDS = (
    "external_position_fused",
    "external_position_dropped",
    "setpoint_taken",
    "setpoint_refused",
    "command",
    "mode_change",
    "param_set",
    "scenario",
    "failsafe",
    "reboot",
)


class VehicleEvent(NamedTuple):
    t_us: int
    kind: str
    detail: dict[str, Any]


def _plain(v: Any) -> Any:
    if isinstance(v, float) and v != v:
        return None
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    return v


class EventLog:
    """Bounded in-memory record plus optional ``events.jsonl`` (see the module docstring)."""

    def __init__(self, clock, *, maxlen: int = 100_000) -> None:
        self._clock = clock  # zero-argument callable: world time in us
        self.events: deque[VehicleEvent] = deque(maxlen=maxlen)
        self.counts: dict[str, int] = {}
        self._file = None

    def open(self, out_dir: str | Path) -> Path:
        path = Path(out_dir) / "events.jsonl"
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file = path.open("w", encoding="utf-8")
        for ev in self.events:  # anything recorded before the file was opened
            self._write(ev)
        return path

    def close(self) -> None:
        f, self._file = self._file, None
        if f is not None:
            f.close()

    def _write(self, ev: VehicleEvent) -> None:
        self._file.write(
            json.dumps({"t_us": ev.t_us, "kind": ev.kind, **_plain(ev.detail)}) + "\n"
        )

    def record(self, kind: str, **detail: Any) -> VehicleEvent:
        ev = VehicleEvent(int(self._clock()), kind, detail)
        self.events.append(ev)
        self.counts[kind] = self.counts.get(kind, 0) + 1
        if self._file is not None:
            self._write(ev)
        return ev

    def of_kind(self, kind: str) -> list[VehicleEvent]:
        return [e for e in self.events if e.kind == kind]
