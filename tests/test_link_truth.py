"""Ground truth is written beside the run and loadable; same seed = same streams; run_sim and
the bench work end to end."""

from __future__ import annotations

import asyncio
import dataclasses

import numpy as np
import pytest
import yaml
from _sim_harness import Harness, make_config

from dynest.tools.sim.link.truth import TruthWriter, load_truth

pytestmark = pytest.mark.udp


def test_truth_written_and_loadable(tmp_path):
    cfg = make_config()
    cfg = dataclasses.replace(cfg, truth=dataclasses.replace(cfg.truth, chunk_rows=300))

    async def main():
        async with Harness(cfg, out_dir=tmp_path) as h:
            await h.run(1.0)
            # chunks are flushed while running (memory bound)
            assert h.ep.truth_writer.flushes == 3
            assert (tmp_path / "truth.parts" / "pos_ned_m.bin").stat().st_size == 900 * 3 * 8
            imu = {m.time_usec: m for m in h.client.of_type("HIGHRES_IMU")}
        return imu

    imu = asyncio.run(main())
    assert not (tmp_path / "truth.parts").exists()
    tr = load_truth(tmp_path)
    n = len(tr["t_us"])
    assert n == 1000
    assert np.all(np.diff(tr["t_us"]) == 1000) and tr["t_us"][-1] == 1_000_000
    for name, width in (("pos_ned_m", 3), ("q_ned_from_body", 4), ("rotor_speed_rad_s", 4),
                        ("motor_command", 4), ("fc_motor_command", 4), ("wind_ned_m_s", 3)):
        assert tr[name].shape == (n, width)
    assert tr["battery_voltage_v"].shape == (n,)
    assert np.all(tr["fc_armed"] == 1) and np.all(tr["fc_mode"] == 5)
    assert np.all(np.isfinite(tr["pos_ned_m"]))
    # the streamed IMU is the recorded IMU: the row of its delivery tick, stamped in
    # HIGHRES_IMU with the measurement time (1 ms IMU latency earlier)
    k = int(np.searchsorted(tr["t_us"], 500_000))
    m = imu[int(tr["t_us"][k]) - 1000]
    assert tr["imu_accel_frd_m_s2"][k][2] == pytest.approx(m.zacc, rel=1e-6)
    # mocap samples at 300 Hz, measured 4 ms before delivery
    assert abs(len(tr["mocap_t_us"]) - 300) <= 3
    assert np.all(tr["mocap_t_us"] - tr["mocap_t_measured_us"] == 4000)
    meta = yaml.safe_load((tmp_path / "truth.yaml").read_text())
    assert meta["complete"] is True and meta["rows"] == n and meta["seed"] == 7
    assert meta["preset"] == "small_1kg"
    lumped = meta["true_lumped_parameters"]
    # the altitude tau is the plant's (no mocap latency), the roll tau adds the IMU's 1 ms
    assert lumped["roll"]["K"] > 0 and lumped["altitude"]["tau_s"] < lumped["roll"]["tau_s"]
    assert meta["sim"]["seed"] == 7 and meta["disturbances"]["wind"]["enabled"] is True
    assert meta["link_stats"]["tx_by_name"]["HIGHRES_IMU"] == 1000


def test_truth_parts_survive_a_crash(tmp_path):
    from dynest.tools.sim.samples import VehicleTruth

    w = TruthWriter(tmp_path, chunk_rows=10)
    z3 = (0.0, 0.0, 0.0)
    for k in range(25):
        tr = VehicleTruth(k, (k, 0.0, 0.0), z3, z3, (1.0, 0, 0, 0), z3, z3, z3, (1.0,) * 4,
                          (0.5,) * 4, 16.0, 5.0, z3)
        w.record(tr, None, None, (0.5,) * 4, True, 5)
    # not closed: two parts on disk, 5 rows only in memory
    tr = load_truth(tmp_path)
    assert len(tr["t_us"]) == 20 and tr["pos_ned_m"][19][0] == 19.0
    assert np.all(np.isnan(tr["imu_accel_frd_m_s2"]))
    w.close()
    assert len(load_truth(tmp_path)["t_us"]) == 25


def _imu_stream(seed: int, seconds: float = 0.5) -> list[bytes]:
    async def main():
        async with Harness(make_config(seed=seed)) as h:
            await h.run(seconds)
            return [bytes(m.get_msgbuf()) for m in h.client.of_type("HIGHRES_IMU")]

    return asyncio.run(main())


def test_same_seed_same_streams():
    a = _imu_stream(3)
    b = _imu_stream(3)
    c = _imu_stream(4)
    assert len(a) == 500
    assert a == b
    assert a != c


def test_run_sim_blocking_writes_truth(tmp_path, capsys):
    from dynest.tools.sim.link.run import run_sim

    cfg = make_config()
    cfg = dataclasses.replace(cfg, mavlink=dataclasses.replace(cfg.mavlink, peer="127.0.0.1:9"))
    assert run_sim(cfg, duration_s=0.3, out_dir=tmp_path) == 0
    err = capsys.readouterr().err
    assert "MAVLink2 on udp 127.0.0.1:" in err and "stopped at t = 0.300" in err
    assert len(load_truth(tmp_path)["t_us"]) == 300


def test_run_sim_paced_real_time(tmp_path):
    """time_scale 20: 0.5 s of sim takes about 25 ms of wall time (loose bound)."""
    import time

    from dynest.tools.sim.link.run import run_sim

    cfg = dataclasses.replace(make_config(), time_scale=20.0)
    cfg = dataclasses.replace(cfg, mavlink=dataclasses.replace(cfg.mavlink, peer="127.0.0.1:9"))
    t0 = time.perf_counter()
    run_sim(cfg, duration_s=0.5, out_dir=tmp_path)
    wall = time.perf_counter() - t0
    assert wall >= 0.5 / 20.0 * 0.9
    assert len(load_truth(tmp_path)["t_us"]) == 500


def test_bench_sim_reports_unpaced_speed(monkeypatch):
    """The bench never paces, whatever the configured time scale (here 1 = real time)."""
    from dynest.tools.bench.sim import bench_sim, format_report
    from dynest.tools.sim.link.endpoint import SimEndpoint

    async def no_pacing(self, scale):
        raise AssertionError(f"bench sim paced the simulation at time_scale {scale}")

    monkeypatch.setattr(SimEndpoint, "_run_paced", no_pacing)
    r = bench_sim(dataclasses.replace(make_config(), time_scale=1.0), duration_s=0.5)
    for key in ("realtime_factor_unpaced", "sim_seconds", "wall_seconds", "messages_sent",
                "per_message", "tick_us_median", "disturbances"):
        assert key in r
    assert "realtime_factor" not in r
    assert r["configured_time_scale"] == 1.0
    assert r["sim_seconds"] == pytest.approx(0.5)
    assert r["per_message"]["HIGHRES_IMU"]["count"] == 500
    assert r["sink_datagrams_received"] == r["datagrams_sent"] > 1000
    assert r["realtime_factor_unpaced"] > 0 and r["tick_us_median"] > 0
    assert r["disturbances"]["wind"]["enabled"] is True
    assert "x unpaced" in format_report(r)
