"""Flight modes (ArduCopter custom-mode numbers) and the records the FC reports.

The numbers are ArduCopter's ``custom_mode`` values, so pymavlink's
``mode_mapping_acm`` / ``mavutil.mode_string_v10`` name them correctly when the MAVLink
endpoint puts ``int(mode)`` in HEARTBEAT.custom_mode.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

from dynest.tools.sim.samples import Quat, Vec3

__all__ = [
    "FlightMode",
    "POSITION_MODES",
    "Ack",
    "StatusText",
    "FcStatus",
    "FcTargets",
    "Severity",
]


class FlightMode(IntEnum):
    STABILIZE = 0  # level attitude, held heading, collective = learned hover thrust
    ALT_HOLD = 2  # level attitude, held heading and altitude (horizontal drift)
    AUTO = 3  # built-in trajectory (start_trajectory), LOITER at its end
    GUIDED = 4  # external setpoints (SET_*_TARGET, actuator controls)
    LOITER = 5  # hold the position and heading where entered
    BRAKE = 17  # stop and hold where entered

    @classmethod
    def parse(cls, mode: FlightMode | int | str) -> FlightMode:
        """Accept a FlightMode, its number or its (case-insensitive) name."""
        if isinstance(mode, FlightMode):
            return mode
        if isinstance(mode, str):
            try:
                return cls[mode.strip().upper()]
            except KeyError:
                raise ValueError(f"unknown flight mode {mode!r}") from None
        if isinstance(mode, bool) or not isinstance(mode, int):
            raise ValueError(f"unknown flight mode {mode!r}")
        return cls(mode)  # ValueError for unknown numbers


#: Modes that need a position estimate (ArduCopter: modes that "require GPS").
POSITION_MODES = frozenset(
    {FlightMode.AUTO, FlightMode.GUIDED, FlightMode.LOITER, FlightMode.BRAKE}
)


class Severity(IntEnum):
    """MAV_SEVERITY values for STATUSTEXT."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


class Ack(NamedTuple):
    """Result of a command or setpoint: unpacks as ``(ok, reason)`` and is falsy on refusal."""

    ok: bool
    reason: str = ""

    def __bool__(self) -> bool:  # a refused command tests False, unlike a plain tuple
        return self.ok


@dataclass(slots=True, frozen=True)
class StatusText:
    """A message for the endpoint to emit as STATUSTEXT."""

    t_us: int
    severity: Severity
    text: str


@dataclass(slots=True, frozen=True)
class FcStatus:
    """Snapshot of the FC state (for HEARTBEAT, SYS_STATUS, EKF/health reporting)."""

    t_us: int
    armed: bool
    mode: FlightMode
    position_valid: bool  # the FC's position estimate is initialised
    position_source: str  # configured source: "mocap" | "external"
    position_source_active: str  # the one fused now ("mocap" on external fallback)
    position_source_healthy: bool  # the configured source is fresh
    hover_thrust: float  # learned collective at hover (MOT_THST_HOVER)
    guided_submode: str  # "position" | "attitude" | "rate" | "" outside GUIDED
    actuator_override: tuple[bool, bool, bool, bool]  # roll, pitch, yaw, thrust overridden
    flying: bool
    last_reason: str  # the most recent failsafe / refusal reason


@dataclass(slots=True, frozen=True)
class FcTargets:
    """What the controller is tracking now (ATTITUDE_TARGET / POSITION_TARGET_LOCAL_NED)."""

    t_us: int
    q_ned_from_body: Quat  # attitude target
    body_rates_frd_rad_s: Vec3  # rate-loop setpoints
    thrust: float  # collective sent to the mixer (before desaturation)
    pos_ned_m: Vec3 | None  # None when no position loop runs (attitude modes)
    vel_ned_m_s: Vec3 | None
    acc_ned_m_s2: Vec3 | None
    yaw_rad: float
