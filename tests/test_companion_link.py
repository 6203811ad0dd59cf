"""Links: codec, memory pair, signing, duplicates, endpoint strings."""

from __future__ import annotations

import asyncio
import hashlib

import pytest
from _link_helpers import Collector, Encoder, imu

from dynest.companion.errors import ConfigError, InputError
from dynest.companion.link import (
    DEFAULT_COMPONENT_ID,
    SigningConfig,
    heartbeat_message,
    load_signing_key,
    memory_pair,
    open_link,
    parse_endpoint,
)
from dynest.companion.link import mavlink2 as M
from dynest.companion.link.codec import signing_timestamp


@pytest.mark.parametrize(
    ("spec", "kind", "args"),
    [
        ("udpin:0.0.0.0:14550", "udp", {"host": "0.0.0.0", "port": 14550, "mode": "in"}),
        ("udp:127.0.0.1:14550", "udp", {"host": "127.0.0.1", "port": 14550, "mode": "in"}),
        ("udpout:10.0.0.2:14555", "udp", {"host": "10.0.0.2", "port": 14555, "mode": "out"}),
        ("udpin:[::1]:14550", "udp", {"host": "::1", "port": 14550, "mode": "in"}),
        ("tcp:localhost:5760", "tcp", {"host": "localhost", "port": 5760}),
        ("/dev/ttyACM0", "serial", {"device": "/dev/ttyACM0"}),
        ("/dev/ttyUSB0:921600", "serial", {"device": "/dev/ttyUSB0", "baud": 921600}),
        ("/dev/ttyUSB0,57600", "serial", {"device": "/dev/ttyUSB0", "baud": 57600}),
        ("serial:/dev/ttyS1:57600", "serial", {"device": "/dev/ttyS1", "baud": 57600}),
        ("tlog:/tmp/x.bin", "tlog", {"path": "/tmp/x.bin"}),
        ("flights/one.tlog", "tlog", {"path": "flights/one.tlog"}),
    ],
)
def test_parse_endpoint(spec, kind, args):
    assert parse_endpoint(spec) == (kind, args)


@pytest.mark.parametrize(
    ("spec", "fragment"),
    [
        ("", "empty"),
        ("udpin:14550", "HOST:PORT"),
        ("udpin::14550", "missing host"),
        ("udpin:h:x", "not a number"),
        ("udpin:h:70000", "out of range"),
        ("udpout:h:0", "destination port"),
        ("tcpin:0.0.0.0:5760", "not supported"),
        ("bogus", "unknown form"),
        ("tlog:", "missing tlog path"),
    ],
)
def test_bad_endpoint_is_a_config_error(spec, fragment):
    with pytest.raises(ConfigError, match=fragment):
        parse_endpoint(spec)


def test_open_link_checks_options_and_ids():
    with pytest.raises(ConfigError, match=r"unknown option\(s\) \['paced'\]"):
        open_link("udpin:127.0.0.1:0", system_id=1, paced=True)
    with pytest.raises(ConfigError, match="system_id"):
        open_link("udpin:127.0.0.1:0", system_id=0)
    with pytest.raises(ConfigError, match="component_id"):
        open_link("udpin:127.0.0.1:0", system_id=1, component_id=300)
    link = open_link("tlog:x.tlog", system_id=7, paced=True, speed=2.0)
    assert link.paced and link.speed == 2.0 and link.mav.srcComponent == DEFAULT_COMPONENT_ID


def test_memory_pair_roundtrip_order_and_taps():
    async def main():
        a, b = memory_pair()
        ra, rb = Collector(), Collector()
        tapped: list[tuple[bytes, bool]] = []
        b.taps.append(lambda raw, out: tapped.append((bytes(raw), out)))
        await a.start(ra)
        await b.start(rb)
        sent = [imu(i) for i in range(50)]
        assert all(a.send(m) for m in sent)
        assert rb.msgs == []  # never synchronous
        await rb.wait_count(50)
        assert [m.time_usec for m in rb.msgs] == list(range(50))
        m0 = rb.msgs[0]
        assert (m0.get_srcSystem(), m0.get_srcComponent()) == (1, 1)
        assert bytes(m0.get_msgbuf())[0] == M.PROTOCOL_MARKER_V2
        assert [m.get_seq() for m in rb.msgs] == list(range(50))
        assert b.send(heartbeat_message())
        await ra.wait_count(1)
        hb = ra.msgs[0]
        assert hb.type == M.MAV_TYPE_ONBOARD_CONTROLLER
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (255, 197)
        assert [out for _, out in tapped] == [False] * 50 + [True]
        assert tapped[0][0] == bytes(rb.msgs[0].get_msgbuf())
        assert b.stats.packets_rx == 50 and b.stats.packets_tx == 1
        assert a.stats.packets_tx == 50 and a.stats.bytes_tx == b.stats.bytes_rx
        await a.close()
        await a.close()  # idempotent
        assert a.done.is_set()
        assert not b.send(heartbeat_message())  # peer closed
        assert b.stats.tx_dropped == 1
        await b.close()

    asyncio.run(main())


def test_send_before_start_and_bad_fields():
    a, _ = memory_pair()
    assert not a.send(heartbeat_message())
    assert a.stats.tx_dropped == 1
    bad = M.MAVLink_heartbeat_message(1000, 0, 0, 0, 0, 3)  # type is uint8
    with pytest.raises(InputError, match="HEARTBEAT"):
        a.send(bad)


def test_callback_and_tap_errors_are_counted_not_raised():
    async def main():
        a, b = memory_pair()
        got = []

        def handler(msg):
            got.append(msg)
            if len(got) == 1:
                raise RuntimeError("handler bug")

        def bad_tap(raw, out):
            raise OSError("disk")

        b.taps.append(bad_tap)
        await a.start(lambda m: None)
        await b.start(handler)
        a.send(imu(1))
        a.send(imu(2))
        for _ in range(5):
            await asyncio.sleep(0)
        assert len(got) == 2
        assert b.stats.callback_errors == 1 and b.stats.tap_errors == 2
        await a.close()
        await b.close()

    asyncio.run(main())


def test_duplicates_are_dropped_and_counted():
    async def main():
        a, b = memory_pair()
        rb = Collector()
        await a.start(lambda m: None)
        await b.start(rb)
        enc = Encoder(1, 1)
        p1, p2, p3 = (enc.pack(imu(i)) for i in range(3))
        other = Encoder(2, 1)
        q1 = other.pack(imu(100))  # same seq as p1 but another sender: not a duplicate
        for p in (p1, p1, p2, q1, p1, p3, p2):
            a.send_packet(p)
        a.send_packet(p1 + p2)  # a datagram holding two duplicates
        await rb.wait_count(4)
        for _ in range(3):
            await asyncio.sleep(0)
        assert [m.time_usec for m in rb.msgs] == [0, 1, 100, 2]
        assert b.stats.duplicates == 5
        assert b.stats.packets_rx == 4
        await a.close()
        await b.close()

    asyncio.run(main())


def test_mavlink1_is_counted_and_passed_on_truncated_and_unknown_counted():
    async def main():
        a, b = memory_pair()
        rb = Collector()
        await a.start(lambda m: None)
        await b.start(rb)
        v1 = imu(5).pack(Encoder().mav, force_mavlink1=True)
        assert v1[0] == M.PROTOCOL_MARKER_V1
        good = Encoder(3, 1).pack(imu(6))
        unknown = bytearray(Encoder(4, 1).pack(imu(7)))
        unknown[7:10] = (0xF0, 0xFF, 0x00)  # msgid 65520: not in the dialect
        a.send_packet(v1)
        a.send_packet(good[:-3])  # truncated at the datagram end
        a.send_packet(bytes(unknown))
        a.send_packet(good)
        await rb.wait_count(2)
        await asyncio.sleep(0)
        st = b.stats
        assert [m.time_usec for m in rb.msgs] == [5, 6]
        assert (st.mavlink1_rx, st.truncated, st.unknown_msgid) == (1, 1, 1)
        await a.close()
        await b.close()

    asyncio.run(main())


def test_stream_resynchronises_after_a_stray_marker():
    """A stray 0xFD whose claimed length swallows real packets must not lose them."""
    a, _ = memory_pair()
    enc = Encoder()
    pkts = [enc.pack(imu(i)) for i in range(10)]
    stream = b"\xfd\xff\x00" + b"".join(pkts)  # bogus header claiming 255 bytes
    got = []
    codec = a.codec
    for i in range(0, len(stream), 7):  # fed in small chunks like a serial port
        codec.feed(stream[i:i + 7], got.append)
    assert [m.time_usec for m in got] == list(range(10))
    assert a.stats.unknown_msgid + a.stats.bad_crc == 1  # the bogus frame, counted once


# -- signing -----------------------------------------------------------------------


def _key_file(tmp_path, name, content):
    p = tmp_path / name
    p.write_bytes(content)
    return str(p)


def test_signing_key_file_forms(tmp_path):
    key = bytes(range(32))
    assert load_signing_key(_key_file(tmp_path, "raw", key)) == key
    assert load_signing_key(_key_file(tmp_path, "hex", key.hex().encode() + b"\n")) == key
    phrase = _key_file(tmp_path, "pp", b"passphrase:correct horse\n")
    assert load_signing_key(phrase) == hashlib.sha256(b"correct horse").digest()
    short = _key_file(tmp_path, "short", b"abc")
    with pytest.raises(ConfigError, match="short"):
        load_signing_key(short)
    with pytest.raises(ConfigError, match="missing.key"):
        load_signing_key(str(tmp_path / "missing.key"))
    with pytest.raises(ConfigError, match="missing.key"):
        memory_pair(signing=(SigningConfig(str(tmp_path / "missing.key")), None))
    with pytest.raises(ConfigError, match="link_id"):
        SigningConfig("x", link_id=256)


class _Clock:
    def __init__(self, t: float = 1.8e9) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def test_signed_both_directions(tmp_path):
    key = _key_file(tmp_path, "k", bytes(range(32)))
    cfg = SigningConfig(key, link_id=3)
    clock = _Clock()

    async def main():
        a, b = memory_pair(signing=(cfg, cfg), clock=clock)
        ra, rb = Collector(), Collector()
        await a.start(ra)
        await b.start(rb)
        for i in range(5):
            a.send(imu(i))
            clock.t += 0.001
        b.send(heartbeat_message())
        await rb.wait_count(5)
        await ra.wait_count(1)
        raw = bytes(rb.msgs[0].get_msgbuf())
        assert raw[2] & M.MAVLINK_IFLAG_SIGNED and raw[-13] == 3
        assert all(m._signed for m in rb.msgs + ra.msgs)
        assert [m.time_usec for m in rb.msgs] == list(range(5))
        stamp = int.from_bytes(raw[-12:-6], "little")
        assert abs(stamp - signing_timestamp(1.8e9)) < 10
        assert b.stats.bad_signature == 0 and b.stats.unsigned_rejected == 0
        await a.close()
        await b.close()

    asyncio.run(main())


def test_signing_rejects_wrong_key_unsigned_and_replay(tmp_path):
    good = SigningConfig(_key_file(tmp_path, "k1", bytes(range(32))))
    wrong = SigningConfig(_key_file(tmp_path, "k2", bytes(range(1, 33))))
    clock = _Clock()

    async def main():
        a, b = memory_pair(signing=(wrong, good), clock=clock)
        rb = Collector()
        await a.start(lambda m: None)
        await b.start(rb)
        for i in range(3):
            a.send(imu(i))  # wrong key
        a.send_packet(Encoder(1, 1).pack(imu(10)))  # unsigned
        a.send_packet(imu(11).pack(Encoder(1, 2).mav, force_mavlink1=True))  # MAVLink1
        # a correctly signed packet, then the same bytes replayed from another path,
        # then a forged packet whose stale timestamp must not block the real stream
        signer = M.MAVLink(None, srcSystem=1, srcComponent=5)
        signer.signing.secret_key = bytes(range(32))
        signer.signing.sign_outgoing = True
        signer.signing.timestamp = signing_timestamp(clock.t)
        ok = imu(20).pack(signer)
        signer.seq += 1
        forged = bytearray(imu(21).pack(signer))
        forged[-1] ^= 0xFF
        signer.seq += 1
        ok2 = imu(22).pack(signer)
        for p in (ok, ok, bytes(forged), ok2):
            a.send_packet(p)
        await rb.wait_count(2)
        for _ in range(3):
            await asyncio.sleep(0)
        st = b.stats
        assert [m.time_usec for m in rb.msgs] == [20, 22]
        assert st.bad_signature == 4  # 3 wrong key + 1 forged
        assert st.unsigned_rejected == 2
        assert st.duplicates == 1
        await a.close()
        await b.close()

    asyncio.run(main())


def test_allow_unsigned_accepts_unsigned_but_not_bad_signatures(tmp_path):
    good = SigningConfig(_key_file(tmp_path, "k1", bytes(range(32))), allow_unsigned=True)
    wrong = SigningConfig(_key_file(tmp_path, "k2", bytes(range(1, 33))))

    async def main():
        a, b = memory_pair(signing=(wrong, good))
        rb = Collector()
        await a.start(lambda m: None)
        await b.start(rb)
        a.send(imu(1))  # badly signed: refused
        a.send_packet(Encoder(1, 1).pack(imu(2)))  # unsigned: accepted
        await rb.wait_count(1)
        await asyncio.sleep(0)
        assert [m.time_usec for m in rb.msgs] == [2]
        assert b.stats.bad_signature == 1 and b.stats.unsigned_rejected == 0
        await a.close()
        await b.close()

    asyncio.run(main())
