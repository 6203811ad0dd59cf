"""TCP client link (``tcp:HOST:PORT``) that reconnects with exponential backoff.

An ``asyncio.Protocol`` feeds the stream parser directly from ``data_received``; writes go
to the transport's buffer, and a packet is dropped (``tx_dropped``) while disconnected or
while more than ``max_write_buffer`` bytes are still unsent, so memory stays bounded.
Every connection after the first counts in ``stats.reconnects``.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
from typing import Any

from dynest.companion.errors import ConfigError
from dynest.companion.link.base import Link, log

__all__ = ["TcpLink"]


class _Protocol(asyncio.Protocol):
    def __init__(self, link: TcpLink) -> None:
        self.link = link
        self.lost: asyncio.Future[None] = asyncio.get_running_loop().create_future()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        sock = transport.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def data_received(self, data: bytes) -> None:
        link = self.link
        link.codec.feed(data, link._deliver)

    def connection_lost(self, exc: Exception | None) -> None:
        if exc is not None:
            self.link.stats.read_errors += 1
        if not self.lost.done():
            self.lost.set_result(None)


class TcpLink(Link):
    """``tcp:HOST:PORT``: a client connection kept up until :meth:`close`."""

    def __init__(
        self,
        name: str,
        host: str,
        port: int,
        *,
        reconnect_min_s: float = 0.1,
        reconnect_max_s: float = 2.0,
        max_write_buffer: int = 256 * 1024,
        **kw: Any,
    ) -> None:
        super().__init__(name, **kw)
        if not 0 < reconnect_min_s <= reconnect_max_s:
            raise ConfigError(
                f"link {name}: need 0 < reconnect_min_s <= reconnect_max_s, got "
                f"{reconnect_min_s!r}, {reconnect_max_s!r}"
            )
        self.host = host
        self.port = port
        self.reconnect_min_s = float(reconnect_min_s)
        self.reconnect_max_s = float(reconnect_max_s)
        self.max_write_buffer = int(max_write_buffer)
        self._transport: asyncio.Transport | None = None
        self._task: asyncio.Task[None] | None = None
        self._connections = 0

    @property
    def connected(self) -> bool:
        return self._transport is not None

    async def _open(self) -> None:
        self._task = asyncio.create_task(self._run(), name=f"dynest-link-{self.name}")

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        delay = self.reconnect_min_s
        down_logged = False
        while not self._closed:
            try:
                transport, proto = await loop.create_connection(
                    lambda: _Protocol(self), self.host, self.port
                )
            except OSError as exc:
                if not down_logged:
                    down_logged = True
                    log.warning("link %s: cannot connect: %s; retrying", self.name, exc)
                await asyncio.sleep(delay)
                delay = min(delay * 2.0, self.reconnect_max_s)
                continue
            self._connections += 1
            if self._connections > 1:
                self.stats.reconnects += 1
            log.info("link %s: connected", self.name)
            down_logged = False
            delay = self.reconnect_min_s
            self.codec.reset()
            self._transport = transport  # type: ignore[assignment]
            try:
                await proto.lost
            finally:
                self._transport = None
                self.codec.end_of_stream()
            if not self._closed:
                log.warning("link %s: connection lost; reconnecting", self.name)
                await asyncio.sleep(delay)

    def _write(self, data: bytes) -> bool:
        t = self._transport
        if t is None or t.is_closing() or t.get_write_buffer_size() > self.max_write_buffer:
            return False
        t.write(data)
        return True

    async def _close(self) -> None:
        task, self._task = self._task, None
        t = self._transport
        if t is not None:
            t.close()  # flushes the write buffer in the background
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
