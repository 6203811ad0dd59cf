"""The restore journal: autopilot parameters an identification changed, until they are back.

During a test the service changes a few autopilot parameters (ArduPilot: ``GUID_TIMEOUT``
shortened, ``GUID_OPTIONS`` bit 3 set). If the service crashes, or the link drops, before
it has put them back, the vehicle keeps flying with them. The journal is the service's
durable memory of what to put back::

    j = ParamJournal(state_dir / "param-journal.jsonl")
    for e in j.pending():                      # at start, e.g. after a crash: restore these
        send PARAM_SET(e.system_id, e.name, e.value, e.param_type)
    e = j.record(1, "GUID_TIMEOUT", 3.0, MAV_PARAM_TYPE_REAL32)   # fsynced; only then
    send PARAM_SET(..., "GUID_TIMEOUT", 0.4, ...)                  # change it
    ...
    on PARAM_VALUE(GUID_TIMEOUT) with e.matches(value): j.restored("GUID_TIMEOUT")

Rules:

- :meth:`ParamJournal.record` returns only once the entry is on disk (write, fsync of the
  file, and of the directory when the file was created). If that fails it raises
  :class:`JournalError`: the caller must then *not* change the parameter.
- The first original wins: recording a parameter that is already pending keeps the pending
  entry (after a crash the autopilot holds the *test* value; recording it again as
  "original" would lose the real one) and returns it.
- :meth:`ParamJournal.restored` is called when the autopilot confirmed the original value
  (PARAM_VALUE); once nothing is pending the file is emptied.
- Reading never raises: a truncated last line (a crash mid-write), a corrupt line (bad JSON,
  a checksum mismatch) or an unreadable file is reported in :attr:`ParamJournal.errors` and
  logged; every line that reads is kept. The damaged file is copied to ``<name>.corrupt``
  and the journal rewritten with what was readable, so later appends start on a clean line.
  A lost ``restored`` line only repeats a restore (harmless); a ``set`` line is fsynced
  before the parameter is changed, so only the disk itself can lose one.

File format: JSON lines, append-only, each with a CRC-32 of its other fields::

    {"op":"set","seq":1,"system_id":1,"name":"GUID_TIMEOUT","value":3.0,"param_type":9,"crc":...}
    {"op":"restored","seq":1,"crc":...}

One service writes a journal; it is not shared between processes.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import struct
import zlib
from pathlib import Path
from typing import Any, NamedTuple

from dynest.companion.errors import DynestError

__all__ = ["JournalEntry", "JournalError", "ParamJournal"]

log = logging.getLogger("dynest.journal")

_NAME_MAX = 16  # MAVLink param_id
_TYPE_RANGE = range(1, 11)  # MAV_PARAM_TYPE_UINT8 (1) .. MAV_PARAM_TYPE_REAL64 (10)


class JournalError(DynestError):
    """The journal could not be written: the parameter must not be changed."""


class JournalEntry(NamedTuple):
    """An autopilot parameter to restore: ``value`` as PARAM_SET sends it (``param_value``,
    the profile's encoding) with its MAV_PARAM_TYPE. Unpacks as ``(system_id, name, value,
    param_type)``, the shape of ``identify_session.MemoryJournal.pending()``."""

    system_id: int
    name: str
    value: float
    param_type: int

    def matches(self, param_value: float) -> bool:
        """Whether a PARAM_VALUE's ``param_value`` (a float32 on the wire) is this value."""
        try:
            f32 = struct.unpack("<f", struct.pack("<f", self.value))[0]
        except OverflowError:
            return param_value == self.value
        return param_value == f32 or param_value == self.value


def _check(system_id: Any, name: Any, value: Any, param_type: Any) -> None:
    if isinstance(system_id, bool) or not isinstance(system_id, int) or not 1 <= system_id <= 255:
        raise ValueError(f"system_id must be an integer in 1..255, got {system_id!r}")
    if (not isinstance(name, str) or not 1 <= len(name) <= _NAME_MAX or not name.isascii()
            or not name.isprintable()):
        raise ValueError(f"name must be 1..{_NAME_MAX} printable ASCII characters, got {name!r}")
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"value must be a finite number, got {value!r}")
    if isinstance(param_type, bool) or not isinstance(param_type, int) or (
            param_type not in _TYPE_RANGE):
        raise ValueError(f"param_type must be a MAV_PARAM_TYPE (1..10), got {param_type!r}")


def _crc(fields: dict[str, Any]) -> int:
    return zlib.crc32(json.dumps(fields, sort_keys=True, separators=(",", ":")).encode())


def _line(fields: dict[str, Any]) -> bytes:
    return (json.dumps({**fields, "crc": _crc(fields)}, separators=(",", ":")) + "\n").encode()


def _fsync_dir(directory: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


class ParamJournal:
    """See the module docstring. ``path``'s directory must exist."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.errors: list[str] = []
        self._pending: dict[int, JournalEntry] = {}  # seq -> entry, in record order
        self._seq = 0
        self._load()

    # -- reading -----------------------------------------------------------------------
    def _load(self) -> None:
        try:
            data = self.path.read_bytes()
        except FileNotFoundError:
            return
        except OSError as exc:
            self._error(f"cannot read the restore journal {self.path}: {exc.strerror or exc}; "
                        "parameters changed by an earlier test may need restoring by hand")
            return
        lines = data.split(b"\n")
        for n, raw in enumerate(lines, 1):
            if not raw.strip():
                continue
            problem = self._apply(raw)
            if problem is not None:
                last = n == len(lines)  # no newline after it: the write was cut short
                self._error(f"restore journal {self.path}, line {n}: "
                            f"{'truncated' if last else problem}; skipped")
        if self.errors or (data and not data.endswith(b"\n")):
            self._salvage(data)

    def _apply(self, raw: bytes) -> str | None:
        """Apply one line; the problem with it, or None."""
        try:
            rec = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, ValueError):
            return "not a JSON line"
        if not isinstance(rec, dict) or "crc" not in rec:
            return "not a journal record"
        crc = rec.pop("crc")
        if crc != _crc(rec):
            return "checksum mismatch"
        op, seq = rec.get("op"), rec.get("seq")
        if not isinstance(seq, int) or isinstance(seq, bool) or seq < 1:
            return f"bad seq {seq!r}"
        if op == "set":
            if set(rec) != {"op", "seq", "system_id", "name", "value", "param_type"}:
                return "bad set record"
            try:
                _check(rec["system_id"], rec["name"], rec["value"], rec["param_type"])
            except ValueError as exc:
                return str(exc)
            self._pending[seq] = JournalEntry(rec["system_id"], rec["name"],
                                              float(rec["value"]), rec["param_type"])
        elif op == "restored":
            self._pending.pop(seq, None)
        else:
            return f"unknown op {op!r}"
        self._seq = max(self._seq, seq)
        return None

    def _salvage(self, data: bytes) -> None:
        """Keep the damaged file for inspection, rewrite the journal from what was read."""
        corrupt = self.path.with_name(self.path.name + ".corrupt")
        try:
            self._replace(corrupt, data)
            self._rewrite()
        except OSError as exc:
            self._error(f"cannot rewrite the restore journal {self.path}: "
                        f"{exc.strerror or exc}")
            return
        log.error("restore journal %s was damaged: kept as %s, %d entr%s still pending",
                  self.path, corrupt, len(self._pending),
                  "y" if len(self._pending) == 1 else "ies")

    def _error(self, msg: str) -> None:
        self.errors.append(msg)
        log.error(msg)

    # -- writing -----------------------------------------------------------------------
    def _replace(self, path: Path, data: bytes) -> None:
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            os.write(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
        _fsync_dir(path.parent)

    def _rewrite(self) -> None:
        data = b"".join(_line({"op": "set", "seq": seq, "system_id": e.system_id,
                               "name": e.name, "value": e.value, "param_type": e.param_type})
                        for seq, e in self._pending.items())
        self._replace(self.path, data)

    def _append(self, line: bytes) -> None:
        created = not self.path.exists()
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
        try:
            view = memoryview(line)
            while view:
                view = view[os.write(fd, view):]
            os.fsync(fd)
        finally:
            os.close(fd)
        if created:
            _fsync_dir(self.path.parent)

    # -- the interface -----------------------------------------------------------------
    def record(self, system_id: int, name: str, original_value: float,
               param_type: int) -> JournalEntry:
        """Remember ``name``'s original value durably, *before* it is changed; the pending
        entry when one exists already (the first original wins). ValueError for a bad
        argument, :class:`JournalError` when it cannot be made durable."""
        _check(system_id, name, original_value, param_type)
        for e in self._pending.values():
            if e.system_id == system_id and e.name == name:
                return e
        seq = self._seq + 1
        entry = JournalEntry(system_id, name, float(original_value), param_type)
        try:
            self._append(_line({"op": "set", "seq": seq, "system_id": system_id, "name": name,
                                "value": entry.value, "param_type": param_type}))
        except OSError as exc:
            raise JournalError(f"cannot write the restore journal {self.path}: "
                               f"{exc.strerror or exc}; {name} must not be changed") from exc
        self._seq = seq
        self._pending[seq] = entry
        return entry

    def restored(self, name: str, system_id: int | None = None) -> bool:
        """The autopilot confirmed ``name``'s original value (of ``system_id``, or of any
        system): no longer pending. False when nothing was pending for it. A failure to
        write is logged and kept in :attr:`errors`, not raised (the restore would repeat)."""
        done = [seq for seq, e in self._pending.items()
                if e.name == name and (system_id is None or e.system_id == system_id)]
        for seq in done:
            del self._pending[seq]
        if not done:
            return False
        try:
            if self._pending:
                self._append(b"".join(_line({"op": "restored", "seq": seq}) for seq in done))
            else:
                self._replace(self.path, b"")  # nothing left to restore: start afresh
        except OSError as exc:
            self._error(f"cannot write the restore journal {self.path}: "
                        f"{exc.strerror or exc}; {name} will be restored again at the next "
                        "start")
        return True

    def pending(self, system_id: int | None = None) -> list[JournalEntry]:
        """What still needs restoring (of ``system_id``, or of all), in record order."""
        return [e for e in self._pending.values()
                if system_id is None or e.system_id == system_id]
