"""Incoming MAVLink: commands, setpoints, external position, TIMESYNC.

Every COMMAND_LONG / COMMAND_INT addressed to us is answered with one COMMAND_ACK (to the
sender's system/component):

=====================================  ============================================
MAV_CMD_COMPONENT_ARM_DISARM (400)     param1 1 arm / 0 disarm, param2 21196 = force;
                                       ACCEPTED or FAILED (the FC's refusal reason is
                                       also sent as STATUSTEXT by the FC)
MAV_CMD_DO_SET_MODE (176)              param1 must have MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                       param2 = ArduCopter custom mode; ACCEPTED / FAILED
MAV_CMD_SET_MESSAGE_INTERVAL (511)     param1 message id, param2 us (-1 off, 0 default);
                                       ACCEPTED, FAILED for a message we cannot stream
MAV_CMD_GET_MESSAGE_INTERVAL (510)     ACK + MESSAGE_INTERVAL
MAV_CMD_REQUEST_MESSAGE (512)          ACK + the message (now); FAILED if unknown
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES ACK + AUTOPILOT_VERSION
anything else                          UNSUPPORTED
=====================================  ============================================

SET_MODE (11) is answered like ArduPilot does: COMMAND_ACK with ``command = 11``.

Setpoints are forwarded to the FC, which decides whether its mode accepts them (like
ArduCopter, outside GUIDED they are ignored silently):

- SET_ATTITUDE_TARGET: type_mask bits 1/2/4 ignore body roll/pitch/yaw rate, 64 ignores
  thrust, 128 ignores the attitude. With the attitude ignored all three rates are required
  (ArduCopter); with an attitude, given rates are feed-forward (ignored axes 0). Thrust
  ignored: the loopback's FC holds the height; ArduCopter stops (a position hold, the
  message dropped); PX4 refuses it (``Personality.throttle_ignore``).
- SET_POSITION_TARGET_LOCAL_NED: MAV_FRAME_LOCAL_NED only; POSITION_TARGET_TYPEMASK groups
  (position, velocity, acceleration) are all-or-nothing; FORCE_SET is unsupported;
  yaw / yaw rate optional.
- SET_ACTUATOR_CONTROL_TARGET: group 0 (roll, pitch, yaw, thrust in controls[0..3]); NaN
  leaves that channel to the FC (all four NaN: the override is cleared).
- ODOMETRY (frame LOCAL_FRD or LOCAL_NED, child BODY_FRD: velocity rotated into NED with the
  message's quaternion, or child LOCAL_NED/LOCAL_FRD: NED velocity) and
  VISION_POSITION_ESTIMATE (+ the latest VISION_SPEED_ESTIMATE within 100 ms) feed
  the FC's external-position input. LOCAL_FRD is taken as NED (the sim's local frame starts
  north-aligned).

Anything non-finite where a value is used, a zero quaternion, a partial type_mask group:
counted in ``invalid_setpoints_rx`` and dropped. Messages for another system or component
are counted in ``wrong_target_rx`` and dropped.

MAVLink1 packets (accepted, like ArduPilot; counted by the decoder) arrive here as the same
message objects and take exactly the same path: there is no protocol-dependent branch, so
every check above applies to them (a forced disarm in flight is accepted for both, as in
ArduPilot; an unforced one is refused for both).
"""

from __future__ import annotations

import logging
import math
from typing import Any

from dynest.tools.sim.link.codec import mavlink2
from dynest.tools.sim.link.stats import LinkStats
from dynest.tools.sim.link.streams import StreamScheduler
from dynest.tools.sim.link.telemetry import MSG, Telemetry
from dynest.tools.sim.quat import quat_from_euler, rotate_body_to_ned

__all__ = ["InputHandler"]

log = logging.getLogger(__name__)
M = mavlink2

ARM_FORCE_MAGIC = 21196.0
_FINITE = math.isfinite


def _all_finite(values) -> bool:
    for v in values:
        if not _FINITE(v):
            return False
    return True


def _unit_quat(q) -> tuple[float, float, float, float] | None:
    if len(q) != 4 or not _all_finite(q):
        return None
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if n < 1e-6:
        return None
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


class InputHandler:
    """Dispatches decoded messages; returns the packets to send back."""

    def __init__(
        self,
        world: Any,
        telemetry: Telemetry,
        scheduler: StreamScheduler,
        stats: LinkStats,
        *,
        system_id: int,
        autopilot_component_id: int,
        mocap_component_id: int,
        mocap_stream: Any,
        personality: Any = None,
        params: Any = None,
        events: Any = None,
        owner: Any = None,
    ) -> None:
        self.world = world
        self.pers = personality
        self.params = params
        self.events = events
        self.owner = owner  # the VehicleLink (streams, reboot, parameter effects)
        self.arrival_t_us: int | None = None  # arrival time of the datagram being handled
        self._feedback_last: dict[str, int] = {}
        self._sp_arrivals: list[int] = []  # last two setpoint arrivals (PX4 offboard signal)
        self._pending_setpoint: Any = None  # PX4: latest setpoint, applied on OFFBOARD entry
        self.tel = telemetry
        self.sched = scheduler
        self.stats = stats
        self.sysid = system_id
        self.compid = autopilot_component_id
        self.mocap_compid = mocap_component_id
        self.mocap_stream = mocap_stream
        self._vision_speed: tuple[int, tuple[float, float, float]] | None = None
        self._timesync_sent: dict[int, int] = {}
        self._logged_errors: set[str] = set()
        self._handlers = {
            M.MAVLINK_MSG_ID_COMMAND_LONG: self._command_long,
            M.MAVLINK_MSG_ID_COMMAND_INT: self._command_int,
            M.MAVLINK_MSG_ID_SET_MODE: self._set_mode,
            M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: self._set_attitude_target,
            M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: self._set_position_target,
            M.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET: self._set_actuator_control_target,
            M.MAVLINK_MSG_ID_ODOMETRY: self._odometry,
            M.MAVLINK_MSG_ID_VISION_POSITION_ESTIMATE: self._vision_position,
            M.MAVLINK_MSG_ID_VISION_SPEED_ESTIMATE: self._vision_speed_msg,
            M.MAVLINK_MSG_ID_TIMESYNC: self._timesync,
            M.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self._param_request_list,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self._param_request_read,
            M.MAVLINK_MSG_ID_PARAM_SET: self._param_set,
            M.MAVLINK_MSG_ID_REQUEST_DATA_STREAM: self._request_data_stream,
        }

    # -- entry -------------------------------------------------------------------------

    def handle(self, msg: Any) -> list[bytes]:
        """Apply one decoded message now; never raises."""
        st = self.stats
        try:
            src_sys = msg.get_srcSystem()
            src_comp = msg.get_srcComponent()
            name = msg.get_type()
        except Exception:  # noqa: BLE001
            st.bad_packets_rx += 1
            return []
        st.messages_rx += 1
        st.rx_by_name[name] = st.rx_by_name.get(name, 0) + 1
        if src_sys == self.sysid and src_comp in (self.compid, self.mocap_compid):
            st.own_echo_rx += 1
            return []
        ts = getattr(msg, "target_system", None)
        if ts is not None and ts not in (0, self.sysid):
            st.wrong_target_rx += 1
            return []
        tc = getattr(msg, "target_component", None)
        if tc is not None and tc not in (0, self.compid, self.mocap_compid):
            st.wrong_target_rx += 1
            return []
        handler = self._handlers.get(msg.get_msgId())
        if handler is None:
            st.ignored_rx += 1
            return []
        try:
            return handler(msg) or []
        except Exception as exc:  # noqa: BLE001 - a bug must not stop the vehicle
            st.handler_errors += 1
            key = f"{name}:{type(exc).__name__}"
            if key not in self._logged_errors:
                self._logged_errors.add(key)
                log.warning("error handling %s: %r (logged once)", name, exc, exc_info=True)
            return []

    # -- commands ----------------------------------------------------------------------

    def _command_long(self, m: Any) -> list[bytes]:
        params = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
        return self._command(m, m.command, params)

    def _command_int(self, m: Any) -> list[bytes]:
        params = (m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z)
        return self._command(m, m.command, params)

    def _command(self, m: Any, cmd: int, p: tuple[float, ...]) -> list[bytes]:
        st = self.stats
        st.commands_rx += 1
        to_mocap = getattr(m, "target_component", 0) == self.mocap_compid
        extra: list[bytes] = []
        if to_mocap:
            # The mocap bridge only knows its own stream.
            if cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL and _FINITE(p[0]) and int(p[0]) == 138:
                result = self._set_interval(p)
            else:
                result = M.MAV_RESULT_UNSUPPORTED
        elif cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self._arm_disarm(p)
        elif cmd == M.MAV_CMD_DO_SET_MODE:
            if self.pers is not None and _FINITE(p[1]):
                result = self._do_set_mode(p[0], float(self.pers.do_set_mode_custom(p)))
            else:
                result = self._do_set_mode(p[0], p[1])
        elif cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(p)
        elif cmd == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            result, extra = self._get_interval(p)
        elif cmd == M.MAV_CMD_REQUEST_MESSAGE:
            result, extra = self._request_message(p)
        elif cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result, extra = M.MAV_RESULT_ACCEPTED, [self.tel.autopilot_version()]
        elif (
            cmd == M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN
            and self.owner is not None
            and self.pers.reboot_command
        ):
            result = self._reboot_command(p)
        else:
            result = M.MAV_RESULT_UNSUPPORTED
        if result == M.MAV_RESULT_UNSUPPORTED:
            st.commands_unsupported += 1
        elif result != M.MAV_RESULT_ACCEPTED:
            st.commands_rejected += 1
        enc = self.tel.mocap if to_mocap else None
        ack = self.tel.command_ack(
            cmd, result, m.get_srcSystem(), m.get_srcComponent(), encoder=enc
        )
        self._record_command(cmd, result)
        return [ack, *extra, *self._take_feedback()]

    def _arm_disarm(self, p: tuple[float, ...]) -> int:
        if not (_FINITE(p[0]) and _FINITE(p[1])):
            return M.MAV_RESULT_DENIED
        force = abs(p[1] - ARM_FORCE_MAGIC) < 0.5
        if p[0] == 1.0:
            ack = self.world.arm(force=force)
        elif p[0] == 0.0:
            ack = self.world.disarm(force=force)
        else:
            return M.MAV_RESULT_DENIED
        return M.MAV_RESULT_ACCEPTED if ack else M.MAV_RESULT_FAILED

    def _do_set_mode(self, base_mode: float, custom_mode: float) -> int:
        if not (_FINITE(base_mode) and _FINITE(custom_mode)):
            return M.MAV_RESULT_DENIED
        if not int(base_mode) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return M.MAV_RESULT_UNSUPPORTED
        if self.owner is not None:
            return self.change_mode(int(custom_mode), by="command")
        ack = self.world.set_mode(int(custom_mode))
        return M.MAV_RESULT_ACCEPTED if ack else M.MAV_RESULT_FAILED

    def change_mode(self, custom_mode: int, *, by: str) -> int:
        """A mode change in the personality's numbering; returns a MAV_RESULT."""
        pers = self.pers
        entry = pers.decode_mode(custom_mode)
        if entry is None:
            self._queue_feedback(f"Unknown mode {custom_mode}")
            return M.MAV_RESULT_FAILED
        return self.change_to(entry, by=by)

    def change_to(self, entry: Any, *, by: str) -> int:
        pers = self.pers
        from dynest.tools.sim.fc.modes import FlightMode

        to_guided = entry.fc_mode == FlightMode.GUIDED
        if to_guided and pers.offboard_entry_rate_hz and not self._offboard_signal():
            self._queue_feedback(
                f"Switching to {entry.name} rejected: no setpoint stream "
                f"(>= {pers.offboard_entry_rate_hz:g} Hz) yet"
            )
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        prev_variant = self.tel.mode_variant
        self.tel.mode_variant = entry.variant
        self.owner.mode_cause = by
        ack = self.world.set_mode(int(entry.fc_mode))
        if not ack:
            self.tel.mode_variant = prev_variant
            self.owner.mode_cause = None
            self._queue_feedback(f"Mode change to {entry.name} failed: {ack.reason}")
            return M.MAV_RESULT_FAILED
        if to_guided and pers.offboard_entry_rate_hz and self._pending_setpoint is not None:
            self._pending_setpoint()  # PX4 flies the latest setpoint on entry
        return M.MAV_RESULT_ACCEPTED

    def _offboard_signal(self) -> bool:
        arr = self._sp_arrivals
        if len(arr) < 2:
            return False
        lim = int(1e6 / self.pers.offboard_entry_rate_hz)
        now = self.world.t_us
        return now - arr[-1] <= lim and arr[-1] - arr[-2] <= lim

    def _set_interval(self, p: tuple[float, ...]) -> int:
        if not (_FINITE(p[0]) and _FINITE(p[1])):
            return M.MAV_RESULT_DENIED
        mid = int(p[0])
        if mid == MSG.ATT_POS_MOCAP:
            ok = self.mocap_stream.set_interval(p[1])
        elif self.owner is not None:
            return self.owner.set_stream_interval(mid, p[1])
        else:
            ok = self.sched.set_interval(mid, p[1])
        return M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_FAILED

    def _get_interval(self, p: tuple[float, ...]) -> tuple[int, list[bytes]]:
        if not _FINITE(p[0]):
            return M.MAV_RESULT_DENIED, []
        mid = int(p[0])
        if mid == MSG.ATT_POS_MOCAP:
            iv = self.mocap_stream.interval_us
        elif self.sched.known(mid):
            iv = self.sched.interval_us(mid)
        else:
            iv = 0  # "not available"
        return M.MAV_RESULT_ACCEPTED, [self.tel.message_interval(mid, iv)]

    def _request_message(self, p: tuple[float, ...]) -> tuple[int, list[bytes]]:
        if not _FINITE(p[0]):
            return M.MAV_RESULT_DENIED, []
        mid = int(p[0])
        builder = self.tel.builders.get(mid)
        if builder is None:
            return M.MAV_RESULT_FAILED, []
        pkt = builder()
        if pkt is None:
            return M.MAV_RESULT_TEMPORARILY_REJECTED, []
        return M.MAV_RESULT_ACCEPTED, [pkt]

    def _set_mode(self, m: Any) -> list[bytes]:
        # SET_MODE has target_system only (checked in handle()).
        self.stats.commands_rx += 1
        result = self._do_set_mode(float(m.base_mode), float(m.custom_mode))
        if result != M.MAV_RESULT_ACCEPTED:
            self.stats.commands_rejected += 1
        self._record_command(M.MAVLINK_MSG_ID_SET_MODE, result, name="SET_MODE")
        return [
            self.tel.command_ack(
                M.MAVLINK_MSG_ID_SET_MODE, result, m.get_srcSystem(), m.get_srcComponent()
            ),
            *self._take_feedback(),
        ]

    # -- setpoints ---------------------------------------------------------------------

    def _invalid(self) -> list[bytes]:
        self.stats.invalid_setpoints_rx += 1
        return []

    def _set_attitude_target(self, m: Any) -> list[bytes]:
        tm = int(m.type_mask)
        q = None
        if not tm & M.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE:
            q = _unit_quat(m.q)
            if q is None:
                return self._invalid()
        ign = (
            bool(tm & M.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE),
            bool(tm & M.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE),
            bool(tm & M.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE),
        )
        raw = (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate)
        rates = None
        if not all(ign):
            if q is None and any(ign):
                return self._invalid()  # rate mode needs all three rates
            vals = tuple(0.0 if i else float(r) for i, r in zip(ign, raw, strict=True))
            if not _all_finite(vals):
                return self._invalid()
            rates = vals
        thrust = None
        rule = self.pers.throttle_ignore if self.pers is not None else "accept"
        if tm & M.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE and rule != "accept":
            if rule == "hold":  # ArduCopter: "The throttle input is not defined" -> stop
                w = self.world
                est = w.position_estimate
                pos = est[0] if est is not None else None
                return self._setpoint("SET_ATTITUDE_TARGET", lambda: (
                    w.set_position_target(pos, None, None, None, None) if pos is not None
                    else None), tm) + self._refuse_setpoint(
                        "SET_ATTITUDE_TARGET", "thrust ignored: position hold (ArduCopter)")
            return self._refuse_setpoint("SET_ATTITUDE_TARGET",
                                         f"thrust ignored: not accepted ({self.pers.name})")
        if not tm & M.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE:
            thrust = float(m.thrust)
            if not _FINITE(thrust):
                return self._invalid()
            thrust = 0.0 if thrust < 0.0 else (1.0 if thrust > 1.0 else thrust)
        if q is None and rates is None and thrust is None:
            return self._invalid()
        climb = None
        if thrust is not None and self.pers is not None:
            thrust, climb = self.pers.thrust(self.params, thrust)
        w = self.world
        return self._setpoint(
            "SET_ATTITUDE_TARGET", lambda: w.set_attitude_target(q, rates, thrust, climb), tm,
        )

    def _set_position_target(self, m: Any) -> list[bytes]:
        if m.coordinate_frame != M.MAV_FRAME_LOCAL_NED:
            self.stats.unsupported_frame_rx += 1
            return []
        tm = int(m.type_mask)
        if tm & M.POSITION_TARGET_TYPEMASK_FORCE_SET:
            return self._invalid()

        def group(bits: int, values: tuple[float, float, float]):
            masked = tm & bits
            if masked == bits:
                return None, True
            if masked != 0:
                return None, False
            vals = (float(values[0]), float(values[1]), float(values[2]))
            return (vals, True) if _all_finite(vals) else (None, False)

        pos, ok_p = group(0x007, (m.x, m.y, m.z))
        vel, ok_v = group(0x038, (m.vx, m.vy, m.vz))
        acc, ok_a = group(0x1C0, (m.afx, m.afy, m.afz))
        if not (ok_p and ok_v and ok_a):
            return self._invalid()
        yaw = None if tm & M.POSITION_TARGET_TYPEMASK_YAW_IGNORE else float(m.yaw)
        yaw_rate = None if tm & M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE else float(m.yaw_rate)
        if yaw is not None and not _FINITE(yaw):
            return self._invalid()
        if yaw_rate is not None and not _FINITE(yaw_rate):
            return self._invalid()
        if pos is None and vel is None and acc is None and yaw is None and yaw_rate is None:
            return self._invalid()
        w = self.world
        return self._setpoint(
            "SET_POSITION_TARGET_LOCAL_NED",
            lambda: w.set_position_target(pos, vel, acc, yaw, yaw_rate), tm,
        )

    def _set_actuator_control_target(self, m: Any) -> list[bytes]:
        if self.pers is not None and not self.pers.actuator_control:
            return self._refuse_setpoint(
                "SET_ACTUATOR_CONTROL_TARGET",
                f"SET_ACTUATOR_CONTROL_TARGET not supported ({self.pers.name})",
            )
        if m.group_mlx != 0:
            self.stats.ignored_rx += 1
            return []
        controls = tuple(float(c) for c in m.controls[:4])
        for c in controls:
            if math.isinf(c):
                return self._invalid()
        # all NaN: every channel back to the FC (how a companion clears its override)
        w = self.world
        return self._setpoint(
            "SET_ACTUATOR_CONTROL_TARGET", lambda: w.set_actuator_controls(controls), None
        )

    # -- external position -------------------------------------------------------------

    def _odometry(self, m: Any) -> list[bytes]:
        if self.pers is not None:
            reason = self.pers.odometry_check(m, self.params)
            if reason is not None:
                if "frame_id" in reason:
                    self.stats.unsupported_frame_rx += 1
                return self._ext_dropped(m, reason)
        elif m.frame_id not in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_FRD):
            self.stats.unsupported_frame_rx += 1
            return []
        pos = (float(m.x), float(m.y), float(m.z))
        if not _all_finite(pos):
            self._ext_dropped(m, "position not finite")
            return self._invalid()
        q = _unit_quat(m.q)
        vel = (float(m.vx), float(m.vy), float(m.vz))
        if not _all_finite(vel):
            vel = None
        elif m.child_frame_id == M.MAV_FRAME_BODY_FRD:
            vel = rotate_body_to_ned(q, vel) if q is not None else None
        elif m.child_frame_id not in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_FRD):
            self.stats.unsupported_frame_rx += 1
            return self._ext_dropped(m, f"child_frame_id {m.child_frame_id} unsupported")
        self.world.set_external_position(pos, vel, q)
        self.stats.external_positions_applied += 1
        self._ext_fused(m)
        return []

    def _vision_position(self, m: Any) -> list[bytes]:
        if self.pers is not None:
            reason = self.pers.vision_check(m, self.params)
            if reason is not None:
                return self._ext_dropped(m, reason)
        pos = (float(m.x), float(m.y), float(m.z))
        if not _all_finite(pos):
            self._ext_dropped(m, "position not finite")
            return self._invalid()
        eul = (float(m.roll), float(m.pitch), float(m.yaw))
        q = quat_from_euler(*eul) if _all_finite(eul) else None
        vel = None
        vs = self._vision_speed
        if vs is not None and self.world.t_us - vs[0] <= 100_000:
            vel = vs[1]
        self.world.set_external_position(pos, vel, q)
        self.stats.external_positions_applied += 1
        self._ext_fused(m)
        return []

    def _vision_speed_msg(self, m: Any) -> list[bytes]:
        vel = (float(m.x), float(m.y), float(m.z))
        if not _all_finite(vel):
            return self._invalid()
        self._vision_speed = (self.world.t_us, vel)
        return []

    # -- time sync, heartbeats ---------------------------------------------------------

    def note_timesync_sent(self, ts1_ns: int) -> None:
        sent = self._timesync_sent
        sent[ts1_ns] = self.world.t_us
        if len(sent) > 8:
            del sent[next(iter(sent))]

    def _timesync(self, m: Any) -> list[bytes]:
        if m.tc1 == 0:
            self.stats.timesync_requests_rx += 1
            return [self.tel.timesync_reply(int(m.ts1))]
        self.stats.timesync_responses_rx += 1
        sent_us = self._timesync_sent.pop(int(m.ts1), None)
        if sent_us is not None:
            self.stats.timesync_rtt_us_last = float(self.world.t_us - sent_us)
        return []

    def _heartbeat(self, m: Any) -> list[bytes]:
        return []

    # -- personality, feedback, vehicle-side record ------------------------------------

    def _arrival(self) -> int:
        a = self.arrival_t_us
        return self.world.t_us if a is None else a

    def _record(self, kind: str, **detail: Any) -> None:
        ev = self.events
        if ev is not None:
            ev.record(kind, **detail)

    def _record_command(self, cmd: int, result: int, name: str | None = None) -> None:
        if self.events is None:
            return
        if name is None:
            e = M.enums["MAV_CMD"].get(cmd)
            name = e.name if e is not None else str(cmd)
        r = M.enums["MAV_RESULT"].get(result)
        self._record("command", command=int(cmd), name=name,
                     result=r.name if r is not None else int(result))

    def _queue_feedback(self, text: str) -> None:
        """A rate-limited STATUSTEXT (one per distinct text per 2 s) saying why."""
        if not hasattr(self, "_feedback_out"):
            self._feedback_out: list[bytes] = []
        t = self.world.t_us
        last = self._feedback_last.get(text)
        if last is not None and t - last < 2_000_000:
            return
        self._feedback_last[text] = t
        if len(self._feedback_last) > 256:
            self._feedback_last.clear()
        self._feedback_out.extend(self.tel.statustexts(4, text))

    def _take_feedback(self) -> list[bytes]:
        out = getattr(self, "_feedback_out", None)
        if not out:
            return []
        self._feedback_out = []
        return out

    def _refuse_setpoint(self, name: str, reason: str) -> list[bytes]:
        self.stats.setpoints_refused += 1
        self._record("setpoint_refused", message=name, reason=reason,
                     arrival_t_us=self._arrival())
        self._queue_feedback(reason)
        return self._take_feedback()

    def _setpoint(self, name: str, apply: Any, type_mask: int | None) -> list[bytes]:
        pers = self.pers
        if pers is None:  # no personality (bare InputHandler): forward as before
            apply()
            self.stats.setpoints_applied += 1
            return []
        from dynest.tools.sim.fc.modes import FlightMode

        if pers.offboard_entry_rate_hz:
            arr = self._sp_arrivals
            arr.append(self.world.t_us)
            if len(arr) > 2:
                del arr[0]
        if int(self.world.mode) != int(FlightMode.GUIDED):
            if pers.offboard_entry_rate_hz:
                self._pending_setpoint = apply
                reason = f"not in {pers.guided_name} (kept as the offboard signal)"
            else:
                reason = f"setpoints are accepted only in {pers.guided_name}"
            return self._refuse_setpoint(name, reason)
        if self.tel.mode_variant == "nogps" and name != "SET_ATTITUDE_TARGET":
            return self._refuse_setpoint(name, f"{name} not accepted in GUIDED_NOGPS")
        ack = apply()
        if ack is not None and not ack:
            return self._refuse_setpoint(name, ack.reason or "refused by the FC")
        self.stats.setpoints_applied += 1
        detail = {"message": name, "mode": pers.mode_name(self.world.mode, self.tel.mode_variant)}
        if type_mask is not None:
            detail["type_mask"] = int(type_mask)
        self._record("setpoint_taken", **detail)
        return []

    def _ext_detail(self, m: Any) -> dict[str, Any]:
        d: dict[str, Any] = {
            "message": m.get_type(),
            "time_usec": int(getattr(m, "time_usec", getattr(m, "usec", 0))),
            "arrival_t_us": self._arrival(),
        }
        for key in ("frame_id", "child_frame_id", "estimator_type", "quality", "reset_counter"):
            if hasattr(m, key):
                d[key] = int(getattr(m, key))
        try:
            d["mavlink1"] = m._msgbuf[0] == 0xFE
        except (AttributeError, IndexError, TypeError):
            pass
        return d

    def _ext_fused(self, m: Any) -> None:
        if self.events is not None:
            self._record("external_position_fused", **self._ext_detail(m))

    def _ext_dropped(self, m: Any, reason: str) -> list[bytes]:
        self.stats.external_positions_dropped += 1
        if self.events is not None:
            self._record("external_position_dropped", reason=reason, **self._ext_detail(m))
        self._queue_feedback(f"{m.get_type()} dropped: {reason}")
        return self._take_feedback()

    # -- parameter protocol ------------------------------------------------------------

    def _param_msg(self, name: str) -> bytes:
        ps = self.params
        return self.tel.param_value(
            name, ps.wire_value(name), ps.type_of(name), len(ps), ps.index_of(name)
        )

    def _param_request_list(self, m: Any) -> list[bytes]:
        if self.params is None:
            self.stats.ignored_rx += 1
            return []
        self.stats.param_requests_rx += 1
        return [self._param_msg(n) for n in self.params.names]

    @staticmethod
    def _param_id(raw: Any) -> str:
        if isinstance(raw, bytes):
            raw = raw.decode("ascii", errors="replace")
        return str(raw).split("\x00", 1)[0].strip()

    def _param_request_read(self, m: Any) -> list[bytes]:
        ps = self.params
        if ps is None:
            self.stats.ignored_rx += 1
            return []
        self.stats.param_requests_rx += 1
        idx = int(m.param_index)
        name = ps.name_at(idx) if idx >= 0 else self._param_id(m.param_id)
        if name is None or name not in ps:
            self._queue_feedback(f"Param not found: {self._param_id(m.param_id) or idx}")
            return self._take_feedback()
        return [self._param_msg(name)]

    def _param_set(self, m: Any) -> list[bytes]:
        ps = self.params
        if ps is None:
            self.stats.ignored_rx += 1
            return []
        name = self._param_id(m.param_id)
        if name not in ps:
            self._queue_feedback(f"Param not found: {name}")
            return self._take_feedback()
        value = ps.decode_set(name, float(m.param_value))
        try:
            old, new = ps.set(name, value)
        except ValueError as exc:
            self._queue_feedback(f"Param {name} refused: {exc}")
            return [self._param_msg(name), *self._take_feedback()]
        self.stats.params_set += 1
        self._record("param_set", name=name, old=old, new=new)
        if self.owner is not None:
            self.owner.on_param_set(name)
            if self.pers.reboot_required(name) and old != new:
                self._queue_feedback(f"{name} takes effect after a reboot")
        return [self._param_msg(name), *self._take_feedback()]

    def set_param(self, name: str, value: float) -> None:
        """Set a parameter as PARAM_SET would (tests, scenarios); KeyError if unknown."""
        old, new = self.params.set(name, value)
        self._record("param_set", name=name, old=old, new=new)
        if self.owner is not None:
            self.owner.on_param_set(name)

    def _request_data_stream(self, m: Any) -> list[bytes]:
        pers = self.pers
        if pers is None or not pers.data_stream_params:
            self.stats.ignored_rx += 1
            self._queue_feedback("REQUEST_DATA_STREAM not supported: use SET_MESSAGE_INTERVAL")
            return self._take_feedback()
        rate = float(m.req_message_rate) if m.start_stop else 0.0
        sid = int(m.req_stream_id)
        names = (
            list(pers.data_stream_params.values()) if sid == M.MAV_DATA_STREAM_ALL
            else [pers.data_stream_params.get(sid)]
        )
        for name in names:
            if name is not None and name in self.params:
                self.set_param(name, rate)
        return []

    def _reboot_command(self, p: tuple[float, ...]) -> int:
        """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: param1 1 = reboot the autopilot."""
        if not _FINITE(p[0]):
            return M.MAV_RESULT_DENIED
        if int(p[0]) == 0:
            return M.MAV_RESULT_ACCEPTED  # "do nothing for autopilot"
        if int(p[0]) != 1:
            return M.MAV_RESULT_UNSUPPORTED
        if self.world.armed:
            self._queue_feedback("Reboot refused: vehicle is armed")
            return M.MAV_RESULT_FAILED
        self.owner.schedule_reboot(by="command")
        return M.MAV_RESULT_ACCEPTED
