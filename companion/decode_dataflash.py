"""ArduPilot DataFlash (``.bin``) messages -> the same typed samples as the MAVLink edge.

=========  ===========================================  ===================================
message    sample                                       notes
=========  ===========================================  ===================================
IMU        ImuSample (GyrX.. rad/s, AccX.. m/s^2, FRD)   instance ``I`` 0 only
GYR + ACC  ImuSample (batch sampler, when no IMU)        gyro with the latest accel <= 5 ms
ATT        AttitudeSample (Roll, Pitch, Yaw deg, ZYX)
RCOU       MotorOutputSample (C1..C14 PWM us)            through the profile's OutputMap
VISP       PositionSample (PX, PY, PZ NED)               vision / motion capture
GPS        PositionSample (Lat, Lng, Alt -> NED about    ``Status`` >= 3 (3-D fix); std from
           the first fix or ORGN)                        GPA HAcc / VAcc, else ``gps_std_m``
XKF1       ReferenceSample (PN.. VN.. Roll..)            EKF3 core ``C`` 0: the autopilot's
                                                         own estimate, for comparison
PARM       parameter (Name, Value)                       MOT_PWM_*, SERVOn_FUNCTION, ...
=========  ===========================================  ===================================

Time is ``TimeUS`` (the flight controller's boot clock), minus ``latency_s`` for positions.
Each method takes a message object with the log's column names as attributes (pymavlink's
``DFReader`` messages) and returns the sample, or None with the reason counted in
:attr:`DataFlashDecoder.rejected`. Pure: no file access.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import Any

from dynest.companion.decode import normalise_pwm, output_scales
from dynest.companion.profiles import OutputMap
from dynest.companion.samples import (
    AttitudeSample,
    ImuSample,
    MotorOutputSample,
    PositionSample,
    Vec3,
    make_imu_sample,
)
from dynest.filters.quat import quat_from_euler

__all__ = ["DataFlashDecoder", "ReferenceSample", "geodetic_to_ned", "DATAFLASH_MESSAGES"]

_isfinite = math.isfinite
_DEG = math.pi / 180.0
_EARTH_R_M = 6378137.0
_ACC_MAX_AGE_US = 5000

# message -> the stream it feeds (for the inventory)
DATAFLASH_MESSAGES = {
    "IMU": "imu", "GYR": "imu", "ACC": "imu", "ATT": "attitude", "RCOU": "actuators",
    "VISP": "position", "GPS": "position", "GPA": "position", "ORGN": "position",
    "XKF1": "reference", "PARM": "parameters",
}


@dataclass(slots=True, frozen=True)
class ReferenceSample:
    """The autopilot's own estimate at ``t_us`` (NED, SI; Euler ZYX in rad)."""

    t_us: int
    pos_ned_m: Vec3
    vel_ned_m_s: Vec3
    rpy_rad: Vec3


def geodetic_to_ned(lat_deg: float, lon_deg: float, alt_m: float,
                    origin: tuple[float, float, float]) -> Vec3:
    """Local tangent plane (flat earth) NED of a fix about ``origin`` (lat, lon deg, alt m):
    adequate over a flight's few kilometres."""
    lat0, lon0, alt0 = origin
    n = (lat_deg - lat0) * _DEG * _EARTH_R_M
    e = (lon_deg - lon0) * _DEG * _EARTH_R_M * math.cos(lat0 * _DEG)
    return (n, e, alt0 - alt_m)


class DataFlashDecoder:
    """See the module docstring. ``outputs`` maps the motors (``set_outputs`` once the
    log's PARM messages are read)."""

    def __init__(self, outputs: OutputMap, *, latency_s: float = 0.0,
                 std_m: float | None = None, gps_std_m: float = 1.5) -> None:
        self.rejected: Counter[str] = Counter()
        self._latency_us = int(round(latency_s * 1e6))
        self.std_m = std_m
        self.gps_std_m = float(gps_std_m)
        self.origin: tuple[float, float, float] | None = None
        self._gps_std: float | None = None
        self._acc: tuple[int, tuple[float, float, float]] | None = None
        self.set_outputs(outputs)

    def set_outputs(self, outputs: OutputMap) -> None:
        self.outputs = outputs
        self._fields = tuple(f"C{c}" for c in outputs.channels)
        self._lo, self._sc = output_scales(outputs)

    def _reject(self, reason: str) -> None:
        self.rejected[reason] += 1

    # -- IMU ---------------------------------------------------------------------------
    def imu(self, m: Any) -> ImuSample | None:
        if getattr(m, "I", 0):
            self._reject("imu_other_instance")
            return None
        try:
            a = (float(m.AccX), float(m.AccY), float(m.AccZ))
            g = (float(m.GyrX), float(m.GyrY), float(m.GyrZ))
            t = int(m.TimeUS)
        except (AttributeError, TypeError, ValueError):
            self._reject("imu_fields_missing")
            return None
        if not all(_isfinite(v) for v in a + g):
            self._reject("imu_non_finite")
            return None
        return make_imu_sample(t, a, g)

    def acc(self, m: Any) -> None:
        """A batch-sampler accelerometer sample (ACC): held for the next GYR."""
        if getattr(m, "I", 0):
            return
        try:
            t = int(getattr(m, "SampleUS", m.TimeUS))
            self._acc = (t, (float(m.AccX), float(m.AccY), float(m.AccZ)))
        except (AttributeError, TypeError, ValueError):
            self._reject("imu_fields_missing")

    def gyr(self, m: Any) -> ImuSample | None:
        """A batch-sampler gyro sample (GYR) with the latest accelerometer sample."""
        if getattr(m, "I", 0):
            self._reject("imu_other_instance")
            return None
        try:
            t = int(getattr(m, "SampleUS", m.TimeUS))
            g = (float(m.GyrX), float(m.GyrY), float(m.GyrZ))
        except (AttributeError, TypeError, ValueError):
            self._reject("imu_fields_missing")
            return None
        acc = self._acc
        if acc is None or abs(t - acc[0]) > _ACC_MAX_AGE_US:
            self._reject("imu_no_accel")
            return None
        if not all(_isfinite(v) for v in acc[1] + g):
            self._reject("imu_non_finite")
            return None
        return make_imu_sample(t, acc[1], g)

    # -- attitude, outputs -------------------------------------------------------------
    def attitude(self, m: Any) -> AttitudeSample | None:
        try:
            r, p, y, t = float(m.Roll), float(m.Pitch), float(m.Yaw), int(m.TimeUS)
        except (AttributeError, TypeError, ValueError):
            self._reject("attitude_fields_missing")
            return None
        if not (_isfinite(r) and _isfinite(p) and _isfinite(y)):
            self._reject("attitude_non_finite")
            return None
        return AttitudeSample(t, quat_from_euler(r * _DEG, p * _DEG, y * _DEG))

    def rcou(self, m: Any) -> MotorOutputSample | None:
        try:
            pwm = tuple(float(getattr(m, f)) for f in self._fields)
            t = int(m.TimeUS)
        except (AttributeError, TypeError, ValueError):
            self._reject("actuator_channel_missing")
            return None
        if not all(_isfinite(v) for v in pwm):
            self._reject("actuator_non_finite")
            return None
        s = normalise_pwm(t, pwm, self._lo, self._sc)
        if s is None:
            self._reject("actuator_out_of_range")
        return s

    # -- position ----------------------------------------------------------------------
    def _fix(self, t_us: int, pos: Vec3, std: float | None) -> PositionSample | None:
        if not all(_isfinite(v) for v in pos):
            self._reject("position_non_finite")
            return None
        if self.std_m is not None:
            std = self.std_m
        return PositionSample(t_us - self._latency_us, pos, std)

    def visp(self, m: Any) -> PositionSample | None:
        try:
            pos = (float(m.PX), float(m.PY), float(m.PZ))
            t = int(m.TimeUS)
        except (AttributeError, TypeError, ValueError):
            self._reject("position_fields_missing")
            return None
        return self._fix(t, pos, None)

    def orgn(self, m: Any) -> None:
        """The EKF origin (ORGN Type 0), preferred to the first fix as the NED origin."""
        try:
            if int(getattr(m, "Type", 0)) == 0 and self.origin is None:
                o = (float(m.Lat), float(m.Lng), float(m.Alt))
                if all(_isfinite(v) for v in o) and (o[0] or o[1]):
                    self.origin = o
        except (AttributeError, TypeError, ValueError):
            self._reject("origin_fields_missing")

    def gpa(self, m: Any) -> None:
        """GPS accuracy (HAcc, VAcc m): the std of the following fixes."""
        try:
            h, v = float(m.HAcc), float(m.VAcc)
        except (AttributeError, TypeError, ValueError):
            return
        if _isfinite(h) and _isfinite(v) and h > 0.0 and v > 0.0:
            self._gps_std = math.sqrt((2.0 * h * h + v * v) / 3.0)

    def gps(self, m: Any) -> PositionSample | None:
        if getattr(m, "I", 0):
            self._reject("gps_other_instance")
            return None
        try:
            status = int(m.Status)
            lat, lon, alt, t = float(m.Lat), float(m.Lng), float(m.Alt), int(m.TimeUS)
        except (AttributeError, TypeError, ValueError):
            self._reject("position_fields_missing")
            return None
        if status < 3:
            self._reject("gps_no_3d_fix")
            return None
        if not (_isfinite(lat) and _isfinite(lon) and _isfinite(alt)):
            self._reject("position_non_finite")
            return None
        if self.origin is None:
            self.origin = (lat, lon, alt)
        std = self._gps_std if self._gps_std is not None else self.gps_std_m
        return self._fix(t, geodetic_to_ned(lat, lon, alt, self.origin), std)

    # -- the autopilot's estimate ------------------------------------------------------
    def xkf1(self, m: Any) -> ReferenceSample | None:
        if getattr(m, "C", 0):
            return None  # another EKF core
        try:
            t = int(m.TimeUS)
            pos = (float(m.PN), float(m.PE), float(m.PD))
            vel = (float(m.VN), float(m.VE), float(m.VD))
            rpy = (float(m.Roll) * _DEG, float(m.Pitch) * _DEG, float(m.Yaw) * _DEG)
        except (AttributeError, TypeError, ValueError):
            self._reject("reference_fields_missing")
            return None
        return ReferenceSample(t, pos, vel, rpy)
