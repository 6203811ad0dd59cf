"""A minimal asyncio MAVLink2 UDP client for tests, benches and demos (codec-only pymavlink).

It binds a non-blocking socket on ``127.0.0.1`` (any free port), drains every readable
datagram on each readiness event (``loop.add_reader``), decodes with pymavlink and keeps the
messages (or only counts them). ``send(msg)`` packs and sends as this client's component::

    client = MavClient()
    await client.start()
    cfg = dataclasses.replace(cfg, mavlink=dataclasses.replace(cfg.mavlink,
                              peer=f"127.0.0.1:{client.port}"))
    ...
    client.send(client.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0), addr)

Not part of the product (the product has its own link layer).
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
from collections import defaultdict
from typing import Any

from dynest.tools.sim.link.codec import Encoder, mavlink2

__all__ = ["MavClient"]


class MavClient:
    """Receives and sends MAVLink2 on a UDP socket inside the running event loop."""

    def __init__(
        self,
        *,
        system_id: int = 255,
        component_id: int = 190,
        keep: bool = True,
        decode: bool = True,
        host: str = "127.0.0.1",
        rcvbuf: int = 4 << 20,
    ) -> None:
        self.encoder = Encoder(system_id, component_id)
        self.mav = self.encoder.mav
        self._parser = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._parser.robust_parsing = True
        self.keep = keep
        self.decode = decode
        self.host = host
        self.rcvbuf = rcvbuf
        self.messages: list[Any] = []
        self.counts: dict[str, int] = defaultdict(int)
        self.datagrams = 0
        self.bytes = 0
        self.bad = 0
        self._sock: socket.socket | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._waiters: list[tuple[Any, asyncio.Future]] = []

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setblocking(False)
        with contextlib.suppress(OSError):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.rcvbuf)
        s.bind((self.host, 0))
        self._sock = s
        self._loop.add_reader(s.fileno(), self._on_readable)

    def close(self) -> None:
        s, self._sock = self._sock, None
        if s is not None:
            with contextlib.suppress(Exception):
                assert self._loop is not None
                self._loop.remove_reader(s.fileno())
            s.close()
        for _, fut in self._waiters:
            if not fut.done():
                fut.cancel()
        self._waiters.clear()

    async def __aenter__(self) -> MavClient:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()

    @property
    def port(self) -> int:
        assert self._sock is not None
        return self._sock.getsockname()[1]

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"

    # -- receive -----------------------------------------------------------------------

    def _on_readable(self) -> None:
        s = self._sock
        if s is None:
            return
        while True:
            try:
                data = s.recv(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            self.datagrams += 1
            self.bytes += len(data)
            if not self.decode:
                continue
            p = self._parser
            p.buf = bytearray()
            p.buf_index = 0
            p.expected_length = mavlink2.HEADER_LEN_V1 + 2
            try:
                msgs = p.parse_buffer(data) or []
            except Exception:  # noqa: BLE001
                self.bad += 1
                continue
            for m in msgs:
                if isinstance(m, mavlink2.MAVLink_bad_data):
                    self.bad += 1
                    continue
                self.counts[m.get_type()] += 1
                if self.keep:
                    self.messages.append(m)
                if self._waiters:
                    self._notify(m)

    def _notify(self, m: Any) -> None:
        still = []
        for pred, fut in self._waiters:
            if fut.done():
                continue
            try:
                hit = pred(m)
            except Exception:  # noqa: BLE001
                hit = False
            if hit:
                fut.set_result(m)
            else:
                still.append((pred, fut))
        self._waiters = still

    def wait_for(self, predicate: Any) -> asyncio.Future:
        """Future resolved with the next received message for which ``predicate(msg)``."""
        assert self._loop is not None
        fut = self._loop.create_future()
        self._waiters.append((predicate, fut))
        return fut

    def of_type(self, name: str, *, src_component: int | None = None) -> list[Any]:
        return [
            m for m in self.messages
            if m.get_type() == name
            and (src_component is None or m.get_srcComponent() == src_component)
        ]

    def clear(self) -> None:
        self.messages.clear()
        self.counts.clear()

    # -- send --------------------------------------------------------------------------

    def send(self, msg: Any, addr: tuple[str, int]) -> None:
        self.send_raw(self.encoder.pack(msg), addr)

    def send_raw(self, data: bytes, addr: tuple[str, int]) -> None:
        assert self._sock is not None
        self._sock.sendto(data, addr)
