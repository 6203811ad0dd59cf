"""TlogRecorder: records read back by pymavlink and by the tlog link, rotation, errors."""

from __future__ import annotations

import asyncio
import os

import pytest
from _link_helpers import Collector, imu
from pymavlink import mavutil

from dynest.companion.errors import ConfigError
from dynest.companion.link import heartbeat_message, memory_pair, open_link
from dynest.companion.recorder import TlogRecorder


class _Clock:
    def __init__(self, t: float = 1_790_000_000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def _read_pymavlink(path):
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    out = []
    try:
        while (m := conn.recv_msg()) is not None:
            out.append(m)
    finally:
        conn.close()
    return out


async def _replay(path):
    link = open_link(str(path), system_id=255)
    col = Collector()
    await link.start(col)
    await asyncio.wait_for(link.done.wait(), 30)
    await link.close()
    return col.msgs, link.stats


def _record_session(rec, n, clock):
    async def main():
        a, b = memory_pair()
        b.taps.append(rec.record)
        rb = Collector()
        await a.start(lambda m: None)
        await b.start(rb)
        for i in range(n):
            a.send(imu(i))
            clock.t += 0.001
            if i % 10 == 0:
                b.send(heartbeat_message())
        await rb.wait_count(n)
        await a.close()
        await b.close()

    asyncio.run(main())


def test_record_and_read_back_with_pymavlink_and_tlog_link(tmp_path):
    clock = _Clock()
    rec = TlogRecorder(tmp_path, clock=clock)
    _record_session(rec, 200, clock)
    rec.close()
    assert len(rec.files) == 1 and rec.files[0] == rec.current_path
    assert rec.current_path.name == "dynest-20260921-141320-000.tlog"
    assert rec.records == 220 and rec.errors == 0
    assert rec.bytes_written == os.path.getsize(rec.current_path)

    ours = _read_pymavlink(rec.current_path)
    types = [m.get_type() for m in ours]
    assert types.count("HIGHRES_IMU") == 200 and types.count("HEARTBEAT") == 20
    assert [m.time_usec for m in ours if m.get_type() == "HIGHRES_IMU"] == list(range(200))
    assert {m.get_srcSystem() for m in ours if m.get_type() == "HEARTBEAT"} == {255}  # ours
    assert ours[0]._timestamp == pytest.approx(1_790_000_000.0)
    assert ours[-1]._timestamp == pytest.approx(1_790_000_000.2, abs=1e-3)

    replayed, st = asyncio.run(_replay(rec.current_path))
    assert [(m.get_type(), bytes(m.get_msgbuf())) for m in replayed] == [
        (m.get_type(), bytes(m.get_msgbuf())) for m in ours
    ]
    assert [m._timestamp for m in replayed] == pytest.approx([m._timestamp for m in ours])
    assert st.packets_rx == 220 and st.malformed == st.truncated == 0


def test_rotation_and_pruning(tmp_path):
    clock = _Clock()
    (tmp_path / "other.tlog").write_bytes(b"")  # not ours: never touched
    rec = TlogRecorder(tmp_path, clock=clock, max_bytes=8192, max_files=3)
    _record_session(rec, 600, clock)
    rec.close()
    files = rec.files
    assert len(files) == 3 and (tmp_path / "other.tlog").exists()
    assert rec.files_opened > 3
    assert files[-1] == rec.current_path
    assert all(os.path.getsize(p) <= 8192 for p in files)
    seen = []
    for p in files:
        msgs = _read_pymavlink(p)
        assert msgs, p
        replayed, st = asyncio.run(_replay(p))
        assert len(replayed) == len(msgs) and st.truncated == 0
        seen += [m.time_usec for m in msgs if m.get_type() == "HIGHRES_IMU"]
    assert seen == list(range(seen[0], 600))  # the newest files, contiguous to the end


def test_close_mid_stream_leaves_a_complete_file_and_flush(tmp_path):
    clock = _Clock()
    rec = TlogRecorder(tmp_path, clock=clock, flush_interval_s=1000.0)
    a, _ = memory_pair()
    pkts = [a.codec.pack(imu(i)) for i in range(50)]
    for p in pkts[:20]:
        rec.record(p, False)
    assert rec.flush()
    assert len(_read_pymavlink(rec.current_path)) == 20
    for p in pkts[20:]:
        rec.record(p, True)
    rec.close()
    rec.close()  # idempotent
    rec.record(pkts[0], False)
    assert rec.dropped == 1
    data = rec.current_path.read_bytes()
    assert len(data) == sum(8 + len(p) for p in pkts)
    assert [m.time_usec for m in _read_pymavlink(rec.current_path)] == list(range(50))


def test_flush_interval_follows_the_clock(tmp_path):
    clock = _Clock()
    rec = TlogRecorder(tmp_path, clock=clock, flush_interval_s=0.5)
    a, _ = memory_pair()
    rec.record(a.codec.pack(imu(0)))
    clock.t += 0.6
    rec.record(a.codec.pack(imu(1)))  # due: handed to the writer
    assert rec.flush()
    assert len(_read_pymavlink(rec.current_path)) == 2
    rec.close()


def test_disk_full_is_counted_logged_once_and_stops(tmp_path, caplog):
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full on this system")
    clock = _Clock()
    rec = TlogRecorder(tmp_path, clock=clock, flush_interval_s=1000.0)
    a, _ = memory_pair()
    p = a.codec.pack(imu(0))
    rec.record(p)  # names the file; the writer has not opened it yet
    rec.current_path.symlink_to("/dev/full")  # so the write hits ENOSPC
    for _ in range(4):
        rec.record(p)
    rec.flush()
    for _ in range(5):
        rec.record(p)  # after the failure: refused, never raises
    rec.close()
    assert rec.errors == 1 and rec.stopped and rec.dropped == 5
    assert rec.records == 5 and rec.bytes_written == 0
    assert sum("recording stopped" in r.message for r in caplog.records) == 1


def test_existing_file_name_is_never_overwritten(tmp_path):
    clock = _Clock()
    taken = tmp_path / "dynest-20260921-141320-000.tlog"
    taken.write_bytes(b"old")
    rec = TlogRecorder(tmp_path, clock=clock)
    a, _ = memory_pair()
    rec.record(a.codec.pack(imu(0)))
    rec.close()
    assert rec.current_path.name == "dynest-20260921-141320-001.tlog"
    assert taken.read_bytes() == b"old"


def test_bad_directory_is_a_config_error(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(ConfigError, match="cannot create"):
        TlogRecorder(f / "sub")
    with pytest.raises(ConfigError, match="max_files"):
        TlogRecorder(tmp_path, max_files=0)
