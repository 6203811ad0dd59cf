"""Two in-memory links for tests: bytes sent on one are decoded by the other.

A real encode / decode; each packet is delivered with ``loop.call_soon`` (datagram
semantics), so ordering is preserved and a send never re-enters the receiver.
"""

from __future__ import annotations

import asyncio
from typing import Any

from dynest.companion.link.base import DEFAULT_COMPONENT_ID, Link, SigningConfig

__all__ = ["MemoryLink", "memory_pair"]


class MemoryLink(Link):
    """One end of :func:`memory_pair`."""

    def __init__(self, name: str, **kw: Any) -> None:
        super().__init__(name, **kw)
        self.peer: MemoryLink | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    async def _open(self) -> None:
        self._loop = asyncio.get_running_loop()

    def _write(self, data: bytes) -> bool:
        peer = self.peer
        if peer is None or peer._closed or not peer._started or self._loop is None:
            return False
        self._loop.call_soon(peer._receive, bytes(data))
        return True

    def _receive(self, data: bytes) -> None:
        if self._closed:
            return
        self.stats.datagrams_rx += 1
        self.codec.feed_datagram(data, self._deliver)

    async def _close(self) -> None:
        return None


def memory_pair(
    *,
    system_ids: tuple[int, int] = (1, 255),
    component_ids: tuple[int, int] = (1, DEFAULT_COMPONENT_ID),
    signing: tuple[SigningConfig | None, SigningConfig | None] = (None, None),
    **kw: Any,
) -> tuple[MemoryLink, MemoryLink]:
    """Two connected links ``(a, b)``: a is the "vehicle" (1, 1), b the companion by default."""
    a = MemoryLink(
        "memory:a", system_id=system_ids[0], component_id=component_ids[0],
        signing=signing[0], **kw,
    )
    b = MemoryLink(
        "memory:b", system_id=system_ids[1], component_id=component_ids[1],
        signing=signing[1], **kw,
    )
    a.peer, b.peer = b, a
    return a, b
