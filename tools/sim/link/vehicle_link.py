"""The vehicle's MAVLink protocol core: bytes in, bytes out, no sockets, no clocks.

:class:`VehicleLink` owns the encoders (autopilot and mocap components), the decoder, the
stream scheduler and the input handler. The endpoint calls :meth:`VehicleLink.receive` for
every datagram (at a tick boundary) and :meth:`VehicleLink.outputs` after every physics
tick; both return the packets to send. Everything is keyed on the world's simulated time,
so the same inputs at the same ticks give byte-identical outputs.
"""

from __future__ import annotations

from typing import Any

from dynest.tools.sim.link.codec import Decoder, Encoder, mavlink2
from dynest.tools.sim.link.commands import InputHandler
from dynest.tools.sim.link.config import MavlinkConfig
from dynest.tools.sim.link.stats import LinkStats
from dynest.tools.sim.link.streams import EventStream, StreamScheduler, interval_us_from_rate
from dynest.tools.sim.link.telemetry import MSG, Telemetry

__all__ = ["VehicleLink", "msg_id_of_packet", "msg_name"]

_IMU = MSG.HIGHRES_IMU
_ATTQ = MSG.ATTITUDE_QUATERNION


def msg_id_of_packet(pkt: bytes) -> int:
    """Message id from a packed MAVLink2 (or MAVLink1) packet header."""
    if pkt[0] == 0xFD:
        return pkt[7] | (pkt[8] << 8) | (pkt[9] << 16)
    return pkt[5]


def msg_name(msg_id: int) -> str:
    cls = mavlink2.mavlink_map.get(msg_id)
    return cls.msgname if cls is not None else f"MSG_{msg_id}"


class VehicleLink:
    """MAVLink side of the simulated vehicle (see the module docstring)."""

    def __init__(self, world: Any, cfg: MavlinkConfig, *, unix_time_at_boot_us: int) -> None:
        self.world = world
        self.cfg = cfg
        self.stats = LinkStats(autopilot_component_id=cfg.autopilot_component_id)
        self.autopilot = Encoder(cfg.system_id, cfg.autopilot_component_id)
        self.mocap = Encoder(cfg.system_id, cfg.mocap_component_id)
        self.decoder = Decoder()
        stats = self.stats
        self.telemetry = Telemetry(
            world, self.autopilot, self.mocap,
            unix_time_at_boot_us=unix_time_at_boot_us,
            errors_comm=lambda: stats.bad_packets_rx,
        )
        s = cfg.streams
        imu_iv = interval_us_from_rate(s.highres_imu_hz)
        servo_iv = imu_iv if s.servo_output_raw_hz is None else interval_us_from_rate(
            s.servo_output_raw_hz
        )
        defaults = {
            MSG.HEARTBEAT: interval_us_from_rate(s.heartbeat_hz),
            MSG.HIGHRES_IMU: imu_iv,
            MSG.SERVO_OUTPUT_RAW: servo_iv,
            MSG.ATTITUDE_QUATERNION: interval_us_from_rate(s.attitude_quaternion_hz),
            MSG.ATTITUDE: interval_us_from_rate(s.attitude_hz),
            MSG.LOCAL_POSITION_NED: interval_us_from_rate(s.local_position_ned_hz),
            MSG.SYSTEM_TIME: interval_us_from_rate(s.system_time_hz),
            MSG.SYS_STATUS: interval_us_from_rate(s.sys_status_hz),
            MSG.BATTERY_STATUS: interval_us_from_rate(s.battery_status_hz),
            MSG.TIMESYNC: interval_us_from_rate(s.timesync_hz),
        }
        self.scheduler = StreamScheduler(defaults, world.tick_us)
        self.mocap_stream = EventStream(
            0 if s.att_pos_mocap_hz is None else interval_us_from_rate(s.att_pos_mocap_hz)
        )
        self._mocap_hb = StreamScheduler(
            {MSG.HEARTBEAT: interval_us_from_rate(s.mocap_heartbeat_hz)}, world.tick_us
        )
        self.input = InputHandler(
            world, self.telemetry, self.scheduler, self.stats,
            system_id=cfg.system_id,
            autopilot_component_id=cfg.autopilot_component_id,
            mocap_component_id=cfg.mocap_component_id,
            mocap_stream=self.mocap_stream,
        )
        self._builders = self.telemetry.builders
        self._last_imu_us: int | None = None
        self._last_att_us: int | None = None

    def receive(self, data: bytes) -> tuple[list[bytes], bool]:
        """Decode and apply one datagram; returns (replies, sender spoke valid MAVLink)."""
        st = self.stats
        st.datagrams_rx += 1
        st.bytes_rx += len(data)
        res = self.decoder.decode(data)
        st.bad_packets_rx += res.bad
        st.truncated_rx += res.truncated
        st.unknown_msgid_rx += res.unknown
        st.mavlink1_rx += res.mavlink1
        out: list[bytes] = []
        handle = self.input.handle
        for m in res.messages:
            out.extend(handle(m))
        return out, bool(res.messages)

    def outputs(self) -> list[bytes]:
        """Packets due after the tick that just ran (streams, mocap, status texts)."""
        w = self.world
        t = w.t_us
        out: list[bytes] = []
        builders = self._builders
        for mid in self.scheduler.due(t):
            if mid == _IMU:  # never the same sample twice (IMU slower than the stream)
                imu = w.imu
                if imu is None or imu.t_us == self._last_imu_us:
                    continue
                self._last_imu_us = imu.t_us
            elif mid == _ATTQ:
                att = w.attitude
                if att is None or att.t_us == self._last_att_us:
                    continue
                self._last_att_us = att.t_us
            pkt = builders[mid]()
            if pkt is not None:
                out.append(pkt)
                if mid == MSG.TIMESYNC:
                    self.input.note_timesync_sent(t * 1000)
        mocap = w.mocap
        if mocap is not None and self.mocap_stream.accept(mocap.t_us):
            out.append(self.telemetry.att_pos_mocap(mocap))
        if self._mocap_hb.due(t):
            out.append(self.telemetry.mocap_heartbeat())
        texts = w.pop_status_texts()
        if texts:
            for severity, text in texts:
                out.extend(self.telemetry.statustexts(severity, text))
        return out
