"""pymavlink as a codec only: pack as one component, parse datagrams or byte streams.

One ``MAVLink`` object (ardupilotmega dialect, MAVLink2, ``robust_parsing``) per link does
both directions, so a signed peer's timestamps advance our own signing timestamp. Parsing
never raises; per parsed item exactly one outcome is counted (delivered, ``bad_crc``,
``malformed``, ``unknown_msgid``, ``duplicates``, ``unsigned_rejected``, ``bad_signature``).

Two improvements over plain ``parse_buffer``: after a CRC or framing error the parser
resynchronises at the byte after the failed start marker (pymavlink would drop the whole
claimed length, losing packets behind a stray 0xFD in a byte stream), and signatures are
checked before the replay timestamp is stored (pymavlink stores the timestamp of a forged
packet first, which lets one forged packet block the real stream).
"""

from __future__ import annotations

import binascii
import hashlib
import operator
import struct
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from dynest.companion.errors import InputError
from dynest.companion.link.base import LinkStats, SigningConfig, load_signing_key

__all__ = ["Codec", "MAVLINK_SIGNING_EPOCH", "signing_timestamp", "DUPLICATE_WINDOW",
           "fast_decode", "FAST_DECODE_IDS"]

MAVLINK_SIGNING_EPOCH = 1420070400  # 2015-01-01T00:00:00Z, signing time unit 10 us
DUPLICATE_WINDOW = 8  # packets remembered per (system, component)

_V1 = mavlink2.PROTOCOL_MARKER_V1
_V2 = mavlink2.PROTOCOL_MARKER_V2
_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED
_SIG_LEN = mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN
_BAD = mavlink2.MAVLink_bad_data
_UNKNOWN = mavlink2.MAVLink_unknown
_EXPECTED0 = mavlink2.HEADER_LEN_V1 + 2
_STAMP = struct.Struct("<IH")


# -- fast decode of the high-rate messages --------------------------------------------
# ``MAVLink.decode`` costs ~8 us a packet, most of it generic Python (the header struct, CRC
# buffer copies, per-field reordering loops); these streams arrive at 2.6 kHz together.
FAST_DECODE_IDS = (
    mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU, mavlink2.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, mavlink2.MAVLINK_MSG_ID_ATT_POS_MOCAP,
    mavlink2.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS,
)
_REV8 = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))


def _crc_binascii(buf: bytes, extra: int) -> int:
    """CRC-16/MCRF4XX (MAVLink's X.25) of ``buf + [extra]``: the reflected CRC-CCITT is the
    bit-reversed ``crc_hqx`` (unreflected, same polynomial) of the bit-reversed bytes."""
    c = binascii.crc_hqx((buf + bytes((extra,))).translate(_REV8), 0xFFFF)
    return _REV8[c >> 8] | (_REV8[c & 0xFF] << 8)


_mcrf4xx = mavlink2.mcrf4xx  # fastcrc's, as pymavlink uses it; None when not installed


def _crc_fastcrc(buf: bytes, extra: int) -> int:
    return _mcrf4xx(bytes((extra,)), _mcrf4xx(buf, 0xFFFF))


_crc = _crc_fastcrc if _mcrf4xx is not None else _crc_binascii


def _field_builder(cls: type) -> Callable[[tuple], Any]:
    """The wire tuple -> constructor arguments, as ``MAVLink.decode`` reorders them."""
    if any(t.startswith("char") for t in cls.fieldtypes):
        raise ValueError(f"{cls.msgname}: char fields are not on the fast path")
    lens = cls.lengths
    if sum(lens) == len(lens):  # no arrays: the wire order permuted
        return operator.itemgetter(*cls.orders)
    parts = []
    for order in cls.orders:
        tip, n = sum(lens[:order]), lens[order]
        parts.append((tip, n))
    return lambda t: [t[a] if n == 1 else list(t[a : a + n]) for a, n in parts]


_FAST = {
    i: (c, c.crc_extra, c.unpacker, c.unpacker.size, _field_builder(c), bytes((c.crc_extra,)))
    for i in FAST_DECODE_IDS
    for c in (mavlink2.mavlink_map[i],)
}


def fast_decode(data: bytes) -> Any | None:
    """``MAVLink.decode(bytearray(data))`` for one unsigned MAVLink2 packet of a
    :data:`FAST_DECODE_IDS` message (the same message object: fields, header, ``_msgbuf``,
    ``_payload``, ``_crc``); None for anything else, a bad CRC included (the caller then runs
    pymavlink's decode, which raises its own errors). Not for a signing link (the signature
    policy is pymavlink's)."""
    n = len(data)
    if n < 12 or data[0] != _V2 or data[2] or n != data[1] + 12:
        return None
    mid = data[7] | (data[8] << 8) | (data[9] << 16)
    entry = _FAST.get(mid)
    if entry is None:
        return None
    cls, extra, unpacker, size, fields, extra_b = entry
    crc = data[n - 2] | (data[n - 1] << 8)
    if _mcrf4xx is not None:  # _crc_fastcrc inlined, the extra byte prebuilt (hot path)
        if _mcrf4xx(extra_b, _mcrf4xx(data[1 : n - 2], 0xFFFF)) != crc:
            return None
    elif _crc(data[1 : n - 2], extra) != crc:
        return None
    mlen = n - 12
    if mlen >= size:
        t = unpacker.unpack_from(data, 10)
    else:  # MAVLink2 trims the payload's trailing zeros
        t = unpacker.unpack(bytes(data[10 : 10 + mlen]) + bytes(size - mlen))
    m = cls(*fields(t))
    buf = bytearray(data)
    m._msgbuf = buf
    m._payload = buf[6:-2]  # sic: what pymavlink stores for MAVLink2 too
    m._crc = crc
    h = m._header  # the constructor's MAVLink_header(mid), filled in (one object fewer)
    h.mlen, h.seq, h.srcSystem, h.srcComponent = mlen, data[4], data[5], data[6]
    h.compat_flags = data[3]
    return m


def signing_timestamp(unix_s: float) -> int:
    """MAVLink2 signing timestamp (10 us units since 2015-01-01) of a Unix time."""
    return max(0, int((unix_s - MAVLINK_SIGNING_EPOCH) * 100_000))


class _Mav(mavlink2.MAVLink):
    """``MAVLink`` with a signature check that verifies the HMAC before the timestamp."""

    _sig_failed = False

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        sig = self.signing
        ok = hashlib.sha256(sig.secret_key + bytes(msgbuf[:-6])).digest()[:6] == msgbuf[-6:]
        if ok:
            tlow, thigh = _STAMP.unpack(msgbuf[-12:-6])
            stamp = tlow + (thigh << 32)
            key = (msgbuf[-13], srcSystem, srcComponent)
            last = sig.stream_timestamps.get(key)
            if last is not None:
                ok = stamp > last
            else:
                ok = stamp + 6_000_000 >= sig.timestamp  # a new stream: at most 60 s old
            if ok:
                sig.stream_timestamps[key] = stamp
                if stamp > sig.timestamp:
                    sig.timestamp = stamp
        self._sig_failed = not ok
        return ok


class Codec:
    """Encoder + decoder of one link; see the module docstring."""

    __slots__ = ("mav", "stats", "_recent", "_clock", "_signing")

    def __init__(
        self,
        stats: LinkStats,
        system_id: int,
        component_id: int,
        signing: SigningConfig | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.stats = stats
        self.mav = mav = _Mav(None, srcSystem=system_id, srcComponent=component_id)
        mav.robust_parsing = True
        self._recent: dict[int, deque[int]] = {}
        self._clock = clock
        self._signing = signing
        if signing is not None:
            s = mav.signing
            s.secret_key = load_signing_key(signing.key_file)
            s.link_id = signing.link_id
            s.sign_outgoing = True
            s.timestamp = signing_timestamp(clock())
            allow = signing.allow_unsigned

            def _allow_unsigned(m: Any, _msgid: int) -> bool:
                if m._sig_failed:  # badly signed: refused even with allow_unsigned
                    m._sig_failed = False
                    return False
                return allow

            s.allow_unsigned_callback = _allow_unsigned

    @property
    def signing(self) -> SigningConfig | None:
        return self._signing

    # -- encoding --------------------------------------------------------------------

    def pack(self, msg: Any) -> bytes:
        """Serialise ``msg`` as our component, advancing the sequence number."""
        mav = self.mav
        sig = mav.signing
        if sig.sign_outgoing:
            now = signing_timestamp(self._clock())
            if now > sig.timestamp:
                sig.timestamp = now
        try:
            buf = msg.pack(mav)
        except (struct.error, TypeError, ValueError, AttributeError) as exc:
            name = getattr(msg, "msgname", type(msg).__name__)
            raise InputError(f"cannot pack {name}: {exc}") from exc
        mav.seq = (mav.seq + 1) & 0xFF
        return buf

    # -- decoding --------------------------------------------------------------------

    def reset(self) -> None:
        """Forget a partial packet (new datagram, new connection)."""
        mav = self.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = _EXPECTED0
        mav.have_prefix_error = False

    def end_of_stream(self) -> None:
        """A stream ended (EOF, disconnect): count a partial packet, reset."""
        if self.mav.buf_len() > 0:
            self.stats.truncated += 1
        self.reset()

    def feed_datagram(self, data: bytes, deliver: Callable[[Any], None]) -> int:
        """Parse one datagram from a clean state; returns the number of messages delivered.

        Fast path: a datagram holding exactly one well-framed packet (what ArduPilot, PX4
        and mavlink-router send) goes straight to ``MAVLink.decode``, skipping pymavlink's
        byte-stream framing (about half of its per-packet cost), or, for the high-rate
        messages on an unsigned link, to :func:`fast_decode` (half the rest); anything else
        takes the general path.
        """
        n = len(data)
        tried = False  # fast_decode already ran (and said: not for me)
        if (n >= 12 and data[0] == _V2 and not data[2] and n == data[1] + 12
                and self.mav.signing.secret_key is None):
            tried = True
            # the hot case (module docstring) in one piece: fast_decode, then _handle's
            # duplicate check and delivery; the parser state is neither read nor touched
            # (the reset below only matters after stream bytes left a partial packet)
            try:
                m = fast_decode(data)
            except Exception:  # noqa: BLE001 - never expected; the general path decides
                m = tried = None
            if m is not None:
                st = self.stats
                st.bytes_rx += n
                mav = self.mav
                if mav.buf or mav.have_prefix_error or mav.expected_length != _EXPECTED0:
                    self.reset()
                key = (data[5] << 8) | data[6]
                tag = (data[4] << 16) | m._crc
                recent = self._recent.get(key)
                if recent is None:
                    recent = self._recent[key] = deque(maxlen=DUPLICATE_WINDOW)
                elif tag in recent:
                    st.duplicates += 1
                    return 0
                recent.append(tag)
                deliver(m)
                return 1
        if n >= 8:
            b0 = data[0]
            if b0 == _V2 and n >= 12 and not data[2] & ~_SIGNED:
                plen = 12 + data[1] + (_SIG_LEN if data[2] & _SIGNED else 0)
            elif b0 == _V1:
                plen = 8 + data[1]
            else:
                plen = 0
            if plen == n:
                self.stats.bytes_rx += n
                mav = self.mav
                try:
                    m = (fast_decode(data) if not tried and mav.signing.secret_key is None
                         else None)
                    if m is None:
                        m = mav.decode(bytearray(data))
                except mavlink2.MAVError as exc:
                    m = _BAD(data, exc.message)
                except Exception:  # noqa: BLE001
                    m = _BAD(data, "undecodable")
                if type(m) is _BAD and m.reason != "Invalid signature":
                    self._bad(m, rewind=False)
                    self.reset()
                    return self._datagram(data[1:], deliver)  # packets behind the marker?
                delivered = self._handle(m, deliver, False)
                self.reset()
                return delivered
        self.stats.bytes_rx += n
        return self._datagram(data, deliver)

    def _datagram(self, data: bytes, deliver: Callable[[Any], None]) -> int:
        self.reset()
        n = self._parse(data, deliver, False) if data else 0
        if self.mav.buf_len() > 0:
            self.stats.truncated += 1
            self.reset()
        return n

    def feed(self, data: bytes, deliver: Callable[[Any], None]) -> int:
        """Parse stream bytes (a partial packet is kept for the next call).

        In a byte stream an unknown-msgid packet cannot be told from a stray start marker
        (no CRC extra to check), so its bytes after the marker are scanned again: no real
        packet is lost behind noise, at the price of extra ``malformed`` counts for a
        genuine unknown message.
        """
        self.stats.bytes_rx += len(data)
        return self._parse(data, deliver, True)

    def _parse(self, data: bytes, deliver: Callable[[Any], None], stream: bool) -> int:
        mav = self.mav
        n = 0
        try:
            m = mav.parse_char(data)
            while m is not None:
                n += self._handle(m, deliver, stream)
                m = mav.parse_char(b"")
        except Exception:  # noqa: BLE001 - garbage must never escape the parser
            self.stats.malformed += 1
            self.reset()
        return n

    def _handle(self, m: Any, deliver: Callable[[Any], None], stream: bool) -> int:
        """Count or deliver one parsed item; 1 when delivered."""
        cls = type(m)
        if cls is _BAD:
            self._bad(m)
            return 0
        st = self.stats
        if cls is _UNKNOWN:
            st.unknown_msgid += 1
            if stream:
                self._rewind(m.data)
            return 0
        hdr = m._header
        key = (hdr.srcSystem << 8) | hdr.srcComponent
        tag = (hdr.seq << 16) | m._crc
        recent = self._recent.get(key)
        if recent is None:
            recent = self._recent[key] = deque(maxlen=DUPLICATE_WINDOW)
        if tag in recent:
            st.duplicates += 1
            return 0
        recent.append(tag)
        if m._msgbuf[0] == _V1:
            st.mavlink1_rx += 1
        deliver(m)
        return 1

    def _bad(self, m: Any, rewind: bool = True) -> None:
        st = self.stats
        reason = m.reason
        data = m.data
        if reason == "Bad prefix":
            st.malformed += 1
            return
        if reason == "Invalid signature":
            # framing and CRC were good: a duplicate of a signed packet fails the replay
            # check, so look it up first; then signed (bad key / stale) vs unsigned.
            if data[0] == _V2 and len(data) >= 12:
                signed = bool(data[2] & _SIGNED)
                crc_at = len(data) - 2 - (_SIG_LEN if signed else 0)
                crc = data[crc_at] | (data[crc_at + 1] << 8)
                recent = self._recent.get((data[5] << 8) | data[6])
                if recent is not None and ((data[4] << 16) | crc) in recent:
                    st.duplicates += 1
                elif signed:
                    st.bad_signature += 1
                else:
                    st.unsigned_rejected += 1
            else:
                st.unsigned_rejected += 1  # MAVLink1 cannot be signed
            return
        if reason.startswith("invalid MAVLink CRC"):
            st.bad_crc += 1
        else:
            st.malformed += 1
        if rewind:
            self._rewind(data)

    def _rewind(self, data: bytes | bytearray) -> None:
        """Resynchronise one byte after the failed start marker."""
        mav = self.mav
        mav.buf = bytearray(data[1:]) + mav.buf[mav.buf_index:]
        mav.buf_index = 0
        mav.expected_length = _EXPECTED0
