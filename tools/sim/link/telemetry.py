"""Outgoing messages built from the world's latest state, timestamped in simulated boot time.

=====================  ======  ==========================================================
message                id      content / time field
=====================  ======  ==========================================================
HEARTBEAT              0       QUADROTOR / ARDUPILOTMEGA, base_mode as ArduCopter builds it
                               (CUSTOM_MODE_ENABLED, STABILIZE, GUIDED in position modes,
                               MANUAL_INPUT, SAFETY_ARMED), custom_mode = ArduCopter mode,
                               system_status ACTIVE when armed else STANDBY
SYS_STATUS             1       battery voltage / current / remaining, errors_comm = bad
                               packets received
SYSTEM_TIME            2       time_unix_usec = epoch at boot + sim time; time_boot_ms
ATTITUDE               30      Euler ZYX of the FC estimate; time_boot_ms
ATTITUDE_QUATERNION    31      FC estimate (not truth), rates = bias-corrected gyro;
                               time_boot_ms of the estimate
LOCAL_POSITION_NED     32      FC position/velocity estimate; time_boot_ms
SERVO_OUTPUT_RAW       36      PWM us of motors 1-4 (1000 + 1000 u, 1000 disarmed);
                               time_usec is uint32 and wraps every ~71.6 min
HIGHRES_IMU            105     accel + gyro + temperature (fields_updated 0x103F);
                               time_usec = sample time
TIMESYNC               111     our own request: tc1 = 0, ts1 = sim time in ns
ATT_POS_MOCAP          138     from the mocap component; time_usec = measurement time
BATTERY_STATUS         147     total voltage in cell 0 (others UINT16_MAX), current,
                               consumed mAh / hJ, remaining %
AUTOPILOT_VERSION      148     on request only
STATUSTEXT             253     FC status texts (chunked above 50 characters)
=====================  ======  ==========================================================
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from dynest.tools.sim.link.codec import Encoder, mavlink2
from dynest.tools.sim.quat import quat_to_euler

__all__ = ["Telemetry", "MSG"]

M = mavlink2


class MSG:
    HEARTBEAT = M.MAVLINK_MSG_ID_HEARTBEAT
    SYS_STATUS = M.MAVLINK_MSG_ID_SYS_STATUS
    SYSTEM_TIME = M.MAVLINK_MSG_ID_SYSTEM_TIME
    ATTITUDE = M.MAVLINK_MSG_ID_ATTITUDE
    ATTITUDE_QUATERNION = M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
    LOCAL_POSITION_NED = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    SERVO_OUTPUT_RAW = M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW
    HIGHRES_IMU = M.MAVLINK_MSG_ID_HIGHRES_IMU
    TIMESYNC = M.MAVLINK_MSG_ID_TIMESYNC
    ATT_POS_MOCAP = M.MAVLINK_MSG_ID_ATT_POS_MOCAP
    BATTERY_STATUS = M.MAVLINK_MSG_ID_BATTERY_STATUS
    AUTOPILOT_VERSION = M.MAVLINK_MSG_ID_AUTOPILOT_VERSION
    STATUSTEXT = M.MAVLINK_MSG_ID_STATUSTEXT
    COMMAND_ACK = M.MAVLINK_MSG_ID_COMMAND_ACK
    MESSAGE_INTERVAL = M.MAVLINK_MSG_ID_MESSAGE_INTERVAL
    ACTUATOR_OUTPUT_STATUS = M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS
    PARAM_VALUE = M.MAVLINK_MSG_ID_PARAM_VALUE


# ArduCopter modes whose HEARTBEAT carries MAV_MODE_FLAG_GUIDED_ENABLED.
_GUIDED_FLAG_MODES = frozenset({3, 4, 5, 6, 7, 16, 17, 19, 21, 23})
_HIGHRES_FIELDS = 0x003F | 0x1000  # accel xyz, gyro xyz, temperature
_SENSORS = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | M.MAV_SYS_STATUS_SENSOR_BATTERY
)
_CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
)
# ArduCopter 4.5.0, FIRMWARE_VERSION_TYPE_OFFICIAL
_FLIGHT_SW_VERSION = (4 << 24) | (5 << 16) | (0 << 8) | 255
_NAN_COV = (float("nan"),) + (0.0,) * 20


def _u16(v: float) -> int:
    v = int(v)
    return 0 if v < 0 else (65535 if v > 65535 else v)


def _i16(v: float) -> int:
    v = int(v)
    return -32768 if v < -32768 else (32767 if v > 32767 else v)


class Telemetry:
    """Builds and packs the vehicle's outgoing messages; one method per message id.

    ``world`` is a :class:`dynest.tools.sim.world.World` (anything with the same
    attributes). ``errors_comm`` is a zero-argument callable (bad packets received so far).
    """

    def __init__(
        self,
        world: Any,
        autopilot: Encoder,
        mocap: Encoder,
        *,
        unix_time_at_boot_us: int,
        errors_comm: Callable[[], int] = lambda: 0,
        personality: Any = None,
    ) -> None:
        self.world = world
        self.personality = personality
        self.mode_variant = ""  # e.g. "nogps" (ArduCopter GUIDED_NOGPS), set by the link
        # world time at which the FC (last) booted: the autopilot's clocks count from it
        self.boot_us = 0
        self.ap = autopilot
        self.mocap = mocap
        self.unix_time_at_boot_us = int(unix_time_at_boot_us)
        self._errors_comm = errors_comm
        self._statustext_id = 0
        mav = autopilot.mav
        self._enc_imu = mav.highres_imu_encode
        self._enc_servo = mav.servo_output_raw_encode
        self._enc_attq = mav.attitude_quaternion_encode
        self._pack = autopilot.pack
        self.builders: dict[int, Callable[[], bytes | None]] = {
            MSG.HEARTBEAT: self.heartbeat,
            MSG.SYS_STATUS: self.sys_status,
            MSG.SYSTEM_TIME: self.system_time,
            MSG.ATTITUDE: self.attitude,
            MSG.ATTITUDE_QUATERNION: self.attitude_quaternion,
            MSG.LOCAL_POSITION_NED: self.local_position_ned,
            MSG.SERVO_OUTPUT_RAW: self.servo_output_raw,
            MSG.ACTUATOR_OUTPUT_STATUS: self.actuator_output_status,
            MSG.HIGHRES_IMU: self.highres_imu,
            MSG.TIMESYNC: self.timesync_request,
            MSG.BATTERY_STATUS: self.battery_status,
            MSG.AUTOPILOT_VERSION: self.autopilot_version,
        }

    # -- autopilot component -----------------------------------------------------------

    def heartbeat(self) -> bytes:
        w = self.world
        mode = int(w.mode)
        armed = bool(w.armed)
        base = (
            M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            | M.MAV_MODE_FLAG_STABILIZE_ENABLED
            | M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        )
        pers = self.personality
        if pers is None:
            if mode in _GUIDED_FLAG_MODES:
                base |= M.MAV_MODE_FLAG_GUIDED_ENABLED
            custom = mode
            autopilot = M.MAV_AUTOPILOT_ARDUPILOTMEGA
        else:
            entry = pers.mode_entry(mode, self.mode_variant)
            if entry is not None:
                base |= entry.base_flags
                custom = entry.custom_mode
            else:
                custom = mode
            autopilot = pers.autopilot
        if armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        status = M.MAV_STATE_ACTIVE if armed else M.MAV_STATE_STANDBY
        return self._pack(
            self.ap.mav.heartbeat_encode(
                M.MAV_TYPE_QUADROTOR, autopilot, base, custom & 0xFFFFFFFF, status, 3,
            )
        )

    def highres_imu(self) -> bytes | None:
        imu = self.world.imu
        if imu is None:
            return None
        a = imu.accel_frd_m_s2
        g = imu.gyro_frd_rad_s
        t = imu.t_us - self.boot_us
        return self._pack(
            self._enc_imu(
                t if t > 0 else 0, a[0], a[1], a[2], g[0], g[1], g[2],
                0.0, 0.0, 0.0, 0.0, 0.0, 0.0, imu.temperature_c, _HIGHRES_FIELDS, 0,
            )
        )

    def attitude_quaternion(self) -> bytes | None:
        att = self.world.attitude
        if att is None:
            return None
        q = att.q_ned_from_body
        w = att.omega_frd_rad_s
        return self._pack(
            self._enc_attq(
                ((att.t_us - self.boot_us) // 1000) & 0xFFFFFFFF, q[0], q[1], q[2], q[3],
                w[0], w[1], w[2],
            )
        )

    def attitude(self) -> bytes | None:
        att = self.world.attitude
        if att is None:
            return None
        r, p, y = quat_to_euler(att.q_ned_from_body)
        w = att.omega_frd_rad_s
        return self._pack(
            self.ap.mav.attitude_encode(
                ((att.t_us - self.boot_us) // 1000) & 0xFFFFFFFF, r, p, y, w[0], w[1], w[2]
            )
        )

    def actuator_output_status(self) -> bytes:
        """PX4's output values (PWM us of motors 1-4), u64 boot time, active bitmask."""
        w = self.world
        p = w.motor_pwm_us
        return self._pack(
            self.ap.mav.actuator_output_status_encode(
                w.t_us - self.boot_us, 0x0F, [float(p[0]), float(p[1]), float(p[2]),
                                              float(p[3])] + [0.0] * 28)
        )

    def servo_output_raw(self) -> bytes:
        w = self.world
        p = w.motor_pwm_us
        return self._pack(
            self._enc_servo(
                (w.t_us - self.boot_us) & 0xFFFFFFFF, 0, p[0], p[1], p[2], p[3], 0, 0, 0, 0
            )
        )

    def local_position_ned(self) -> bytes | None:
        w = self.world
        est = w.position_estimate
        if est is None:
            return None
        (x, y, z), (vx, vy, vz) = est
        t_ms = ((w.t_us - self.boot_us) // 1000) & 0xFFFFFFFF
        return self._pack(self.ap.mav.local_position_ned_encode(t_ms, x, y, z, vx, vy, vz))

    def system_time(self) -> bytes:
        t = self.world.t_us
        return self._pack(
            self.ap.mav.system_time_encode(
                self.unix_time_at_boot_us + t, ((t - self.boot_us) // 1000) & 0xFFFFFFFF
            )
        )

    def sys_status(self) -> bytes:
        w = self.world
        tr = w.truth
        sensors = _SENSORS
        if w.external_position_active:
            sensors |= M.MAV_SYS_STATUS_SENSOR_VISION_POSITION
        return self._pack(
            self.ap.mav.sys_status_encode(
                sensors, sensors, sensors, 0,
                _u16(tr.battery_voltage_v * 1000.0), _i16(tr.battery_current_a * 100.0),
                int(w.battery_remaining_pct), 0, _u16(self._errors_comm()), 0, 0, 0, 0,
            )
        )

    def battery_status(self) -> bytes:
        w = self.world
        tr = w.truth
        mv = int(round(tr.battery_voltage_v * 1000.0))
        if mv > 65534:
            cells = [65534, min(mv - 65534, 65534)] + [65535] * 8
        else:
            cells = [max(mv, 0)] + [65535] * 9
        return self._pack(
            self.ap.mav.battery_status_encode(
                0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 32767, cells,
                _i16(tr.battery_current_a * 100.0), int(w.battery_consumed_mah),
                int(w.battery_consumed_hj), int(w.battery_remaining_pct),
            )
        )

    def timesync_request(self) -> bytes:
        return self._pack(self.ap.mav.timesync_encode(0, self.fc_time_ns()))

    def timesync_reply(self, ts1: int) -> bytes:
        return self._pack(self.ap.mav.timesync_encode(self.fc_time_ns(), ts1))

    def fc_time_ns(self) -> int:
        """The autopilot's clock (boot time, restarts at a reboot) in ns."""
        return (self.world.t_us - self.boot_us) * 1000

    def param_value(self, name: str, value: float, ptype: int, count: int, index: int) -> bytes:
        return self._pack(
            self.ap.mav.param_value_encode(name.encode("ascii"), value, ptype, count, index)
        )

    def autopilot_version(self) -> bytes:
        pers = self.personality
        caps = _CAPABILITIES
        version = _FLIGHT_SW_VERSION
        if pers is not None:
            version = pers.flight_sw_version
            caps |= pers.capabilities
        return self._pack(
            self.ap.mav.autopilot_version_encode(
                caps, version, 0, 0, 0, list(b"dynestsm"), [0] * 8, [0] * 8,
                0, 0, 0,
            )
        )

    def command_ack(
        self, command: int, result: int, target_system: int, target_component: int,
        *, encoder: Encoder | None = None,
    ) -> bytes:
        enc = encoder or self.ap
        return enc.pack(
            enc.mav.command_ack_encode(command, result, 0, 0, target_system, target_component)
        )

    def message_interval(self, msg_id: int, interval_us: int) -> bytes:
        return self._pack(self.ap.mav.message_interval_encode(msg_id, interval_us))

    def statustexts(self, severity: int, text: str) -> list[bytes]:
        raw = text.encode("ascii", errors="replace")
        sev = max(0, min(7, int(severity)))
        if len(raw) <= 50:
            return [self._pack(self.ap.mav.statustext_encode(sev, raw, 0, 0))]
        self._statustext_id = self._statustext_id % 65535 + 1
        out = []
        for seq, i in enumerate(range(0, len(raw), 50)):
            out.append(
                self._pack(
                    self.ap.mav.statustext_encode(sev, raw[i : i + 50], self._statustext_id, seq)
                )
            )
            if seq >= 254:
                break
        if len(raw) % 50 == 0 and len(out) < 255:  # terminate an exact multiple of 50
            out.append(
                self._pack(self.ap.mav.statustext_encode(sev, b"", self._statustext_id, len(out)))
            )
        return out

    # -- mocap component ---------------------------------------------------------------

    def att_pos_mocap(self, sample: Any) -> bytes:
        p = sample.pos_ned_m
        return self.mocap.pack(
            self.mocap.mav.att_pos_mocap_encode(
                # on the autopilot's boot clock, as a bridge synchronised to it stamps (after
                # an FC reboot too)
                sample.t_measured_us - self.boot_us, sample.q_ned_from_body, p[0], p[1], p[2],
                _NAN_COV
            )
        )

    def mocap_heartbeat(self) -> bytes:
        return self.mocap.pack(
            self.mocap.mav.heartbeat_encode(
                M.MAV_TYPE_GENERIC, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE, 3
            )
        )
