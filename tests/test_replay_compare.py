"""Comparison of replayed estimates: against truth (the simulator's truth.npz), against a
reference CSV the user names, and the command line's answers to bad input.

Given a log of a simulated flight and that flight's truth written as the simulator writes it,
when it is replayed with ``--truth``, then the RMSE table's figures are the RMSE of the
estimates against that truth computed here independently; a reference CSV equal to the truth
gives the same position RMSE; the progress callback runs from 0 to 1; bad flags give one line.
"""

from __future__ import annotations

import numpy as np
import pytest

import _replay_logs as L
from dynest.tools.cli import main
from dynest.tools.replay.compare import estimate_arrays
from dynest.tools.replay.rows import COLUMNS
from dynest.tools.replay.run import ReplayJob, replay_log


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    f = L.simulate(4.0, 400.0, seed=11, trajectory="figure_eight")
    d = tmp_path_factory.mktemp("cmp")
    L.write_params(f, d / "params.yaml")
    log = d / "fig8.bin"
    log.write_bytes(L.dataflash_log(f, gps=False, visp_hz=50).bytes())
    # the truth as the simulator's TruthWriter names it (a row per IMU sample here)
    n = len(f.t_us)
    np.savez(d / "truth.npz", t_us=f.t_us, pos_ned_m=f.pos, vel_ned_m_s=f.vel,
             accel_ned_m_s2=np.gradient(f.vel, f.t_us * 1e-6, axis=0), q_ned_from_body=f.q,
             omega_frd_rad_s=np.zeros((n, 3)))
    ref = d / "ref.csv"
    with open(ref, "w") as fh:
        fh.write("t_s,pos_n_m,pos_e_m,pos_d_m\n")
        for t, p in zip(f.t_us * 1e-6, f.pos, strict=True):
            fh.write(f"{t:.6f},{float(p[0])!r},{float(p[1])!r},{float(p[2])!r}\n")
    return f, d, log, ref


def test_rmse_against_truth_is_the_rmse(case, tmp_path):
    f, d, log, _ = case
    res = replay_log(ReplayJob(str(log), str(tmp_path), params=str(d / "params.yaml"),
                               plot=True, truth=str(d / "truth.npz")))
    assert (tmp_path / "truth_error_spectra.png").stat().st_size > 10_000
    tr = res.comparison["truth"]
    est = estimate_arrays(res.table)
    t = est.t_us
    # the comparison skips 2 s after each discontinuity (the filters' start, a position
    # reset: reset_counter moves)
    rc = res.table[:, COLUMNS.index("reset_counter")]
    t_start = t[np.flatnonzero(np.r_[True, np.diff(rc) != 0])[-1]]
    keep = t >= t_start + 2_000_000
    pos = np.stack([np.interp(t[keep], f.t_us, f.pos[:, j]) for j in range(3)], axis=1)
    mine = np.sqrt(np.mean((est.pos_ned_m[keep] - pos) ** 2, axis=0))
    assert tr["samples"] == int(np.count_nonzero(keep))
    assert tr["per_axis"]["pos"] == pytest.approx(mine.tolist(), rel=1e-9)
    assert 0 < tr["rmse"]["pos"] < 0.02
    text = (tmp_path / "summary.txt").read_text()
    assert "vs truth" in text and "mean pos [m]" in text


def test_a_named_reference_csv(case, tmp_path):
    f, d, log, ref = case
    a = replay_log(ReplayJob(str(log), str(tmp_path / "a"), params=str(d / "params.yaml"),
                             plot=False, reference=str(ref), truth=str(d / "truth.npz")))
    r = a.comparison["reference"]
    assert r["source"] == str(ref) and set(r["rmse"]) == {"pos"}  # only the columns given
    assert r["rmse"]["pos"] == pytest.approx(a.comparison["truth"]["rmse"]["pos"], rel=1e-3)


def test_progress_runs_to_the_end(case, tmp_path):
    from dynest.tools.replay.dataflash import replay_dataflash
    from dynest.tools.replay.run import load_inputs

    f, d, log, _ = case
    seen = []
    s, fc, m = load_inputs(str(d / "params.yaml"), None)
    res = replay_dataflash(log, s, fc, m, progress=seen.append)
    assert res.ok and seen[-1] == 1.0 and seen == sorted(seen)


def test_bad_input_on_the_command_line(case, tmp_path, capsys):
    f, d, log, _ = case
    assert main(["replay", str(log), "--out", str(tmp_path / "x"),
                 "--params", str(tmp_path / "missing.yaml")]) == 2
    assert "is not a file" in capsys.readouterr().err
    assert main(["replay", str(log), "--out", str(tmp_path / "x"), "--config",
                 str(tmp_path / "none.yaml")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("dynest: error:") and "Traceback" not in err
    assert main(["replay", str(log), "--out", str(tmp_path / "x"), "--no-plot",
                 "--params", str(d / "params.yaml"), "--position", "GPSX"]) == 2
    assert "unknown position source 'GPSX'" in capsys.readouterr().err
    assert main(["replay", str(log), "--out", str(tmp_path / "x"), "--no-plot",
                 "--params", str(d / "params.yaml"), "--position", "att_pos_mocap"]) == 2
    assert "not a position source of a DataFlash log" in capsys.readouterr().err
    assert main(["replay", str(tmp_path), "--out", str(tmp_path / "y"),
                 "--params", str(d / "params.yaml")]) == 2
    assert "no .tlog, .bin or .ulg" in capsys.readouterr().err


def test_parquet_needs_pyarrow_or_writes_it(case, tmp_path):
    f, d, log, _ = case
    job = ReplayJob(str(log), str(tmp_path), params=str(d / "params.yaml"), plot=False,
                    table_format="parquet")
    try:
        import pyarrow.parquet as pq
    except ImportError:
        from dynest.companion.errors import DynestError

        with pytest.raises(DynestError, match="pyarrow"):
            replay_log(job)
        return
    res = replay_log(job)
    t = pq.read_table(tmp_path / "estimates.parquet")
    assert t.num_rows == res.estimates
