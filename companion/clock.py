"""Clocks at the edge: the flight controller's boot time, 32-bit unwrapping, reboots, TIMESYNC.

Every sample the cores see is on the flight controller's clock (boot microseconds, the time
fields of its own messages). :class:`FcClock` keeps the newest FC time seen, unwraps 32-bit
stamps against it (SERVO_OUTPUT_RAW's ``time_usec`` wraps every 71.6 min, ``time_boot_ms``
every 49.7 days) and tells a reboot (its clock jumps back) from a late packet.

:class:`TimeSync` answers and issues TIMESYNC (111). Our replies carry ``tc1`` = *our
estimate of the flight controller's time*, because that is the clock dynest stamps its
ODOMETRY with: PX4, which maps a companion's stamps through its TIMESYNC offset, then sees
an offset of about zero and takes the stamps as they are. Our own requests measure the
offset between the companion's monotonic clock and the FC's (for position sources that
stamp on the companion's clock), keeping the estimate of the fastest round trip.
"""

from __future__ import annotations

from collections import deque

__all__ = ["FcClock", "TimeSync", "unwrap_u32", "OK", "REBOOT", "HELD"]

OK, REBOOT, HELD = 0, 1, 2
_U32 = 1 << 32
_HALF = 1 << 31


def unwrap_u32(raw: int, reference: int) -> int:
    """The value congruent to ``raw`` mod 2^32 nearest to ``reference`` (both in the same unit)."""
    base = reference - _HALF
    return base + ((raw - base) % _U32)


class FcClock:
    """Newest flight-controller boot time (µs) and the companion-clock instant it arrived.

    A stamp more than ``jump_s`` away from the newest one is a *discontinuity*: it is held
    back (:data:`HELD`) until ``confirm`` consecutive stamps continue from it, so one stray
    or corrupt packet never resets anything. Confirmed backwards, it is a reboot
    (:data:`REBOOT`); forwards, a gap (the link was down while the FC ran on: :data:`OK`).
    """

    __slots__ = ("t_us", "arrived_s", "jump_us", "confirm", "reboots", "held", "_cand",
                 "_cand_n")

    def __init__(self, jump_s: float = 1.0, confirm: int = 5) -> None:
        self.t_us: int | None = None
        self.arrived_s = 0.0
        self.jump_us = int(jump_s * 1e6)
        self.confirm = confirm
        self.reboots = 0
        self.held = 0
        self._cand: int | None = None
        self._cand_n = 0

    def observe(self, t_us: int, now_s: float) -> int:
        """Note an FC stamp: :data:`OK`, :data:`REBOOT` (adopted; the caller resets), or
        :data:`HELD` (a discontinuity not yet confirmed: do not use the sample)."""
        cur = self.t_us
        if cur is None:
            self.t_us, self.arrived_s = t_us, now_s
            return OK
        d = t_us - cur
        if -self.jump_us <= d <= self.jump_us:
            if self._cand is not None:
                self.held += self._cand_n
                self._cand = None
            if d > 0:
                self.t_us, self.arrived_s = t_us, now_s
            return OK
        cand = self._cand
        if cand is not None and 0 < t_us - cand <= self.jump_us:
            self._cand = t_us
            self._cand_n += 1
            if self._cand_n >= self.confirm:
                self._cand = None
                self.t_us, self.arrived_s = t_us, now_s
                if d < 0:
                    self.reboots += 1
                    return REBOOT
                return OK
            return HELD
        if cand is not None:
            self.held += self._cand_n
        self._cand, self._cand_n = t_us, 1
        return HELD

    def unwrap(self, raw_u32: int) -> int:
        """A 32-bit µs stamp on the FC clock, unwrapped against the newest time."""
        ref = self.t_us
        return raw_u32 if ref is None else unwrap_u32(raw_u32, ref)

    def unwrap_ms(self, raw_ms: int) -> int:
        """A 32-bit ``time_boot_ms`` in µs, unwrapped against the newest time."""
        ref = self.t_us
        if ref is None or ref < _U32 * 1000 // 2:
            return raw_ms * 1000
        return unwrap_u32(raw_ms, ref // 1000) * 1000

    def now_us(self, now_s: float) -> int | None:
        """The FC time now: the newest stamp carried forward on the companion's clock."""
        if self.t_us is None:
            return None
        return self.t_us + int((now_s - self.arrived_s) * 1e6)

    def reset(self) -> None:
        self.t_us = None
        self._cand = None


class TimeSync:
    """TIMESYNC requests, replies and the companion -> FC clock offset (see module doc)."""

    __slots__ = ("_pending", "_samples", "offset_us", "rtt_us", "replies", "requests_answered")

    def __init__(self, window: int = 16) -> None:
        self._pending: dict[int, float] = {}
        self._samples: deque[tuple[float, float]] = deque(maxlen=window)
        self.offset_us: float | None = None  # FC time - companion time
        self.rtt_us: float | None = None
        self.replies = 0
        self.requests_answered = 0

    def request(self, now_s: float) -> int:
        """ts1 (ns, companion clock) of a request to send now."""
        ts1 = int(now_s * 1e9)
        self._pending[ts1] = now_s
        if len(self._pending) > 8:
            del self._pending[next(iter(self._pending))]
        return ts1

    def on_timesync(self, tc1: int, ts1: int, now_s: float, fc_now_us: int | None) -> int | None:
        """Handle one TIMESYNC: returns the ``tc1`` (ns) to reply with for a request from
        the FC, or None for a reply to one of ours (used for the offset) or a stray."""
        if tc1 == 0:
            if fc_now_us is None:
                return None  # no FC time yet: PX4 retries
            self.requests_answered += 1
            return fc_now_us * 1000
        sent = self._pending.pop(ts1, None)
        if sent is None:
            return None
        rtt = (now_s - sent) * 1e6
        if rtt < 0:
            return None
        self.replies += 1
        mid_us = (sent + now_s) * 0.5e6
        self._samples.append((rtt, tc1 / 1000.0 - mid_us))
        best = min(self._samples)
        self.rtt_us, self.offset_us = best
        return None

    def reset(self) -> None:
        """After an FC reboot: the offset to its old boot clock is meaningless."""
        self._pending.clear()
        self._samples.clear()
        self.offset_us = self.rtt_us = None

    def to_fc_us(self, companion_us: float) -> int | None:
        off = self.offset_us
        return None if off is None else int(companion_us + off)
