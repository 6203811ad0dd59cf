"""MAVLink -> typed samples on the flight controller's clock, once, at the edge.

=========================  ==========================================  =====================
message                    sample                                      time
=========================  ==========================================  =====================
HIGHRES_IMU (105)          ImuSample (m/s^2, rad/s, body FRD)          time_usec
SCALED_IMU (26)            ImuSample from mG, mrad/s (1 mG, 1 mrad/s    time_boot_ms
                           quantisation)
RAW_IMU (27)               as SCALED_IMU where the profile says it is  time_usec
                           scaled (ArduPilot); refused otherwise
ATTITUDE_QUATERNION (31)   AttitudeSample (w, x, y, z; NED <- FRD)     time_boot_ms
ATTITUDE (30)              AttitudeSample from Euler ZYX               time_boot_ms
SERVO_OUTPUT_RAW (36)      MotorOutputSample through the OutputMap     time_usec (u32,
                                                                       unwrapped)
ACTUATOR_OUTPUT_STATUS     MotorOutputSample through the OutputMap     time_usec
ATT_POS_MOCAP (138),       PositionSample (NED) with the std from the  per PositionSettings
VISION_POSITION_ESTIMATE   covariance where stated                     .clock, minus
(102), ODOMETRY (331),                                                 latency_s
LOCAL_POSITION_NED (32)
=========================  ==========================================  =====================

Each decoder method returns the sample, or None with the reason counted in
:attr:`EdgeDecoder.rejected` (non-finite values, missing fields, a frame the filters cannot
use). Preference among fall-back messages (an IMU on both HIGHRES_IMU and SCALED_IMU) is
:class:`SourceSelector`'s: the best one that is flowing wins, so a sample never enters the
filters twice.
"""

from __future__ import annotations

import math
import operator
from collections import Counter
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as M

from dynest.companion.clock import FcClock, TimeSync
from dynest.companion.profiles import AutopilotProfile, OutputMap
from dynest.companion.samples import (
    AttitudeSample,
    ImuSample,
    MotorOutputSample,
    PositionSample,
    make_imu_sample,
    make_motor_output_sample,
)
from dynest.companion.settings import PositionSettings
from dynest.filters.quat import quat_from_euler

__all__ = ["EdgeDecoder", "SourceSelector", "POSITION_MESSAGES", "quat_from_euler",
           "normalise_pwm", "output_scales", "G0"]

G0 = 9.80665
_MG = G0 * 1e-3
_isfinite = math.isfinite
_HIGHRES_ACC_GYRO = 0x3F  # fields_updated bits: x/y/z acc, x/y/z gyro

POSITION_MESSAGES = {
    "att_pos_mocap": "ATT_POS_MOCAP",
    "vision_position_estimate": "VISION_POSITION_ESTIMATE",
    "odometry": "ODOMETRY",
    "local_position_ned": "LOCAL_POSITION_NED",
}
# ODOMETRY frames whose pose is NED-aligned (the filters' world frame)
_NED_FRAMES = frozenset({
    M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_FRD,
    getattr(M, "MAV_FRAME_MOCAP_NED", 14), getattr(M, "MAV_FRAME_VISION_NED", 16),
    getattr(M, "MAV_FRAME_ESTIM_NED", 18),
})


def _pose_std(cov: Any) -> float | None:
    """1-sigma per axis from a 21-element upper-triangular pose covariance (x, y, z, ...);
    None when unknown (NaN first element, as MAVLink specifies) or not usable."""
    try:
        c0 = float(cov[0])
    except (TypeError, IndexError, ValueError):
        return None
    if not _isfinite(c0):
        return None
    try:
        v = (c0 + float(cov[6]) + float(cov[11])) / 3.0
    except (IndexError, ValueError, TypeError):
        return None
    return math.sqrt(v) if _isfinite(v) and v > 0.0 else None


def output_scales(outputs: OutputMap) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """``(pwm_min, 1 / (pwm_max - pwm_min))`` per motor, for :func:`normalise_pwm`."""
    return outputs.pwm_min, tuple(
        1.0 / (hi - lo) for lo, hi in zip(outputs.pwm_min, outputs.pwm_max, strict=True))


def normalise_pwm(t: int, pwm: tuple[float, ...], lo: tuple[float, ...],
                  sc: tuple[float, ...]) -> MotorOutputSample | None:
    """Four motors' PWM (us, quad-X order) -> outputs 0..1 (clipped; a first output below
    the range, a disarmed ESC's 0 / 900 us, reads as all motors stopped); None when an
    output lies outside the range by more than 5 % (not a motor)."""
    u0 = (pwm[0] - lo[0]) * sc[0]
    u1 = (pwm[1] - lo[1]) * sc[1]
    u2 = (pwm[2] - lo[2]) * sc[2]
    u3 = (pwm[3] - lo[3]) * sc[3]
    if not (-0.05 <= u0 <= 1.05 and -0.05 <= u1 <= 1.05 and -0.05 <= u2 <= 1.05
            and -0.05 <= u3 <= 1.05):
        for v in (u0, u1, u2, u3):  # the first output out of range decides
            if not -0.05 <= v <= 1.05:  # disarmed outputs (0 / 900 us) read as 0
                if v < -0.05:
                    return MotorOutputSample(t, (0.0, 0.0, 0.0, 0.0))
                break
        return None
    return make_motor_output_sample(t, (0.0 if u0 < 0.0 else (1.0 if u0 > 1.0 else u0),
                                        0.0 if u1 < 0.0 else (1.0 if u1 > 1.0 else u1),
                                        0.0 if u2 < 0.0 else (1.0 if u2 > 1.0 else u2),
                                        0.0 if u3 < 0.0 else (1.0 if u3 > 1.0 else u3)))


class SourceSelector:
    """Chooses one message among fall-backs (most preferred first): a message is used when
    nothing preferred to it has been seen within ``hold_us`` of FC time."""

    __slots__ = ("preference", "last_us", "current", "switches", "hold_us")

    def __init__(self, preference: tuple[str, ...], hold_us: int = 1_000_000) -> None:
        self.preference = preference
        self.last_us: dict[str, int] = {}
        self.current: str | None = None
        self.switches = 0
        self.hold_us = hold_us

    def accept(self, name: str, t_us: int) -> bool:
        if name == self.current:
            self.last_us[name] = t_us
            return True
        self.last_us[name] = t_us
        rank = self.preference.index(name)
        cur = self.current
        if cur is not None:
            crank = self.preference.index(cur)
            # a stamp far behind the preferred one's last is a new FC boot: not flowing
            if crank < rank and -self.hold_us <= t_us - self.last_us.get(cur, t_us) \
                    <= self.hold_us:
                return False  # a preferred source is flowing
        self.current = name
        self.switches += 1
        return True

    def reset(self) -> None:
        self.last_us.clear()
        self.current = None


class EdgeDecoder:
    """Decodes the flight controller's and the position source's messages (module doc)."""

    def __init__(
        self,
        profile: AutopilotProfile,
        outputs: OutputMap,
        position: PositionSettings,
        clock: FcClock,
        timesync: TimeSync | None = None,
    ) -> None:
        self.profile = profile
        self.position = position
        self.clock = clock
        self.timesync = timesync
        self.rejected: Counter[str] = Counter()
        self.imu_selector = SourceSelector(profile.imu_messages)
        self.attitude_selector = SourceSelector(profile.attitude_messages)
        self.actuator_selector = SourceSelector(profile.actuator_messages)
        self.unix_offset_us: int | None = None  # FC boot time - unix time (SYSTEM_TIME)
        self._latency_us = int(round(position.latency_s * 1e6))
        # what the position time field means; the service may fall back to "arrival"
        self.clock_mode: str = position.clock
        self.set_outputs(outputs)

    def set_outputs(self, outputs: OutputMap) -> None:
        self.outputs = outputs
        self._out_idx = tuple(c - 1 for c in outputs.channels)
        self._out_lo, self._out_scale = output_scales(outputs)
        # the four mapped SERVO_OUTPUT_RAW fields in one C call (AttributeError if absent)
        self._servo_pwm = operator.attrgetter(*(f"servo{c}_raw" for c in outputs.channels))

    def _reject(self, reason: str) -> None:
        self.rejected[reason] += 1

    # -- IMU ---------------------------------------------------------------------------
    def highres_imu(self, m: Any) -> ImuSample | None:
        if m.id:  # another IMU instance: one IMU feeds the filters (their noise, their rate)
            self._reject("imu_other_instance")
            return None
        if (m.fields_updated & _HIGHRES_ACC_GYRO) != _HIGHRES_ACC_GYRO and m.fields_updated:
            self._reject("imu_fields_missing")
            return None
        ax, ay, az, gx, gy, gz = m.xacc, m.yacc, m.zacc, m.xgyro, m.ygyro, m.zgyro
        if not (_isfinite(ax) and _isfinite(ay) and _isfinite(az)
                and _isfinite(gx) and _isfinite(gy) and _isfinite(gz)):
            self._reject("imu_non_finite")
            return None
        t = int(m.time_usec)
        if not self.imu_selector.accept("HIGHRES_IMU", t):
            return None
        return make_imu_sample(t, (ax, ay, az), (gx, gy, gz))

    def scaled_imu(self, m: Any) -> ImuSample | None:
        t = self.clock.unwrap_ms(int(m.time_boot_ms))
        if not self.imu_selector.accept(m.get_type(), t):
            return None
        return self._scaled(t, m)

    def raw_imu(self, m: Any) -> ImuSample | None:
        if not self.profile.raw_imu_scaled:
            self._reject("raw_imu_unscaled")
            return None
        if m.id:
            self._reject("imu_other_instance")
            return None
        t = int(m.time_usec)
        if not self.imu_selector.accept("RAW_IMU", t):
            return None
        return self._scaled(t, m)

    @staticmethod
    def _scaled(t: int, m: Any) -> ImuSample:
        return ImuSample(
            t,
            (m.xacc * _MG, m.yacc * _MG, m.zacc * _MG),
            (m.xgyro * 1e-3, m.ygyro * 1e-3, m.zgyro * 1e-3),
        )

    # -- attitude ----------------------------------------------------------------------
    def attitude_quaternion(self, m: Any) -> AttitudeSample | None:
        t = self.clock.unwrap_ms(int(m.time_boot_ms))
        if not self.attitude_selector.accept("ATTITUDE_QUATERNION", t):
            return None
        return AttitudeSample(t, (m.q1, m.q2, m.q3, m.q4))

    def attitude(self, m: Any) -> AttitudeSample | None:
        t = self.clock.unwrap_ms(int(m.time_boot_ms))
        if not self.attitude_selector.accept("ATTITUDE", t):
            return None
        r, p, y = m.roll, m.pitch, m.yaw
        if not (_isfinite(r) and _isfinite(p) and _isfinite(y)):
            self._reject("attitude_non_finite")
            return None
        return AttitudeSample(t, quat_from_euler(r, p, y))

    # -- actuator outputs --------------------------------------------------------------
    def servo_output_raw(self, m: Any) -> MotorOutputSample | None:
        if m.port != 0:
            self._reject("servo_port")
            return None
        t = self.clock.unwrap(int(m.time_usec))
        if not self.actuator_selector.accept("SERVO_OUTPUT_RAW", t):
            return None
        try:
            pwm = self._servo_pwm(m)
        except AttributeError:
            self._reject("servo_channel_missing")
            return None
        return self._normalised(t, pwm)

    def actuator_output_status(self, m: Any) -> MotorOutputSample | None:
        t = int(m.time_usec)
        if not self.actuator_selector.accept("ACTUATOR_OUTPUT_STATUS", t):
            return None
        act = m.actuator
        pwm = tuple(float(act[i]) for i in self._out_idx)
        if not all(_isfinite(v) for v in pwm):
            self._reject("actuator_non_finite")
            return None
        return self._normalised(t, pwm)

    def _normalised(self, t: int, pwm: tuple[float, ...]) -> MotorOutputSample | None:
        s = normalise_pwm(t, pwm, self._out_lo, self._out_scale)
        if s is None:
            self._reject("actuator_out_of_range")
        return s

    # -- position ----------------------------------------------------------------------
    def _position_time(self, stamp_us: int, fc_now_us: int | None) -> int | None:
        clock = self.clock_mode
        if clock == "fc":
            t = stamp_us
        elif clock == "arrival":
            if fc_now_us is None:
                return None
            t = fc_now_us
        elif clock == "companion":
            ts = self.timesync
            t = None if ts is None else ts.to_fc_us(stamp_us)
            if t is None:
                self._reject("position_no_timesync")
                return None
        else:  # unix
            off = self.unix_offset_us
            if off is None:
                self._reject("position_no_system_time")
                return None
            t = stamp_us + off
        return t - self._latency_us

    def _fix(self, stamp_us: int, pos: tuple[float, float, float], std: float | None,
             fc_now_us: int | None) -> PositionSample | None:
        if not (_isfinite(pos[0]) and _isfinite(pos[1]) and _isfinite(pos[2])):
            self._reject("position_non_finite")
            return None
        t = self._position_time(stamp_us, fc_now_us)
        if t is None:
            return None
        if self.position.std_m is not None:
            std = self.position.std_m
        return PositionSample(t, pos, std)

    def att_pos_mocap(self, m: Any, fc_now_us: int | None) -> PositionSample | None:
        return self._fix(int(m.time_usec), (m.x, m.y, m.z), _pose_std(m.covariance), fc_now_us)

    def vision_position_estimate(self, m: Any, fc_now_us: int | None) -> PositionSample | None:
        return self._fix(int(m.usec), (m.x, m.y, m.z), _pose_std(m.covariance), fc_now_us)

    def odometry(self, m: Any, fc_now_us: int | None) -> PositionSample | None:
        if m.frame_id not in _NED_FRAMES:
            self._reject("position_frame")
            return None
        return self._fix(int(m.time_usec), (m.x, m.y, m.z), _pose_std(m.pose_covariance),
                         fc_now_us)

    def local_position_ned(self, m: Any, fc_now_us: int | None) -> PositionSample | None:
        # the autopilot's own estimate: its time is always the FC's
        t = self.clock.unwrap_ms(int(m.time_boot_ms)) - self._latency_us
        pos = (m.x, m.y, m.z)
        if not all(_isfinite(v) for v in pos):
            self._reject("position_non_finite")
            return None
        return PositionSample(t, pos, self.position.std_m)

    def system_time(self, m: Any) -> None:
        unix = int(m.time_unix_usec)
        if unix > 0:
            self.unix_offset_us = self.clock.unwrap_ms(int(m.time_boot_ms)) - unix

    def reset(self) -> None:
        """After an FC reboot: the fall-back choices start again."""
        self.imu_selector.reset()
        self.attitude_selector.reset()
        self.actuator_selector.reset()
        self.unix_offset_us = None
