"""pymavlink as a codec only: encode per component, decode one UDP datagram at a time.

No pymavlink connection objects, no blocking reads, no file handles: an :class:`Encoder`
turns a message object into bytes (advancing that component's sequence number) and a
:class:`Decoder` turns one datagram into the messages it holds plus a count of what was
wrong with it. The ArduPilot dialect (``ardupilotmega``, a superset of ``common``) is
imported directly from ``pymavlink.dialects.v20``, so MAVLink2 framing is used without
the ``MAVLINK20`` environment variable.

MAVLink1 packets (0xFE) are decoded by the same parser into the same message classes and
counted in :attr:`DecodeResult.mavlink1`; the vehicle accepts them like ArduPilot does
(:mod:`dynest.tools.sim.link.commands`).

Datagram semantics: every datagram is parsed from a clean state (a truncated packet at the
end of one datagram never swallows the start of the next), which is how UDP MAVLink peers
(ArduPilot, PX4, mavlink-router) frame their traffic.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

__all__ = ["mavlink2", "Encoder", "Decoder", "DecodeResult"]

PROTOCOL_MARKER_V1 = 0xFE
PROTOCOL_MARKER_V2 = 0xFD


class Encoder:
    """Packs messages as one MAVLink2 component (own source ids and sequence counter)."""

    __slots__ = ("mav", "packets", "bytes")

    def __init__(self, system_id: int, component_id: int) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.packets = 0
        self.bytes = 0

    @property
    def system_id(self) -> int:
        return self.mav.srcSystem

    @property
    def component_id(self) -> int:
        return self.mav.srcComponent

    def pack(self, msg: Any) -> bytes:
        """Serialise ``msg`` (a pymavlink message object) and advance the sequence number."""
        mav = self.mav
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) & 0xFF
        self.packets += 1
        self.bytes += len(buf)
        return buf


@dataclass(slots=True)
class DecodeResult:
    """What one datagram held."""

    messages: list[Any] = field(default_factory=list)
    bad: int = 0  # CRC errors, bad prefixes, bad lengths, undecodable payloads
    truncated: int = 0  # bytes of an incomplete packet left at the end of the datagram
    unknown: int = 0  # well-framed packets of a message id the dialect does not know
    mavlink1: int = 0  # valid MAVLink1 packets among ``messages``


class Decoder:
    """Decodes datagrams; never raises on malformed input."""

    __slots__ = ("mav",)

    def __init__(self) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=0, srcComponent=0)
        self.mav.robust_parsing = True

    def _reset(self) -> None:
        mav = self.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False

    def decode(self, data: bytes) -> DecodeResult:
        res = DecodeResult()
        self._reset()
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - garbage must never crash the vehicle
            res.bad += 1
            msgs = []
        for m in msgs:
            if isinstance(m, mavlink2.MAVLink_bad_data):
                res.bad += 1
            elif isinstance(m, mavlink2.MAVLink_unknown):
                res.unknown += 1
            else:
                try:
                    if m._msgbuf[0] == PROTOCOL_MARKER_V1:
                        res.mavlink1 += 1
                except (AttributeError, IndexError, TypeError):
                    pass
                res.messages.append(m)
        if self.mav.buf_len() > 0:
            res.truncated += 1
        self._reset()
        return res
