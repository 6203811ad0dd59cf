"""TCP client link against asyncio servers on 127.0.0.1, including a server restart."""

from __future__ import annotations

import asyncio

from _link_helpers import GUARD_S, Collector, Encoder, imu

from dynest.companion.link import heartbeat_message, open_link
from dynest.companion.link import mavlink2 as M


class _Server:
    """A stand-in flight controller: streams on connect, records what it receives."""

    def __init__(self) -> None:
        self.enc = Encoder(1, 1)
        self.received = bytearray()
        self.writers: list[asyncio.StreamWriter] = []
        self.got_data = asyncio.Event()
        self.server: asyncio.AbstractServer | None = None

    async def start(self, port: int = 0, first: int = 0) -> int:
        async def handle(reader, writer):
            self.writers.append(writer)
            # split packets across writes to exercise the stream parser
            blob = b"".join(self.enc.pack(imu(first + i)) for i in range(10))
            writer.write(blob[:17])
            await writer.drain()
            writer.write(blob[17:])
            await writer.drain()
            while data := await reader.read(4096):
                self.received += data
                self.got_data.set()

        self.server = await asyncio.start_server(handle, "127.0.0.1", port)
        return self.server.sockets[0].getsockname()[1]

    async def stop(self) -> None:
        self.server.close()
        for w in self.writers:
            w.close()
        await self.server.wait_closed()
        self.writers.clear()


def test_tcp_stream_send_and_reconnect_after_server_restart():
    async def main():
        srv = _Server()
        port = await srv.start()
        link = open_link(
            f"tcp:127.0.0.1:{port}", system_id=255, reconnect_min_s=0.02, reconnect_max_s=0.1
        )
        col = Collector()
        await link.start(col)
        await col.wait_count(10)
        assert [m.time_usec for m in col.msgs] == list(range(10))
        assert link.connected and link.send(heartbeat_message())
        await asyncio.wait_for(srv.got_data.wait(), GUARD_S)
        dec = M.MAVLink(None)
        msgs = dec.parse_buffer(bytes(srv.received))
        assert [m.get_type() for m in msgs] == ["HEARTBEAT"]
        assert msgs[0].get_srcComponent() == 197

        await srv.stop()
        while link.connected:  # noqa: ASYNC110 - the link notices the loss (hang-guarded)
            await asyncio.sleep(0.01)
        assert not link.send(heartbeat_message())  # disconnected: dropped, never blocks
        assert link.stats.tx_dropped == 1
        srv2 = _Server()
        await srv2.start(port, first=100)
        await col.wait_count(20)
        assert [m.time_usec for m in col.msgs[10:]] == list(range(100, 110))
        assert link.stats.reconnects == 1
        await link.close()
        assert link.done.is_set() and not link.connected
        await srv2.stop()

    asyncio.run(asyncio.wait_for(main(), 2 * GUARD_S))


def test_tcp_retries_until_a_server_appears():
    async def main():
        probe = await asyncio.start_server(lambda r, w: None, "127.0.0.1", 0)
        port = probe.sockets[0].getsockname()[1]
        probe.close()
        await probe.wait_closed()
        link = open_link(f"tcp:127.0.0.1:{port}", system_id=255, reconnect_min_s=0.02)
        col = Collector()
        await link.start(col)
        await asyncio.sleep(0.1)  # a few refused attempts
        assert not link.connected
        srv = _Server()
        await srv.start(port)
        await col.wait_count(10)
        assert link.stats.reconnects == 0  # the first connection is not a reconnect
        await link.close()
        await srv.stop()

    asyncio.run(asyncio.wait_for(main(), 2 * GUARD_S))
