"""Replay of a tlog (``tlog:PATH`` or ``PATH.tlog``): records of 8-byte big-endian
microseconds since the epoch + one raw MAVLink packet, as MAVProxy and the recorder write.

``paced=True`` follows the record stamps (divided by ``speed``; a stamp that goes backwards
re-anchors the schedule), ``paced=False`` runs as fast as the consumer allows, yielding to
the event loop every ``batch`` records. Corrupt or truncated records are counted and skipped
by resynchronising on the next record that decodes with a good CRC; nothing raises. ``done``
is set at end of file. Each delivered message carries ``msg._timestamp`` (Unix seconds of
its record), as pymavlink's own tlog reader sets it. ``send`` is a counted no-op.
"""

from __future__ import annotations

import asyncio
import contextlib
import struct
from pathlib import Path
from collections.abc import Iterator
from typing import Any

from dynest.companion.errors import ConfigError
from dynest.companion.link.base import Link, log
from dynest.companion.link.codec import _V1, _V2, _SIGNED, _SIG_LEN

__all__ = ["TlogLink", "TlogScanner", "packet_length", "NEED_MORE", "END"]

_STAMP = struct.Struct(">Q")
_CHUNK = 1 << 16
_MIN_PACKET = 8  # MAVLink1 with an empty payload


def packet_length(buf: bytes | bytearray | memoryview, i: int) -> int:
    """Length of the packet starting at ``buf[i]`` from its header, 0 if not a start marker,
    -1 if the header is incomplete."""
    n = len(buf) - i
    if n < 1:
        return -1
    magic = buf[i]
    if magic == _V2:
        if n < 3:
            return -1
        return 12 + buf[i + 1] + (_SIG_LEN if buf[i + 2] & _SIGNED else 0)
    if magic == _V1:
        if n < 2:
            return -1
        return 8 + buf[i + 1]
    return 0


NEED_MORE, END = -1, -2


class TlogScanner:
    """The record framing of a tlog, fed chunk by chunk (no I/O: the async link and the
    replay tool's reader share it).

    :meth:`peek` skips corrupt bytes (counted once per corrupt stretch in ``stats.malformed``)
    and returns the next record's stamp (µs since the epoch), :data:`NEED_MORE` or, at
    end of file, :data:`END` (a record cut short there counted in ``stats.truncated``);
    :meth:`consume` decodes that record through the codec (its counters say what it was)
    and moves past it, resynchronising when it did not decode.
    """

    __slots__ = ("codec", "stats", "buf", "pos", "_n", "_resyncing", "records")

    def __init__(self, codec: Any, stats: Any) -> None:
        self.codec = codec
        self.stats = stats
        self.buf = b""
        self.pos = 0
        self._n = 0
        self._resyncing = False
        self.records = 0

    def want(self) -> bool:
        """Fewer bytes buffered than a whole record needs at most."""
        return len(self.buf) - self.pos < 8 + 280

    def stamps(self, f: Any, chunk: int = 1 << 20) -> Iterator[int]:
        """The stamp (µs) of each record of the binary file ``f`` as it reaches the front
        (read ``chunk`` bytes at a time), until the end of the file; the caller
        :meth:`consume` s it before asking for the next (the synchronous readers' loop; the
        async link reads through its executor instead)."""
        eof = False
        want, peek, feed = self.want, self.peek, self.feed
        while True:
            if not eof and want():
                data = f.read(chunk)
                if data:
                    feed(data)
                else:
                    eof = True
            stamp = peek(eof)
            if stamp < 0:
                if stamp == END:
                    return
                continue  # NEED_MORE
            yield stamp

    def feed(self, chunk: bytes) -> None:
        # immutable bytes: a record's packet is then one slice (one copy), not a bytearray
        # slice copied again into bytes
        self.buf = self.buf[self.pos:] + chunk
        self.pos = 0

    def peek(self, eof: bool) -> int:
        # hot path: a whole well-framed record at pos (the header bytes as packet_length
        # reads them); everything else (short, corrupt, resynchronising) below
        buf = self.buf
        pos = self.pos
        j = pos + 8
        if not self._resyncing and len(buf) > j + 2:
            magic = buf[j]
            if magic == _V2:
                n = 12 + buf[j + 1] + (_SIG_LEN if buf[j + 2] & _SIGNED else 0)
            elif magic == _V1:
                n = 8 + buf[j + 1]
            else:
                n = 0
            if n and len(buf) >= j + n:
                self._n = n
                return _STAMP.unpack_from(buf, pos)[0]
        return self._peek(eof)

    def _peek(self, eof: bool) -> int:
        buf = self.buf
        while True:
            pos = self.pos
            avail = len(buf) - pos
            if avail == 0:
                return END if eof else NEED_MORE
            n = packet_length(buf, pos + 8) if avail >= 9 else -1
            if n == -1 or (n > 0 and avail < 8 + n):
                if eof:
                    self.stats.truncated += 1
                    self.pos = len(buf)
                    return END
                return NEED_MORE
            if n == 0 or (self._resyncing and self._record_ok(pos) <= 0):
                # corrupt: find the next offset holding a record that decodes
                if not self._resyncing:
                    self.stats.malformed += 1
                    self._resyncing = True
                self.pos = pos + 1
                continue
            self._resyncing = False
            self._n = n
            return _STAMP.unpack_from(buf, pos)[0]

    def consume(self, deliver: Any) -> None:
        """Decode the record :meth:`peek` found into ``deliver`` (messages that decode)."""
        st = self.stats
        buf, pos, n = self.buf, self.pos, self._n
        st.datagrams_rx += 1
        self.records += 1
        before = st.unknown_msgid + st.duplicates
        got = self.codec.feed_datagram(buf[pos + 8:pos + 8 + n], deliver)
        if not got and st.unknown_msgid + st.duplicates == before:
            # a bad packet: its length byte may be wrong too, so resynchronise unless
            # a good record follows at the framed boundary
            if self._record_ok(pos + 8 + n) == 0:
                self._resyncing = True
                self.pos = pos + 1
                return
        self.pos = pos + 8 + n

    def _record_ok(self, i: int) -> int:
        """Length of a good record at ``buf[i]`` (decodes, good CRC), else 0; -1 if incomplete."""
        buf = self.buf
        n = packet_length(buf, i + 8)
        if n <= 0:
            return n
        if len(buf) < i + 8 + n:
            return -1
        probe = self.codec.mav
        probe.buf = bytearray(buf[i + 8:i + 8 + n])
        probe.buf_index = 0
        probe.expected_length = 8
        try:
            m = probe.parse_char(b"")
        except Exception:  # noqa: BLE001
            m = None
        self.codec.reset()
        if m is None or type(m).__name__ == "MAVLink_bad_data":
            return 0
        return 8 + n


class TlogLink(Link):
    """Reads a recorded tlog into ``on_message``; see the module docstring."""

    def __init__(
        self,
        name: str,
        path: str | Path,
        *,
        paced: bool = False,
        speed: float = 1.0,
        batch: int = 256,
        **kw: Any,
    ) -> None:
        super().__init__(name, **kw)
        if not speed > 0:
            raise ConfigError(f"link {name}: speed must be > 0, got {speed!r}")
        if batch < 1:
            raise ConfigError(f"link {name}: batch must be >= 1, got {batch!r}")
        self.path = Path(path)
        self.paced = bool(paced)
        self.speed = float(speed)
        self.batch = int(batch)
        self._task: asyncio.Task[None] | None = None
        self._file: Any = None
        self._stamp: int = 0
        self.records_read = 0

    async def _open(self) -> None:
        try:
            self._file = await asyncio.to_thread(open, self.path, "rb")
        except OSError as exc:
            raise ConfigError(f"link {self.name}: cannot open {self.path}: {exc.strerror}") from exc
        self._task = asyncio.create_task(self._run(), name=f"dynest-link-{self.name}")

    def _write(self, data: bytes) -> bool:
        return False

    async def _close(self) -> None:
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._close_file()

    def _close_file(self) -> None:
        f, self._file = self._file, None
        if f is not None:
            f.close()

    async def _run(self) -> None:
        try:
            await self._replay()
        except asyncio.CancelledError:
            raise
        except Exception:  # noqa: BLE001 - a replay failure ends the link, logged
            self.stats.read_errors += 1
            log.exception("link %s: replay failed", self.name)
        finally:
            self._close_file()
            self.done.set()

    def _deliver_stamped(self, msg: Any) -> None:
        msg._timestamp = self._stamp * 1e-6
        self._deliver(msg)

    async def _replay(self) -> None:
        loop = asyncio.get_running_loop()
        f = self._file
        sc = TlogScanner(self.codec, self.stats)
        deliver = self._deliver_stamped
        eof = False
        t0_stamp: int | None = None
        t0_wall = 0.0
        last_stamp = 0
        since_yield = 0
        while True:
            if not eof and sc.want():
                chunk = await loop.run_in_executor(None, f.read, _CHUNK)
                if chunk:
                    sc.feed(chunk)
                else:
                    eof = True
            stamp = sc.peek(eof)
            if stamp == END:
                break
            if stamp == NEED_MORE:
                continue
            if self.paced:
                if t0_stamp is None or stamp < last_stamp:
                    t0_stamp, t0_wall = stamp, loop.time()
                due = t0_wall + (stamp - t0_stamp) * 1e-6 / self.speed
                delay = due - loop.time()
                if delay > 0:
                    await asyncio.sleep(delay)
                    since_yield = 0
            last_stamp = stamp
            self._stamp = stamp
            sc.consume(deliver)
            self.records_read = sc.records
            since_yield += 1
            if since_yield >= self.batch:
                since_yield = 0
                await asyncio.sleep(0)
