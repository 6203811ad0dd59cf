"""The restore journal: durable before the change, survives a restart, the first original
wins, damaged files keep what is readable and never raise."""

from __future__ import annotations

import os

import pytest

from dynest.companion.journal import JournalError, ParamJournal

REAL32, INT32 = 9, 6  # MAV_PARAM_TYPE_REAL32, MAV_PARAM_TYPE_INT32


def test_pending_survives_a_restart_until_restored(tmp_path):
    path = tmp_path / "param-journal.jsonl"
    j = ParamJournal(path)
    assert j.pending() == [] and j.errors == []
    a = j.record(1, "GUID_TIMEOUT", 3.0, REAL32)
    b = j.record(1, "GUID_OPTIONS", 0.0, INT32)
    assert [(e.name, e.value, e.param_type) for e in j.pending()] == [
        ("GUID_TIMEOUT", 3.0, REAL32), ("GUID_OPTIONS", 0.0, INT32)]
    after_crash = ParamJournal(path)  # a new process reads what the crashed one wrote
    assert after_crash.pending() == [a, b] and after_crash.errors == []
    assert [tuple(e) for e in after_crash.pending()] == [  # MemoryJournal's shape
        (1, "GUID_TIMEOUT", 3.0, REAL32), (1, "GUID_OPTIONS", 0.0, INT32)]
    assert after_crash.restored("GUID_TIMEOUT") is True
    assert after_crash.restored("GUID_TIMEOUT") is False  # nothing pending for it any more
    assert ParamJournal(path).pending() == [b]
    assert after_crash.restored("GUID_OPTIONS") is True
    assert after_crash.pending() == [] and path.read_bytes() == b""  # emptied
    assert ParamJournal(path).pending() == []


def test_the_first_original_wins(tmp_path):
    j = ParamJournal(tmp_path / "j.jsonl")
    first = j.record(1, "GUID_TIMEOUT", 3.0, REAL32)
    # the service restarted while the test value was still set, and reads 0.4 as "original"
    again = ParamJournal(tmp_path / "j.jsonl").record(1, "GUID_TIMEOUT", 0.4, REAL32)
    assert again == first and again.value == 3.0
    assert [e.value for e in ParamJournal(tmp_path / "j.jsonl").pending()] == [3.0]
    # after the restore a new test records afresh
    j = ParamJournal(tmp_path / "j.jsonl")
    j.restored("GUID_TIMEOUT")
    assert j.record(1, "GUID_TIMEOUT", 2.5, REAL32).value == 2.5


def test_systems_are_kept_apart(tmp_path):
    j = ParamJournal(tmp_path / "j.jsonl")
    j.record(1, "GUID_OPTIONS", 0.0, INT32)
    j.record(2, "GUID_OPTIONS", 8.0, INT32)
    assert [e.system_id for e in j.pending()] == [1, 2]
    assert j.restored("GUID_OPTIONS", system_id=2) is True
    assert [e.system_id for e in ParamJournal(tmp_path / "j.jsonl").pending()] == [1]
    assert j.pending(system_id=2) == [] and len(j.pending(system_id=1)) == 1


def test_record_is_fsynced_before_it_returns(tmp_path, monkeypatch):
    path = tmp_path / "j.jsonl"
    synced = []
    real = os.fsync

    def fsync(fd):
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        return real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    j = ParamJournal(path)
    j.record(1, "GUID_TIMEOUT", 3.0, REAL32)
    assert synced == [str(path), str(tmp_path)]  # the file, then the new directory entry
    synced.clear()
    j.record(1, "GUID_OPTIONS", 0.0, INT32)
    assert synced == [str(path)]


def test_an_unwritable_journal_refuses_the_change(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    j = ParamJournal(blocker / "j.jsonl")  # its directory is a file: reading is fine (absent)
    assert j.pending() == []
    with pytest.raises(JournalError, match="GUID_TIMEOUT must not be changed"):
        j.record(1, "GUID_TIMEOUT", 3.0, REAL32)
    assert j.pending() == []


def test_a_truncated_last_line_keeps_the_rest(tmp_path):
    path = tmp_path / "j.jsonl"
    j = ParamJournal(path)
    j.record(1, "GUID_TIMEOUT", 3.0, REAL32)
    j.record(1, "GUID_OPTIONS", 0.0, INT32)
    data = path.read_bytes()
    cut = data[: len(data) - 20]  # the crash cut the second line short
    path.write_bytes(cut)
    j2 = ParamJournal(path)
    assert [e.name for e in j2.pending()] == ["GUID_TIMEOUT"]
    assert len(j2.errors) == 1 and "line 2: truncated" in j2.errors[0]
    assert (tmp_path / "j.jsonl.corrupt").read_bytes() == cut
    # the journal was rewritten clean: a new record does not glue onto the partial line
    j2.record(1, "GUID_OPTIONS", 0.0, INT32)
    j3 = ParamJournal(path)
    assert [e.name for e in j3.pending()] == ["GUID_TIMEOUT", "GUID_OPTIONS"]
    assert j3.errors == []


def test_corrupt_lines_are_skipped_and_named(tmp_path):
    path = tmp_path / "j.jsonl"
    j = ParamJournal(path)
    j.record(1, "GUID_TIMEOUT", 3.0, REAL32)
    j.record(1, "GUID_OPTIONS", 0.0, INT32)
    j.record(1, "ATC_RAT_RLL_P", 0.135, REAL32)
    lines = path.read_bytes().splitlines(keepends=True)
    lines[1] = lines[1].replace(b'"value":0.0', b'"value":8.0')  # bit rot: checksum fails
    lines.insert(2, b"\x00\xff garbage\n")
    lines.append(b'{"op":"launch","seq":9,"crc":0}\n')
    path.write_bytes(b"".join(lines))
    j2 = ParamJournal(path)
    assert [(e.name, e.value) for e in j2.pending()] == [("GUID_TIMEOUT", 3.0),
                                                        ("ATC_RAT_RLL_P", 0.135)]
    assert [e.split(f"{path}, ", 1)[1] for e in j2.errors] == [
        "line 2: checksum mismatch; skipped", "line 3: not a JSON line; skipped",
        "line 5: checksum mismatch; skipped"]


@pytest.mark.parametrize("content", [b"\x00" * 64, b"{}\n[]\n", b"no newline at all"])
def test_a_file_of_garbage_never_raises(tmp_path, content):
    path = tmp_path / "j.jsonl"
    path.write_bytes(content)
    j = ParamJournal(path)
    assert j.pending() == [] and j.errors
    j.record(1, "GUID_TIMEOUT", 3.0, REAL32)
    assert [e.name for e in ParamJournal(path).pending()] == ["GUID_TIMEOUT"]


def test_an_unreadable_journal_is_an_error_not_a_crash(tmp_path):
    (tmp_path / "j.jsonl").mkdir()  # a directory where the file should be
    j = ParamJournal(tmp_path / "j.jsonl")
    assert j.pending() == [] and "cannot read the restore journal" in j.errors[0]
    with pytest.raises(JournalError):
        j.record(1, "GUID_TIMEOUT", 3.0, REAL32)


@pytest.mark.parametrize(("args", "fragment"), [
    ((0, "GUID_TIMEOUT", 3.0, REAL32), "system_id"),
    ((1, "", 3.0, REAL32), "name"),
    ((1, "A_NAME_LONGER_THAN_16", 3.0, REAL32), "name"),
    ((1, "GUID\u00e9", 3.0, REAL32), "name"),
    ((1, "GUID_TIMEOUT", float("nan"), REAL32), "finite"),
    ((1, "GUID_TIMEOUT", 3.0, 11), "param_type"),
])
def test_bad_arguments_are_refused(tmp_path, args, fragment):
    j = ParamJournal(tmp_path / "j.jsonl")
    with pytest.raises(ValueError, match=fragment):
        j.record(*args)
    assert not (tmp_path / "j.jsonl").exists()


def test_matches_compares_as_the_wire_float32(tmp_path):
    import struct

    e = ParamJournal(tmp_path / "j.jsonl").record(1, "ATC_RAT_RLL_P", 0.135, REAL32)
    wire = struct.unpack("<f", struct.pack("<f", 0.135))[0]
    assert wire != 0.135 and e.matches(wire) and e.matches(0.135)
    assert not e.matches(0.1351)


def test_a_drop_in_for_the_sessions_memory_journal(tmp_path):
    """The identification session's in-memory journal and this one agree, call for call."""
    from dynest.companion.identify_session import MemoryJournal

    mem, disk = MemoryJournal(), ParamJournal(tmp_path / "j.jsonl")
    calls = [("record", (1, "GUID_TIMEOUT", 3.0, REAL32)), ("record", (1, "GUID_OPTIONS", 0.0,
                                                                        INT32)),
             ("record", (1, "GUID_TIMEOUT", 0.4, REAL32)), ("record", (2, "GUID_OPTIONS", 8.0,
                                                                        INT32)),
             ("restored", ("GUID_OPTIONS", 1)), ("restored", ("GUID_TIMEOUT",)),
             ("record", (1, "GUID_TIMEOUT", 2.0, REAL32))]
    for op, args in calls:
        getattr(mem, op)(*args)
        getattr(disk, op)(*args)
        assert sorted(map(tuple, disk.pending())) == sorted(mem.pending())
    assert sorted(map(tuple, ParamJournal(tmp_path / "j.jsonl").pending())) == sorted(
        mem.pending())
