"""dynest replay on small logs of one simulated flight in each format: a tlog with ArduPilot's
stream set (RAW_IMU 400 Hz, ATTITUDE, SERVO_OUTPUT_RAW, LOCAL_POSITION_NED, GPS, no motion
capture), an ArduPilot DataFlash .bin (IMU, ATT, RCOU, GPS, XKF1, PARM) and a PX4 .ulg
(sensor_combined, vehicle_attitude, actuator_outputs, sensor_gps, vehicle_local_position).

Given each log, when it is replayed, then the streams present are found and mapped to their
roles, what is missing or degraded is said, the estimates follow the vehicle's truth as the
position source allows, the output files are written, and a second replay is identical.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import _replay_logs as L
from dynest.tools.replay.compare import estimate_arrays
from dynest.tools.replay.rows import COLUMNS
from dynest.tools.replay.run import ReplayJob, detect_format, replay_log

C = {c: i for i, c in enumerate(COLUMNS)}


@pytest.fixture(scope="module")
def flight():
    return L.simulate(4.0, 400.0)


@pytest.fixture(scope="module")
def logs(flight, tmp_path_factory):
    d = tmp_path_factory.mktemp("logs")
    L.write_params(flight, d / "params.yaml")
    L.write_tlog(d / "ap.tlog", L.ardupilot_messages(flight))
    (d / "ap.bin").write_bytes(L.dataflash_log(flight).bytes())
    (d / "px4.ulg").write_bytes(L.ulog_log(flight))
    (d / "ap_visp.bin").write_bytes(L.dataflash_log(flight, gps=False, visp_hz=50).bytes())
    (d / "px4_vio.ulg").write_bytes(L.ulog_log(flight, gps=False, odometry_hz=50))
    return d


def _replay(logs, name, tmp_path, **kw):
    return replay_log(ReplayJob(str(logs / name), str(tmp_path / name),
                                params=str(logs / "params.yaml"), plot=False, **kw))


def _truth_error(res, flight, skip_s=1.5):
    """RMSE of position and velocity against the flight's truth at the estimates' stamps
    (the ULog's clock starts 1 s into the flight)."""
    t = res.table[:, 0] - (1.0 if res.format == "ulog" else 0.0)
    keep = t >= t[0] + skip_s
    tt = flight.t_us * 1e-6
    est = estimate_arrays(res.table)
    pos = np.stack([np.interp(t[keep], tt, flight.pos[:, j]) for j in range(3)], axis=1)
    vel = np.stack([np.interp(t[keep], tt, flight.vel[:, j]) for j in range(3)], axis=1)
    return (float(np.sqrt(np.mean((est.pos_ned_m[keep] - pos) ** 2))),
            float(np.sqrt(np.mean((est.vel_ned_m_s[keep] - vel) ** 2))))


def test_formats_are_told_by_their_content(logs):
    assert detect_format(logs / "ap.tlog") == "tlog"
    assert detect_format(logs / "ap.bin") == "dataflash"
    assert detect_format(logs / "px4.ulg") == "ulog"


def test_ardupilot_style_tlog(logs, flight, tmp_path):
    res = _replay(logs, "ap.tlog", tmp_path)
    assert res.ok and not res.problems
    assert res.used == {"imu": "RAW_IMU", "attitude": "ATTITUDE",
                        "actuators": "SERVO_OUTPUT_RAW", "position": "LOCAL_POSITION_NED",
                        "reference": None}
    assert res.imu_rate_hz == pytest.approx(400.0, rel=0.01)
    # the filters start after the 1 s rate window, then tick on every IMU sample
    assert 0.95 * 2.9 * 400 <= res.estimates <= 3.1 * 400
    assert res.streams["GPS_RAW_INT"]["feeds"].startswith("gps")
    assert any("autopilot's own estimate" in d for d in res.degraded)
    assert res.comparison is None  # never against the position source itself
    assert res.filter_starts == 1 and res.reboots == 0
    pos_err, vel_err = _truth_error(res, flight)
    assert pos_err < 0.01 and vel_err < 0.05  # fixes are the truth: the filters follow them
    # the files
    out = tmp_path / "ap.tlog"
    head = (out / "estimates.csv").read_text().splitlines()
    assert head[0].split(",") == list(COLUMNS) and len(head) == res.estimates + 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["estimates"] == res.estimates and summary["used"] == res.used
    assert "RAW_IMU" in (out / "summary.txt").read_text()


def test_dataflash_bin(logs, flight, tmp_path):
    res = _replay(logs, "ap.bin", tmp_path)
    assert res.ok and not res.problems
    assert res.used == {"imu": "IMU", "attitude": "ATT", "actuators": "RCOU",
                        "position": "GPS", "reference": "XKF1"}
    assert res.streams["ZZZ1"]["feeds"] is None  # a message replay does not know: listed
    assert res.streams["IMU"]["rate_hz"] == pytest.approx(400.0, rel=0.01)
    assert any(d.startswith("position from GPS") for d in res.degraded)
    assert not any("PWM range" in d for d in res.degraded)  # motors from the PARM records
    assert 0.95 * 2.9 * 400 <= res.estimates <= 3.1 * 400
    pos_err, vel_err = _truth_error(res, flight)
    assert pos_err < 1.0 and vel_err < 1.0  # GPS-grade
    assert res.comparison["reference"]["source"] == "XKF1"
    assert res.comparison["reference"]["rmse"]["angle"] < 0.05


def test_px4_ulog(logs, flight, tmp_path):
    res = _replay(logs, "px4.ulg", tmp_path)
    assert res.ok and not res.problems
    assert res.used == {"imu": "sensor_combined", "attitude": "vehicle_attitude",
                        "actuators": "actuator_outputs", "position": "sensor_gps",
                        "reference": "vehicle_local_position"}
    assert res.imu_rate_hz == pytest.approx(400.0, rel=0.01)
    pos_err, vel_err = _truth_error(res, flight)
    assert pos_err < 1.0 and vel_err < 1.0  # about the EKF's origin (ref_lat / ref_lon)


@pytest.mark.parametrize("name, source", [("ap_visp.bin", "VISP"),
                                          ("px4_vio.ulg", "vehicle_visual_odometry")])
def test_an_external_position_source_is_preferred_and_followed(logs, flight, tmp_path, name,
                                                               source):
    res = _replay(logs, name, tmp_path)
    assert res.ok and res.used["position"] == source
    assert not any(d.startswith("position from") for d in res.degraded)
    pos_err, vel_err = _truth_error(res, flight)
    assert pos_err < 0.01 and vel_err < 0.05


def test_replay_is_deterministic(logs, tmp_path):
    for name in ("ap.tlog", "ap.bin", "px4.ulg"):
        a = _replay(logs, name, tmp_path / "a")
        b = _replay(logs, name, tmp_path / "b")
        assert a.estimates > 0
        assert np.array_equal(a.table, b.table, equal_nan=True)
        assert (tmp_path / "a" / name / "estimates.csv").read_bytes() == (
            tmp_path / "b" / name / "estimates.csv").read_bytes()


def test_status_columns_say_when_each_source_fused(logs, tmp_path):
    res = _replay(logs, "px4_vio.ulg", tmp_path)
    tab = res.table
    st = {s: tab[:, C[f"{s}_status"]] for s in ("gyro", "accel", "attitude", "position")}
    # gyro and accelerometer on every IMU tick; attitude at 100 Hz; position at 50 Hz
    assert np.mean(st["gyro"] > 0) > 0.99 and np.mean(st["accel"] > 0) > 0.99
    assert 0.15 < np.mean(st["attitude"] > 0) < 0.35
    assert 0.08 < np.mean(st["position"] > 0) < 0.2
    none = st["position"] == 0
    assert np.all(np.isnan(tab[none, C["position_innov_n_m"]]))
    fused = st["position"] == 1
    assert np.all(tab[fused, C["position_ratio"]] <= 1.0)
    assert np.all(tab[:, C["var_pos_n_m2"]] > 0) and np.all(tab[:, C["var_att_x_rad2"]] > 0)


def test_plots_are_written(logs, tmp_path):
    res = replay_log(ReplayJob(str(logs / "ap.bin"), str(tmp_path / "p"),
                               params=str(logs / "params.yaml"), plot=True))
    for name in ("position", "velocity", "attitude", "rate", "acceleration", "innovations",
                 "error_spectra"):
        p = tmp_path / "p" / f"{name}.png"
        assert p.stat().st_size > 10_000, name
        assert res.outputs[name] == str(p)
