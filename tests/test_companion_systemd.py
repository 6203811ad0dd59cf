"""sd_notify Notifier against real AF_UNIX datagram sockets; the shipped unit file."""

from __future__ import annotations

import os
import platform
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from dynest.companion.systemd import Notifier, unit_file_path

ROOT = Path(__file__).resolve().parents[1]


def _listener(address):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(address)
    s.settimeout(30)  # hang guard only
    return s


def test_notify_to_a_path_socket(tmp_path):
    path = str(tmp_path / "notify.sock")
    srv = _listener(path)
    try:
        n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "5000000"}, pid=42)
        assert n.enabled and n.watchdog_interval_s == 5.0
        assert n.ready("link up\nsecond line")
        assert srv.recv(4096) == b"READY=1\nSTATUS=link up second line"
        assert n.status("identifying roll")
        assert srv.recv(4096) == b"STATUS=identifying roll"
        assert n.watchdog()
        assert srv.recv(4096) == b"WATCHDOG=1"
        assert n.reloading()
        assert srv.recv(4096).startswith(b"RELOADING=1\nMONOTONIC_USEC=")
        assert n.extend_timeout(2.5)
        assert srv.recv(4096) == b"EXTEND_TIMEOUT_USEC=2500000"
        assert n.stopping()
        assert srv.recv(4096) == b"STOPPING=1"
        assert n.sent == 6 and n.errors == 0
        n.close()
    finally:
        srv.close()


@pytest.mark.skipif(platform.system() != "Linux", reason="abstract sockets are Linux-only")
def test_notify_to_an_abstract_socket():
    name = f"dynest-test-{os.getpid()}"
    srv = _listener("\0" + name)
    try:
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        assert n.ready()
        assert srv.recv(4096) == b"READY=1"
        n.close()
    finally:
        srv.close()


def test_no_socket_is_a_no_op_and_watchdog_pid_is_honoured(tmp_path):
    n = Notifier({})
    assert not n.enabled and n.watchdog_interval_s is None
    assert not n.ready() and not n.watchdog() and not n.stopping()
    assert n.sent == 0 and n.errors == 0
    other = Notifier({"NOTIFY_SOCKET": str(tmp_path / "s"), "WATCHDOG_USEC": "4000000",
                      "WATCHDOG_PID": "1"}, pid=99)
    assert other.watchdog_interval_s is None and not other.watchdog()
    mine = Notifier({"NOTIFY_SOCKET": str(tmp_path / "s"), "WATCHDOG_USEC": "4000000",
                     "WATCHDOG_PID": "99"}, pid=99)
    assert mine.watchdog_interval_s == 4.0
    assert Notifier({"WATCHDOG_USEC": "junk"}).watchdog_interval_s is None
    assert not Notifier({"NOTIFY_SOCKET": "relative/path"}).enabled


def test_send_errors_are_counted_and_logged_once(tmp_path, caplog):
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "nobody-listens.sock")})
    assert not n.ready()
    assert not n.status("x")
    assert n.errors == 2 and n.sent == 0
    n.close()
    assert sum("sd_notify" in r.message for r in caplog.records) == 1


# -- the unit file -----------------------------------------------------------------


def _unit() -> dict[str, dict[str, list[str]]]:
    sections: dict[str, dict[str, list[str]]] = {}
    current = None
    for line in unit_file_path().read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            current = sections.setdefault(line.strip("[]"), {})
            continue
        key, _, value = line.partition("=")
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def test_unit_file_has_the_required_settings():
    unit = _unit()
    svc = unit["Service"]
    one = {k: v[-1] for k, v in svc.items()}
    assert one["Type"] == "notify" and one["NotifyAccess"] == "main"
    assert one["ExecStart"].split()[:2] == ["/opt/dynest/.venv/bin/dynest", "run"]
    assert "--config" in one["ExecStart"]
    assert (one["WatchdogSec"], one["Restart"], one["RestartSec"]) == ("5", "on-failure", "2")
    assert one["DynamicUser"] == "yes" and "dialout" in one["SupplementaryGroups"]
    assert one["StateDirectory"] == "dynest" and one["LogsDirectory"] == "dynest"
    assert one["RuntimeDirectory"] == "dynest"  # the control socket (companion/control.py)
    for key in ("NoNewPrivileges", "ProtectHome", "PrivateTmp", "ProtectKernelTunables",
                "ProtectKernelModules", "ProtectControlGroups", "RestrictNamespaces",
                "LockPersonality", "MemoryDenyWriteExecute"):
        assert one[key] == "yes", key
    assert one["ProtectSystem"] == "strict"
    assert one["SystemCallArchitectures"] == "native"
    assert set(one["RestrictAddressFamilies"].split()) == {"AF_UNIX", "AF_INET", "AF_INET6"}
    assert {"char-ttyACM rw", "char-ttyUSB rw"} <= set(svc["DeviceAllow"])
    assert unit["Install"]["WantedBy"] == ["multi-user.target"]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_unit_file_verifies(tmp_path):
    text = unit_file_path().read_text().replace("/opt/dynest/.venv/bin/dynest", "/bin/true")
    unit = tmp_path / "dynest.service"
    unit.write_text(text)
    res = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True,
                         text=True, timeout=60)
    out = res.stdout + res.stderr
    assert res.returncode == 0, out
    assert str(unit) not in out, out  # any warning about our file names it


def test_unit_file_ships_as_package_data():
    import tomllib

    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert "systemd/*.service" in data["package-data"]["dynest.companion"]
    assert unit_file_path().is_file()


_MDWE_PROBE = r"""
import ctypes, glob, mmap, sys
libc = ctypes.CDLL(None, use_errno=True)
if libc.prctl(65, 1, 0, 0, 0) != 0:  # PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN
    sys.exit(77)
try:
    mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
    sys.exit("MDWE not in force")
except OSError:
    pass
import numpy as np, onnxruntime as ort, scipy.linalg, scipy.signal, yaml  # noqa: F401
from pymavlink.dialects.v20 import ardupilotmega  # noqa: F401
import dynest.companion.link, dynest.companion.recorder  # noqa: F401
models = sorted(glob.glob(sys.argv[1] + "/*.onnx"))
assert models
for f in models:
    s = ort.InferenceSession(f, providers=["CPUExecutionProvider"])
    feeds = {i.name: np.zeros([d if isinstance(d, int) else 1 for d in i.shape], np.float32)
             for i in s.get_inputs()}
    s.run(None, feeds)
print("ok")
"""


@pytest.mark.skipif(platform.system() != "Linux", reason="PR_SET_MDWE is Linux-only")
def test_memory_deny_write_execute_is_safe_for_the_stack():
    """The unit sets MemoryDenyWriteExecute=yes: the stack must run without W+X memory."""
    res = subprocess.run([sys.executable, "-c", _MDWE_PROBE, str(ROOT / "identification/models")],
                         capture_output=True, text=True, timeout=120)
    if res.returncode == 77:
        pytest.skip("kernel without PR_SET_MDWE (Linux < 6.3)")
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr
