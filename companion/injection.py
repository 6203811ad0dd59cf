"""Relay setpoints to MAVLink, per autopilot profile: the only place that builds them.

The experiment (:mod:`dynest.identification.experiment`) says *what* to command in the loop's
own terms; :class:`Injector` turns it into the message the autopilot takes
(:mod:`dynest.companion.profiles`, "identification"):

==================  ==================================================================
ActuatorSetpoint    SET_ACTUATOR_CONTROL_TARGET group 0 (NaN: the autopilot's channel)
RateSetpoint        SET_ATTITUDE_TARGET, attitude ignored, the three body rates given
                    (ArduCopter takes all three or none)
AttitudeSetpoint    SET_ATTITUDE_TARGET, rates ignored
thrust None         "the autopilot holds the height": left out on the loopback, 0.5 on
                    ArduCopter while GUID_OPTIONS bit 3 is clear (its zero climb rate;
                    ArduCopter *stops* on a SET_ATTITUDE_TARGET without thrust),
                    refused on PX4 (its thrust is always the collective: the
                    experiment's altitude hold must give it)
HoldTarget          SET_POSITION_TARGET_LOCAL_NED, position and yaw (the autopilot's
                    position controller holds there)
==================  ==================================================================

**Refresh.** A message goes out when ``refresh_s`` passed since the last one (the autopilots
time setpoints out: ArduCopter after GUID_TIMEOUT, PX4 offboard after COM_OF_LOSS_T, the
loopback after SIM_SP_TIMEOUT), at once when the caller marks it ``urgent`` (a relay switch
goes out on the sample that caused it), and when its content changed but not more often than
every ``min_interval_s`` (the slow position and altitude holds change it on every sample:
the link carries at most ``1 / min_interval_s`` of them, not the sample rate).

Times: ``time_boot_ms`` is the autopilot's clock (the newest stamp the service has seen).
"""

from __future__ import annotations

import math
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as M

from dynest.companion.profiles import AutopilotProfile
from dynest.identification.experiment import (
    ActuatorSetpoint,
    AttitudeSetpoint,
    HoldTarget,
    RateSetpoint,
)

__all__ = ["Injector", "InjectionError", "POSITION_HOLD_MASK"]

#: SET_POSITION_TARGET_LOCAL_NED: position and yaw used; velocity, acceleration, yaw rate not
POSITION_HOLD_MASK = (M.POSITION_TARGET_TYPEMASK_VX_IGNORE | M.POSITION_TARGET_TYPEMASK_VY_IGNORE
                      | M.POSITION_TARGET_TYPEMASK_VZ_IGNORE
                      | M.POSITION_TARGET_TYPEMASK_AX_IGNORE
                      | M.POSITION_TARGET_TYPEMASK_AY_IGNORE
                      | M.POSITION_TARGET_TYPEMASK_AZ_IGNORE
                      | M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
_RATES_IGNORE = (M.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                 | M.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                 | M.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)
_NAN = float("nan")


class InjectionError(ValueError):
    """A setpoint this autopilot cannot take as given (the session aborts the loop)."""


class Injector:
    """Builds and rate-limits the setpoint messages of one autopilot (module docstring)."""

    def __init__(self, profile: AutopilotProfile, target_system: int, target_component: int,
                 *, refresh_s: float = 0.1, min_interval_s: float = 0.02) -> None:
        self.profile = profile
        self.ts = int(target_system)
        self.tc = int(target_component)
        self.refresh_s = float(refresh_s)
        self.min_interval_s = float(min_interval_s)
        #: ArduCopter: GUID_OPTIONS bit 3 is set (thrust is the collective, not a climb rate)
        self.thrust_as_thrust = False
        self._last_key: Any = None
        self._last_s = -math.inf

    def reset(self) -> None:
        """Forget the last message: the next one goes out whatever it holds."""
        self._last_key = None
        self._last_s = -math.inf

    # ------------------------------------------------------------------ thrust
    def _thrust(self, thrust: float | None) -> tuple[float, int]:
        """(thrust field, extra type_mask bits)."""
        if thrust is not None:
            if self.profile.hold_thrust == 0.5 and not self.thrust_as_thrust:
                raise InjectionError("a collective thrust needs GUID_OPTIONS bit 3 (thrust as "
                                     "thrust), which is not set")
            return float(thrust), 0
        hold = self.profile.hold_thrust
        if hold is None:
            return 0.0, M.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
        if hold == "required" or self.thrust_as_thrust:
            raise InjectionError(f"{self.profile.name}: an attitude or rate setpoint must carry "
                                 "the collective thrust (the experiment's altitude hold)")
        return float(hold), 0

    # ------------------------------------------------------------------ messages
    def setpoint(self, sp: Any, now: float, t_boot_ms: int, urgent: bool = False) -> list[Any]:
        """The message for a setpoint, or [] when it is not due (module docstring)."""
        if isinstance(sp, ActuatorSetpoint):
            if not self.profile.actuator_override:
                raise InjectionError(f"{self.profile.name} takes no actuator override")
            key = ("act", *(round(v, 6) if v == v else None for v in sp.as_controls()))
            build = lambda: M.MAVLink_set_actuator_control_target_message(  # noqa: E731
                t_boot_ms * 1000, 0, self.ts, self.tc,
                [*sp.as_controls(), _NAN, _NAN, _NAN, _NAN])
        elif isinstance(sp, RateSetpoint):
            thrust, bits = self._thrust(sp.thrust)
            r = sp.body_rates_frd_rad_s
            key = ("rate", round(r[0], 6), round(r[1], 6), round(r[2], 6), round(thrust, 4),
                   bits)
            build = lambda: M.MAVLink_set_attitude_target_message(  # noqa: E731
                t_boot_ms, self.ts, self.tc,
                M.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE | bits, [1.0, 0.0, 0.0, 0.0],
                float(r[0]), float(r[1]), float(r[2]), thrust)
        elif isinstance(sp, AttitudeSetpoint):
            thrust, bits = self._thrust(sp.thrust)
            q = sp.q_ned_from_body
            key = ("att", *(round(c, 6) for c in q), round(thrust, 4), bits)
            build = lambda: M.MAVLink_set_attitude_target_message(  # noqa: E731
                t_boot_ms, self.ts, self.tc, _RATES_IGNORE | bits, [float(c) for c in q],
                0.0, 0.0, 0.0, thrust)
        elif isinstance(sp, HoldTarget):
            p = sp.pos_ned_m
            key = ("hold", round(p[0], 3), round(p[1], 3), round(p[2], 3), round(sp.yaw_rad, 3))
            build = lambda: M.MAVLink_set_position_target_local_ned_message(  # noqa: E731
                t_boot_ms, self.ts, self.tc, M.MAV_FRAME_LOCAL_NED, POSITION_HOLD_MASK,
                float(p[0]), float(p[1]), float(p[2]), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                float(sp.yaw_rad), 0.0)
        else:
            raise InjectionError(f"not a setpoint: {type(sp).__name__}")
        since = now - self._last_s
        if not urgent and since < self.refresh_s and (
                key == self._last_key or since < self.min_interval_s):
            return []
        self._last_key = key
        self._last_s = now
        return [build()]

    def clear_override(self, t_boot_ms: int) -> list[Any]:
        """An actuator override with every channel NaN: all back to the autopilot."""
        self.reset()
        return [M.MAVLink_set_actuator_control_target_message(
            t_boot_ms * 1000, 0, self.ts, self.tc, [_NAN] * 8)]

    def set_mode(self, custom_mode: int) -> Any:
        """MAV_CMD_DO_SET_MODE for a custom mode of this autopilot."""
        p1, p2, p3 = self.profile.set_mode_params(custom_mode)
        return M.MAVLink_command_long_message(self.ts, self.tc, M.MAV_CMD_DO_SET_MODE, 0,
                                              p1, p2, p3, 0, 0, 0, 0)

