"""The control socket (``dynest ctl``): the pure request handler, the asyncio server over a
real Unix socket (permissions, stale and live sockets, malformed and hostile clients), its
wiring into ``Service.run``, and the CLI client's output and exit codes."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import shutil
import socket
import stat
import tempfile
import threading
from pathlib import Path

import pytest

from dynest.companion.control import (
    MAX_REQUEST_BYTES,
    NOT_AVAILABLE,
    ControlError,
    ControlServer,
    ControlUnavailable,
    client_socket_paths,
    encode_reply,
    handle_request,
    send_request,
)
from dynest.companion.service import Service, resolve_directories
from dynest.companion.settings import service_from_mapping
from dynest.tools.cli import main


class FakeController:
    """The three methods the lead implements on ServiceCore, with a tiny state machine."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, str]] = []
        self.state = "idle"

    def request_identification(self, source: str) -> tuple[bool, str]:
        self.calls.append(("identify", source))
        if self.state == "identifying":
            return False, "already identifying"
        self.state = "identifying"
        return True, "identification starts: altitude first"

    def abort_identification(self, source: str) -> tuple[bool, str]:
        self.calls.append(("abort", source))
        if self.state != "identifying":
            return False, "nothing to abort"
        self.state = "aborted"
        return True, "aborted: holding"

    def identification_status(self) -> dict:
        return {"state": self.state, "loops": {"roll": {"J": 1.04}}}


@pytest.fixture
def sockdir():
    """A short directory (a Unix socket path has at most 107 bytes; tmp_path can be longer)."""
    d = tempfile.mkdtemp(prefix="dyn-ctl-", dir="/tmp")
    yield Path(d)
    shutil.rmtree(d, ignore_errors=True)


# -- the pure handler ------------------------------------------------------------------------

def test_commands_reach_the_controller_with_the_source():
    c = FakeController()
    r = handle_request(b'{"cmd": "identify", "id": 7}\n', c, "ctl pid=1 uid=0")
    assert r == {"ok": True, "reason": "identification starts: altitude first",
                 "status": {"state": "identifying", "loops": {"roll": {"J": 1.04}}}, "id": 7}
    r = handle_request(b'{"cmd": "identify"}', c, "ctl pid=2 uid=0")
    assert r["ok"] is False and r["reason"] == "already identifying"
    assert handle_request(b'{"cmd": "status"}', c, "x")["status"]["state"] == "identifying"
    assert handle_request(b'{"cmd": "abort"}', c, "x")["ok"] is True
    assert c.calls == [("identify", "ctl pid=1 uid=0"), ("identify", "ctl pid=2 uid=0"),
                       ("abort", "x")]


@pytest.mark.parametrize(("line", "fragment"), [
    (b"not json", "not JSON"),
    (b"\xff\xfe{}", "UTF-8"),
    (b"[1, 2]", "JSON object"),
    (b'"identify"', "JSON object"),
    (b"{}", "unknown cmd None"),
    (b'{"cmd": "launch"}', "unknown cmd 'launch'; commands are identify, abort, status"),
    (b'{"cmd": 3}', "unknown cmd 3"),
    (b'{"cmd": "status", "force": true}', "unknown key(s) ['force']"),
])
def test_malformed_requests_get_an_error_reply_and_touch_nothing(line, fragment):
    c = FakeController()
    r = handle_request(line, c, "x")
    assert r["ok"] is False and r["error"] == "bad_request" and fragment in r["reason"]
    assert c.calls == []


def test_a_controller_without_the_methods_is_not_available():
    for cmd in ("identify", "abort", "status"):
        r = handle_request(json.dumps({"cmd": cmd}).encode(), object(), "x")
        assert r == {"ok": False, "reason": NOT_AVAILABLE}

    class Partial:  # two of three is not the interface
        def identification_status(self):
            return {}

        def abort_identification(self, source):
            return True, ""

    assert handle_request(b'{"cmd": "abort"}', Partial(), "x")["reason"] == NOT_AVAILABLE


def test_a_failing_controller_is_an_internal_error_reply():
    class Broken(FakeController):
        def request_identification(self, source):
            raise RuntimeError("boom")

    r = handle_request(b'{"cmd": "identify"}', Broken(), "x")
    assert r["ok"] is False and r["error"] == "internal" and "RuntimeError: boom" in r["reason"]


def test_replies_are_strict_json_lines():
    raw = encode_reply({"ok": True, "reason": "r",
                        "status": {"j": float("nan"), "t": (1, 2), "p": Path("/x"), 3: "int"}})
    assert raw.endswith(b"\n") and raw.count(b"\n") == 1
    assert json.loads(raw) == {"ok": True, "reason": "r",
                               "status": {"j": None, "t": [1, 2], "p": "/x", "3": "int"}}


# -- the server over a real socket ------------------------------------------------------------

async def _ask(path: str, line: bytes) -> tuple[dict, bool]:
    """One request on a new connection: (reply, the server closed the connection after it)."""
    reader, writer = await asyncio.open_unix_connection(path)
    writer.write(line)
    await writer.drain()
    reply = json.loads(await reader.readline())
    try:
        writer.write_eof()
        closed = await reader.read() == b""
    except ConnectionResetError:  # the server closed with our request unread
        closed = True
    writer.close()
    return reply, closed


def test_round_trip_mode_and_cleanup(sockdir):
    path = str(sockdir / "dynest.sock")
    c = FakeController()

    async def scenario():
        srv = ControlServer(path, lambda: c)
        await srv.start()
        assert stat.S_ISSOCK(os.stat(path).st_mode)
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o660
        assert not [p for p in os.listdir(sockdir) if p != "dynest.sock"]  # no temporary name
        reply, _ = await _ask(path, b'{"cmd": "identify"}\n')
        assert reply["ok"] is True and reply["status"]["state"] == "identifying"
        # several requests on one connection, garbage in between
        reader, writer = await asyncio.open_unix_connection(path)
        writer.write(b'{"cmd": "status"}\n\xff\xff junk\n\n{"cmd": "abort", "id": "a"}\n')
        replies = [json.loads(await reader.readline()) for _ in range(3)]
        writer.close()
        assert [r["ok"] for r in replies] == [True, False, True]
        assert replies[1]["error"] == "bad_request" and replies[2]["id"] == "a"
        # the blocking client of the CLI, from a thread
        reply = await asyncio.to_thread(send_request, path, "status")
        assert reply["status"]["state"] == "aborted"
        await srv.close()
        return srv

    srv = asyncio.run(scenario())
    assert not os.path.exists(path)
    assert c.calls[0][0] == "identify" and c.calls[0][1].startswith(f"ctl pid={os.getpid()} ")
    assert srv.counters["requests"] == 4 and srv.counters["bad_request"] == 1


def test_stale_socket_replaced_live_one_and_other_files_refused(sockdir):
    path = str(sockdir / "dynest.sock")
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(path)  # a crashed service's socket file: nobody listens
    stale.close()

    async def scenario():
        first = ControlServer(path, FakeController)
        await first.start()
        assert (await _ask(path, b'{"cmd": "status"}\n'))[0]["ok"] is True
        second = ControlServer(path, FakeController)
        with pytest.raises(ControlError, match="another process listens"):
            await second.start()
        assert (await _ask(path, b'{"cmd": "status"}\n'))[0]["ok"] is True  # still the first
        await first.close()

    asyncio.run(scenario())
    assert not os.path.exists(path)
    Path(path).write_text("not a socket")

    async def refused():
        with pytest.raises(ControlError, match="not a socket"):
            await ControlServer(path, FakeController).start()

    asyncio.run(refused())
    assert Path(path).read_text() == "not a socket"
    with pytest.raises(ControlError, match="longer than 107 bytes"):
        asyncio.run(ControlServer(str(sockdir / ("s" * 120)), FakeController).start())
    with pytest.raises(ControlError, match="cannot create"):
        asyncio.run(ControlServer(str(sockdir / "no" / "dir.sock"), FakeController).start())


def test_close_leaves_a_socket_that_is_no_longer_ours(sockdir):
    path = str(sockdir / "dynest.sock")

    async def scenario():
        srv = ControlServer(path, FakeController)
        await srv.start()
        os.unlink(path)
        with open(path, "w") as f:  # noqa: ASYNC230 - a test, nothing else runs
            f.write("someone else's")
        await srv.close()

    asyncio.run(scenario())
    assert Path(path).read_text() == "someone else's"


def test_hostile_clients_are_dropped_and_the_others_served(sockdir):
    path = str(sockdir / "dynest.sock")
    c = FakeController()

    async def scenario():
        srv = ControlServer(path, lambda: c, idle_timeout_s=0.3, max_clients=3)
        await srv.start()
        # no newline, ever: another client is served meanwhile; this one is dropped
        r_idle, w_idle = await asyncio.open_unix_connection(path)
        w_idle.write(b'{"cmd": "iden')
        await w_idle.drain()
        assert (await _ask(path, b'{"cmd": "identify"}\n'))[0]["ok"] is True
        rest = await r_idle.read()  # the error reply, then EOF
        assert b"no complete request line within 0.3 s" in rest
        w_idle.close()
        # oversized line: an error reply, then the connection is closed
        reply, closed = await _ask(path, b'{"cmd": "status", "id": "' + b"x" * 5000 + b'"}\n')
        assert reply["error"] == "bad_request" and str(MAX_REQUEST_BYTES) in reply["reason"]
        assert closed
        reply, closed = await _ask(path, b"y" * 100_000)
        assert str(MAX_REQUEST_BYTES) in reply["reason"] and closed
        # a line just under the limit is a request
        pad = b"p" * (MAX_REQUEST_BYTES - 64)
        reply, _ = await _ask(path, b'{"cmd": "status", "id": "' + pad + b'"}\n')
        assert reply["ok"] is True and len(reply["id"]) == len(pad)
        # a request without its newline, then EOF
        reader, writer = await asyncio.open_unix_connection(path)
        writer.write(b'{"cmd": "abort"}')
        writer.write_eof()
        assert b"without its newline" in await reader.read()
        writer.close()
        # too many at once: the extra one is refused; the held ones were served first
        held = []
        for _ in range(3):
            r, w = await asyncio.open_unix_connection(path)
            w.write(b'{"cmd": "status"}\n')
            assert json.loads(await r.readline())["ok"] is True
            held.append(w)
        reply, closed = await _ask(path, b'{"cmd": "status"}\n')
        assert reply["error"] == "busy" and closed
        for w in held:
            w.close()
        await srv.close()
        return srv

    srv = asyncio.run(scenario())
    assert c.calls == [("identify", c.calls[0][1])]  # only the well-formed identify arrived
    assert c.state == "identifying"
    assert srv.counters["idle_timeout"] == 1 and srv.counters["oversized"] == 2
    assert srv.counters["rejected_clients"] == 1


def test_close_drops_connected_clients(sockdir):
    path = str(sockdir / "dynest.sock")

    async def scenario():
        srv = ControlServer(path, FakeController, idle_timeout_s=3600.0)
        await srv.start()
        reader, writer = await asyncio.open_unix_connection(path)
        writer.write(b'{"cmd": "status"}\n')
        await reader.readline()
        await srv.close()  # returns although the client keeps its connection open
        assert await reader.read() == b""
        writer.close()

    asyncio.run(scenario())
    assert not os.path.exists(path)


# -- the service -----------------------------------------------------------------------------

class _Link:
    """The link interface Service.run uses, without a flight controller."""

    name = "fake"

    def __init__(self) -> None:
        self.taps: list = []
        self.done = asyncio.Event()
        self.closed = False

    async def start(self, on_message) -> None:
        pass

    def send(self, m) -> bool:
        return True

    async def close(self) -> None:
        self.closed = True


def _service(path: str) -> Service:
    from dynest.companion.core import ServiceCore
    from dynest.filters.config import FilterConfig

    settings = service_from_mapping({"control": {"socket": path}, "record": {"enabled": False},
                                     "status_interval_s": 1e6})
    core = ServiceCore(settings, FilterConfig(), load_model=False)
    return Service(settings, FilterConfig(), link=_Link(), core=core, poll_interval_s=None)


def test_the_service_serves_its_controller_from_start_to_stop(sockdir):
    path = str(sockdir / "dynest.sock")
    svc = _service(path)
    assert svc.controller is svc.core

    async def scenario():
        task = asyncio.create_task(svc.run())
        while svc.control is None or svc.control._server is None:  # noqa: ASYNC110
            await asyncio.sleep(0.005)
        svc.controller = object()
        assert (await _ask(path, b'{"cmd": "identify"}\n'))[0] == {
            "ok": False, "reason": NOT_AVAILABLE}
        svc.controller = fake = FakeController()
        reply, _ = await _ask(path, b'{"cmd": "identify"}\n')
        assert reply["ok"] is True and fake.calls[0][0] == "identify"
        svc.stop()
        await task

    asyncio.run(scenario())
    assert not os.path.exists(path) and svc.link.closed


def test_a_control_socket_that_cannot_be_made_stops_the_service_cleanly(sockdir):
    path = sockdir / "dynest.sock"
    path.write_text("in the way")
    svc = _service(str(path))
    with pytest.raises(ControlError, match="not a socket"):
        asyncio.run(svc.run())
    assert svc.link.closed and path.read_text() == "in the way"


def test_disabled_control_opens_no_socket(sockdir):
    from dynest.companion.core import ServiceCore
    from dynest.filters.config import FilterConfig

    settings = service_from_mapping({"control": {"enabled": False,
                                                 "socket": str(sockdir / "x.sock")},
                                     "record": {"enabled": False}})
    svc = Service(settings, FilterConfig(), link=_Link(),
                  core=ServiceCore(settings, FilterConfig(), load_model=False),
                  poll_interval_s=None)

    async def scenario():
        task = asyncio.create_task(svc.run())
        await asyncio.sleep(0)
        svc.stop()
        await task

    asyncio.run(scenario())
    assert svc.control is None and os.listdir(sockdir) == []


def test_socket_path_resolution_service_and_client():
    s = service_from_mapping({})
    assert s.control.socket == "dynest.sock" and s.control.enabled
    run = resolve_directories(s, {"RUNTIME_DIRECTORY": "/run/dynest",
                                  "STATE_DIRECTORY": "/var/lib/dynest"})
    assert run.control.socket == "/run/dynest/dynest.sock"
    assert run.journal_file == "/var/lib/dynest/param-journal.jsonl"
    assert resolve_directories(s, {"STATE_DIRECTORY": "/var/lib/dynest"}).control.socket == (
        "/var/lib/dynest/dynest.sock")
    assert resolve_directories(s, {}).control.socket == "dynest.sock"
    absolute = service_from_mapping({"control": {"socket": "/srv/c.sock"}})
    assert resolve_directories(absolute, {"RUNTIME_DIRECTORY": "/run/x"}).control.socket == (
        "/srv/c.sock")
    assert client_socket_paths("/srv/c.sock", {"RUNTIME_DIRECTORY": "/run/x"}) == ["/srv/c.sock"]
    assert client_socket_paths("dynest.sock", {}) == [
        "/run/dynest/dynest.sock", "/var/lib/dynest/dynest.sock", "dynest.sock"]
    assert client_socket_paths("d.sock", {"RUNTIME_DIRECTORY": "/run/o",
                                          "STATE_DIRECTORY": "/var/lib/dynest"})[:2] == [
        "/run/o/d.sock", "/run/dynest/d.sock"]
    for bad in ("", "s" * 108):
        with pytest.raises(Exception, match="service.control"):
            service_from_mapping({"control": {"socket": bad}})


# -- the CLI client --------------------------------------------------------------------------

@contextlib.contextmanager
def _served(path: str, controller):
    """A ControlServer on its own event loop in a thread (the CLI client blocks)."""
    loop = asyncio.new_event_loop()
    srv = ControlServer(path, lambda: controller)
    started = threading.Event()
    failed: list[BaseException] = []

    def run() -> None:
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(srv.start())
        except BaseException as exc:  # noqa: BLE001 - reported to the test
            failed.append(exc)
            return
        finally:
            started.set()
        loop.run_forever()

    t = threading.Thread(target=run, daemon=True)
    t.start()
    started.wait()
    if failed:
        raise failed[0]
    try:
        yield srv
    finally:
        asyncio.run_coroutine_threadsafe(srv.close(), loop).result()
        loop.call_soon_threadsafe(loop.stop)
        t.join()
        loop.close()


def test_cli_prints_the_reply_and_exits_by_it(sockdir, capsys):
    path = str(sockdir / "dynest.sock")
    c = FakeController()
    with _served(path, c):
        assert main(["ctl", "status", "--socket", path]) == 0
        out = capsys.readouterr().out
        assert out.splitlines()[0] == "status:" and "  state: idle" in out.splitlines()
        assert main(["ctl", "identify", "--socket", path]) == 0
        assert capsys.readouterr().out.startswith(
            "identify: accepted: identification starts: altitude first\n")
        assert main(["ctl", "identify", "--socket", path]) == 1
        assert capsys.readouterr().out.startswith("identify: refused: already identifying\n")
        assert main(["ctl", "abort", "--socket", path, "--json"]) == 0
        reply = json.loads(capsys.readouterr().out)
        assert reply["ok"] is True and reply["status"]["state"] == "aborted"
    with _served(path, object()):
        assert main(["ctl", "status", "--socket", path]) == 1
        assert capsys.readouterr().out == f"status: refused: {NOT_AVAILABLE}\n"


def test_cli_finds_the_socket_from_the_configuration(sockdir, capsys, monkeypatch):
    monkeypatch.chdir(sockdir)
    cfg = sockdir / "config.yaml"
    cfg.write_text("service:\n  control: {socket: here.sock}\n")
    with _served("here.sock", FakeController()):
        assert main(["ctl", "status", "--config", str(cfg)]) == 0
        assert "state: idle" in capsys.readouterr().out
    abs_cfg = sockdir / "abs.yaml"
    abs_cfg.write_text(f"service:\n  control: {{socket: {sockdir / 'abs.sock'}}}\n")
    with _served(str(sockdir / "abs.sock"), FakeController()):
        assert main(["ctl", "status", "--config", str(abs_cfg), "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["ok"] is True


def test_cli_without_a_service_is_exit_2_naming_the_socket(sockdir, capsys):
    path = str(sockdir / "nobody.sock")
    assert main(["ctl", "identify", "--socket", path]) == 2
    out, err = capsys.readouterr()
    assert out == "" and len(err.strip().splitlines()) == 1
    assert err.startswith("dynest: error: ctl identify: no dynest service listens on ")
    assert path in err
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(path)  # a socket file nobody listens on
    stale.close()
    assert main(["ctl", "status", "--socket", path]) == 2
    assert path in capsys.readouterr().err
    with pytest.raises(ControlUnavailable, match="Connection refused"):
        send_request(path, "status")


def test_client_refuses_a_reply_that_is_not_the_protocol(sockdir, capsys):
    path = str(sockdir / "other.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    srv.bind(path)
    srv.listen(1)

    def answer() -> None:
        conn, _ = srv.accept()
        conn.recv(4096)
        conn.sendall(b"HTTP/1.0 200 OK\r\n\r\n")
        conn.close()

    t = threading.Thread(target=answer, daemon=True)
    t.start()
    try:
        assert main(["ctl", "status", "--socket", path]) == 2
        err = capsys.readouterr().err
        assert "the reply is not JSON" in err and path in err
    finally:
        t.join()
        srv.close()


@pytest.mark.udp
def test_dynest_run_serves_ctl_in_its_runtime_directory_and_removes_it(sockdir):
    """The real process: the socket appears in $RUNTIME_DIRECTORY with mode 0660, `dynest ctl`
    gets a protocol reply from it, SIGTERM removes it."""
    import signal
    import subprocess
    import sys

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    run_dir = sockdir / "run"
    run_dir.mkdir()
    (sockdir / "config.yaml").write_text(
        f"service:\n  link: {{endpoint: 'udpin:127.0.0.1:{port}'}}\n"
        "  record: {enabled: false}\n")
    env = dict(os.environ, RUNTIME_DIRECTORY=str(run_dir))
    proc = subprocess.Popen([sys.executable, "-m", "dynest.tools.cli", "run", "--config",
                             "config.yaml"], cwd=sockdir, env=env, stderr=subprocess.PIPE,
                            text=True)
    path = run_dir / "dynest.sock"
    try:
        while not path.exists():
            assert proc.poll() is None, proc.stderr.read()
            threading.Event().wait(0.02)
        assert stat.S_IMODE(path.stat().st_mode) == 0o660
        ctl = subprocess.run([sys.executable, "-m", "dynest.tools.cli", "ctl", "status",
                              "--json"], cwd=sockdir, env=env, capture_output=True, text=True,
                             timeout=120)
        reply = json.loads(ctl.stdout)
        assert ctl.returncode == (0 if reply["ok"] else 1), ctl
        assert reply["ok"] is True or reply["reason"] == NOT_AVAILABLE
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert not path.exists() and "control socket" in err
