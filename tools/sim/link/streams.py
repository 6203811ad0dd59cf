"""Per-message interval scheduler on simulated time.

Each streamed message id has an interval in microseconds of *simulated* time (``-1`` =
disabled). :meth:`StreamScheduler.due` is called once per physics tick and returns the
message ids whose next due time has been reached; the next due time then advances by the
interval (keeping the long-run rate exact when the interval is not a multiple of the tick)
and is re-anchored to "now + interval" after a gap, so a rate change or a re-enabled stream
never produces a burst.

MAV_CMD_SET_MESSAGE_INTERVAL semantics (param2): ``-1`` disables, ``0`` restores the
configured default, ``> 0`` sets the interval in us. Intervals shorter than one physics tick
are clamped to one tick (a message cannot be produced faster than the data it carries).
MAV_CMD_REQUEST_MESSAGE queues a one-shot emission for the next tick.
"""

from __future__ import annotations

__all__ = ["StreamScheduler", "EventStream", "interval_us_from_rate", "DISABLED"]

DISABLED = -1


def interval_us_from_rate(rate_hz: float | None) -> int:
    """Stream rate in Hz -> interval in us (``-1`` when the rate is 0 or None)."""
    if rate_hz is None or rate_hz <= 0.0:
        return DISABLED
    return max(1, int(round(1e6 / rate_hz)))


class StreamScheduler:
    """Intervals, due times and one-shot requests for a fixed set of message ids."""

    __slots__ = ("_default", "_interval", "_next", "_oneshot", "_ids", "tick_us")

    def __init__(self, defaults_us: dict[int, int], tick_us: int) -> None:
        if tick_us <= 0:
            raise ValueError(f"tick_us must be > 0, got {tick_us}")
        self.tick_us = int(tick_us)
        self._default = {int(k): self._clamp(int(v)) for k, v in defaults_us.items()}
        self._interval = dict(self._default)
        self._next: dict[int, int | None] = {k: None for k in self._default}
        self._oneshot: list[int] = []
        self._ids = tuple(self._default)

    def _clamp(self, interval_us: int) -> int:
        if interval_us < 0:
            return DISABLED
        return max(interval_us, self.tick_us)

    def known(self, msg_id: int) -> bool:
        return msg_id in self._default

    @property
    def message_ids(self) -> tuple[int, ...]:
        return self._ids

    def interval_us(self, msg_id: int) -> int:
        """Current interval (us) of ``msg_id``; ``-1`` disabled; KeyError if unknown."""
        return self._interval[msg_id]

    def rate_hz(self, msg_id: int) -> float:
        iv = self._interval[msg_id]
        return 0.0 if iv <= 0 else 1e6 / iv

    def set_interval(self, msg_id: int, interval_us: float) -> bool:
        """Apply MAV_CMD_SET_MESSAGE_INTERVAL's param2; False when the id is not streamable."""
        if msg_id not in self._default:
            return False
        if interval_us != interval_us:  # NaN
            return False
        iv = int(interval_us)
        if iv == 0:
            new = self._default[msg_id]
        elif iv < 0:
            new = DISABLED
        else:
            new = self._clamp(iv)
        if new != self._interval[msg_id]:
            self._interval[msg_id] = new
            self._next[msg_id] = None  # re-anchor at the next tick
        return True

    def set_default(self, msg_id: int, interval_us: int) -> None:
        """Change what param2 = 0 restores (ArduPilot: the SRx_ group rate)."""
        if msg_id in self._default:
            self._default[msg_id] = self._clamp(int(interval_us))

    def request_once(self, msg_id: int) -> None:
        if msg_id not in self._oneshot:
            self._oneshot.append(msg_id)

    def due(self, t_us: int) -> list[int]:
        """Message ids to emit at tick ``t_us`` (stable order: configuration order)."""
        out: list[int] = []
        interval = self._interval
        nxt = self._next
        for mid in self._ids:
            iv = interval[mid]
            if iv < 0:
                continue
            n = nxt[mid]
            if n is None or t_us >= n:
                out.append(mid)
                if n is None or t_us - n >= iv:
                    nxt[mid] = t_us + iv
                else:
                    nxt[mid] = n + iv
        if self._oneshot:
            for mid in self._oneshot:
                if mid not in out:
                    out.append(mid)
            self._oneshot.clear()
        return out


class EventStream:
    """A stream driven by data arrival (ATT_POS_MOCAP: one message per new sample).

    ``interval_us`` 0 = every sample, -1 = disabled, > 0 = at most one sample per interval
    (10 % tolerance, so a 300 Hz source decimated to 100 Hz sends every third sample).
    """

    __slots__ = ("_default", "interval_us", "_last_us")

    def __init__(self, default_interval_us: int) -> None:
        self._default = int(default_interval_us)
        self.interval_us = self._default
        self._last_us: int | None = None

    def set_interval(self, interval_us: float) -> bool:
        if interval_us != interval_us:  # NaN
            return False
        iv = int(interval_us)
        self.interval_us = self._default if iv == 0 else (DISABLED if iv < 0 else iv)
        self._last_us = None
        return True

    def accept(self, t_us: int) -> bool:
        iv = self.interval_us
        if iv < 0:
            return False
        last = self._last_us
        if iv > 0 and last is not None and (t_us - last) * 10 < iv * 9:
            return False
        self._last_us = t_us
        return True
