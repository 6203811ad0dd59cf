"""The request/acknowledge conversations with the flight controller: stream rates, parameters.

Both are pure state machines driven by ``now`` (seconds of the service's monotonic clock,
injectable, so a lockstep test drives them on simulated time): ``poll(now)`` returns the
messages to send, ``on_*`` feed what came back.

:class:`StreamRequester` sends one MAV_CMD_SET_MESSAGE_INTERVAL (511) at a time and waits for
its COMMAND_ACK (the ack does not say which message it answers, so requests are never in
flight together), retrying ``retries`` times. A refused request with a fall-back (a lower
IMU rate, the next message of the profile's preference) tries that next. The outcome of
every request is kept in :attr:`StreamRequester.results` for the log and the status.

:class:`ParamReader` reads named parameters with PARAM_REQUEST_READ, a few in flight, and
gives up on a name after its retries (ArduPilot does not answer for a name it lacks).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as M

__all__ = ["StreamRequest", "StreamRequester", "ParamReader", "RESULT_NAMES"]

RESULT_NAMES = {
    M.MAV_RESULT_ACCEPTED: "accepted",
    M.MAV_RESULT_TEMPORARILY_REJECTED: "temporarily rejected",
    M.MAV_RESULT_DENIED: "denied",
    M.MAV_RESULT_UNSUPPORTED: "unsupported",
    M.MAV_RESULT_FAILED: "failed",
    M.MAV_RESULT_IN_PROGRESS: "in progress",
}


@dataclass(slots=True)
class StreamRequest:
    """One message at one rate, and what to try if the autopilot refuses it."""

    msg_id: int
    rate_hz: float
    fallbacks: list[tuple[int, float]] = field(default_factory=list)

    @property
    def name(self) -> str:
        cls = M.mavlink_map.get(self.msg_id)
        return cls.msgname if cls is not None else str(self.msg_id)


class StreamRequester:
    """SET_MESSAGE_INTERVAL requests, one in flight at a time (module doc)."""

    def __init__(self, target_system: int, target_component: int, *, retry_s: float,
                 retries: int, log: Callable[[str], None]) -> None:
        self.target = (target_system, target_component)
        self.retry_s = retry_s
        self.retries = retries
        self.log = log
        self._queue: list[StreamRequest] = []
        self._current: StreamRequest | None = None
        self._sent_at = 0.0
        self._tries = 0
        self.results: dict[str, str] = {}  # message name -> "accepted at 400 Hz" / refusal

    def request(self, reqs: list[StreamRequest]) -> None:
        """Queue requests (replacing any queued ones); sent from the next :meth:`poll`."""
        self._queue = list(reqs)
        self._current = None
        self.results.clear()

    @property
    def done(self) -> bool:
        return self._current is None and not self._queue

    def _message(self, req: StreamRequest) -> Any:
        interval_us = int(round(1e6 / req.rate_hz)) if req.rate_hz > 0 else -1
        return M.MAVLink_command_long_message(
            self.target[0], self.target[1], M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
            float(req.msg_id), float(interval_us), 0, 0, 0, 0, 0)

    def poll(self, now: float) -> list[Any]:
        cur = self._current
        if cur is None:
            if not self._queue:
                return []
            cur = self._current = self._queue.pop(0)
            self._tries = 0
        elif now - self._sent_at < self.retry_s:
            return []
        elif self._tries > self.retries:
            self._finish(cur, f"no COMMAND_ACK after {self._tries} requests")
            return self.poll(now)
        self._tries += 1
        self._sent_at = now
        return [self._message(cur)]

    def on_ack(self, command: int, result: int, now: float) -> None:
        cur = self._current
        if cur is None or command != M.MAV_CMD_SET_MESSAGE_INTERVAL:
            return
        if result == M.MAV_RESULT_IN_PROGRESS:
            return
        if result == M.MAV_RESULT_ACCEPTED:
            self.results[cur.name] = f"accepted at {cur.rate_hz:g} Hz"
            self.log(f"stream {cur.name} at {cur.rate_hz:g} Hz: accepted")
            self._current = None
            return
        if result == M.MAV_RESULT_TEMPORARILY_REJECTED and self._tries <= self.retries:
            self._sent_at = now - self.retry_s * 0.5  # retry soon
            return
        # DENIED: the rate is too high, try lower ones; FAILED / UNSUPPORTED: the autopilot
        # cannot stream this message at all, go to the next message
        skip_message = result in (M.MAV_RESULT_FAILED, M.MAV_RESULT_UNSUPPORTED)
        self._finish(cur, RESULT_NAMES.get(result, f"result {result}"), skip_message)

    def _finish(self, cur: StreamRequest, why: str, skip_message: bool = False) -> None:
        self._current = None
        if skip_message:
            cur.fallbacks = [(m, r) for m, r in cur.fallbacks if m != cur.msg_id]
        if cur.fallbacks:
            mid, rate = cur.fallbacks[0]
            nxt = StreamRequest(mid, rate, cur.fallbacks[1:])
            self.log(f"stream {cur.name} at {cur.rate_hz:g} Hz: {why}; trying "
                     f"{nxt.name} at {rate:g} Hz")
            self._queue.insert(0, nxt)
        else:
            self.results[cur.name] = f"refused at {cur.rate_hz:g} Hz ({why})"
            self.log(f"stream {cur.name} at {cur.rate_hz:g} Hz: {why}")


class ParamReader:
    """Reads the named parameters of one component (module doc)."""

    def __init__(self, target_system: int, target_component: int, names: tuple[str, ...], *,
                 retry_s: float, retries: int = 2, window: int = 16) -> None:
        self.target = (target_system, target_component)
        self._todo = list(names)
        self._inflight: dict[str, tuple[float, int]] = {}
        self.retry_s = retry_s
        self.retries = retries
        self.window = window
        self.values: dict[str, tuple[float, int]] = {}  # name -> (raw float, param_type)
        self.missing: list[str] = []

    @property
    def done(self) -> bool:
        return not self._todo and not self._inflight

    def _read(self, name: str) -> Any:
        return M.MAVLink_param_request_read_message(
            self.target[0], self.target[1], name.encode("ascii"), -1)

    def poll(self, now: float) -> list[Any]:
        out = []
        for name, (sent, tries) in list(self._inflight.items()):
            if now - sent >= self.retry_s:
                if tries > self.retries:
                    del self._inflight[name]
                    self.missing.append(name)
                else:
                    self._inflight[name] = (now, tries + 1)
                    out.append(self._read(name))
        while self._todo and len(self._inflight) < self.window:
            name = self._todo.pop(0)
            self._inflight[name] = (now, 1)
            out.append(self._read(name))
        return out

    def on_param_value(self, name: str, value: float, param_type: int) -> None:
        self._inflight.pop(name, None)
        if name in self._todo:
            self._todo.remove(name)
        self.values[name] = (value, param_type)
