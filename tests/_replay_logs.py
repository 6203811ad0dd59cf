"""Small flight logs for the replay tests, made from the simulator (seeded): a tlog, an
ArduPilot DataFlash ``.bin`` and a PX4 ``.ulg`` of the same flight, with ArduPilot-style
(200-400 Hz IMU, GPS, no motion capture) and PX4-style stream sets.

:func:`simulate` flies the simulated vehicle and keeps one row per IMU sample; the writers
encode those rows as each autopilot logs them. The writers are the tests' own minimal
encoders of the formats (DataFlash: FMT + records; ULog: header, flags, formats, parameters,
subscriptions, data), read back by pymavlink's DFReader and pyulog as real logs are.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from dynest.identification.parameters import VehicleModel, save_parameters
from dynest.tools.sim.config import SimConfig
from dynest.tools.sim.world import World

UNIX0_US = 1_790_000_000_000_000
LAT0, LON0, ALT0 = 47.3977, 8.5456, 488.0
_DEG = 180.0 / math.pi
_R = 6378137.0


@dataclass
class Flight:
    """One row per IMU sample (FC boot time), plus the vehicle's truth at each."""

    t_us: np.ndarray
    acc: np.ndarray
    gyro: np.ndarray
    q: np.ndarray  # the FC's attitude estimate
    pwm: np.ndarray
    pos: np.ndarray  # truth
    vel: np.ndarray
    model: VehicleModel
    cfg: SimConfig

    def every(self, hz: float) -> np.ndarray:
        """Row indices at about ``hz``."""
        step = max(1, int(round(self.rate_hz / hz)))
        return np.arange(0, len(self.t_us), step)

    @property
    def rate_hz(self) -> float:
        return 1e6 / float(np.median(np.diff(self.t_us)))


_CACHE: dict = {}


def simulate(seconds: float = 4.0, imu_hz: float = 400.0, seed: int = 5,
             trajectory: str = "hover") -> Flight:
    key = (seconds, imu_hz, seed, trajectory)
    if key in _CACHE:
        return _CACHE[key]
    r = dataclasses.replace
    cfg = SimConfig(seed=seed, time_scale=0.0)
    cfg = r(cfg, imu=r(cfg.imu, rate_hz=imu_hz), truth=r(cfg.truth, enabled=False),
            trajectory=r(cfg.trajectory, name=trajectory))
    w = World(cfg)
    rows = []
    last = None
    end = int(seconds * 1e6)
    while w.t_us < end:
        w.step()
        imu = w.imu
        if imu.t_us != last:
            last = imu.t_us
            tr = w.truth
            rows.append((imu.t_us, *imu.accel_frd_m_s2, *imu.gyro_frd_rad_s,
                         *w.attitude.q_ned_from_body, *w.motor_pwm_us, *tr.pos_ned_m,
                         *tr.vel_ned_m_s))
    a = np.array(rows, dtype=float)
    model = VehicleModel.from_simulator_truth(w.lumped.to_mapping())
    f = Flight(a[:, 0].astype(np.int64), a[:, 1:4], a[:, 4:7], a[:, 7:11], a[:, 11:15],
               a[:, 15:18], a[:, 18:21], model, cfg)
    _CACHE[key] = f
    return f


def write_params(flight: Flight, path: Path) -> Path:
    save_parameters(flight.model, path)
    return path


def _geo(pos):
    lat = LAT0 + pos[0] / _R * _DEG
    lon = LON0 + pos[1] / (_R * math.cos(LAT0 / _DEG)) * _DEG
    return lat, lon, ALT0 - pos[2]


def _euler(q):
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


# -- tlog ---------------------------------------------------------------------------------
def ardupilot_messages(flight: Flight, *, boot_us: int = 0, imu: str = "RAW_IMU",
                       mocap_hz: float = 0.0) -> list[tuple[int, object]]:
    """(FC time us, message) in time order, as an ArduCopter streams them to a GCS: heartbeat
    1 Hz, the PWM parameters once, the IMU at its rate, ATTITUDE 50 Hz, SERVO_OUTPUT_RAW
    100 Hz, LOCAL_POSITION_NED 10 Hz, GPS_RAW_INT 5 Hz (and ATT_POS_MOCAP with mocap_hz)."""
    out: list[tuple[int, object]] = []
    t = flight.t_us + boot_us
    out.append((int(t[0]), M.MAVLink_heartbeat_message(
        M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA, 209, 5, 4, 3)))
    names = ["MOT_PWM_MIN", "MOT_PWM_MAX", "RC3_MIN", "RC3_MAX"] + [
        f"SERVO{n}_FUNCTION" for n in range(1, 17)]
    vals = [1000.0, 2000.0, 1000.0, 2000.0] + [33.0, 34.0, 35.0, 36.0] + [0.0] * 12
    for i, (n, v) in enumerate(zip(names, vals, strict=True)):
        out.append((int(t[0]), M.MAVLink_param_value_message(
            n.encode(), v, M.MAV_PARAM_TYPE_REAL32, 800, i)))
    hb_every = flight.every(1.0)
    for i in range(len(t)):
        ti = int(t[i])
        if i in set(hb_every.tolist()) and i:
            out.append((ti, M.MAVLink_heartbeat_message(
                M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA, 209, 5, 4, 3)))
        a, g = flight.acc[i], flight.gyro[i]
        if imu == "RAW_IMU":
            out.append((ti, M.MAVLink_raw_imu_message(
                ti, *(int(round(v / 9.80665 * 1000)) for v in a),
                *(int(round(v * 1000)) for v in g), 0, 0, 0, 0, 0)))
        else:
            out.append((ti, M.MAVLink_highres_imu_message(
                ti, *a, *g, 0, 0, 0, 0, 0, 0, 0x3F, 0)))
    for idx, make in ((flight.every(50.0), _attitude), (flight.every(100.0), _servo),
                      (flight.every(10.0), _lpn), (flight.every(5.0), _gps)):
        out.extend((int(t[i]), make(flight, i, int(t[i]))) for i in idx.tolist())
    if mocap_hz:
        for i in flight.every(mocap_hz).tolist():
            p = flight.pos[i]
            out.append((int(t[i]), M.MAVLink_att_pos_mocap_message(
                int(t[i]), list(flight.q[i]), *p, [math.nan] + [0.0] * 20)))
    out.sort(key=lambda x: x[0])  # stable: the order above among equal stamps
    return out


def _attitude(f, i, t):
    return M.MAVLink_attitude_message(t // 1000, *_euler(f.q[i]), *f.gyro[i])


def _servo(f, i, t):
    pwm = [int(v) for v in f.pwm[i]] + [0] * 12
    return M.MAVLink_servo_output_raw_message(t & 0xFFFFFFFF, 0, *pwm)


def _lpn(f, i, t):
    return M.MAVLink_local_position_ned_message(t // 1000, *f.pos[i], *f.vel[i])


def _gps(f, i, t):
    lat, lon, alt = _geo(f.pos[i])
    return M.MAVLink_gps_raw_int_message(t, 3, int(lat * 1e7), int(lon * 1e7),
                                         int(alt * 1000), 80, 120, 0, 0, 12)


def write_tlog(path: Path, items, *, unix0_us: int = UNIX0_US, sysid: int = 1,
               compid: int = 1) -> Path:
    """Records ``stamp + packet`` for (FC time us, message) items; stamps = unix0 + FC time
    (items may carry ``bytes`` already packed, written as they are)."""
    mav = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.robust_parsing = True
    parts = []
    for t, m in items:
        raw = m if isinstance(m, bytes | bytearray) else m.pack(mav)
        if not isinstance(m, bytes | bytearray):
            mav.seq = (mav.seq + 1) & 0xFF
        parts.append(struct.pack(">Q", unix0_us + int(t)) + bytes(raw))
    path.write_bytes(b"".join(parts))
    return path


# -- DataFlash ----------------------------------------------------------------------------
_DF_FORMATS = {
    "PARM": ("QNff", "TimeUS,Name,Value,Default"),
    "IMU": ("QBffffff", "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ"),
    "ATT": ("Qffffff", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw"),
    "RCOU": ("Q" + "H" * 14, "TimeUS," + ",".join(f"C{i}" for i in range(1, 15))),
    "GPS": ("QBBIHLLf", "TimeUS,I,Status,GMS,GWk,Lat,Lng,Alt"),
    "ORGN": ("QBLLf", "TimeUS,Type,Lat,Lng,Alt"),
    "GPA": ("QBff", "TimeUS,I,HAcc,VAcc"),
    "XKF1": ("QBffffffffff", "TimeUS,C,Roll,Pitch,Yaw,VN,VE,VD,dPD,PN,PE,PD"),
    "VISP": ("Qfff", "TimeUS,PX,PY,PZ"),
    "ZZZ1": ("Qf", "TimeUS,Val"),  # a message replay does not know
}
_STRUCT = {"Q": "Q", "B": "B", "f": "f", "H": "H", "I": "I", "N": "16s", "L": "i"}


class DataFlashWriter:
    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.ids: dict[str, int] = {}
        for k, (name, (fmt, cols)) in enumerate(_DF_FORMATS.items()):
            tid = 130 + k
            self.ids[name] = tid
            length = 3 + struct.calcsize("<" + "".join(_STRUCT[c] for c in fmt))
            body = struct.pack("<BB4s16s64s", tid, length, name.encode(), fmt.encode(),
                               cols.encode())
            self.parts.append(b"\xa3\x95\x80" + body)

    def add(self, name: str, *values) -> None:
        fmt = _DF_FORMATS[name][0]
        vals = []
        for c, v in zip(fmt, values, strict=True):
            if c == "N":
                v = v.encode()
            elif c == "L":
                v = int(round(v * 1e7))
            elif c in "QBHI":
                v = int(v)
            vals.append(v)
        self.parts.append(b"\xa3\x95" + bytes((self.ids[name],)) + struct.pack(
            "<" + "".join(_STRUCT[c] for c in fmt), *vals))

    def bytes(self) -> bytes:
        return b"".join(self.parts)


def dataflash_log(flight: Flight, *, boot_us: int = 0, gps: bool = True,
                  visp_hz: float = 0.0, writer: DataFlashWriter | None = None,
                  params: bool = True) -> DataFlashWriter:
    """The flight as ArduCopter logs it (IMU at the loop rate, ATT / RCOU 50 Hz... here 100 Hz
    RCOU, GPS 5 Hz with GPA, XKF1 10 Hz, PARM at the start)."""
    w = writer or DataFlashWriter()
    t = flight.t_us + boot_us
    if params:
        for n, v in (("MOT_PWM_MIN", 1000), ("MOT_PWM_MAX", 2000), ("SERVO1_FUNCTION", 33),
                     ("SERVO2_FUNCTION", 34), ("SERVO3_FUNCTION", 35),
                     ("SERVO4_FUNCTION", 36)):
            w.add("PARM", t[0], n, v, v)
    att = set(flight.every(50.0).tolist())
    rcou = set(flight.every(100.0).tolist())
    gpsi = set(flight.every(5.0).tolist())
    xkf = set(flight.every(10.0).tolist())
    vis = set(flight.every(visp_hz).tolist()) if visp_hz else set()
    gps_seen = False
    for i in range(len(t)):
        ti = int(t[i])
        w.add("IMU", ti, 0, *flight.gyro[i], *flight.acc[i])
        if i in att:
            r, p, y = (v * _DEG for v in _euler(flight.q[i]))
            w.add("ATT", ti, r, r, p, p, y, y)
        if i in rcou:
            w.add("RCOU", ti, *flight.pwm[i], *([0] * 10))
        if gps and i in gpsi:
            w.add("GPA", ti, 0, 0.8, 1.2)
            if not gps_seen:
                w.add("ORGN", ti, 0, LAT0, LON0, ALT0)
                gps_seen = True
            w.add("GPS", ti, 0, 3, 300_000_000 + ti // 1000, 2350, *_geo(flight.pos[i]))
        if i in xkf:
            r, p, y = (v * _DEG for v in _euler(flight.q[i]))
            w.add("XKF1", ti, 0, r, p, y, *flight.vel[i], 0.0, *flight.pos[i])
            w.add("ZZZ1", ti, 1.0)
        if i in vis:
            w.add("VISP", ti, *flight.pos[i])
    return w


# -- ULog ---------------------------------------------------------------------------------
_ULOG_TOPICS = {
    "sensor_combined": ("uint64_t timestamp;float[3] gyro_rad;uint32_t gyro_integral_dt;"
                        "int32_t accelerometer_timestamp_relative;float[3] accelerometer_m_s2;",
                        "<Q3fIi3f"),
    "vehicle_attitude": ("uint64_t timestamp;uint64_t timestamp_sample;float[4] q;", "<QQ4f"),
    "actuator_outputs": ("uint64_t timestamp;uint32_t noutputs;float[16] output;", "<QI16f"),
    "vehicle_local_position": ("uint64_t timestamp;uint64_t timestamp_sample;float x;float y;"
                               "float z;float vx;float vy;float vz;double ref_lat;"
                               "double ref_lon;float ref_alt;", "<QQ6fddf"),
    "sensor_gps": ("uint64_t timestamp;uint64_t timestamp_sample;double latitude_deg;"
                   "double longitude_deg;double altitude_msl_m;float eph;float epv;"
                   "uint8_t fix_type;", "<QQdddffB"),
    "vehicle_visual_odometry": ("uint64_t timestamp;uint64_t timestamp_sample;"
                                "float[3] position;float[3] position_variance;", "<QQ6f"),
}


def _umsg(kind: bytes, body: bytes) -> bytes:
    return struct.pack("<HB", len(body), kind[0]) + body


def ulog_log(flight: Flight, *, gps: bool = True, odometry_hz: float = 0.0,
             params: bool = True, truncate: int = 0) -> bytes:
    """The flight as PX4 logs it: sensor_combined at the IMU rate, vehicle_attitude 100 Hz,
    actuator_outputs 100 Hz, vehicle_local_position 50 Hz, sensor_gps 5 Hz."""
    t = flight.t_us + 1_000_000  # PX4 starts logging after boot
    parts = [b"ULog\x01\x12\x35\x01" + struct.pack("<Q", int(t[0]))]
    parts.append(_umsg(b"B", bytes(16) + struct.pack("<3Q", 0, 0, 0)))
    for name, (fields, _) in _ULOG_TOPICS.items():
        parts.append(_umsg(b"F", f"{name}:{fields}".encode()))
    parts.append(_umsg(b"I", bytes((len("char[4] sys_name"),)) + b"char[4] sys_namePX4_"))
    if params:
        for n in range(1, 5):
            for key, typ, v in ((f"PWM_MAIN_FUNC{n}", "int32_t", 100 + n),
                                (f"PWM_MAIN_MIN{n}", "int32_t", 1000),
                                (f"PWM_MAIN_MAX{n}", "int32_t", 2000)):
                k = f"{typ} {key}".encode()
                parts.append(_umsg(b"P", bytes((len(k),)) + k + struct.pack("<i", v)))
    topics = ["sensor_combined", "vehicle_attitude", "actuator_outputs",
              "vehicle_local_position"] + (["sensor_gps"] if gps else []) + (
        ["vehicle_visual_odometry"] if odometry_hz else [])
    ids = {}
    for k, name in enumerate(topics):
        ids[name] = k
        parts.append(_umsg(b"A", struct.pack("<BH", 0, k) + name.encode()))
    every = {"vehicle_attitude": set(flight.every(100.0).tolist()),
             "actuator_outputs": set(flight.every(100.0).tolist()),
             "vehicle_local_position": set(flight.every(50.0).tolist()),
             "sensor_gps": set(flight.every(5.0).tolist()),
             "vehicle_visual_odometry": set(flight.every(odometry_hz).tolist())
             if odometry_hz else set()}
    st = {n: struct.Struct(_ULOG_TOPICS[n][1]) for n in topics}

    def data(name, *vals):
        parts.append(_umsg(b"D", struct.pack("<H", ids[name]) + st[name].pack(*vals)))

    for i in range(len(t)):
        ti = int(t[i])
        data("sensor_combined", ti, *flight.gyro[i], 2500, 0, *flight.acc[i])
        if i in every["vehicle_attitude"]:
            data("vehicle_attitude", ti, ti, *flight.q[i])
        if i in every["actuator_outputs"]:
            data("actuator_outputs", ti, 4, *flight.pwm[i], *([0.0] * 12))
        if i in every["vehicle_local_position"]:
            data("vehicle_local_position", ti, ti, *flight.pos[i], *flight.vel[i], LAT0, LON0,
                 ALT0)
        if gps and i in every["sensor_gps"]:
            data("sensor_gps", ti, ti, *_geo(flight.pos[i]), 0.8, 1.2, 3)
        if odometry_hz and i in every["vehicle_visual_odometry"]:
            data("vehicle_visual_odometry", ti, ti, *flight.pos[i], 1e-6, 1e-6, 1e-6)
    blob = b"".join(parts)
    return blob[:-truncate] if truncate else blob
