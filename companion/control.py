"""The operator's control socket: ``dynest ctl identify | abort | status``.

A Unix-domain stream socket of the running service (mode 0660; ``service.control``), one
JSON object per line each way::

    -> {"cmd": "identify"}                      cmd: identify | abort | status; "id" is echoed
    <- {"ok": true, "reason": "...", "status": {...}}
    <- {"ok": false, "error": "bad_request", "reason": "unknown cmd 'x'; ..."}

The server calls a *controller* (the service's :class:`~dynest.companion.core.ServiceCore`)
through three methods; an object without them gets ``{"ok": false, "reason":
"identification not available"}``::

    request_identification(source: str) -> tuple[bool, str]   # accepted?, what happens / why not
    abort_identification(source: str) -> tuple[bool, str]
    identification_status() -> dict[str, Any]                  # JSON-able

``source`` names the requester: ``ctl pid=1234 uid=0`` (the peer's credentials). The calls
run in the service's event loop, between two messages, like every other piece of the core.

Robustness: a request that is not UTF-8 JSON, not an object, has unknown keys or an
unknown ``cmd`` gets an error reply and the connection stays usable; a line longer than
:data:`MAX_REQUEST_BYTES` gets an error reply and the connection is closed (its framing is
lost); a client that sends no complete line within ``idle_timeout_s``, or does not read its
replies, is dropped; more than ``max_clients`` at once are refused. Nothing a client does
reaches the service's data path. At start a stale socket file (nobody listening) is replaced;
a live one (another service) or a non-socket file at the path is an error; at close the
socket file is removed if it is still ours.

:func:`handle_request` is the pure part (bytes in, reply out); :func:`send_request` is the
client the CLI uses.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import socket
import stat
import struct
from collections import Counter
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Protocol

from dynest.companion.errors import DynestError

__all__ = [
    "COMMANDS",
    "MAX_REQUEST_BYTES",
    "SUN_PATH_MAX",
    "SYSTEMD_RUNTIME_DIR",
    "ControlError",
    "ControlUnavailable",
    "IdentificationController",
    "ControlServer",
    "handle_request",
    "parse_request",
    "encode_reply",
    "send_request",
    "client_socket_paths",
]

log = logging.getLogger("dynest.control")

COMMANDS = ("identify", "abort", "status")
MAX_REQUEST_BYTES = 4096
SUN_PATH_MAX = 107  # bytes of a Unix socket path (sockaddr_un.sun_path, 108 with the NUL)
SYSTEMD_RUNTIME_DIR = Path("/run/dynest")  # the unit's RuntimeDirectory=dynest
SYSTEMD_STATE_DIR = Path("/var/lib/dynest")  # its StateDirectory=dynest
_METHODS = ("request_identification", "abort_identification", "identification_status")
_REQUEST_KEYS = frozenset(("cmd", "id"))
NOT_AVAILABLE = "identification not available"


class ControlError(DynestError):
    """The control socket cannot be created, or a reply is not the protocol's."""


class ControlUnavailable(ControlError):
    """No service listens on the socket (absent, refused, or not ours to open)."""


class IdentificationController(Protocol):
    def request_identification(self, source: str) -> tuple[bool, str]: ...

    def abort_identification(self, source: str) -> tuple[bool, str]: ...

    def identification_status(self) -> dict[str, Any]: ...


# -- the pure part ---------------------------------------------------------------------------

def _bad(reason: str) -> dict[str, Any]:
    return {"ok": False, "error": "bad_request", "reason": reason}


def parse_request(line: bytes) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
    """``(request, None)`` for a well-formed request line, else ``(None, error reply)``."""
    try:
        text = line.decode("utf-8")
    except UnicodeDecodeError:
        return None, _bad("a request is one line of UTF-8 JSON")
    try:
        req = json.loads(text)
    except ValueError as exc:
        return None, _bad(f"not JSON: {exc}")
    if not isinstance(req, dict):
        return None, _bad('a request is a JSON object, e.g. {"cmd": "status"}')
    unknown = sorted(map(str, set(req) - _REQUEST_KEYS))
    if unknown:
        return None, _bad(f"unknown key(s) {unknown}; a request has 'cmd' and optionally 'id'")
    if req.get("cmd") not in COMMANDS:
        return None, _bad(f"unknown cmd {req.get('cmd')!r}; commands are {', '.join(COMMANDS)}")
    return req, None


def handle_request(line: bytes, controller: Any, source: str) -> dict[str, Any]:
    """The reply to one request line (without or with its newline). Never raises."""
    req, err = parse_request(line)
    if req is None:
        return err
    reply = _call(req["cmd"], controller, source)
    if "id" in req:
        reply["id"] = req["id"]
    return reply


def _call(cmd: str, controller: Any, source: str) -> dict[str, Any]:
    fns = [getattr(controller, name, None) for name in _METHODS]
    if not all(callable(f) for f in fns):
        return {"ok": False, "reason": NOT_AVAILABLE}
    request, abort, status = fns
    try:
        if cmd == "identify":
            ok, reason = request(source)
        elif cmd == "abort":
            ok, reason = abort(source)
        else:
            ok, reason = True, "status"
        state = status()
    except Exception as exc:  # noqa: BLE001 - a controller bug must not reach the socket loop
        log.exception("control: %s from %s failed", cmd, source)
        return {"ok": False, "error": "internal", "reason": f"internal error: "
                f"{type(exc).__name__}: {exc}"}
    return {"ok": bool(ok), "reason": str(reason),
            "status": dict(state) if isinstance(state, Mapping) else state}


def _jsonable(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, Mapping):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if v is None or isinstance(v, bool | int | float | str):
        return v
    return str(v)


def encode_reply(reply: Mapping[str, Any]) -> bytes:
    """One line of strict JSON (non-finite numbers -> null, unknown objects -> str)."""
    return (json.dumps(_jsonable(reply), allow_nan=False, separators=(",", ":")) + "\n").encode()


# -- the server ------------------------------------------------------------------------------

def _peer(writer: asyncio.StreamWriter) -> str:
    sock = writer.get_extra_info("socket")
    try:
        pid, uid, _gid = struct.unpack(
            "3i", sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i")))
    except (OSError, AttributeError, struct.error):
        return "ctl"
    return f"ctl pid={pid} uid={uid}"


def _listening(path: str) -> bool:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(1.0)
    try:
        s.connect(path)
    except OSError:
        return False
    finally:
        s.close()
    return True


class ControlServer:
    """The asyncio server (see the module docstring). ``controller`` is called for every
    request, so the object answering can change while the server runs."""

    def __init__(self, path: str | Path, controller: Callable[[], Any], *,
                 mode: int = 0o660, idle_timeout_s: float = 10.0, max_clients: int = 8) -> None:
        self.path = str(path)
        self.controller = controller
        self.mode = mode
        self.idle_timeout_s = idle_timeout_s
        self.max_clients = max_clients
        self.counters: Counter[str] = Counter()
        self._server: asyncio.AbstractServer | None = None
        self._inode: tuple[int, int] | None = None
        self._clients: dict[asyncio.Task | None, asyncio.StreamWriter] = {}

    async def start(self) -> None:
        """Bind, set the mode, listen; a :class:`ControlError` naming the path if not."""
        sock = self._bind()
        try:
            self._server = await asyncio.start_unix_server(
                self._client, sock=sock, limit=MAX_REQUEST_BYTES)
        except OSError as exc:  # pragma: no cover - listen() succeeded already
            sock.close()
            self._unlink()
            raise ControlError(f"control socket {self.path}: {exc.strerror or exc}") from exc
        log.info("control socket %s (mode %04o)", self.path, self.mode)

    def _bind(self) -> socket.socket:
        path = self.path
        if len(os.fsencode(path)) > SUN_PATH_MAX:
            raise ControlError(f"control socket {path}: path longer than {SUN_PATH_MAX} bytes")
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            st = None
        except OSError as exc:
            raise ControlError(f"control socket {path}: {exc.strerror or exc}") from exc
        if st is not None:
            if not stat.S_ISSOCK(st.st_mode):
                raise ControlError(f"control socket {path}: a file that is not a socket is in "
                                   "the way; refusing to replace it")
            if _listening(path):
                raise ControlError(f"control socket {path}: another process listens on it "
                                   "(a second dynest service?)")
        p = Path(path)
        # bind under a temporary name, set the mode, then rename over the final (stale) path:
        # the socket never exists at its final path with the umask's permissions
        tmp = str(p.with_name(f".{p.name}.{os.getpid()}"))
        direct = len(os.fsencode(tmp)) > SUN_PATH_MAX
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            if direct:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(path)
                sock.bind(path)
                os.chmod(path, self.mode)
            else:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(tmp)
                sock.bind(tmp)
                os.chmod(tmp, self.mode)
                os.rename(tmp, path)
            sock.listen(16)
            st = os.stat(path)
            self._inode = (st.st_dev, st.st_ino)
        except OSError as exc:
            sock.close()
            if not direct:
                with contextlib.suppress(OSError):
                    os.unlink(tmp)
            raise ControlError(f"control socket {path}: cannot create it: "
                               f"{exc.strerror or exc}") from exc
        sock.setblocking(False)
        return sock

    def _unlink(self) -> None:
        """Remove the socket file if it is still the one we bound."""
        if self._inode is None:
            return
        with contextlib.suppress(OSError):
            st = os.stat(self.path)
            if (st.st_dev, st.st_ino) == self._inode:
                os.unlink(self.path)
        self._inode = None

    async def close(self) -> None:
        """Stop listening, drop the clients, remove the socket file."""
        if self._server is not None:
            self._server.close()
        # closing the transport ends a client's read (EOF) even where Python 3.11's wait_for
        # swallowed the cancellation (a future that completed as it was cancelled)
        clients = list(self._clients.items())
        for task, writer in clients:
            with contextlib.suppress(Exception):
                writer.close()
            if task is not None:
                task.cancel()
        tasks = [t for t, _ in clients if t is not None]
        if tasks:
            await asyncio.gather(*tasks, return_exceptions=True)
        if self._server is not None:
            with contextlib.suppress(Exception):
                await self._server.wait_closed()
            self._server = None
        self._unlink()

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if len(self._clients) >= self.max_clients:
            self.counters["rejected_clients"] += 1
            writer.write(encode_reply({"ok": False, "error": "busy",
                                       "reason": "too many control connections"}))
            with contextlib.suppress(Exception):
                writer.close()
            return
        self._clients[task] = writer
        source = _peer(writer)
        try:
            await self._serve(reader, writer, source)
        except (ConnectionError, TimeoutError, asyncio.IncompleteReadError):
            self.counters["dropped"] += 1
        except asyncio.CancelledError:
            pass
        except Exception:  # noqa: BLE001 - a client must never stop the service
            self.counters["errors"] += 1
            log.exception("control: client %s", source)
        finally:
            self._clients.pop(task, None)
            with contextlib.suppress(Exception):
                writer.close()

    async def _reply(self, writer: asyncio.StreamWriter, reply: Mapping[str, Any]) -> None:
        writer.write(encode_reply(reply))
        await asyncio.wait_for(writer.drain(), self.idle_timeout_s)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                     source: str) -> None:
        while True:
            try:
                line = await asyncio.wait_for(reader.readuntil(b"\n"), self.idle_timeout_s)
            except TimeoutError:
                self.counters["idle_timeout"] += 1
                await self._reply(writer, _bad(
                    f"no complete request line within {self.idle_timeout_s:g} s"))
                return
            except asyncio.LimitOverrunError:
                self.counters["oversized"] += 1
                await self._reply(writer, _bad(
                    f"request longer than {MAX_REQUEST_BYTES} bytes"))
                return
            except asyncio.IncompleteReadError as exc:  # the client closed
                if exc.partial.strip():
                    self.counters["bad_request"] += 1
                    with contextlib.suppress(Exception):
                        await self._reply(writer, _bad("request without its newline"))
                return
            if not line.strip():
                continue
            req, reply = parse_request(line)
            if req is None:
                self.counters["bad_request"] += 1
            else:
                self.counters["requests"] += 1
                reply = _call(req["cmd"], self.controller(), source)
                if "id" in req:
                    reply["id"] = req["id"]
                if req["cmd"] != "status":
                    log.info("control: %s from %s: %s (%s)", req["cmd"], source,
                             "accepted" if reply["ok"] else "refused", reply["reason"])
            await self._reply(writer, reply)


# -- the client ------------------------------------------------------------------------------

def client_socket_paths(socket_setting: str, env: Mapping[str, str]) -> list[str]:
    """Where a client looks for the service's socket, in order. An absolute setting is the
    one place; a relative one is looked for where the service puts it: ``$RUNTIME_DIRECTORY``
    (when set), ``/run/dynest`` (the unit's RuntimeDirectory, which an operator's shell does
    not see as a variable), ``$STATE_DIRECTORY``, ``/var/lib/dynest``, the working directory."""
    if Path(socket_setting).is_absolute():
        return [socket_setting]
    dirs = [env.get("RUNTIME_DIRECTORY"), str(SYSTEMD_RUNTIME_DIR), env.get("STATE_DIRECTORY"),
            str(SYSTEMD_STATE_DIR)]
    out = [str(Path(d.split(":")[0]) / socket_setting) for d in dirs if d]
    return list(dict.fromkeys([*out, socket_setting]))


def send_request(path: str | Path, cmd: str, *, timeout_s: float = 10.0) -> dict[str, Any]:
    """One request, its reply. :class:`ControlUnavailable` when nobody listens at ``path``
    (no file, connection refused, permission denied), :class:`ControlError` when the reply
    does not come within ``timeout_s`` or is not the protocol's."""
    path = str(path)
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout_s)
    try:
        try:
            s.connect(path)
        except (FileNotFoundError, ConnectionRefusedError, NotADirectoryError) as exc:
            raise ControlUnavailable(f"no dynest service listens on {path} "
                                     f"({exc.strerror or exc})") from exc
        except PermissionError as exc:
            raise ControlUnavailable(
                f"{path}: permission denied (the socket is mode 0660: run as root or as a "
                "member of the service's group)") from exc
        except OSError as exc:
            raise ControlUnavailable(f"cannot connect to {path}: {exc.strerror or exc}") from exc
        buf = b""
        try:
            s.sendall(json.dumps({"cmd": cmd}).encode() + b"\n")
            while b"\n" not in buf:
                chunk = s.recv(65536)
                if not chunk:
                    break
                buf += chunk
        except TimeoutError as exc:
            raise ControlError(f"{path}: no reply within {timeout_s:g} s") from exc
        except OSError as exc:
            raise ControlError(f"{path}: {exc.strerror or exc}") from exc
    finally:
        s.close()
    line = buf.split(b"\n", 1)[0]
    try:
        reply = json.loads(line)
    except ValueError as exc:
        raise ControlError(f"{path}: the reply is not JSON: {line[:200]!r}") from exc
    if not isinstance(reply, dict) or not isinstance(reply.get("ok"), bool):
        raise ControlError(f"{path}: not a dynest control reply: {line[:200]!r}")
    return reply
