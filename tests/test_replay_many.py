"""Many logs: ``dynest replay DIR --jobs N`` in worker processes with a summary table, and the
pluggable executor with Dask on a local cluster.

Given a folder of logs in every format (and an empty one), when it is replayed with two
processes, then each log gets its own output folder with the same estimates as a serial run,
the table lists every log (the empty one as failed, with its reason) and the exit status is
1; the Dask executor on an in-process local cluster returns the same summaries.
"""

from __future__ import annotations

import json

import pytest

import _replay_logs as L
from dynest.tools.cli import main
from dynest.tools.replay.executors import SerialExecutor
from dynest.tools.replay.run import ReplayJob, replay_many


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    f = L.simulate(3.0, 400.0, seed=7)
    d = tmp_path_factory.mktemp("fleet")
    logs = d / "logs"
    (logs / "px4").mkdir(parents=True)
    L.write_params(f, d / "params.yaml")
    L.write_tlog(logs / "a.tlog", L.ardupilot_messages(f))
    (logs / "b.bin").write_bytes(L.dataflash_log(f).bytes())
    (logs / "px4" / "c.ulg").write_bytes(L.ulog_log(f))
    (logs / "empty.tlog").write_bytes(b"")
    return d


def test_a_folder_in_two_processes(fleet, tmp_path, capsys):
    args = ["replay", str(fleet / "logs"), "--params", str(fleet / "params.yaml"),
            "--no-plot"]
    rc = main([*args, "--out", str(tmp_path / "j2"), "--jobs", "2"])
    table = capsys.readouterr().out
    assert rc == 1  # the empty log estimated nothing
    lines = [ln for ln in table.splitlines()[2:] if ln.strip()]
    assert [ln.split()[0] for ln in lines] == ["a.tlog", "b.bin", "empty.tlog", "c.ulg"]
    assert [ln.split()[2] for ln in lines] == ["yes", "yes", "NO", "yes"]
    assert "no IMU stream" in table
    rows = json.loads((tmp_path / "j2" / "summary.json").read_text())
    assert [r["ok"] for r in rows] == [True, True, False, True]
    assert main([*args, "--out", str(tmp_path / "j1")]) == 1
    capsys.readouterr()
    for sub in ("a", "b", "px4/c"):
        a = (tmp_path / "j2" / sub / "estimates.csv").read_bytes()
        assert a == (tmp_path / "j1" / sub / "estimates.csv").read_bytes() and len(a) > 10_000


def test_dask_executor_on_a_local_cluster(fleet, tmp_path):
    pytest.importorskip("dask.distributed")  # the dev extra installs it
    from dynest.tools.replay.executors import DaskExecutor

    def jobs(out):
        return [ReplayJob(str(p), str(out / p.stem), params=str(fleet / "params.yaml"),
                          plot=False)
                for p in sorted((fleet / "logs").rglob("*.*")) if p.stat().st_size]

    ex = DaskExecutor(jobs=1, processes=False)
    try:
        got = replay_many(jobs(tmp_path / "dask"), ex)
    finally:
        ex.close()
    ref = replay_many(jobs(tmp_path / "serial"), SerialExecutor())
    assert len(got) == 3 and all(r["ok"] for r in got)
    for a, b in zip(got, ref, strict=True):
        assert (a["log"], a["estimates"], a["used"]) == (b["log"], b["estimates"], b["used"])
