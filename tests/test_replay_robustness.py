"""Replay of damaged logs: each case says what was wrong, uses what could be used, and never
raises (the CLI prints one line and exits 1 when nothing could be estimated).

Cases: gaps, duplicated and out-of-order samples, wrapped 32-bit stamps, a flight-controller
reboot inside the log, unknown messages, truncated and corrupted records, empty logs, logs
without IMU; for tlogs, DataFlash and ULog.
"""

from __future__ import annotations

import random
import struct

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

import _replay_logs as L
from dynest.tools.cli import main
from dynest.tools.replay.run import ReplayJob, replay_log


@pytest.fixture(scope="module")
def flight():
    return L.simulate(4.0, 400.0)


@pytest.fixture(scope="module")
def params(flight, tmp_path_factory):
    return L.write_params(flight, tmp_path_factory.mktemp("p") / "params.yaml")


@pytest.fixture(scope="module")
def clean(flight, params, tmp_path_factory):
    d = tmp_path_factory.mktemp("clean")
    path = L.write_tlog(d / "clean.tlog", L.ardupilot_messages(flight, imu="HIGHRES_IMU"))
    return path, _run(path, params, d)


def _run(path, params, out):
    return replay_log(ReplayJob(str(path), str(out / (path.name + ".out")), params=str(params),
                                plot=False))


def _records(path):
    """The tlog's records as bytes (stamp + packet), split on the packets' lengths."""
    data = path.read_bytes()
    out, i = [], 0
    while i < len(data):
        n = 12 + data[i + 9] if data[i + 8] == 0xFD else 8 + data[i + 9]
        out.append(data[i:i + 8 + n])
        i += 8 + n
    return out


def _mid(rec: bytes) -> int:
    return rec[15] | (rec[16] << 8) | (rec[17] << 16)


def test_byte_identical_duplicates_are_dropped_and_change_nothing(clean, params, tmp_path):
    path, ref = clean
    recs = _records(path)
    dup = []
    for k, r in enumerate(recs):
        dup.append(r)
        if k % 7 == 0:
            dup.append(r)  # the same packet twice (a router loop): same sequence number
    p = tmp_path / "dup.tlog"
    p.write_bytes(b"".join(dup))
    res = _run(p, params, tmp_path)
    assert res.ok and res.counters["link_duplicates"] == len(range(0, len(recs), 7))
    assert np.array_equal(res.table, ref.table, equal_nan=True)


def test_duplicated_and_out_of_order_samples_are_counted(flight, params, tmp_path):
    items = L.ardupilot_messages(flight, imu="HIGHRES_IMU")
    imu = [k for k, (_, m) in enumerate(items) if m.get_type() == "HIGHRES_IMU"]
    rng = random.Random(3)
    # the same sample again in a new packet (new sequence number): a duplicated stamp
    for k in sorted(rng.sample(imu[500:], 20), reverse=True):
        items.insert(k + 1, items[k])
    # neighbours swapped: the later one arrives first
    imu = [k for k, (_, m) in enumerate(items) if m.get_type() == "HIGHRES_IMU"]
    for k in rng.sample(imu[600:-2], 15):
        j = imu[imu.index(k) + 1]
        items[k], items[j] = items[j], items[k]
    res = _run(L.write_tlog(tmp_path / "ooo.tlog", items), params, tmp_path)
    assert res.ok and not res.problems
    c = res.counters
    assert c["filters_imu_duplicate"] >= 15 and c["filters_imu_backwards"] >= 10
    assert np.all(np.diff(res.table[:, 0]) > 0)  # estimates stay in time order


def test_a_gap_resets_the_filters_state_and_estimation_goes_on(flight, params, tmp_path):
    items = [(t, m) for t, m in L.ardupilot_messages(flight, imu="HIGHRES_IMU")
             if not 2.0e6 <= t < 2.8e6]  # 0.8 s of nothing
    res = _run(L.write_tlog(tmp_path / "gap.tlog", items), params, tmp_path)
    assert res.ok
    assert res.counters["filters_imu_gap_reset"] == 1
    t = res.table[:, 0]
    assert np.any(t < 2.0) and np.any(t > 3.5)
    assert np.all(np.isfinite(res.table[:, 1:22]))


def test_wrapped_32_bit_stamps(flight, params, tmp_path):
    """SERVO_OUTPUT_RAW's u32 time_usec wraps at 4294.967 s of boot time: the commands go on
    across it (unwrapped against the IMU's 64-bit time)."""
    boot = (1 << 32) - 2_500_000  # the wrap 2.5 s into the log
    items = L.ardupilot_messages(flight, boot_us=boot, imu="HIGHRES_IMU")
    res = _run(L.write_tlog(tmp_path / "wrap.tlog", items), params, tmp_path)
    assert res.ok and not res.problems and res.reboots == 0
    t = res.table[:, 0]
    assert t[0] < 4294.967 < t[-1] and np.all(np.diff(t) > 0)
    assert not any(k.startswith("filters_command") for k in res.counters)
    assert res.filter_starts == 1


def test_a_flight_controller_reboot_inside_the_log(flight, params, tmp_path):
    first = L.ardupilot_messages(flight, boot_us=60_000_000, imu="HIGHRES_IMU")
    second = L.ardupilot_messages(flight, imu="HIGHRES_IMU")  # boot time from 0 again
    p = tmp_path / "reboot.tlog"
    # record stamps go on (the recorder's clock), the FC's boot clock restarts
    _write_with_record_stamps(p, first, second)
    res = _run(p, params, tmp_path)
    assert res.ok and res.reboots == 1 and res.filter_starts == 2
    t = res.table[:, 0]
    boot1, boot2 = t[t > 30.0], t[t < 30.0]
    # each boot: the filters start after the 1 s rate window, then run to its end
    for b, end in ((boot1, 64.0), (boot2, 4.0)):
        assert len(b) > 0.9 * 2.9 * 400 and b[-1] == pytest.approx(end, abs=0.01)
    assert res.duration_s > 5.5


def _write_with_record_stamps(path, first, second):
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    parts = []
    t0 = first[0][0]
    for t, m in first:
        parts.append(struct.pack(">Q", L.UNIX0_US + t - t0) + m.pack(mav))
    off = first[-1][0] - t0 + 5_000_000
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)  # sequence numbers restart too
    for t, m in second:
        parts.append(struct.pack(">Q", L.UNIX0_US + off + t) + m.pack(mav))
    path.write_bytes(b"".join(parts))


def test_unknown_messages_are_counted_and_skipped(clean, params, tmp_path):
    path, ref = clean
    recs = _records(path)
    unknown = bytes((0xFD, 4, 0, 0, 0, 1, 1)) + (60000).to_bytes(3, "little") + b"abcd\x00\x00"
    out = []
    for k, r in enumerate(recs):
        out.append(r)
        if k % 50 == 0:
            out.append(r[:8] + unknown)
    p = tmp_path / "unknown.tlog"
    p.write_bytes(b"".join(out))
    res = _run(p, params, tmp_path)
    assert res.ok and res.counters["link_unknown_msgid"] == len(range(0, len(recs), 50))
    assert np.array_equal(res.table, ref.table, equal_nan=True)


def test_truncated_and_corrupted_records(clean, params, tmp_path):
    path, ref = clean
    recs = _records(path)
    rng = random.Random(5)
    bad = set(rng.sample(range(100, len(recs) - 1), 25))
    out = []
    for k, r in enumerate(recs):
        if k in bad:
            b = bytearray(r)
            b[8 + rng.randrange(1, len(r) - 8)] ^= 0x5A
            r = bytes(b)
        out.append(r)
    blob = b"".join(out)[:-7]  # the last record cut short
    p = tmp_path / "corrupt.tlog"
    p.write_bytes(blob)
    res = _run(p, params, tmp_path)
    assert res.ok
    c = res.counters
    assert c["link_truncated"] >= 1  # the last record (and packets cut by a bad length)
    assert c.get("link_bad_crc", 0) + c.get("link_malformed", 0) >= 20
    assert res.estimates >= ref.estimates - 30  # only the damaged IMU samples are lost


def test_empty_log_says_so(params, tmp_path, capsys):
    p = tmp_path / "empty.tlog"
    p.write_bytes(b"")
    res = _run(p, params, tmp_path)
    assert not res.ok and res.estimates == 0
    assert any("HEARTBEAT" in x for x in res.problems)
    assert any("no IMU" in x for x in res.problems)
    rc = main(["replay", str(p), "--params", str(params), "--out", str(tmp_path / "o"),
               "--no-plot"])
    out = capsys.readouterr()
    assert rc == 1 and "NOTHING ESTIMATED" in out.out and "Traceback" not in out.err


def test_log_without_imu(flight, params, tmp_path):
    items = [(t, m) for t, m in L.ardupilot_messages(flight) if m.get_type() != "RAW_IMU"]
    res = _run(L.write_tlog(tmp_path / "noimu.tlog", items), params, tmp_path)
    assert not res.ok and res.missing[0] == "imu"
    assert any(p.startswith("no IMU stream") for p in res.problems)
    assert res.streams["ATTITUDE"]["count"] > 0  # the rest was read and listed


def test_dataflash_truncated_corrupted_and_without_imu(flight, params, tmp_path):
    blob = bytearray(L.dataflash_log(flight).bytes())
    rng = random.Random(9)
    for _ in range(30):
        blob[rng.randrange(2000, len(blob) // 2)] = rng.randrange(256)  # hit a few records
    p = tmp_path / "bad.bin"
    p.write_bytes(bytes(blob[: len(blob) * 3 // 4 + 5]))  # and cut mid-record
    res = _run(p, params, tmp_path)
    assert res.ok and res.estimates > 500
    # a record without IMU: nothing to estimate, said so
    w = L.DataFlashWriter()
    for i in flight.every(50.0).tolist():
        w.add("ATT", int(flight.t_us[i]), 0, 0, 0, 0, 0, 0)
    p2 = tmp_path / "noimu.bin"
    p2.write_bytes(w.bytes())
    res = _run(p2, params, tmp_path)
    assert not res.ok and any(x.startswith("no IMU stream") for x in res.problems)


def test_dataflash_reboot_inside_the_log(flight, params, tmp_path):
    w = L.dataflash_log(flight, boot_us=30_000_000)
    L.dataflash_log(flight, writer=w, params=False)  # the FC's clock from 0 again
    p = tmp_path / "reboot.bin"
    p.write_bytes(w.bytes())
    res = _run(p, params, tmp_path)
    assert res.ok and res.reboots == 1 and res.filter_starts == 2


def test_ulog_truncated_and_not_a_log(flight, params, tmp_path):
    p = tmp_path / "cut.ulg"
    p.write_bytes(L.ulog_log(flight, truncate=1234))
    res = _run(p, params, tmp_path)
    assert res.ok and res.estimates > 1000
    q = tmp_path / "junk.bin"
    q.write_bytes(bytes(random.Random(1).randrange(256) for _ in range(5000)))
    res = _run(q, params, tmp_path)
    assert not res.ok and res.problems and res.estimates == 0
