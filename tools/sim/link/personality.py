"""Autopilot personalities: how the simulated vehicle behaves on MAVLink where stock
autopilots differ in ways a companion service depends on.

One :class:`Personality` object per name (``loopback``, ``ardupilot``, ``px4``), consulted by
the link (:mod:`.vehicle_link`, :mod:`.commands`, :mod:`.telemetry`, :mod:`.params`); nothing
else branches on the name. Every difference is a field or a method here, and the README of
``tools/sim`` lists each with the autopilot source file it was taken from.

The flight controller underneath stays the same emulation (ArduCopter-numbered
:class:`~dynest.tools.sim.fc.modes.FlightMode`); a personality maps its own mode numbers
onto it (PX4 OFFBOARD = the FC's GUIDED, POSCTL = LOITER, ...), decides which setpoints and
external-position messages reach it, which parameters exist and what they change.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from dynest.tools.sim.fc.modes import FlightMode
from dynest.tools.sim.link.codec import mavlink2 as M
from dynest.tools.sim.link.streams import DISABLED, interval_us_from_rate
from dynest.tools.sim.link.telemetry import MSG

__all__ = [
    "ParamSpec",
    "ModeEntry",
    "Personality",
    "PERSONALITIES",
    "get_personality",
    "PERSONALITY_NAMES",
]

INT8 = M.MAV_PARAM_TYPE_INT8
INT16 = M.MAV_PARAM_TYPE_INT16
INT32 = M.MAV_PARAM_TYPE_INT32
REAL32 = M.MAV_PARAM_TYPE_REAL32

PERSONALITY_NAMES = ("loopback", "ardupilot", "px4")


@dataclass(frozen=True, slots=True)
class ParamSpec:
    """One parameter: default value, MAV_PARAM_TYPE, and whether it needs a reboot."""

    name: str
    value: float
    type: int
    reboot: bool = False  # stored at once, effective at the next FC reboot (as on the FC)


@dataclass(frozen=True, slots=True)
class ModeEntry:
    """A mode as the personality names and numbers it, and the FC mode that flies it."""

    name: str
    custom_mode: int  # HEARTBEAT.custom_mode / SET_MODE.custom_mode
    fc_mode: FlightMode
    variant: str = ""  # "nogps": ArduCopter GUIDED_NOGPS (attitude targets only)
    base_flags: int = 0  # extra HEARTBEAT base_mode flags in this mode


def _p(params: Mapping[str, float], name: str, default: float = 0.0) -> float:
    v = params.get(name)
    return default if v is None else float(v)


# ---------------------------------------------------------------------------------- modes

_GUIDED_FLAG = M.MAV_MODE_FLAG_GUIDED_ENABLED
_AUTO_FLAG = M.MAV_MODE_FLAG_AUTO_ENABLED

# ArduCopter/mode.h: Mode::Number (STABILIZE 0, ALT_HOLD 2, AUTO 3, GUIDED 4, LOITER 5,
# BRAKE 17, GUIDED_NOGPS 20); HEARTBEAT sets GUIDED_ENABLED in the position modes
# (ArduCopter/GCS_Mavlink.cpp base_mode()).
_ARDUCOPTER_MODES = (
    ModeEntry("STABILIZE", 0, FlightMode.STABILIZE),
    ModeEntry("ALT_HOLD", 2, FlightMode.ALT_HOLD),
    ModeEntry("AUTO", 3, FlightMode.AUTO, base_flags=_GUIDED_FLAG),
    ModeEntry("GUIDED", 4, FlightMode.GUIDED, base_flags=_GUIDED_FLAG),
    ModeEntry("LOITER", 5, FlightMode.LOITER, base_flags=_GUIDED_FLAG),
    ModeEntry("BRAKE", 17, FlightMode.BRAKE, base_flags=_GUIDED_FLAG),
)
_GUIDED_NOGPS = ModeEntry("GUIDED_NOGPS", 20, FlightMode.GUIDED, variant="nogps",
                          base_flags=_GUIDED_FLAG)


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT custom_mode: ``union px4_custom_mode`` (reserved u16, main_mode u8,
    sub_mode u8), little-endian: main in bits 16-23, sub in bits 24-31."""
    return ((int(main) & 0xFF) << 16) | ((int(sub) & 0xFF) << 24)


# src/modules/commander/px4_custom_mode.h: PX4_CUSTOM_MAIN_MODE MANUAL 1, ALTCTL 2, POSCTL 3,
# AUTO 4, ACRO 5, OFFBOARD 6, STABILIZED 7; AUTO sub modes READY 1, TAKEOFF 2, LOITER 3,
# MISSION 4, RTL 5, LAND 6.
_PX4_MODES = (
    ModeEntry("STABILIZED", px4_custom_mode(7), FlightMode.STABILIZE),
    ModeEntry("ALTCTL", px4_custom_mode(2), FlightMode.ALT_HOLD),
    ModeEntry("POSCTL", px4_custom_mode(3), FlightMode.LOITER, base_flags=_GUIDED_FLAG),
    ModeEntry("AUTO_MISSION", px4_custom_mode(4, 4), FlightMode.AUTO,
              base_flags=_GUIDED_FLAG | _AUTO_FLAG),
    ModeEntry("AUTO_LOITER", px4_custom_mode(4, 3), FlightMode.BRAKE,
              base_flags=_GUIDED_FLAG | _AUTO_FLAG),
    ModeEntry("OFFBOARD", px4_custom_mode(6), FlightMode.GUIDED,
              base_flags=_GUIDED_FLAG | _AUTO_FLAG),
)


# ---------------------------------------------------------------------------- parameters

def _servo_params() -> tuple[ParamSpec, ...]:
    out = []
    for i in range(1, 5):
        out += [
            ParamSpec(f"SERVO{i}_FUNCTION", 32 + i, INT16),  # 33..36 = Motor1..4
            ParamSpec(f"SERVO{i}_MIN", 1000, INT16),
            ParamSpec(f"SERVO{i}_MAX", 2000, INT16),
            ParamSpec(f"SERVO{i}_TRIM", 1500, INT16),
        ]
    return tuple(out)


_SR_GROUPS: dict[str, tuple[int, ...]] = {
    # libraries/GCS_MAVLink/GCS_MAVLink_Parameters.cpp STREAM_*_msgs (the messages the sim
    # has); Copter's default rate of every group is 0 (AP_MAV_DEFAULT_STREAM_RATE_* 0).
    "SR0_RAW_SENS": (),
    "SR0_EXT_STAT": (MSG.SYS_STATUS,),
    "SR0_RC_CHAN": (MSG.SERVO_OUTPUT_RAW,),
    "SR0_RAW_CTRL": (),
    "SR0_POSITION": (MSG.LOCAL_POSITION_NED,),
    "SR0_EXTRA1": (MSG.ATTITUDE,),
    "SR0_EXTRA2": (),
    "SR0_EXTRA3": (MSG.SYSTEM_TIME, MSG.BATTERY_STATUS),
    "SR0_PARAMS": (),
    "SR0_ADSB": (),
}
# MAV_DATA_STREAM ids of REQUEST_DATA_STREAM -> SRx_ parameter (GCS_Common.cpp
# handle_request_data_stream)
_DATA_STREAM_PARAM = {
    M.MAV_DATA_STREAM_RAW_SENSORS: "SR0_RAW_SENS",
    M.MAV_DATA_STREAM_EXTENDED_STATUS: "SR0_EXT_STAT",
    M.MAV_DATA_STREAM_RC_CHANNELS: "SR0_RC_CHAN",
    M.MAV_DATA_STREAM_RAW_CONTROLLER: "SR0_RAW_CTRL",
    M.MAV_DATA_STREAM_POSITION: "SR0_POSITION",
    M.MAV_DATA_STREAM_EXTRA1: "SR0_EXTRA1",
    M.MAV_DATA_STREAM_EXTRA2: "SR0_EXTRA2",
    M.MAV_DATA_STREAM_EXTRA3: "SR0_EXTRA3",
}

_ARDUPILOT_PARAMS = (
    ParamSpec("SYSID_THISMAV", 1, INT16),
    ParamSpec("SYSID_MYGCS", 255, INT16),
    ParamSpec("GUID_OPTIONS", 0, INT32),
    ParamSpec("GUID_TIMEOUT", 3.0, REAL32),
    ParamSpec("PILOT_SPEED_UP", 250, INT16),
    ParamSpec("PILOT_SPEED_DN", 0, INT16),
    *_servo_params(),
    ParamSpec("MOT_PWM_MIN", 1000, INT16),
    ParamSpec("MOT_PWM_MAX", 2000, INT16),
    ParamSpec("MOT_SPIN_MIN", 0.15, REAL32),
    ParamSpec("MOT_THST_HOVER", 0.35, REAL32),  # live: the FC's learned hover thrust
    *(ParamSpec(name, 0, INT16) for name in _SR_GROUPS),
    ParamSpec("SCHED_LOOP_RATE", 400, INT16, reboot=True),
    ParamSpec("VISO_TYPE", 1, INT8),  # sim: MAVLink ExternalNav set up (stock default 0)
    ParamSpec("VISO_DELAY_MS", 10, INT16),
    ParamSpec("VISO_QUAL_MIN", 0, INT8),
    ParamSpec("EK3_SRC1_POSXY", 6, INT8),  # 6 = ExternalNav
    ParamSpec("EK3_SRC1_VELXY", 6, INT8),
    ParamSpec("EK3_SRC1_POSZ", 6, INT8),
    ParamSpec("EK3_SRC1_YAW", 6, INT8),
)

_PX4_PARAMS = (
    ParamSpec("MAV_SYS_ID", 1, INT32),
    ParamSpec("MAV_COMP_ID", 1, INT32),
    ParamSpec("MAV_0_MODE", 2, INT32, reboot=True),  # 0 Normal, 2 Onboard (sim default)
    ParamSpec("COM_OF_LOSS_T", 1.0, REAL32),
    ParamSpec("COM_OBL_RC_ACT", 0, INT32),  # 0 Position, 1 Altitude, 2 Manual, 5 Hold
    ParamSpec("EKF2_EV_CTRL", 15, INT32),  # bits: 0 hpos, 1 vpos, 2 vel, 3 yaw
    ParamSpec("EKF2_EV_DELAY", 0.0, REAL32),
    ParamSpec("EKF2_HGT_REF", 3, INT32),  # 3 = vision (sim; stock 1 = GNSS)
    *(ParamSpec(f"PWM_MAIN_MIN{i}", 1000, INT32) for i in range(1, 5)),
    *(ParamSpec(f"PWM_MAIN_MAX{i}", 2000, INT32) for i in range(1, 5)),
    *(ParamSpec(f"PWM_MAIN_FUNC{i}", 100 + i, INT32) for i in range(1, 5)),  # Motor 1..4
    ParamSpec("IMU_GYRO_RATEMAX", 400, INT32, reboot=True),
    ParamSpec("MPC_THR_HOVER", 0.35, REAL32),  # live: the FC's learned hover thrust
)

_LOOPBACK_PARAMS = (
    ParamSpec("SIM_SYSID", 1, INT32),
    ParamSpec("SIM_SP_TIMEOUT", 0.5, REAL32),  # GUIDED setpoint timeout -> LOITER
    ParamSpec("SIM_PWM_MIN", 1000, INT32),
    ParamSpec("SIM_PWM_MAX", 2000, INT32),
)


# ------------------------------------------------------------- external-position checks

def _finite(*vals: float) -> bool:
    return all(math.isfinite(v) for v in vals)


def _odometry_loopback(m: Any, params: Mapping[str, float]) -> str | None:
    if m.frame_id not in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_FRD):
        return f"frame_id {m.frame_id} not LOCAL_NED (1) / LOCAL_FRD (20)"
    if m.child_frame_id not in (M.MAV_FRAME_BODY_FRD, M.MAV_FRAME_LOCAL_NED,
                                M.MAV_FRAME_LOCAL_FRD):
        return f"child_frame_id {m.child_frame_id} not BODY_FRD / LOCAL_NED / LOCAL_FRD"
    return None


def _ardupilot_viso(params: Mapping[str, float]) -> str | None:
    if int(_p(params, "VISO_TYPE")) == 0:
        return "VISO_TYPE 0: no visual-odometry backend, message ignored"
    if int(_p(params, "EK3_SRC1_POSXY")) != 6:
        return "EK3_SRC1_POSXY is not 6 (ExternalNav): not fused by EKF3"
    return None


def _odometry_ardupilot(m: Any, params: Mapping[str, float]) -> str | None:
    r = _ardupilot_viso(params)
    if r:
        return r
    # GCS_Common.cpp handle_odometry: frame_id LOCAL_FRD and child BODY_FRD only
    if m.frame_id != M.MAV_FRAME_LOCAL_FRD or m.child_frame_id != M.MAV_FRAME_BODY_FRD:
        return (
            f"frame_id {m.frame_id} / child_frame_id {m.child_frame_id}: ArduPilot takes "
            f"only LOCAL_FRD (20) / BODY_FRD (12)"
        )
    q = int(getattr(m, "quality", 0))
    if q < int(_p(params, "VISO_QUAL_MIN")) or q < 0:
        return f"quality {q} below VISO_QUAL_MIN {int(_p(params, 'VISO_QUAL_MIN'))}"
    return None


def _vision_ardupilot(m: Any, params: Mapping[str, float]) -> str | None:
    return _ardupilot_viso(params)


_PX4_EV_TYPES = (
    M.MAV_ESTIMATOR_TYPE_UNKNOWN,
    M.MAV_ESTIMATOR_TYPE_NAIVE,
    M.MAV_ESTIMATOR_TYPE_VISION,
    M.MAV_ESTIMATOR_TYPE_VIO,
)


def _odometry_px4(m: Any, params: Mapping[str, float]) -> str | None:
    # mavlink_receiver.cpp handle_message_odometry: VISION / VIO / NAIVE / UNKNOWN ->
    # vehicle_visual_odometry (EKF2), MOCAP -> vehicle_mocap_odometry (not fused by EKF2)
    et = int(getattr(m, "estimator_type", 0))
    if et == M.MAV_ESTIMATOR_TYPE_MOCAP:
        return "estimator_type MOCAP: published as vehicle_mocap_odometry, EKF2 ignores it"
    if et not in _PX4_EV_TYPES:
        return f"estimator_type {et} unsupported (needs VISION, VIO, NAIVE or UNKNOWN)"
    if m.frame_id not in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_FRD):
        return f"frame_id {m.frame_id} unsupported (LOCAL_NED or LOCAL_FRD)"
    if m.child_frame_id not in (M.MAV_FRAME_BODY_FRD, M.MAV_FRAME_LOCAL_NED,
                                M.MAV_FRAME_LOCAL_FRD):
        return f"child_frame_id {m.child_frame_id} unsupported (BODY_FRD, LOCAL_NED, LOCAL_FRD)"
    if int(_p(params, "EKF2_EV_CTRL")) & 1 == 0:
        return "EKF2_EV_CTRL bit 0 clear: horizontal vision position not fused"
    return None


def _vision_px4(m: Any, params: Mapping[str, float]) -> str | None:
    if int(_p(params, "EKF2_EV_CTRL")) & 1 == 0:
        return "EKF2_EV_CTRL bit 0 clear: horizontal vision position not fused"
    return None


def _accept(m: Any, params: Mapping[str, float]) -> str | None:
    return None


# ------------------------------------------------------------------------ stream tables

def _rates(table: Mapping[int, float]) -> dict[int, int]:
    return {mid: interval_us_from_rate(hz) for mid, hz in table.items()}


def _streams_loopback(params: Mapping[str, float], s: Any) -> dict[int, int]:
    imu_iv = interval_us_from_rate(s.highres_imu_hz)
    servo = imu_iv if s.servo_output_raw_hz is None else interval_us_from_rate(
        s.servo_output_raw_hz
    )
    return {
        MSG.HEARTBEAT: interval_us_from_rate(s.heartbeat_hz),
        MSG.HIGHRES_IMU: imu_iv,
        MSG.SERVO_OUTPUT_RAW: servo,
        MSG.ATTITUDE_QUATERNION: interval_us_from_rate(s.attitude_quaternion_hz),
        MSG.ATTITUDE: interval_us_from_rate(s.attitude_hz),
        MSG.LOCAL_POSITION_NED: interval_us_from_rate(s.local_position_ned_hz),
        MSG.SYSTEM_TIME: interval_us_from_rate(s.system_time_hz),
        MSG.SYS_STATUS: interval_us_from_rate(s.sys_status_hz),
        MSG.BATTERY_STATUS: interval_us_from_rate(s.battery_status_hz),
        MSG.TIMESYNC: interval_us_from_rate(s.timesync_hz),
    }


def _streams_ardupilot(params: Mapping[str, float], s: Any) -> dict[int, int]:
    out = {mid: DISABLED for mid in _streams_loopback(params, s)}
    out[MSG.HEARTBEAT] = interval_us_from_rate(1.0)
    out[MSG.TIMESYNC] = interval_us_from_rate(s.timesync_hz)
    for name, mids in _SR_GROUPS.items():
        for mid in mids:
            out[mid] = interval_us_from_rate(_p(params, name))
    return out


# src/modules/mavlink/mavlink_main.cpp configure_streams_to_default(): the rates of the
# messages the sim has, MAVLINK_MODE_NORMAL (0) and MAVLINK_MODE_ONBOARD (2).
_PX4_NORMAL = {
    MSG.HEARTBEAT: 1.0, MSG.ATTITUDE: 15.0, MSG.LOCAL_POSITION_NED: 1.0,
    MSG.SERVO_OUTPUT_RAW: 1.0, MSG.SYS_STATUS: 1.0, MSG.BATTERY_STATUS: 0.5,
    MSG.HIGHRES_IMU: 0.0, MSG.ATTITUDE_QUATERNION: 0.0, MSG.SYSTEM_TIME: 0.0,
    MSG.TIMESYNC: 0.0,
}
_PX4_ONBOARD = {
    MSG.HEARTBEAT: 1.0, MSG.TIMESYNC: 10.0, MSG.HIGHRES_IMU: 50.0,
    MSG.LOCAL_POSITION_NED: 30.0, MSG.ATTITUDE: 100.0, MSG.ATTITUDE_QUATERNION: 50.0,
    MSG.BATTERY_STATUS: 0.5, MSG.SERVO_OUTPUT_RAW: 10.0, MSG.SYS_STATUS: 5.0,
    MSG.SYSTEM_TIME: 1.0,
}
# PX4 streams ACTUATOR_OUTPUT_STATUS on request (src/modules/mavlink/streams/
# ACTUATOR_OUTPUT_STATUS.hpp); ArduPilot has no such message
_PX4_NORMAL[MSG.ACTUATOR_OUTPUT_STATUS] = 0.0
_PX4_ONBOARD[MSG.ACTUATOR_OUTPUT_STATUS] = 0.0


def _streams_px4(params: Mapping[str, float], s: Any) -> dict[int, int]:
    table = _PX4_ONBOARD if int(_p(params, "MAV_0_MODE", 2)) == 2 else _PX4_NORMAL
    return _rates(table)


# --------------------------------------------------------------- guided / offboard rules

@dataclass(frozen=True, slots=True)
class SetpointTimeout:
    timeout_s: float
    action: str  # "mode" | "hold" (FlightController.configure_setpoint_timeout)
    mode: FlightMode
    text: str
    failsafe: bool  # report the timeout as a failsafe event


def _timeout_loopback(params: Mapping[str, float]) -> SetpointTimeout:
    t = max(0.05, _p(params, "SIM_SP_TIMEOUT", 0.5))
    return SetpointTimeout(t, "mode", FlightMode.LOITER,
                           "GUIDED: setpoint timeout, switching to LOITER", True)


def _timeout_ardupilot(params: Mapping[str, float]) -> SetpointTimeout:
    # mode_guided.cpp get_timeout_ms(): MAX(GUID_TIMEOUT, 0.1) s; then level and stop
    # climbing (angle control) / zero velocity (velocity, acceleration control), in GUIDED.
    t = max(0.1, _p(params, "GUID_TIMEOUT", 3.0))
    return SetpointTimeout(t, "hold", FlightMode.GUIDED,
                           "Guided: setpoint timeout, levelling", False)


_PX4_OBL_MODE = {0: FlightMode.LOITER, 1: FlightMode.ALT_HOLD, 2: FlightMode.STABILIZE,
                 5: FlightMode.BRAKE}


def _timeout_px4(params: Mapping[str, float]) -> SetpointTimeout:
    # commander: offboard lost after COM_OF_LOSS_T -> COM_OBL_RC_ACT (0 Position, ...)
    t = max(0.05, _p(params, "COM_OF_LOSS_T", 1.0))
    mode = _PX4_OBL_MODE.get(int(_p(params, "COM_OBL_RC_ACT")), FlightMode.LOITER)
    return SetpointTimeout(t, "mode", mode, "Failsafe: offboard control lost", True)


def _pwm_loopback(params: Mapping[str, float]) -> tuple[int, int]:
    return int(_p(params, "SIM_PWM_MIN", 1000)), int(_p(params, "SIM_PWM_MAX", 2000))


def _pwm_ardupilot(params: Mapping[str, float]) -> tuple[int, int]:
    # SRV_Channels / AP_MotorsMulticopter: MOT_PWM_MIN/MAX when set, else the servo range
    lo, hi = int(_p(params, "MOT_PWM_MIN")), int(_p(params, "MOT_PWM_MAX"))
    if lo <= 0 or hi <= lo:
        lo, hi = int(_p(params, "SERVO1_MIN", 1000)), int(_p(params, "SERVO1_MAX", 2000))
    return lo, hi


def _pwm_px4(params: Mapping[str, float]) -> tuple[int, int]:
    return int(_p(params, "PWM_MAIN_MIN1", 1000)), int(_p(params, "PWM_MAIN_MAX1", 2000))


def _thrust_loopback(
    params: Mapping[str, float], thrust: float
) -> tuple[float | None, float | None]:
    return thrust, None


def _thrust_ardupilot(
    params: Mapping[str, float], thrust: float
) -> tuple[float | None, float | None]:
    """(collective, climb rate m/s): GUID_OPTIONS bit 3 = thrust as thrust, else climb rate
    (0.5 = hold, 1 = PILOT_SPEED_UP, 0 = PILOT_SPEED_DN or PILOT_SPEED_UP if 0)."""
    if int(_p(params, "GUID_OPTIONS")) & 8:
        return thrust, None
    up = _p(params, "PILOT_SPEED_UP", 250.0) * 0.01
    dn = _p(params, "PILOT_SPEED_DN") * 0.01 or up
    return None, (thrust - 0.5) * 2.0 * (up if thrust > 0.5 else dn)


def _max_rate_none(params: Mapping[str, float]) -> float | None:
    return None


def _max_rate_ardupilot(params: Mapping[str, float]) -> float | None:
    # measured on ArduCopter SITL (shared notes): 200 Hz works at SCHED_LOOP_RATE 400,
    # 400 Hz is refused below SCHED_LOOP_RATE 800
    return 0.5 * _p(params, "SCHED_LOOP_RATE", 400.0)


def _imu_rate_none(params: Mapping[str, float]) -> float | None:
    return None


def _imu_rate_ardupilot(params: Mapping[str, float]) -> float | None:
    return _p(params, "SCHED_LOOP_RATE", 400.0)  # the main loop runs at the IMU rate


def _imu_rate_px4(params: Mapping[str, float]) -> float | None:
    return _p(params, "IMU_GYRO_RATEMAX", 400.0)


# ------------------------------------------------------------------------- the object

@dataclass(frozen=True)
class Personality:
    """Everything the link asks about the autopilot it impersonates (module docstring)."""

    name: str
    autopilot: int  # HEARTBEAT.autopilot (MAV_AUTOPILOT)
    modes: tuple[ModeEntry, ...]
    params: tuple[ParamSpec, ...]
    param_bytewise: bool  # PX4: INT32 bits in PARAM_VALUE.param_value; ArduPilot: float(v)
    system_id_param: str
    live_hover_param: str | None  # parameter that reads the FC's learned hover thrust
    stream_defaults: Callable[[Mapping[str, float], Any], dict[int, int]]
    stream_groups: Mapping[str, tuple[int, ...]]  # SRx_ parameter -> message ids
    data_stream_params: Mapping[int, str]  # REQUEST_DATA_STREAM id -> SRx_ parameter
    max_message_rate_hz: Callable[[Mapping[str, float]], float | None]
    imu_rate_hz: Callable[[Mapping[str, float]], float | None]  # None = sim config
    odometry_check: Callable[[Any, Mapping[str, float]], str | None]  # drop reason
    vision_check: Callable[[Any, Mapping[str, float]], str | None]
    setpoint_timeout: Callable[[Mapping[str, float]], SetpointTimeout]
    pwm_range: Callable[[Mapping[str, float]], tuple[int, int]]
    thrust: Callable[[Mapping[str, float], float], tuple[float | None, float | None]]
    actuator_control: bool  # SET_ACTUATOR_CONTROL_TARGET taken
    offboard_entry_rate_hz: float | None  # PX4: setpoints must stream at >= this to enter
    guided_name: str  # the mode setpoints need, for refusal texts
    flight_sw_version: int
    capabilities: int = 0  # extra AUTOPILOT_VERSION capability bits (parameter encoding)
    # SET_ATTITUDE_TARGET with THROTTLE_IGNORE: "accept" (the FC holds the height: the
    # loopback), "hold" (ArduCopter, GCS_MAVLink_Copter.cpp: mode_guided.init(true), a
    # position hold, and the message is dropped), "refuse" (PX4: not verified; the product
    # must always send the collective there, so the simulator refuses the message)
    throttle_ignore: str = "accept"
    reboot_command: bool = True  # MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN reboots the FC
    param_names: tuple[str, ...] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "param_names", tuple(p.name for p in self.params))

    # modes
    def mode_entry(self, fc_mode: int, variant: str = "") -> ModeEntry | None:
        fallback = None
        for e in self.modes:
            if int(e.fc_mode) == int(fc_mode):
                if e.variant == variant:
                    return e
                fallback = fallback or e
        return fallback

    def custom_mode(self, fc_mode: int, variant: str = "") -> int:
        e = self.mode_entry(fc_mode, variant)
        return int(fc_mode) if e is None else e.custom_mode

    def mode_name(self, fc_mode: int, variant: str = "") -> str:
        e = self.mode_entry(fc_mode, variant)
        if e is not None:
            return e.name
        try:
            return FlightMode(int(fc_mode)).name
        except ValueError:
            return str(fc_mode)

    def decode_mode(self, custom_mode: int) -> ModeEntry | None:
        """SET_MODE / DO_SET_MODE custom mode -> entry (PX4: main and sub mode compared;
        a main mode without sub mode matches its first entry)."""
        cm = int(custom_mode) & 0xFFFFFFFF
        for e in self.modes:
            if e.custom_mode == cm:
                return e
        if self.autopilot == M.MAV_AUTOPILOT_PX4 and cm & 0xFF000000 == 0:
            for e in self.modes:
                if e.custom_mode & 0x00FF0000 == cm & 0x00FF0000:
                    return e
        return None

    def parse_mode_name(self, name: str) -> ModeEntry | None:
        n = str(name).strip().upper()
        for e in self.modes:
            if e.name == n:
                return e
        return None

    def do_set_mode_custom(self, p: tuple[float, ...]) -> int:
        """MAV_CMD_DO_SET_MODE params -> custom mode (PX4: param2 main, param3 sub)."""
        if self.autopilot == M.MAV_AUTOPILOT_PX4:
            return px4_custom_mode(int(p[1]), int(p[2]) if math.isfinite(p[2]) else 0)
        return int(p[1])

    def default_params(self, system_id: int, hover_thrust: float) -> dict[str, tuple[float, int]]:
        out: dict[str, tuple[float, int]] = {}
        for spec in self.params:
            v = spec.value
            if spec.name == self.system_id_param:
                v = system_id
            elif spec.name == self.live_hover_param:
                v = hover_thrust
            out[spec.name] = (float(v), spec.type)
        return out

    def reboot_required(self, name: str) -> bool:
        for spec in self.params:
            if spec.name == name:
                return spec.reboot
        return False


_AP_VERSION = (4 << 24) | (5 << 16) | (0 << 8) | 255  # 4.5.0 official
_PX4_VERSION = (1 << 24) | (14 << 16) | (0 << 8) | 255  # v1.14.0 release

PERSONALITIES: Mapping[str, Personality] = {
    "loopback": Personality(
        name="loopback",
        autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA,
        modes=_ARDUCOPTER_MODES,
        params=_LOOPBACK_PARAMS,
        param_bytewise=False,
        system_id_param="SIM_SYSID",
        live_hover_param=None,
        stream_defaults=_streams_loopback,
        stream_groups={},
        data_stream_params={},
        max_message_rate_hz=_max_rate_none,
        imu_rate_hz=_imu_rate_none,
        odometry_check=_odometry_loopback,
        vision_check=_accept,
        setpoint_timeout=_timeout_loopback,
        pwm_range=_pwm_loopback,
        thrust=_thrust_loopback,
        actuator_control=True,
        offboard_entry_rate_hz=None,
        guided_name="GUIDED",
        flight_sw_version=_AP_VERSION,
        reboot_command=False,  # as before: UNSUPPORTED (scenarios can still reboot it)
    ),
    "ardupilot": Personality(
        name="ardupilot",
        autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA,
        modes=(*_ARDUCOPTER_MODES, _GUIDED_NOGPS),
        params=_ARDUPILOT_PARAMS,
        param_bytewise=False,
        system_id_param="SYSID_THISMAV",
        live_hover_param="MOT_THST_HOVER",
        stream_defaults=_streams_ardupilot,
        stream_groups=_SR_GROUPS,
        data_stream_params=_DATA_STREAM_PARAM,
        max_message_rate_hz=_max_rate_ardupilot,
        imu_rate_hz=_imu_rate_ardupilot,
        odometry_check=_odometry_ardupilot,
        vision_check=_vision_ardupilot,
        setpoint_timeout=_timeout_ardupilot,
        pwm_range=_pwm_ardupilot,
        thrust=_thrust_ardupilot,
        actuator_control=False,
        offboard_entry_rate_hz=None,
        guided_name="GUIDED / GUIDED_NOGPS",
        throttle_ignore="hold",
        flight_sw_version=_AP_VERSION,
        capabilities=M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST,
    ),
    "px4": Personality(
        name="px4",
        autopilot=M.MAV_AUTOPILOT_PX4,
        modes=_PX4_MODES,
        params=_PX4_PARAMS,
        param_bytewise=True,
        system_id_param="MAV_SYS_ID",
        live_hover_param="MPC_THR_HOVER",
        stream_defaults=_streams_px4,
        stream_groups={},
        data_stream_params={},
        max_message_rate_hz=_max_rate_none,
        imu_rate_hz=_imu_rate_px4,
        odometry_check=_odometry_px4,
        vision_check=_vision_px4,
        setpoint_timeout=_timeout_px4,
        pwm_range=_pwm_px4,
        thrust=_thrust_loopback,
        actuator_control=False,
        offboard_entry_rate_hz=2.0,
        throttle_ignore="refuse",
        guided_name="OFFBOARD",
        flight_sw_version=_PX4_VERSION,
        capabilities=M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
    ),
}


def get_personality(name: str) -> Personality:
    try:
        return PERSONALITIES[name]
    except KeyError:
        raise ValueError(
            f"unknown personality {name!r} (choose from {', '.join(PERSONALITY_NAMES)})"
        ) from None
