"""Serial link: the reader / writer thread bridge over a pty pair (needs pyserial)."""

from __future__ import annotations

import asyncio
import os
import tty

import pytest
from _link_helpers import GUARD_S, Collector, Encoder, imu

from dynest.companion.errors import ConfigError
from dynest.companion.link import heartbeat_message, open_link
from dynest.companion.link import mavlink2 as M
from dynest.companion.link import serial as serial_mod


def _have_pyserial() -> bool:
    try:
        import serial  # noqa: F401
    except ImportError:
        return False
    return True


needs_pyserial = pytest.mark.skipif(
    not _have_pyserial(), reason="pyserial is an optional extra (pip install 'dynest[serial]')"
)


@needs_pyserial
def test_serial_bridge_over_a_pty():
    master, slave = os.openpty()
    tty.setraw(master)
    path = os.ttyname(slave)

    async def main():
        link = open_link(f"serial:{path}:921600", system_id=255)
        assert link.baud == 921600
        col = Collector()
        await link.start(col)
        enc = Encoder(1, 1)
        blob = b"\x00\x13noise" + b"".join(enc.pack(imu(i)) for i in range(30))
        for i in range(0, len(blob), 100):  # arrives in pieces
            os.write(master, blob[i:i + 100])
        await col.wait_count(30)
        assert [m.time_usec for m in col.msgs] == list(range(30))
        assert link.stats.malformed == 1
        assert link.send(heartbeat_message())
        dec = M.MAVLink(None)
        got = []
        loop = asyncio.get_running_loop()
        while not got:
            chunk = await asyncio.wait_for(loop.run_in_executor(None, os.read, master, 512),
                                           GUARD_S)
            got = dec.parse_buffer(chunk) or []
        assert got[0].get_type() == "HEARTBEAT" and got[0].get_srcSystem() == 255
        await link.close()
        assert link.done.is_set()
        assert not link.send(heartbeat_message())

    try:
        asyncio.run(asyncio.wait_for(main(), 2 * GUARD_S))
    finally:
        os.close(master)
        os.close(slave)


@needs_pyserial
def test_serial_missing_device_is_a_config_error(tmp_path):
    async def main():
        link = open_link("/dev/ttyDOESNOTEXIST9:57600", system_id=1)
        with pytest.raises(ConfigError, match="ttyDOESNOTEXIST9"):
            await link.start(lambda m: None)

    asyncio.run(main())


def test_missing_pyserial_gives_a_clear_error(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def fake_import(name, *a, **k):
        if name == "serial":
            raise ImportError("no serial")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    with pytest.raises(ConfigError, match=r"dynest\[serial\]"):
        serial_mod._require_pyserial()
