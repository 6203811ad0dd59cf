"""``dynest run`` as a process: bad configuration and parameters, SIGTERM mid-flight."""

from __future__ import annotations

import asyncio
import dataclasses
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from dynest.identification.parameters import VehicleModel, save_parameters
from dynest.tools.sim.link.endpoint import SimEndpoint
from dynest.tools.sim.world import sim_lumped_parameters

from _service_harness import sim_config

pytestmark = pytest.mark.udp


def _run(args: list[str], cwd: Path, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dynest.tools.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=600, **kw)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_corrupt_config_is_one_error_line(tmp_path):
    (tmp_path / "config.yaml").write_text("service:\n  publish: {rate_hz: fast}\n")
    r = _run(["run", "--config", "config.yaml"], tmp_path)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("dynest: error:")
    assert "service.publish.rate_hz" in lines[0] and "Traceback" not in r.stderr


def test_corrupt_parameters_file_is_one_error_line_and_untouched(tmp_path):
    bad = "format: dynest-parameters/1\nroll: {K: -1.0, T_prop_s: nan, T_drag_s: 1, tau_s: 0}\n"
    p = tmp_path / "parameters.yaml"
    p.write_text(bad)
    r = _run(["run", "--params", str(p)], tmp_path)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "parameters" in lines[0] and str(p) in lines[0]
    assert p.read_text() == bad
    assert not (tmp_path / "runs").exists()  # nothing opened, nothing recorded


def test_sigterm_mid_flight_exits_cleanly_with_a_complete_tlog(tmp_path):
    port = _free_port()
    sim = sim_config()
    lumped, _ = sim_lumped_parameters(sim)
    save_parameters(VehicleModel.from_simulator_truth(lumped.to_mapping()),
                    tmp_path / "parameters.yaml")
    (tmp_path / "config.yaml").write_text(yaml.safe_dump({"service": {
        "link": {"endpoint": f"udpin:127.0.0.1:{port}"}, "profile": "loopback",
        "record": {"directory": "tlogs"}, "status_interval_s": 0.5}}))
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)  # systemd's side
    notify.bind(str(tmp_path / "notify.sock"))
    notify.setblocking(False)
    env = dict(os.environ, PYTHONUNBUFFERED="1", NOTIFY_SOCKET=str(tmp_path / "notify.sock"),
               WATCHDOG_USEC="5000000")
    proc = subprocess.Popen([sys.executable, "-m", "dynest.tools.cli", "run", "--config",
                             "config.yaml", "--stats-out", "stats.json"], cwd=tmp_path,
                            stderr=subprocess.PIPE, text=True, env=env)
    cfg = dataclasses.replace(sim, mavlink=dataclasses.replace(sim.mavlink,
                                                               peer=f"127.0.0.1:{port}"))

    states = []

    def drain() -> None:  # as systemd does: the socket queues only net.unix.max_dgram_qlen
        while True:
            try:
                states.append(notify.recv(4096).decode())
            except BlockingIOError:
                return

    async def fly() -> int:
        async with SimEndpoint(cfg, paced=False) as ep:
            deadline = time.monotonic() + 300
            while ep.stats.rx_by_name.get("ODOMETRY", 0) < 50:
                assert proc.poll() is None, "dynest run exited early"
                assert time.monotonic() < deadline, "no odometry from dynest run"
                await ep.advance(0.02)
                await asyncio.sleep(0.002)  # real time for the other process
                drain()
            proc.send_signal(signal.SIGTERM)  # mid-flight, streams still coming
            for _ in range(100):
                await ep.advance(0.01)
                await asyncio.sleep(0.002)
                drain()
            return ep.stats.rx_by_name.get("ODOMETRY", 0)

    try:
        asyncio.run(fly())
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "Traceback" not in err and "stopping:" in err
    drain()
    notify.close()
    keys = [line.split("=")[0] for st in states for line in st.splitlines()]
    assert keys.count("READY") == 1 and keys[-1] in ("STOPPING", "STATUS")
    assert "STOPPING" in keys and keys.count("WATCHDOG") >= 3 and "STATUS" in keys
    assert keys.index("READY") < keys.index("STOPPING")
    assert (tmp_path / "stats.json").exists()
    files = sorted((tmp_path / "tlogs").glob("*.tlog"))
    assert files
    data = files[-1].read_bytes()
    # whole records only: 8-byte stamp + one MAVLink2 packet, to the last byte
    i = n = 0
    while i < len(data):
        assert data[i + 8] == 0xFD, f"record {n} does not start a MAVLink2 packet"
        plen = data[i + 9]
        signed = data[i + 10] & 0x01
        i += 8 + 12 + plen + (13 if signed else 0)
        n += 1
    assert i == len(data) and n > 1000


def test_relative_paths_go_to_the_systemd_directories():
    from dynest.companion.service import resolve_directories
    from dynest.companion.settings import ServiceSettings

    s = resolve_directories(ServiceSettings(), {"STATE_DIRECTORY": "/var/lib/dynest",
                                                "LOGS_DIRECTORY": "/var/log/dynest"})
    assert s.parameters_file == "/var/lib/dynest/parameters.yaml"
    assert s.record.directory == "/var/log/dynest/tlogs"
    assert resolve_directories(ServiceSettings(), {}) == ServiceSettings()
    absolute = dataclasses.replace(ServiceSettings(), parameters_file="/etc/dynest/p.yaml")
    assert resolve_directories(absolute, {"STATE_DIRECTORY": "/x"}).parameters_file == \
        "/etc/dynest/p.yaml"
