"""A tlog recorder: every packet of a link, as MAVProxy / ``mavlogdump.py`` read them.

A record is an 8-byte big-endian timestamp (microseconds since the Unix epoch, from
``clock()``) followed by the raw packet. ``record(raw, outgoing)`` has the signature of a
link tap (``link.taps.append(recorder.record)``) and costs the caller a buffer append under
a lock: a writer thread does the file work (open, write, rotate, prune, fsync), so a slow SD
card never stalls the event loop. Buffers are handed over when ``flush_interval_s`` of
``clock()`` time has passed or ``buffer_bytes`` are pending; the thread also writes what
is pending every ``flush_interval_s`` of real time, so a quiet link is on disk too.

Only whole records are ever written, and a failed write is cut back to the last whole
record, so a file never ends in half a record; a crash loses at most the pending buffer.
Files rotate by size to ``PREFIX-YYYYmmdd-HHMMSS-NNN.tlog`` (UTC of the first record); the
oldest beyond ``max_files`` (of this prefix in the directory) are deleted. A write error
(disk full, permissions) is counted in ``errors``, logged once, and stops the recording;
nothing raises into the caller. ``close()`` writes what is pending and fsyncs.
"""

from __future__ import annotations

import contextlib
import logging
import os
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path

from dynest.companion.errors import ConfigError

__all__ = ["TlogRecorder"]

log = logging.getLogger(__name__)

_STAMP = struct.Struct(">Q")
MiB = 1 << 20


class TlogRecorder:
    """Records raw MAVLink packets into rotating tlog files; see the module docstring."""

    def __init__(
        self,
        directory: str | Path,
        *,
        prefix: str = "dynest",
        max_bytes: int = 64 * MiB,
        max_files: int = 20,
        clock: Callable[[], float] = time.time,
        flush_interval_s: float = 0.5,
        buffer_bytes: int = 256 * 1024,
        max_pending_bytes: int = 16 * MiB,
    ) -> None:
        if max_bytes < 4096:
            raise ConfigError(f"recorder: max_bytes must be >= 4096, got {max_bytes!r}")
        if max_files < 1:
            raise ConfigError(f"recorder: max_files must be >= 1, got {max_files!r}")
        if not flush_interval_s > 0:
            raise ConfigError(f"recorder: flush_interval_s must be > 0, got {flush_interval_s!r}")
        if not prefix or "/" in prefix:
            raise ConfigError(f"recorder: bad file prefix {prefix!r}")
        self.directory = Path(directory)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"recorder: cannot create {self.directory}: {exc.strerror}") from exc
        self.prefix = prefix
        self.max_bytes = int(max_bytes)
        self.max_files = int(max_files)
        self.flush_interval_s = float(flush_interval_s)
        self.buffer_bytes = int(buffer_bytes)
        self.max_pending_bytes = int(max_pending_bytes)
        self._clock = clock
        # producer side (under _lock)
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._idle = threading.Condition(self._lock)
        self._segments: list[tuple[Path, bytearray]] = []
        self._pending = 0
        self._path: Path | None = None
        self._file_bytes = 0
        self._seq = 0
        self._last_handoff = clock()
        self._busy = False
        self._closing = False
        self._stopped = False
        # counters
        self.records = 0  # records accepted
        self.dropped = 0  # records refused (stopped, closed, writer too far behind)
        self.errors = 0  # write / open errors (the first one stops the recording)
        self.bytes_written = 0  # bytes on disk (whole records), all files
        self.files_opened = 0
        self._thread = threading.Thread(target=self._run, name="dynest-tlog", daemon=True)
        self._thread.start()

    # -- producer side ---------------------------------------------------------------

    @property
    def current_path(self) -> Path | None:
        """The file records go to now (None before the first record)."""
        return self._path

    @property
    def files(self) -> list[Path]:
        """This prefix's tlogs in the directory, oldest first."""
        return sorted(self.directory.glob(f"{self.prefix}-*.tlog"))

    @property
    def stopped(self) -> bool:
        """True after close() or after a write error."""
        return self._stopped

    def record(self, raw: bytes, outgoing: bool = False) -> None:
        """Append one packet (a link tap); never raises."""
        if self._stopped:
            self.dropped += 1
            return
        try:
            now = self._clock()
            rec = _STAMP.pack(int(now * 1e6)) + raw
            n = len(rec)
            with self._lock:
                if self._pending + n > self.max_pending_bytes:
                    self.dropped += 1
                    return
                if self._path is None or self._file_bytes + n > self.max_bytes:
                    self._new_file(now)
                segs = self._segments
                if segs and segs[-1][0] is self._path:
                    segs[-1][1].extend(rec)
                else:
                    segs.append((self._path, bytearray(rec)))  # type: ignore[arg-type]
                self._file_bytes += n
                self._pending += n
                self.records += 1
                if (
                    self._pending >= self.buffer_bytes
                    or now - self._last_handoff >= self.flush_interval_s
                ):
                    self._last_handoff = now
                    self._wake.notify()
        except Exception as exc:  # noqa: BLE001 - the hot path never sees recorder trouble
            self._fail(f"cannot record: {exc!r}")

    def _new_file(self, now: float) -> None:
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(now))
        while True:
            path = self.directory / f"{self.prefix}-{stamp}-{self._seq:03d}.tlog"
            self._seq += 1
            if not path.exists():
                break
        self._path = path
        self._file_bytes = 0

    def flush(self, timeout: float | None = 30.0) -> bool:
        """Block until everything recorded so far is written; False on timeout."""
        with self._lock:
            self._wake.notify()
            return self._idle.wait_for(
                lambda: (not self._segments and not self._busy) or not self._thread.is_alive(),
                timeout,
            )

    def close(self, timeout: float | None = 30.0) -> None:
        """Write what is pending, fsync, close; idempotent."""
        with self._lock:
            self._closing = True
            self._wake.notify()
        self._thread.join(timeout)
        self._stopped = True

    def __enter__(self) -> TlogRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _fail(self, text: str) -> None:
        self.errors += 1
        if not self._stopped:
            self._stopped = True
            log.error("tlog recorder: %s; recording stopped (logged once)", text)

    # -- writer thread -----------------------------------------------------------------

    def _run(self) -> None:
        fd: int | None = None
        fd_path: Path | None = None
        size = 0
        try:
            while True:
                with self._lock:
                    if not self._segments and not self._closing:
                        self._wake.wait(self.flush_interval_s)
                    segs, self._segments = self._segments, []
                    self._pending = 0
                    closing = self._closing
                    self._busy = bool(segs)
                for path, data in segs:
                    if self.errors:
                        break
                    if path != fd_path:
                        if fd is not None:
                            self._close_fd(fd, fd_path)
                            fd = None
                        fd_path = path
                        fd = self._open(path)
                        size = 0
                        if fd is None:
                            break
                        self._prune(path)
                    if fd is None or not self._write(fd, path, data, size):
                        break
                    size += len(data)
                with self._lock:
                    self._busy = False
                    self._idle.notify_all()
                if closing:
                    with self._lock:
                        if not self._segments:
                            return
        finally:
            if fd is not None:
                self._close_fd(fd, fd_path)
            with self._lock:
                self._busy = False
                self._segments = []
                self._idle.notify_all()

    def _open(self, path: Path) -> int | None:
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            self._fail(f"cannot open {path}: {exc.strerror or exc}")
            return None
        self.files_opened += 1
        log.info("tlog recorder: writing %s", path)
        return fd

    def _write(self, fd: int, path: Path, data: bytearray, size: int) -> bool:
        view = memoryview(data)
        try:
            while view:
                n = os.write(fd, view)
                view = view[n:]
        except OSError as exc:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, size)  # never leave half a record behind
            self._fail(f"write to {path} failed: {exc.strerror or exc}")
            return False
        self.bytes_written += len(data)
        return True

    def _close_fd(self, fd: int, path: Path | None) -> None:
        try:
            os.fsync(fd)
        except OSError as exc:
            if exc.errno not in (22,):  # EINVAL: not a regular file (tests, /dev/null)
                log.warning("tlog recorder: fsync %s failed: %s", path, exc)
        finally:
            os.close(fd)

    def _prune(self, current: Path) -> None:
        files = [p for p in self.files if p != current]
        excess = len(files) + 1 - self.max_files
        for p in files[:max(0, excess)]:
            try:
                p.unlink()
                log.info("tlog recorder: deleted old %s", p)
            except OSError as exc:
                log.warning("tlog recorder: cannot delete %s: %s", p, exc)
