"""The Link interface, its counters and the signing configuration.

A :class:`Link` is one MAVLink2 channel to a flight controller (or a recording of one).
Decoded messages are handed synchronously to one callback (no queue per message); raw
packets in both directions go to the ``taps`` (the recorder). Nothing here blocks the
event loop and nothing raises on bad input: everything odd is counted in :class:`LinkStats`.
"""

from __future__ import annotations

import abc
import asyncio
import hashlib
import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from dynest.companion.errors import ConfigError

__all__ = [
    "Link",
    "LinkStats",
    "SigningConfig",
    "load_signing_key",
    "heartbeat_message",
    "mavlink2",
    "DEFAULT_COMPONENT_ID",
]

log = logging.getLogger(__name__)

DEFAULT_COMPONENT_ID = mavlink2.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY  # 197

MessageCallback = Callable[[Any], None]
Tap = Callable[[bytes, bool], None]


@dataclass(slots=True)
class LinkStats:
    """Counters of one link; nothing odd raises, everything odd is counted here."""

    packets_rx: int = 0  # good messages passed to on_message
    bytes_rx: int = 0  # every byte read from the transport, garbage included
    datagrams_rx: int = 0  # UDP datagrams / memory deliveries / tlog records read
    packets_tx: int = 0
    bytes_tx: int = 0
    tx_dropped: int = 0  # not written: buffer full, no peer yet, closed, tlog link
    bad_crc: int = 0
    malformed: int = 0  # bad prefix runs, bad length / flags, undecodable payload
    unknown_msgid: int = 0  # well framed, id not in the ardupilotmega dialect
    mavlink1_rx: int = 0  # accepted (when signing is off) and counted
    unsigned_rejected: int = 0
    bad_signature: int = 0  # wrong key, replayed or stale timestamp
    duplicates: int = 0  # same sender, (seq, crc) among its last few packets
    truncated: int = 0  # incomplete packet at a datagram / stream / file end
    reconnects: int = 0
    read_errors: int = 0
    callback_errors: int = 0  # on_message raised (logged once)
    tap_errors: int = 0  # a tap raised (logged once)

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


@dataclass(frozen=True, slots=True)
class SigningConfig:
    """MAVLink2 signing: a 32-byte secret key in ``key_file``.

    The file holds 32 raw bytes, or 64 hex characters (surrounding whitespace ignored),
    or one line ``passphrase:TEXT`` meaning SHA-256(TEXT), which is how MAVProxy's
    ``signing setup TEXT`` derives its key. ``link_id`` goes into every signature;
    ``allow_unsigned`` accepts unsigned input (badly signed input is refused regardless).
    """

    key_file: str
    link_id: int = 0
    allow_unsigned: bool = False

    def __post_init__(self) -> None:
        if not 0 <= self.link_id <= 255:
            raise ConfigError(f"signing.link_id must be 0..255, got {self.link_id!r}")


def load_signing_key(path: str | Path) -> bytes:
    """Read a signing key file (see :class:`SigningConfig`); ConfigError naming the file."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"signing key file {p}: cannot read: {exc.strerror or exc}") from exc
    if len(raw) == 32:
        return raw
    text = raw.decode("ascii", errors="replace").strip()
    if text.startswith("passphrase:"):
        phrase = text[len("passphrase:"):]
        if not phrase:
            raise ConfigError(f"signing key file {p}: empty passphrase")
        return hashlib.sha256(phrase.encode("utf-8")).digest()
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    raise ConfigError(
        f"signing key file {p}: expected 32 raw bytes, 64 hex characters or "
        f"'passphrase:TEXT', got {len(raw)} bytes"
    )


def heartbeat_message(
    system_status: int = mavlink2.MAV_STATE_ACTIVE,
) -> Any:
    """Our own HEARTBEAT: MAV_TYPE_ONBOARD_CONTROLLER, no autopilot. Send it at 1 Hz."""
    return mavlink2.MAVLink_heartbeat_message(
        mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
        mavlink2.MAV_AUTOPILOT_INVALID,
        0,
        0,
        system_status,
        3,
    )


class Link(abc.ABC):
    """One MAVLink2 channel. Subclasses implement :meth:`_open`, :meth:`_write`, :meth:`_close`.

    ``start(on_message)`` opens it; every good decoded message is passed to
    ``on_message(msg)`` synchronously from the event loop (a pymavlink ardupilotmega
    message; ``msg.get_msgbuf()`` is its raw packet). ``send``/``send_packet`` never block
    and return False (counted in ``stats.tx_dropped``) when the packet cannot be written.
    """

    def __init__(
        self,
        name: str,
        *,
        system_id: int,
        component_id: int = DEFAULT_COMPONENT_ID,
        signing: SigningConfig | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        from dynest.companion.link.codec import Codec

        if not 1 <= system_id <= 255:
            raise ConfigError(f"link {name}: system_id must be 1..255, got {system_id!r}")
        if not 0 <= component_id <= 255:
            raise ConfigError(f"link {name}: component_id must be 0..255, got {component_id!r}")
        self.name = name
        self.stats = LinkStats()
        self.taps: list[Tap] = []
        self.done = asyncio.Event()
        self.codec = Codec(self.stats, system_id, component_id, signing, clock)
        self._on_message: MessageCallback | None = None
        self._started = False
        self._closed = False
        self._warned: set[str] = set()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name!r}>"

    @property
    def mav(self) -> Any:
        """The pymavlink ``MAVLink`` object used as codec (``link.mav.heartbeat_encode(...)``)."""
        return self.codec.mav

    @property
    def closed(self) -> bool:
        return self._closed

    async def start(self, on_message: MessageCallback) -> None:
        """Open the link; from now on every good message goes to ``on_message(msg)``."""
        if self._started:
            raise RuntimeError(f"link {self.name} already started")
        if self._closed:
            raise RuntimeError(f"link {self.name} is closed")
        self._started = True
        self._on_message = on_message
        await self._open()

    def send(self, msg: Any) -> bool:
        """Pack ``msg`` as our system/component (MAVLink2, signed if configured) and write it."""
        return self.send_packet(self.codec.pack(msg))

    def send_packet(self, data: bytes) -> bool:
        """Write one raw packet as it is; False and ``tx_dropped`` when it cannot be written."""
        st = self.stats
        if self._closed or not self._started or not self._write(data):
            st.tx_dropped += 1
            return False
        st.packets_tx += 1
        st.bytes_tx += len(data)
        if self.taps:
            self._run_taps(data, True)
        return True

    async def close(self) -> None:
        """Stop the link for good (idempotent); flushes what it can, then sets ``done``."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._started:
                await self._close()
        finally:
            self.done.set()

    async def __aenter__(self) -> Link:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # -- for subclasses --------------------------------------------------------------

    @abc.abstractmethod
    async def _open(self) -> None: ...

    @abc.abstractmethod
    def _write(self, data: bytes) -> bool: ...

    @abc.abstractmethod
    async def _close(self) -> None: ...

    def _deliver(self, msg: Any) -> None:
        """Called by the codec for every good message."""
        self.stats.packets_rx += 1
        if self.taps:
            self._run_taps(msg._msgbuf, False)
        try:
            self._on_message(msg)  # type: ignore[misc]
        except Exception:  # noqa: BLE001 - a handler bug must not kill the link
            self.stats.callback_errors += 1
            self._warn_once("callback", "on_message raised (counted in callback_errors)", True)

    def _run_taps(self, data: bytes, outgoing: bool) -> None:
        for tap in self.taps:
            try:
                tap(data, outgoing)
            except Exception:  # noqa: BLE001
                self.stats.tap_errors += 1
                self._warn_once("tap", "a link tap raised (counted in tap_errors)", True)

    def _warn_once(self, key: str, text: str, exc_info: bool = False) -> None:
        if key in self._warned:
            return
        self._warned.add(key)
        log.warning("link %s: %s (logged once)", self.name, text, exc_info=exc_info)

