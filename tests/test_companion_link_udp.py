"""UDP links over real loopback sockets: udpin <-> udpout, last-sender replies, fuzzing."""

from __future__ import annotations

import asyncio
import random
import socket

import pytest
from _link_helpers import GUARD_S, Collector, Encoder, imu

from dynest.companion.link import heartbeat_message, open_link

pytestmark = pytest.mark.udp


def test_udpin_udpout_both_ways_and_last_sender_replies():
    async def main():
        server = open_link("udpin:127.0.0.1:0", system_id=255)
        rs = Collector()
        await server.start(rs)
        assert not server.send(heartbeat_message())  # nobody has talked to it yet
        assert server.stats.tx_dropped == 1
        port = server.local_address[1]
        c1 = open_link(f"udpout:127.0.0.1:{port}", system_id=1, component_id=1)
        c2 = open_link(f"udpout:127.0.0.1:{port}", system_id=2, component_id=1)
        r1, r2 = Collector(), Collector()
        await c1.start(r1)
        await c2.start(r2)
        for i in range(20):
            assert c1.send(imu(i))
        await rs.wait_count(20)
        assert [m.time_usec for m in rs.msgs] == list(range(20))
        assert server.peer == ("127.0.0.1", c1.local_address[1])
        assert server.send(heartbeat_message())
        await r1.wait_count(1)
        assert r1.msgs[0].get_srcSystem() == 255
        # garbage from a third socket does not move the reply address
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        raw.sendto(b"\x00garbage", ("127.0.0.1", port))
        c2.send(imu(100))
        await rs.wait_count(21)
        assert server.peer == ("127.0.0.1", c2.local_address[1])
        server.send(heartbeat_message())
        await r2.wait_count(1)
        assert server.stats.malformed == 1 and server.stats.datagrams_rx == 22
        assert len(r1.msgs) == 1
        raw.close()
        for link in (c1, c2, server):
            await link.close()
        assert server.done.is_set()
        assert not server.send(heartbeat_message())

    asyncio.run(main())


def test_reply_from_the_callback_goes_to_the_requester():
    async def main():
        server = open_link("udpin:127.0.0.1:0", system_id=255)

        def on_msg(msg):  # answer at once, from inside the callback
            server.send(heartbeat_message())

        await server.start(on_msg)
        port = server.local_address[1]
        clients = [open_link(f"udpout:127.0.0.1:{port}", system_id=i + 1) for i in range(3)]
        cols = [Collector() for _ in clients]
        for c, col in zip(clients, cols, strict=True):
            await c.start(col)
        for c, col in zip(clients, cols, strict=True):
            c.send(imu(1))
            await col.wait_count(1)
        assert [len(col.msgs) for col in cols] == [1, 1, 1]
        for c in [*clients, server]:
            await c.close()

    asyncio.run(main())


def _mutations(rng: random.Random, valid: list[bytes], n: int) -> list[bytes]:
    out = []
    for k in range(n):
        kind = k % 5
        if kind == 0:  # pure noise
            out.append(rng.randbytes(rng.randint(1, 300)))
        elif kind == 1:  # flipped byte in a valid packet
            p = bytearray(rng.choice(valid))
            i = rng.randrange(len(p))
            p[i] ^= 1 << rng.randrange(8)
            out.append(bytes(p))
        elif kind == 2:  # truncated valid packet
            p = rng.choice(valid)
            out.append(p[: rng.randint(1, len(p) - 1)])
        elif kind == 3:  # noise starting with a MAVLink marker
            out.append(bytes([rng.choice((0xFD, 0xFE))]) + rng.randbytes(rng.randint(0, 290)))
        else:  # valid packet behind a short noise prefix (no start marker in it)
            p = rng.choice(valid)
            prefix = rng.randbytes(rng.randint(1, 8)).replace(b"\xfd", b"\x00")
            out.append(prefix.replace(b"\xfe", b"\x00") + p)
    return out


def test_fuzz_udpin_counts_everything_and_keeps_working():
    rng = random.Random(1234)
    enc = Encoder(1, 1)
    valid = [enc.pack(imu(10_000 + i)) for i in range(64)]
    garbage = _mutations(rng, valid, 10_000)

    async def main():
        server = open_link("udpin:127.0.0.1:0", system_id=255)
        rs = Collector()
        await server.start(rs)
        port = server.local_address[1]
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        good = Encoder(9, 9)  # sentinels from a sender the garbage never imitates
        batch = 50
        sentinels = 0
        for start in range(0, len(garbage), batch):
            for g in garbage[start:start + batch]:
                tx.sendto(g, ("127.0.0.1", port))
            sentinels += 1
            tx.sendto(good.pack(imu(sentinels)), ("127.0.0.1", port))
            n = sentinels
            await rs.wait(lambda c, n=n: any(
                m.get_srcSystem() == 9 and m.time_usec == n for m in c.msgs
            ))
        tx.close()
        st = server.stats
        assert st.datagrams_rx == len(garbage) + sentinels
        got = [m.time_usec for m in rs.msgs if m.get_srcSystem() == 9]
        assert got == list(range(1, sentinels + 1))
        errors = st.bad_crc + st.malformed + st.truncated + st.unknown_msgid + st.duplicates
        from_garbage = st.packets_rx - sentinels
        # every garbage datagram is accounted for: counted as an error or (rarely, a
        # mutation that kept a valid packet) delivered
        assert errors + from_garbage >= len(garbage)
        assert st.bad_crc > 1000 and st.truncated > 1000 and st.malformed > 1000
        assert from_garbage > 1000  # the noise-prefixed valid packets were recovered
        assert st.read_errors == 0 and st.callback_errors == 0
        await server.close()

    asyncio.run(asyncio.wait_for(main(), 4 * GUARD_S))
