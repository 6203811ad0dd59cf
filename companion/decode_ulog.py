"""PX4 ULog topics -> the same typed samples as the MAVLink edge.

=========================  ==========================================  ====================
topic (instance 0)         sample                                      time
=========================  ==========================================  ====================
sensor_combined            ImuSample (gyro_rad, accelerometer_m_s2,    timestamp (+ accel
                           FRD)                                        relative offset)
vehicle_attitude           AttitudeSample (q: w x y z, NED <- FRD)     timestamp_sample
actuator_outputs           MotorOutputSample (output[] PWM us)         timestamp
vehicle_visual_odometry    PositionSample (position, NED; std from     timestamp_sample
                           position_variance)
sensor_gps /               PositionSample (lat / lon / alt -> NED      timestamp_sample or
vehicle_gps_position       about the first fix; std from eph / epv)    timestamp
vehicle_local_position     ReferenceSample (x y z, vx vy vz; the       timestamp_sample
                           autopilot's estimate), or PositionSample
                           as the fall-back source
=========================  ==========================================  ====================

Each function takes one topic's columns (a mapping of field name -> numpy array, as pyulog's
``ULog.Data.data`` holds them) and returns ``(t_us, samples)`` with rows that cannot be
used (non-finite values, missing fields) dropped and counted in ``rejected``. Pure: the file
is read by the replay tool (pyulog, the ``ulog`` extra).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping

import numpy as np

from dynest.companion.decode import normalise_pwm, output_scales
from dynest.companion.decode_dataflash import ReferenceSample, geodetic_to_ned
from dynest.companion.profiles import OutputMap
from dynest.companion.samples import (
    AttitudeSample,
    ImuSample,
    MotorOutputSample,
    PositionSample,
    make_imu_sample,
)
from dynest.filters.quat import euler_from_quat

__all__ = ["ULOG_TOPICS", "ekf_origin", "imu_samples", "attitude_samples", "output_samples",
           "odometry_samples", "gps_samples", "local_position_samples", "reference_samples"]

Columns = Mapping[str, np.ndarray]

# topic -> the stream it feeds (for the inventory)
ULOG_TOPICS = {
    "sensor_combined": "imu", "vehicle_attitude": "attitude", "actuator_outputs": "actuators",
    "vehicle_visual_odometry": "position", "sensor_gps": "position",
    "vehicle_gps_position": "position", "vehicle_local_position": "reference",
}


def _cols(d: Columns, names: tuple[str, ...], rejected: Counter, what: str):
    try:
        return [np.asarray(d[n], dtype=np.float64) for n in names]
    except KeyError as exc:
        rejected[f"{what}_fields_missing"] += 1
        raise _Missing(str(exc)) from None


class _Missing(Exception):
    pass


def _time(d: Columns, prefer_sample: bool = True) -> np.ndarray:
    if prefer_sample and "timestamp_sample" in d:
        t = np.asarray(d["timestamp_sample"], dtype=np.int64)
        if t.size and np.all(t > 0):
            return t
    return np.asarray(d["timestamp"], dtype=np.int64)


def _finite(rows: np.ndarray, rejected: Counter, what: str) -> np.ndarray:
    ok = np.all(np.isfinite(rows), axis=1)
    bad = int(ok.size - np.count_nonzero(ok))
    if bad:
        rejected[f"{what}_non_finite"] += bad
    return ok


def imu_samples(d: Columns, rejected: Counter) -> tuple[np.ndarray, list[ImuSample]]:
    try:
        v = _cols(d, tuple(f"accelerometer_m_s2[{i}]" for i in range(3))
                  + tuple(f"gyro_rad[{i}]" for i in range(3)), rejected, "imu")
    except _Missing:
        return np.zeros(0, np.int64), []
    t = np.asarray(d["timestamp"], dtype=np.int64)
    rows = np.column_stack(v)
    ok = _finite(rows, rejected, "imu")
    t, rows = t[ok], rows[ok]
    return t, [make_imu_sample(ti, (r[0], r[1], r[2]), (r[3], r[4], r[5]))
               for ti, r in zip(t.tolist(), rows.tolist(), strict=True)]


def attitude_samples(d: Columns, rejected: Counter) -> tuple[np.ndarray, list[AttitudeSample]]:
    try:
        v = _cols(d, tuple(f"q[{i}]" for i in range(4)), rejected, "attitude")
    except _Missing:
        return np.zeros(0, np.int64), []
    t = _time(d)
    rows = np.column_stack(v)
    ok = _finite(rows, rejected, "attitude")
    t, rows = t[ok], rows[ok]
    return t, [AttitudeSample(ti, (r[0], r[1], r[2], r[3]))
               for ti, r in zip(t.tolist(), rows.tolist(), strict=True)]


def output_samples(d: Columns, outputs: OutputMap,
                   rejected: Counter) -> tuple[np.ndarray, list[MotorOutputSample]]:
    try:
        v = _cols(d, tuple(f"output[{c - 1}]" for c in outputs.channels), rejected, "actuator")
    except _Missing:
        return np.zeros(0, np.int64), []
    t = np.asarray(d["timestamp"], dtype=np.int64)
    rows = np.column_stack(v)
    ok = _finite(rows, rejected, "actuator")
    lo, sc = output_scales(outputs)
    ts, out = [], []
    for ti, r in zip(t[ok].tolist(), rows[ok].tolist(), strict=True):
        s = normalise_pwm(ti, r, lo, sc)
        if s is None:
            rejected["actuator_out_of_range"] += 1
            continue
        ts.append(ti)
        out.append(s)
    return np.asarray(ts, dtype=np.int64), out


def _positions(t: np.ndarray, rows: np.ndarray, std: np.ndarray | None, latency_us: int,
               std_m: float | None) -> list[PositionSample]:
    out = []
    stds = std.tolist() if std is not None else [None] * len(t)
    for ti, r, s in zip(t.tolist(), rows.tolist(), stds, strict=True):
        if std_m is not None:
            s = std_m
        elif s is not None and not (math.isfinite(s) and s > 0.0):
            s = None
        out.append(PositionSample(ti - latency_us, (r[0], r[1], r[2]), s))
    return out


def odometry_samples(d: Columns, rejected: Counter, *, latency_us: int = 0,
                     std_m: float | None = None) -> tuple[np.ndarray, list[PositionSample]]:
    try:
        v = _cols(d, tuple(f"position[{i}]" for i in range(3)), rejected, "position")
    except _Missing:
        return np.zeros(0, np.int64), []
    t = _time(d)
    rows = np.column_stack(v)
    ok = _finite(rows, rejected, "position")
    std = None
    if all(f"position_variance[{i}]" in d for i in range(3)):
        var = np.column_stack([np.asarray(d[f"position_variance[{i}]"], np.float64)
                               for i in range(3)])
        std = np.sqrt(np.mean(var, axis=1))[ok]
    t = t[ok] - latency_us
    return t, _positions(t + latency_us, rows[ok], std, latency_us, std_m)


def gps_samples(d: Columns, rejected: Counter, *, latency_us: int = 0,
                std_m: float | None = None, default_std_m: float = 1.5,
                origin: tuple[float, float, float] | None = None,
                ) -> tuple[np.ndarray, list[PositionSample]]:
    """GPS fixes in NED about ``origin`` (the EKF's: vehicle_local_position ref_lat /
    ref_lon / ref_alt, see :func:`ekf_origin`), else about the first fix."""
    if "latitude_deg" in d:  # PX4 >= 1.14
        names, scale = ("latitude_deg", "longitude_deg", "altitude_msl_m"), (1.0, 1.0, 1.0)
    else:
        names, scale = ("lat", "lon", "alt"), (1e-7, 1e-7, 1e-3)
    try:
        v = _cols(d, names, rejected, "position")
    except _Missing:
        return np.zeros(0, np.int64), []
    geo = np.column_stack([c * s for c, s in zip(v, scale, strict=True)])
    t = _time(d)
    ok = _finite(geo, rejected, "position")
    if "fix_type" in d:
        fix = np.asarray(d["fix_type"]) >= 3
        nf = int(np.count_nonzero(ok & ~fix))
        if nf:
            rejected["gps_no_3d_fix"] += nf
        ok &= fix
    t, geo = t[ok], geo[ok]
    if not len(t):
        return t, []
    if origin is None:
        origin = tuple(float(x) for x in geo[0])
    ned = np.array([geodetic_to_ned(a, b, c, origin) for a, b, c in geo.tolist()])
    std = None
    if "eph" in d and "epv" in d:
        h = np.asarray(d["eph"], np.float64)[ok]
        vv = np.asarray(d["epv"], np.float64)[ok]
        std = np.sqrt((2.0 * h * h + vv * vv) / 3.0)
    else:
        std = np.full(len(t), default_std_m)
    return t - latency_us, _positions(t, ned, std, latency_us, std_m)


def ekf_origin(local: Columns | None) -> tuple[float, float, float] | None:
    """The EKF's origin from vehicle_local_position's ref_lat / ref_lon / ref_alt."""
    if local is None or not all(k in local for k in ("ref_lat", "ref_lon", "ref_alt")):
        return None
    for la, lo, al in zip(local["ref_lat"], local["ref_lon"], local["ref_alt"], strict=True):
        if math.isfinite(la) and math.isfinite(lo) and (la or lo):
            return float(la), float(lo), float(al)
    return None


def local_position_samples(d: Columns, rejected: Counter, *, latency_us: int = 0,
                           std_m: float | None = None) -> tuple[np.ndarray, list[PositionSample]]:
    """The autopilot's estimate as the position source (the last resort)."""
    try:
        v = _cols(d, ("x", "y", "z"), rejected, "position")
    except _Missing:
        return np.zeros(0, np.int64), []
    t = _time(d)
    rows = np.column_stack(v)
    ok = _finite(rows, rejected, "position")
    return t[ok] - latency_us, _positions(t[ok], rows[ok], None, latency_us, std_m)


def reference_samples(local: Columns | None,
                      attitude: Columns | None) -> list[ReferenceSample]:
    """vehicle_local_position (+ vehicle_attitude, interpolated to its stamps) as the
    autopilot's estimate for comparison."""
    if local is None or not all(k in local for k in ("x", "y", "z", "vx", "vy", "vz")):
        return []
    t = _time(local)
    pos = np.column_stack([np.asarray(local[k], np.float64) for k in ("x", "y", "z")])
    vel = np.column_stack([np.asarray(local[k], np.float64) for k in ("vx", "vy", "vz")])
    rpy = np.full((len(t), 3), np.nan)
    if attitude is not None and all(f"q[{i}]" in attitude for i in range(4)) and len(t):
        ta = _time(attitude)
        q = np.column_stack([np.asarray(attitude[f"q[{i}]"], np.float64) for i in range(4)])
        if len(ta) > 1:
            e = np.array([euler_from_quat(tuple(r)) for r in q.tolist()])
            e[:, 2] = np.unwrap(e[:, 2])
            rpy = np.column_stack([np.interp(t, ta, e[:, i]) for i in range(3)])
    return [ReferenceSample(ti, tuple(p), tuple(v), tuple(a))
            for ti, p, v, a in zip(t.tolist(), pos.tolist(), vel.tolist(), rpy.tolist(),
                                   strict=True)]
