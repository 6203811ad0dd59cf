"""Autopilot profiles: everything in the service that depends on which autopilot it talks to.

Nothing else in ``companion/`` branches on the autopilot; it asks the profile. A profile
says which messages carry the IMU, attitude and actuator outputs (in order of preference),
how those outputs map to normalised motor commands 0..1 (which parameters give the PWM range
and the motor channels), which odometry message and frame ids the autopilot fuses, and
whether it needs an EKF origin.

==================  ======================  =======================  ========================
                    loopback (dynest sim)   ardupilot (ArduCopter)   px4
==================  ======================  =======================  ========================
selected by         config, or any other    HEARTBEAT autopilot      HEARTBEAT autopilot
                    autopilot type          ARDUPILOTMEGA (3)        PX4 (12)
IMU                 HIGHRES_IMU, then SCALED_IMU, then RAW_IMU (ArduPilot's RAW_IMU is scaled
                    like SCALED_IMU: mG, mrad/s)
attitude            ATTITUDE_QUATERNION, then ATTITUDE
actuator outputs    SERVO_OUTPUT_RAW        SERVO_OUTPUT_RAW         ACTUATOR_OUTPUT_STATUS,
                                                                     then SERVO_OUTPUT_RAW
PWM range           configured              MOT_PWM_MIN/MAX (0:      PWM_MAIN_MINn/MAXn
                                            RC3_MIN/MAX)             (per output)
motor channels      1..4                    SERVOn_FUNCTION 33..36   PWM_MAIN_FUNCn 101..104
odometry            ODOMETRY, frame LOCAL_FRD, child BODY_FRD (ArduPilot drops any other pair;
                    velocity in the body frame), estimator_type VISION (PX4 EKF2 fuses VISION,
                    VIO, NAIVE, UNKNOWN; MOCAP goes to a topic EKF2 ignores)
EKF origin          no                      yes (SET_GPS_GLOBAL_      no
                                            ORIGIN, no-GPS set-up)
INT32 PARAM_VALUE   value as float          value as float           bytes of the int32
identification      actuator override       GUIDED; thrust = climb   OFFBOARD (setpoints
(relay injection)   (SET_ACTUATOR_CONTROL_  rate (0.5 holds) unless  streamed >= 1 s before
                    TARGET) in GUIDED       GUID_OPTIONS bit 3;      the switch); thrust is
                                            GUID_TIMEOUT shortened   always the collective
hand back           LOITER (the sim's is a  GUIDED position hold     AUTO.LOITER (hold)
                    pure position hold)
==================  ======================  =======================  ========================

Custom modes: ArduCopter numbers its modes (GUIDED 4, LOITER 5, BRAKE 17, GUIDED_NOGPS 20);
PX4's ``custom_mode`` packs main mode in bits 16-23 and sub mode in bits 24-31
(``px4_custom_mode.h``: POSCTL 3, AUTO 4 with LOITER sub mode 3, OFFBOARD 6), and
MAV_CMD_DO_SET_MODE takes them as param2 / param3.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as M

__all__ = ["AutopilotProfile", "OutputMap", "PROFILES", "profile_for", "decode_param_value",
           "px4_custom_mode"]


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT ``custom_mode`` (main mode bits 16-23, sub mode bits 24-31)."""
    return ((int(main) & 0xFF) << 16) | ((int(sub) & 0xFF) << 24)


_AP_MODES = {0: "STABILIZE", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
             9: "LAND", 16: "POSHOLD", 17: "BRAKE", 20: "GUIDED_NOGPS"}
_PX4_MODES = {px4_custom_mode(1): "MANUAL", px4_custom_mode(2): "ALTCTL",
              px4_custom_mode(3): "POSCTL", px4_custom_mode(4, 3): "AUTO.LOITER",
              px4_custom_mode(4, 4): "AUTO.MISSION", px4_custom_mode(4, 5): "AUTO.RTL",
              px4_custom_mode(4, 6): "AUTO.LAND", px4_custom_mode(5): "ACRO",
              px4_custom_mode(6): "OFFBOARD", px4_custom_mode(7): "STABILIZED"}


@dataclass(frozen=True, slots=True)
class OutputMap:
    """Motor k (quad-X order 1..4) is output ``channels[k]`` (1-based) of the actuator
    message, normalised ``(pwm - pwm_min[k]) / (pwm_max[k] - pwm_min[k])``."""

    channels: tuple[int, int, int, int]
    pwm_min: tuple[float, float, float, float]
    pwm_max: tuple[float, float, float, float]
    source: str  # "parameters" or "configured"

    def __post_init__(self) -> None:
        if len(set(self.channels)) != 4 or not all(1 <= c <= 32 for c in self.channels):
            raise ValueError(f"motor channels must be 4 distinct outputs 1..32: {self.channels}")
        for lo, hi in zip(self.pwm_min, self.pwm_max, strict=True):
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"PWM range must satisfy min < max, got {lo} / {hi}")

    @classmethod
    def uniform(cls, lo: float, hi: float, source: str = "configured") -> OutputMap:
        return cls((1, 2, 3, 4), (lo,) * 4, (hi,) * 4, source)

    def normalise(self, outputs: tuple[float, ...] | list[float]) -> tuple[float, ...]:
        """Motor commands 0..1 (quad-X order) from the raw outputs of channels 1..n (PWM
        us), clipped. The decoder's hot path has its own unrolled form of this, which also
        reads disarmed outputs (below the range) as zero thrust."""
        out = []
        for c, lo, hi in zip(self.channels, self.pwm_min, self.pwm_max, strict=True):
            u = (outputs[c - 1] - lo) / (hi - lo)
            out.append(0.0 if u < 0.0 else (1.0 if u > 1.0 else u))
        return tuple(out)


@dataclass(frozen=True, slots=True)
class AutopilotProfile:
    """One autopilot's MAVLink behaviour, as far as the service depends on it."""

    name: str
    imu_messages: tuple[str, ...] = ("HIGHRES_IMU", "SCALED_IMU", "RAW_IMU")
    attitude_messages: tuple[str, ...] = ("ATTITUDE_QUATERNION", "ATTITUDE")
    actuator_messages: tuple[str, ...] = ("SERVO_OUTPUT_RAW",)
    raw_imu_scaled: bool = True  # RAW_IMU in mG / mrad/s (ArduPilot) rather than raw counts
    odometry_message: str = "odometry"  # "odometry" or "vision"
    odometry_frame_id: int = M.MAV_FRAME_LOCAL_FRD
    odometry_child_frame_id: int = M.MAV_FRAME_BODY_FRD
    estimator_type: int = M.MAV_ESTIMATOR_TYPE_VISION
    needs_origin: bool = False
    param_int_bytewise: bool = False  # PX4 packs INT32 parameters bytewise in the float
    pwm_parameters: tuple[str, ...] = ()  # read at connect; output_map() interprets them
    # -- identification (relay injection, module docstring)
    actuator_override: bool = True  # takes SET_ACTUATOR_CONTROL_TARGET (the loopback sim)
    control_mode: int = 4  # custom mode of the external-control mode (GUIDED)
    hold_mode: int | None = None  # hand back to this mode; None: stay, hold the position
    setpoint_prestream_s: float = 0.0  # PX4: stream setpoints this long before the switch
    # thrust field when the autopilot is to hold the height: None = leave it out
    # (type_mask THROTTLE_IGNORE), 0.5 = ArduCopter's "zero climb rate", "required" = PX4
    hold_thrust: float | str | None = None
    guided_timeout_param: str | None = None  # shortened for the test, restored after
    thrust_as_thrust_param: str | None = None  # bit 3 set for the altitude test (ArduPilot)
    mode_names: Mapping[int, str] = dataclasses.field(default_factory=lambda: dict(_AP_MODES))

    def mode_name(self, custom_mode: int) -> str:
        return self.mode_names.get(int(custom_mode), f"mode {int(custom_mode)}")

    def set_mode_params(self, custom_mode: int) -> tuple[float, float, float]:
        """MAV_CMD_DO_SET_MODE param1..3 for a custom mode (PX4: main and sub mode)."""
        base = float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        if self.name == "px4":
            return base, float((custom_mode >> 16) & 0xFF), float((custom_mode >> 24) & 0xFF)
        return base, float(custom_mode), 0.0

    def output_map(
        self, params: Mapping[str, float], default_min: float, default_max: float
    ) -> OutputMap:
        """The motor outputs from the autopilot's parameters (missing ones: the defaults)."""
        if self.name == "ardupilot":
            return _ardupilot_outputs(params, default_min, default_max)
        if self.name == "px4":
            return _px4_outputs(params, default_min, default_max)
        return OutputMap.uniform(default_min, default_max)


def _pwm_range(a: float | None, b: float | None) -> bool:
    """A usable PWM range read from the autopilot (garbage, inf and NaN are not)."""
    return (a is not None and b is not None and math.isfinite(a) and math.isfinite(b)
            and 0 < a < b)


def _ardupilot_outputs(p: Mapping[str, float], lo: float, hi: float) -> OutputMap:
    # ArduCopter: motors use MOT_PWM_MIN/MAX; 0 means "use RC3_MIN/MAX" (AP_MotorsMulticopter)
    pmin, pmax = p.get("MOT_PWM_MIN", 0.0), p.get("MOT_PWM_MAX", 0.0)
    if not _pwm_range(pmin, pmax):
        pmin, pmax = p.get("RC3_MIN", 0.0), p.get("RC3_MAX", 0.0)
    read = _pwm_range(pmin, pmax)
    if not read:
        pmin, pmax = lo, hi
    chans = {}
    for n in range(1, 17):
        f = p.get(f"SERVO{n}_FUNCTION")
        if f is not None and 33 <= f <= 36 and int(f) - 32 not in chans:
            chans[int(f) - 32] = n  # SERVOn_FUNCTION 33 = Motor1
    channels = tuple(chans.get(k, k) for k in (1, 2, 3, 4))
    if len(set(channels)) != 4:
        channels = (1, 2, 3, 4)
    return OutputMap(channels, (pmin,) * 4, (pmax,) * 4,  # type: ignore[arg-type]
                     "parameters" if read else "configured")


def _px4_outputs(p: Mapping[str, float], lo: float, hi: float) -> OutputMap:
    # PX4 >= 1.14 control allocation: PWM_MAIN_FUNCn 101.. = Motor 1..; PWM_MAIN_MINn / MAXn
    chans = {}
    for n in range(1, 17):
        f = p.get(f"PWM_MAIN_FUNC{n}")
        if f is not None and 101 <= f <= 104 and int(f) - 100 not in chans:
            chans[int(f) - 100] = n
    channels = tuple(chans.get(k, k) for k in (1, 2, 3, 4))
    if len(set(channels)) != 4:
        channels = (1, 2, 3, 4)
    mins, maxs, read = [], [], True
    for c in channels:
        a, b = p.get(f"PWM_MAIN_MIN{c}"), p.get(f"PWM_MAIN_MAX{c}")
        if not _pwm_range(a, b):
            a, b, read = lo, hi, False
        mins.append(float(a))
        maxs.append(float(b))
    return OutputMap(channels, tuple(mins), tuple(maxs),  # type: ignore[arg-type]
                     "parameters" if read else "configured")


# SERVO_OUTPUT_RAW carries outputs 1..16: the motors may be on any of them
_AP_PWM = ("MOT_PWM_MIN", "MOT_PWM_MAX", "RC3_MIN", "RC3_MAX") + tuple(
    f"SERVO{n}_FUNCTION" for n in range(1, 17))
_PX4_PWM = tuple(f"PWM_MAIN_FUNC{n}" for n in range(1, 9)) + tuple(
    f"PWM_MAIN_{k}{n}" for n in range(1, 9) for k in ("MIN", "MAX"))

PROFILES: Mapping[str, AutopilotProfile] = {
    # the simulator's LOITER is a plain position hold (no pilot throttle to fall to); its
    # GUIDED times setpoints out into a failsafe, so the hand-back commands LOITER
    "loopback": AutopilotProfile("loopback", hold_mode=5),
    "ardupilot": AutopilotProfile(
        "ardupilot", needs_origin=True, pwm_parameters=_AP_PWM, actuator_override=False,
        hold_thrust=0.5, guided_timeout_param="GUID_TIMEOUT",
        thrust_as_thrust_param="GUID_OPTIONS"),
    "px4": AutopilotProfile(
        "px4",
        actuator_messages=("ACTUATOR_OUTPUT_STATUS", "SERVO_OUTPUT_RAW"),
        raw_imu_scaled=False,
        param_int_bytewise=True,
        pwm_parameters=_PX4_PWM,
        actuator_override=False,
        control_mode=px4_custom_mode(6),
        hold_mode=px4_custom_mode(4, 3),
        setpoint_prestream_s=1.0,
        hold_thrust="required",
        mode_names=_PX4_MODES,
    ),
}


def profile_for(configured: str, autopilot_type: int | None) -> AutopilotProfile:
    """The configured profile, or (``auto``) the one the HEARTBEAT's autopilot type selects."""
    if configured != "auto":
        try:
            return PROFILES[configured]
        except KeyError:
            raise ValueError(
                f"unknown profile {configured!r}; valid are {sorted(PROFILES)}") from None
    if autopilot_type == M.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return PROFILES["ardupilot"]
    if autopilot_type == M.MAV_AUTOPILOT_PX4:
        return PROFILES["px4"]
    return PROFILES["loopback"]


_INT_TYPES = {
    M.MAV_PARAM_TYPE_UINT8: "<B", M.MAV_PARAM_TYPE_INT8: "<b",
    M.MAV_PARAM_TYPE_UINT16: "<H", M.MAV_PARAM_TYPE_INT16: "<h",
    M.MAV_PARAM_TYPE_UINT32: "<I", M.MAV_PARAM_TYPE_INT32: "<i",
}


def decode_param_value(profile: AutopilotProfile, value: float, param_type: int) -> float:
    """A PARAM_VALUE's number: ArduPilot sends every type as its float value; PX4 copies the
    bytes of an integer parameter into the float field (MAVLink's "bytewise" encoding)."""
    fmt = _INT_TYPES.get(param_type)
    if fmt is None or not profile.param_int_bytewise:
        return float(value)
    raw = struct.pack("<f", value)
    size = struct.calcsize(fmt)
    return float(struct.unpack(fmt, raw[:size])[0])
