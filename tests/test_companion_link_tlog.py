"""tlog replay link: paced (speed factor), unpaced, corrupt and truncated files."""

from __future__ import annotations

import asyncio
import struct

import pytest
from _link_helpers import GUARD_S, Collector, Encoder, imu

from dynest.companion.errors import ConfigError
from dynest.companion.link import heartbeat_message, open_link

T0_US = 1_790_000_000_000_000


def _record(stamp_us: int, packet: bytes) -> bytes:
    return struct.pack(">Q", stamp_us) + packet


def _write(path, records):
    path.write_bytes(b"".join(records))
    return path


async def _replay(spec, **options):
    link = open_link(spec, system_id=255, **options)
    col = Collector()
    await link.start(col)
    await asyncio.wait_for(link.done.wait(), GUARD_S)
    await link.close()
    return link, col.msgs


def test_unpaced_runs_fast_in_order_and_yields(tmp_path):
    enc = Encoder()
    # stamps 10 s apart: pacing would take 2000 s
    path = _write(tmp_path / "a.tlog",
                  [_record(T0_US + i * 10_000_000, enc.pack(imu(i))) for i in range(200)])

    async def main():
        link = open_link(str(path), system_id=255, batch=10)
        col = Collector()
        seen_mid = []

        async def side():
            await asyncio.sleep(0)
            seen_mid.append(len(col.msgs))

        task = asyncio.create_task(side())
        await link.start(col)
        await asyncio.wait_for(link.done.wait(), GUARD_S)
        await task
        assert [m.time_usec for m in col.msgs] == list(range(200))
        assert col.msgs[3]._timestamp == pytest.approx((T0_US + 30_000_000) * 1e-6)
        assert seen_mid and seen_mid[0] < 200  # the loop ran while the replay went on
        assert not link.send(heartbeat_message()) and link.stats.tx_dropped == 1
        assert link.stats.datagrams_rx == 200 and link.stats.packets_rx == 200
        await link.close()

    asyncio.run(main())


def test_paced_follows_stamps_with_speed(tmp_path):
    enc = Encoder()
    # 0.4 s of recording; at speed 2 at least 0.2 s of wall time
    path = _write(tmp_path / "p.tlog",
                  [_record(T0_US + i * 20_000, enc.pack(imu(i))) for i in range(21)])

    async def main():
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        link, msgs = await _replay(f"tlog:{path}", paced=True, speed=2.0)
        elapsed = loop.time() - t0
        assert [m.time_usec for m in msgs] == list(range(21))
        assert elapsed >= 0.19  # a lower bound only: a loaded machine is slower, never faster
        t0 = loop.time()
        link, msgs = await _replay(f"tlog:{path}", paced=False)
        assert len(msgs) == 21

    asyncio.run(main())


def test_paced_reanchors_on_stamps_going_backwards(tmp_path):
    enc = Encoder()
    stamps = [T0_US, T0_US + 10_000, T0_US - 3_600_000_000, T0_US - 3_600_000_000 + 10_000]
    path = _write(tmp_path / "b.tlog", [_record(s, enc.pack(imu(i))) for i, s in enumerate(stamps)])
    link, msgs = asyncio.run(asyncio.wait_for(_replay(str(path), paced=True), GUARD_S))
    assert [m.time_usec for m in msgs] == [0, 1, 2, 3]


def test_corrupt_and_truncated_records_are_counted_and_skipped(tmp_path):
    enc = Encoder()
    recs = [_record(T0_US + i * 1000, enc.pack(imu(i))) for i in range(24)]
    bad_crc = bytearray(recs[5])
    bad_crc[20] ^= 0xFF  # a payload byte: CRC fails
    bad_len = bytearray(recs[11])
    bad_len[9] = 3  # the length byte: the framing is wrong
    blob = (
        b"".join(recs[:5]) + bytes(bad_crc) + b"".join(recs[6:8])
        + b"\x01\xfd\x02garbage-between-records\xfe\x00"
        + b"".join(recs[8:11]) + bytes(bad_len) + b"".join(recs[12:23])
        + recs[23][:-5]  # truncated at the end of the file
    )
    path = tmp_path / "c.tlog"
    path.write_bytes(blob)
    link, msgs = asyncio.run(_replay(str(path)))
    st = link.stats
    expected = [i for i in range(23) if i not in (5, 11)]
    assert [m.time_usec for m in msgs] == expected
    assert st.bad_crc >= 1 and st.malformed >= 1 and st.truncated == 1
    assert st.read_errors == 0


def test_missing_tlog_and_bad_options(tmp_path):
    with pytest.raises(ConfigError, match="speed"):
        open_link(str(tmp_path / "x.tlog"), system_id=1, speed=0)

    async def main():
        link = open_link(str(tmp_path / "missing.tlog"), system_id=1)
        with pytest.raises(ConfigError, match="missing.tlog"):
            await link.start(lambda m: None)

    asyncio.run(main())


def test_empty_tlog_is_done_at_once(tmp_path):
    path = tmp_path / "e.tlog"
    path.write_bytes(b"")
    link, msgs = asyncio.run(_replay(str(path)))
    assert msgs == [] and link.stats.truncated == 0 and link.done.is_set()
