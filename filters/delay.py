"""Input delay as a command buffer on timestamps (the lumped models' ``e^{-tau s}``).

Commands are zero-order held from their timestamp on. :meth:`DelayLine.at` returns the
command in effect at ``t_us - delay_us``; queries must not go backwards (each filter owns
its line), which makes the lookup amortised O(1).
"""

from __future__ import annotations

from collections import deque

__all__ = ["DelayLine"]


class DelayLine:
    """Timestamped zero-order-hold buffer read ``delay_us`` in the past."""

    __slots__ = ("delay_us", "_buf", "_max_len")

    def __init__(self, delay_s: float, max_len: int = 4096) -> None:
        self.delay_us = int(round(delay_s * 1e6))
        self._buf: deque[tuple[int, tuple[float, ...]]] = deque()
        self._max_len = max_len

    def __len__(self) -> int:
        return len(self._buf)

    def push(self, t_us: int, value: tuple[float, ...]) -> bool:
        """Append; False (not stored) when ``t_us`` is not after the newest entry."""
        b = self._buf
        if b and t_us <= b[-1][0]:
            return False
        b.append((t_us, value))
        if len(b) > self._max_len:
            b.popleft()
        return True

    def at(self, t_us: int) -> tuple[float, ...] | None:
        """The value held at ``t_us - delay``; None before the first command."""
        target = t_us - self.delay_us
        b = self._buf
        while len(b) > 1 and b[1][0] <= target:
            b.popleft()
        if not b or b[0][0] > target:
            return None
        return b[0][1]
