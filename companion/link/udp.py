"""UDP links: ``udpin`` (bind, reply to the last valid sender) and ``udpout`` (send to a peer).

One non-blocking socket registered with ``loop.add_reader``; every readiness event drains
the queued datagrams (up to ``_DRAIN_MAX``, then the loop gets a turn). Each datagram is
parsed from a clean parser state. Sends are plain non-blocking ``sendto``: a full socket
buffer drops the packet (``tx_dropped``), it never blocks and never queues.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import socket
from typing import Any

from dynest.companion.errors import ConfigError
from dynest.companion.link.base import Link

__all__ = ["UdpLink"]

_RX_MAX = 65535
_DRAIN_MAX = 2048
_QUIET_ERRNOS = (errno.ECONNREFUSED, errno.EHOSTUNREACH, errno.ENETUNREACH)


class UdpLink(Link):
    """``udpin:HOST:PORT`` (``mode="in"``) or ``udpout:HOST:PORT`` (``mode="out"``)."""

    def __init__(
        self,
        name: str,
        host: str,
        port: int,
        *,
        mode: str,
        rcvbuf: int = 4 << 20,
        sndbuf: int = 1 << 20,
        **kw: Any,
    ) -> None:
        super().__init__(name, **kw)
        if mode not in ("in", "out"):
            raise ConfigError(f"link {name}: UDP mode must be 'in' or 'out', got {mode!r}")
        self.host = host
        self.port = port
        self.mode = mode
        self.rcvbuf = int(rcvbuf)
        self.sndbuf = int(sndbuf)
        self._sock: socket.socket | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._peer: Any = None  # where send() goes
        self._rx_addr: Any = None
        deliver = self._deliver_in if mode == "in" else self._deliver
        self._feed = lambda data: self.codec.feed_datagram(data, deliver)

    @property
    def local_address(self) -> tuple[str, int]:
        """The bound (host, port) (useful with port 0)."""
        if self._sock is None:
            raise RuntimeError(f"link {self.name} is not open")
        name = self._sock.getsockname()
        return name[0], name[1]

    @property
    def peer(self) -> Any:
        """The current destination of send(): the fixed peer or the last valid sender."""
        return self._peer

    async def _open(self) -> None:
        self._loop = loop = asyncio.get_running_loop()
        try:
            infos = await loop.getaddrinfo(self.host, self.port, type=socket.SOCK_DGRAM)
        except OSError as exc:
            raise ConfigError(f"link {self.name}: cannot resolve {self.host}: {exc}") from exc
        family, _, _, _, addr = infos[0]
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.rcvbuf)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.sndbuf)
            if self.mode == "in":
                sock.bind(addr)
            else:
                sock.bind(("::", 0) if family == socket.AF_INET6 else ("0.0.0.0", 0))
                self._peer = addr
        except OSError as exc:
            sock.close()
            raise ConfigError(f"link {self.name}: cannot bind UDP socket: {exc}") from exc
        self._sock = sock
        loop.add_reader(sock.fileno(), self._on_readable)

    def _deliver_in(self, msg: Any) -> None:
        # the reply address switches before the message is handled, so that a reply sent
        # from on_message goes back to the sender of the request
        if self._rx_addr != self._peer:
            self._peer = self._rx_addr
        self._deliver(msg)

    def _on_readable(self) -> None:
        sock = self._sock
        if sock is None:
            return
        st = self.stats
        feed = self._feed
        recvfrom = sock.recvfrom
        for _ in range(_DRAIN_MAX):
            try:
                data, addr = recvfrom(_RX_MAX)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # ICMP errors surface here on some stacks
                st.read_errors += 1
                if exc.errno not in _QUIET_ERRNOS:
                    self._warn_once("recv", f"UDP receive failed: {exc}")
                continue
            st.datagrams_rx += 1
            self._rx_addr = addr
            feed(data)

    def _write(self, data: bytes) -> bool:
        sock = self._sock
        peer = self._peer
        if sock is None or peer is None:
            return False
        try:
            sock.sendto(data, peer)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError as exc:
            if exc.errno not in _QUIET_ERRNOS:
                self._warn_once("send", f"UDP send to {peer} failed: {exc}")
            return False
        return True

    async def _close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is None:
            return
        if self._loop is not None:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(sock.fileno())
        sock.close()
