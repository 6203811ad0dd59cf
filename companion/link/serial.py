"""Serial link (``/dev/ttyACM0``, ``/dev/ttyUSB0:921600``, ``serial:/dev/ttyS1:57600``).

The port is opened through pymavlink's ``mavutil.mavserial`` (pyserial underneath, an
optional extra: ``pip install 'dynest[serial]'``). A reader thread waits on the port with
``select`` and hands each chunk to the event loop with ``call_soon_threadsafe`` (the stream
parser runs on the loop); a writer thread drains a bounded queue, so ``send`` never blocks
and drops (``tx_dropped``) when the queue is full. A read error (device unplugged) is
counted; the reader then reopens the device every ``reopen_s`` (``reconnects``).
"""

from __future__ import annotations

import asyncio
import contextlib
import queue
import select
import threading
from typing import Any

from dynest.companion.errors import ConfigError
from dynest.companion.link.base import Link, log

__all__ = ["SerialLink", "DEFAULT_BAUD"]

DEFAULT_BAUD = 115200
_READ_MAX = 4096
_POLL_S = 0.2


def _require_pyserial() -> None:
    try:
        import serial  # noqa: F401
    except ImportError as exc:
        raise ConfigError(
            "serial links need pyserial, an optional dependency: pip install 'dynest[serial]'"
        ) from exc


class SerialLink(Link):
    """A serial port bridged to the event loop by a reader and a writer thread."""

    def __init__(
        self,
        name: str,
        device: str,
        baud: int = DEFAULT_BAUD,
        *,
        tx_queue: int = 512,
        reopen_s: float = 1.0,
        **kw: Any,
    ) -> None:
        super().__init__(name, **kw)
        if baud <= 0:
            raise ConfigError(f"link {name}: baud rate must be > 0, got {baud!r}")
        if tx_queue < 1 or not reopen_s > 0:
            raise ConfigError(f"link {name}: need tx_queue >= 1 and reopen_s > 0")
        self.device = device
        self.baud = int(baud)
        self.reopen_s = float(reopen_s)
        self._txq: queue.Queue[bytes | None] = queue.Queue(maxsize=tx_queue)
        self._stop = threading.Event()
        self._port: Any = None
        self._port_lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        self._loop: asyncio.AbstractEventLoop | None = None

    def _open_port(self) -> Any:
        from pymavlink import mavutil

        sysid = self.mav.srcSystem
        compid = self.mav.srcComponent
        return mavutil.mavserial(
            self.device, baud=self.baud, source_system=sysid, source_component=compid
        )

    async def _open(self) -> None:
        _require_pyserial()
        self._loop = asyncio.get_running_loop()
        try:
            self._port = await asyncio.to_thread(self._open_port)
        except Exception as exc:  # noqa: BLE001 - serial.SerialException, OSError
            raise ConfigError(f"link {self.name}: cannot open {self.device}: {exc}") from exc
        for target, tag in ((self._reader, "rx"), (self._writer, "tx")):
            t = threading.Thread(target=target, name=f"dynest-{tag}-{self.device}", daemon=True)
            t.start()
            self._threads.append(t)

    def _on_chunk(self, data: bytes) -> None:
        if not self._closed:
            self.codec.feed(data, self._deliver)

    def _on_lost(self) -> None:
        self.stats.read_errors += 1
        self.codec.end_of_stream()

    def _on_reopened(self) -> None:
        self.stats.reconnects += 1
        self.codec.reset()

    def _reader(self) -> None:
        loop = self._loop
        assert loop is not None
        stop = self._stop
        while not stop.is_set():
            port = self._port
            try:
                if port is None:
                    raise OSError("port closed")
                fd = port.port.fileno()
                ready, _, _ = select.select([fd], [], [], _POLL_S)
                if not ready:
                    continue
                data = port.port.read(_READ_MAX)
                if not data:
                    raise OSError("device reports readiness to read but returned no data")
            except Exception as exc:  # noqa: BLE001 - unplugged, closed, I/O error
                if stop.is_set():
                    return
                log.warning("serial %s: read failed: %s; reopening", self.device, exc)
                with contextlib.suppress(RuntimeError):
                    loop.call_soon_threadsafe(self._on_lost)
                if not self._reopen():
                    return
                with contextlib.suppress(RuntimeError):
                    loop.call_soon_threadsafe(self._on_reopened)
                continue
            try:
                loop.call_soon_threadsafe(self._on_chunk, data)
            except RuntimeError:  # loop closed
                return

    def _reopen(self) -> bool:
        with self._port_lock:
            old, self._port = self._port, None
        if old is not None:
            with contextlib.suppress(Exception):
                old.close()
        while not self._stop.wait(self.reopen_s):
            try:
                port = self._open_port()
            except Exception:  # noqa: BLE001
                continue
            with self._port_lock:
                if self._stop.is_set():
                    port.close()
                    return False
                self._port = port
            return True
        return False

    def _writer(self) -> None:
        q = self._txq
        while True:
            data = q.get()
            if data is None:
                return
            port = self._port
            if port is None:
                continue
            try:
                port.port.write(data)
            except Exception as exc:  # noqa: BLE001
                log.debug("serial %s: write failed: %s", self.device, exc)

    def _write(self, data: bytes) -> bool:
        if self._port is None:
            return False
        try:
            self._txq.put_nowait(bytes(data))
        except queue.Full:
            return False
        return True

    async def _close(self) -> None:
        self._stop.set()
        await asyncio.to_thread(self._txq.put, None)  # after what is queued: flushed
        for t in self._threads:
            await asyncio.to_thread(t.join, 5.0)
        with self._port_lock:
            port, self._port = self._port, None
        if port is not None:
            with contextlib.suppress(Exception):
                port.port.flush()
            with contextlib.suppress(Exception):
                port.close()
