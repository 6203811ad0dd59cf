"""The codec's fast decode of the high-rate messages against pymavlink's ``MAVLink.decode``.

Given seeded random valid MAVLink2 packets of every fast-path message (random payload bytes,
so NaN / inf floats and trimmed or over-long payloads occur) and corrupted copies of them,
when each is decoded by :func:`fast_decode` and by pymavlink, then a valid packet gives the
same message object (every attribute, the header, ``_msgbuf``, ``_payload``, ``_crc``) and a
corrupted one is either left to pymavlink (None) or decodes exactly as pymavlink does.
"""

from __future__ import annotations

import random

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from dynest.companion.link import codec
from dynest.companion.link.base import LinkStats
from dynest.companion.link.codec import FAST_DECODE_IDS, Codec, fast_decode


def _state(m) -> str:
    d = dict(vars(m))
    d["_header"] = vars(d["_header"])
    return repr(d)  # NaN == NaN, -0.0 != 0.0


def _packet(rng: random.Random, mid: int, mlen: int) -> bytes:
    cls = M.mavlink_map[mid]
    head = bytes((M.PROTOCOL_MARKER_V2, mlen, 0, rng.randrange(256), rng.randrange(256),
                  rng.randrange(256), rng.randrange(256), mid & 0xFF, (mid >> 8) & 0xFF,
                  mid >> 16))
    body = head + bytes(rng.randrange(256) for _ in range(mlen))
    crc = M.x25crc(body[1:] + bytes((cls.crc_extra,))).crc
    return body + bytes((crc & 0xFF, crc >> 8))


def _pymavlink(data: bytes):
    try:
        return M.MAVLink(None).decode(bytearray(data))
    except M.MAVError:
        return None


def test_fast_decode_equals_pymavlink_on_random_valid_packets():
    rng = random.Random(7)
    for mid in FAST_DECODE_IDS:
        size = M.mavlink_map[mid].unpacker.size
        for _ in range(300):
            mlen = rng.choice((size, rng.randrange(1, size + 1), min(255, size + 5)))
            data = _packet(rng, mid, mlen)
            ref, fast = _pymavlink(data), fast_decode(data)
            assert ref is not None and fast is not None
            assert _state(fast) == _state(ref)
            assert (fast.get_msgId(), fast.get_type(), fast.get_srcSystem(),
                    fast.get_srcComponent(), fast.get_seq(), bytes(fast.get_msgbuf())) == (
                        ref.get_msgId(), ref.get_type(), ref.get_srcSystem(),
                        ref.get_srcComponent(), ref.get_seq(), bytes(ref.get_msgbuf()))
            assert type(fast.get_msgbuf()) is bytearray and type(fast) is type(ref)


def test_fast_decode_on_corrupted_packets_never_differs_from_pymavlink():
    rng = random.Random(11)
    left = 0
    for mid in FAST_DECODE_IDS:
        size = M.mavlink_map[mid].unpacker.size
        for _ in range(400):
            b = bytearray(_packet(rng, mid, rng.randrange(1, size + 1)))
            for _ in range(rng.choice((1, 1, 2, 5))):
                i = rng.randrange(len(b))
                b[i] ^= 1 << rng.randrange(8) if rng.random() < 0.7 else rng.randrange(256)
            data = bytes(b)
            fast = fast_decode(data)
            if fast is None:
                left += 1
                continue  # the codec falls back to pymavlink's decode (and its errors)
            ref = _pymavlink(data)
            assert ref is not None and _state(fast) == _state(ref)
    assert left > 1500  # nearly every corruption is caught by the CRC or the framing


def test_fast_decode_leaves_other_packets_to_pymavlink():
    rng = random.Random(3)
    hb = M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(M.MAVLink(None))
    assert fast_decode(bytes(hb)) is None  # not a fast-path id
    data = _packet(rng, M.MAVLINK_MSG_ID_HIGHRES_IMU, 63)
    signed = bytearray(data)
    signed[2] = M.MAVLINK_IFLAG_SIGNED
    assert fast_decode(bytes(signed) + bytes(13)) is None
    assert fast_decode(data[:-1]) is None and fast_decode(data + b"\x00") is None
    assert fast_decode(b"\xfe" + data[1:]) is None  # MAVLink1 marker


@pytest.mark.parametrize("crc", [codec._crc_binascii, codec._crc_fastcrc])
def test_crc_implementations_are_mavlinks_x25(crc):
    if crc is codec._crc_fastcrc and codec._mcrf4xx is None:
        pytest.skip("fastcrc not installed")
    rng = random.Random(5)
    for n in (0, 1, 2, 9, 60, 255, 280):
        buf = bytes(rng.randrange(256) for _ in range(n))
        extra = rng.randrange(256)
        assert crc(buf, extra) == M.x25crc(buf + bytes((extra,))).crc


def test_codec_delivers_the_same_messages_with_and_without_the_fast_path(monkeypatch):
    rng = random.Random(9)
    packets = [_packet(rng, mid, M.mavlink_map[mid].unpacker.size)
               for _ in range(30) for mid in FAST_DECODE_IDS]
    bad = bytearray(packets[3])
    bad[-1] ^= 0x40
    packets.append(bytes(bad))

    def run() -> tuple[list[str], LinkStats]:
        st = LinkStats()
        c = Codec(st, 255, 190)
        out = []
        for p in packets:
            c.feed_datagram(p, lambda m: out.append(_state(m)))
        return out, st

    fast, st_fast = run()
    monkeypatch.setattr(codec, "fast_decode", lambda data: None)
    ref, st_ref = run()
    assert fast == ref and len(fast) == len(packets) - 1
    assert st_fast == st_ref and st_fast.bad_crc == 1


def test_fast_path_counts_duplicates_and_drops_stream_leftovers_as_the_general_path(
        monkeypatch):
    """Given hot packets, each sent twice, and half packets fed to the stream parser before
    some of them, when the codec takes them with and without the fast path, then the same
    messages are delivered, the same duplicates counted, and every half packet is dropped
    by the next datagram either way (nothing left to count as truncated at the end)."""
    rng = random.Random(13)
    packets = [_packet(rng, mid, M.mavlink_map[mid].unpacker.size)
               for _ in range(10) for mid in FAST_DECODE_IDS]

    def run() -> tuple[list[str], LinkStats]:
        st = LinkStats()
        c = Codec(st, 255, 190)
        out: list[str] = []
        for i, p in enumerate(packets):
            if i % 3 == 0:
                c.feed(packets[(i + 7) % len(packets)][:9], out.append)
            for _ in range(2):
                c.feed_datagram(p, lambda m: out.append(_state(m)))
        c.feed(packets[1][:5], out.append)
        c.feed_datagram(packets[2], lambda m: out.append(_state(m)))
        c.end_of_stream()
        return out, st

    fast, st_fast = run()
    monkeypatch.setattr(codec, "fast_decode", lambda data: None)
    ref, st_ref = run()
    assert fast == ref and len(fast) == len(packets)
    assert st_fast == st_ref
    assert st_fast.duplicates == len(packets) + 1 and st_fast.truncated == 0
