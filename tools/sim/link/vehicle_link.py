"""The vehicle's MAVLink protocol core: bytes in, bytes out, no sockets, no clocks.

:class:`VehicleLink` owns the encoders (autopilot and mocap components), the decoder, the
stream scheduler and the input handler. The endpoint calls :meth:`VehicleLink.receive` for
every datagram (at a tick boundary) and :meth:`VehicleLink.outputs` after every physics
tick; both return the packets to send. Everything is keyed on the world's simulated time,
so the same inputs at the same ticks give byte-identical outputs.
"""

from __future__ import annotations

from typing import Any

from dynest.tools.sim.fc.modes import FlightMode

from dynest.tools.sim.link.codec import Decoder, Encoder, mavlink2
from dynest.tools.sim.link.commands import InputHandler
from dynest.tools.sim.link.config import MavlinkConfig
from dynest.tools.sim.link.events import EventLog
from dynest.tools.sim.link.params import ParamStore
from dynest.tools.sim.link.personality import get_personality
from dynest.tools.sim.link.stats import LinkStats
from dynest.tools.sim.link.streams import EventStream, StreamScheduler, interval_us_from_rate
from dynest.tools.sim.link.telemetry import MSG, Telemetry

__all__ = ["VehicleLink", "msg_id_of_packet", "msg_name"]

_IMU = MSG.HIGHRES_IMU
_HB = MSG.HEARTBEAT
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
        self.personality = pers = get_personality(cfg.personality)
        self.stats = LinkStats(autopilot_component_id=cfg.autopilot_component_id)
        self.events = EventLog(lambda: self.world.t_us)
        self.params = ParamStore(
            pers.default_params(cfg.system_id, world.fc.hover_thrust),
            bytewise=pers.param_bytewise,
            live={pers.live_hover_param: lambda: self.world.fc.hover_thrust}
            if pers.live_hover_param else None,
        )
        self.autopilot = Encoder(cfg.system_id, cfg.autopilot_component_id)
        self.mocap = Encoder(cfg.system_id, cfg.mocap_component_id)
        self.decoder = Decoder()
        stats = self.stats
        self.telemetry = Telemetry(
            world, self.autopilot, self.mocap,
            unix_time_at_boot_us=unix_time_at_boot_us,
            errors_comm=lambda: stats.bad_packets_rx,
            personality=pers,
        )
        s = cfg.streams
        self.scheduler = StreamScheduler(self._stream_defaults(), world.tick_us)
        self._overrides: set[int] = set()  # SET_MESSAGE_INTERVAL over a stream group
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
            personality=pers,
            params=self.params,
            events=self.events,
            owner=self,
        )
        self._builders = self.telemetry.builders
        self.last_imu_sent_us: int | None = None
        self._last_att_us: int | None = None
        # scripted link state (scenario events) and the FC reboot
        self.output_muted = False  # link cut: nothing leaves the autopilot
        self.input_muted = False  # link cut: nothing reaches the autopilot
        self.heartbeat_muted = False  # only the autopilot's HEARTBEAT stops
        self.mocap_muted = False  # the mocap bridge's output stops too (mocap dropout)
        self.mode_cause: str | None = None  # who asked for the next mode change
        self._reboot_end_us: int | None = None
        self._reboot_stay_flying = False
        self._last_mode = (int(world.mode), "")
        self._apply_params(boot=True)

    # -- personality and parameters ----------------------------------------------------

    def _stream_defaults(self) -> dict[int, int]:
        return self.personality.stream_defaults(self.params, self.cfg.streams)

    def _apply_params(self, *, boot: bool = False) -> None:
        """Make the parameters effective (the reboot-only ones only at boot)."""
        pers = self.personality
        p = self.params
        w = self.world
        sp = pers.setpoint_timeout(p)
        w.fc.configure_setpoint_timeout(sp.timeout_s, sp.action, sp.mode, sp.text)
        lo, hi = pers.pwm_range(p)
        if 0 <= lo < hi:
            w.set_pwm_range(lo, hi)
        if boot:
            rate = pers.imu_rate_hz(p)
            if rate is not None and abs(rate - w.imu_rate_hz) > 1e-6:
                w.set_imu_rate(min(rate, 1e6 / w.tick_us))

    def on_param_set(self, name: str) -> None:
        pers = self.personality
        if pers.reboot_required(name):
            return
        mids = pers.stream_groups.get(name)
        if mids is not None:
            iv = interval_us_from_rate(self.params.get(name))
            for mid in mids:
                self.scheduler.set_default(mid, iv)
                if mid not in self._overrides:
                    self.scheduler.set_interval(mid, 0)
        self._apply_params()

    def set_param(self, name: str, value: float) -> None:
        """Set a parameter as a PARAM_SET would (recorded, effective at once)."""
        self.input.set_param(name, value)

    def set_stream_interval(self, msg_id: int, interval_us: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL (param2 us: -1 off, 0 default) -> MAV_RESULT."""
        M = mavlink2
        iv = int(interval_us)
        cap = self.personality.max_message_rate_hz(self.params)
        if iv > 0 and cap is not None and 1e6 / iv > cap + 1e-6:
            self.input._queue_feedback(
                f"{msg_name(msg_id)} at {1e6 / iv:g} Hz refused: above {cap:g} Hz "
                f"(SCHED_LOOP_RATE {self.params.get('SCHED_LOOP_RATE'):g})"
            )
            return M.MAV_RESULT_DENIED
        if not self.scheduler.set_interval(msg_id, interval_us):
            return M.MAV_RESULT_FAILED
        if iv == 0:
            self._overrides.discard(msg_id)
        else:
            self._overrides.add(msg_id)
        return M.MAV_RESULT_ACCEPTED

    def set_mode(self, mode: str | int, *, by: str = "scenario") -> int:
        """Change mode by the personality's name (``"OFFBOARD"``) or custom mode number."""
        pers = self.personality
        entry = pers.parse_mode_name(mode) if isinstance(mode, str) else pers.decode_mode(mode)
        if entry is None:
            raise ValueError(
                f"unknown mode {mode!r} for {pers.name} "
                f"(modes: {', '.join(e.name for e in pers.modes)})"
            )
        return self.input.change_to(entry, by=by)

    # -- reboot ------------------------------------------------------------------------

    def schedule_reboot(self, *, by: str = "command", down_s: float = 1.0,
                        stay_flying: bool = False) -> None:
        """Reboot the FC now: silent (no output, input lost) for ``down_s``, then back with
        boot time 0, sequence numbers from 0 and the default streams."""
        w = self.world
        self.events.record("reboot", by=by, stay_flying=bool(stay_flying), down_s=down_s)
        self.mode_cause = "reboot"
        w.reboot_fc(stay_flying=stay_flying)
        self._apply_params()
        self.telemetry.mode_variant = ""
        self._reboot_end_us = w.t_us + max(0, int(round(down_s * 1e6)))
        self._reboot_stay_flying = stay_flying

    def _finish_reboot(self) -> None:
        w = self.world
        self._reboot_end_us = None
        self.telemetry.boot_us = w.t_us
        self.autopilot.mav.seq = 0
        self._apply_params(boot=True)
        self.scheduler = StreamScheduler(self._stream_defaults(), w.tick_us)
        self.input.sched = self.scheduler
        self.input._pending_setpoint = None
        self.input._sp_arrivals.clear()
        self._overrides.clear()
        self.last_imu_sent_us = self._last_att_us = None
        w.pop_status_texts()

    @property
    def rebooting(self) -> bool:
        return self._reboot_end_us is not None

    def receive(
        self, data: bytes, arrival_t_us: int | None = None
    ) -> tuple[list[bytes], bool]:
        """Decode and apply one datagram; returns (replies, sender spoke valid MAVLink).
        ``arrival_t_us``: when it arrived on the simulated clock (None = now)."""
        st = self.stats
        if self.input_muted or self._reboot_end_us is not None:
            st.rx_suppressed += 1
            return [], False
        st.datagrams_rx += 1
        st.bytes_rx += len(data)
        self.input.arrival_t_us = arrival_t_us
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
        if self._reboot_end_us is not None:
            if t < self._reboot_end_us:
                self._track_mode(w.pop_status_texts())
                return []
            self._finish_reboot()
        hb_muted = self.heartbeat_muted
        for mid in self.scheduler.due(t):
            if mid == _HB and hb_muted:
                continue
            if mid == _IMU:  # never the same sample twice (IMU slower than the stream)
                imu = w.imu
                if imu is None or imu.t_us == self.last_imu_sent_us:
                    continue
                self.last_imu_sent_us = imu.t_us
            elif mid == _ATTQ:
                att = w.attitude
                if att is None or att.t_us == self._last_att_us:
                    continue
                self._last_att_us = att.t_us
            pkt = builders[mid]()
            if pkt is not None:
                out.append(pkt)
                if mid == MSG.TIMESYNC:
                    self.input.note_timesync_sent(self.telemetry.fc_time_ns())
        mocap = w.mocap
        if (mocap is not None and mocap.t_measured_us >= self.telemetry.boot_us
                and self.mocap_stream.accept(mocap.t_us)):  # measured after the FC booted
            out.append(self.telemetry.att_pos_mocap(mocap))
        if self._mocap_hb.due(t):
            out.append(self.telemetry.mocap_heartbeat())
        texts = w.pop_status_texts()
        if texts:
            for severity, text in texts:
                out.extend(self.telemetry.statustexts(severity, text))
        self._track_mode(texts)
        if self.output_muted:
            self.stats.tx_suppressed += len(out)
            return []
        return out

    def _track_mode(self, texts: list[tuple[int, str]]) -> None:
        """Record FC-side failsafes and every mode change (with who caused it)."""
        failsafe = None
        for _, text in texts:
            low = text.lower()
            if "timeout" in low or " lost" in low:
                failsafe = text
                self.events.record("failsafe", reason=text)
        w = self.world
        tel = self.telemetry
        m = int(w.mode)
        if m != int(FlightMode.GUIDED):
            tel.mode_variant = ""
        cur = (m, tel.mode_variant)
        if cur == self._last_mode:
            return
        pers = self.personality
        by = self.mode_cause or ("failsafe" if failsafe else "fc")
        self.events.record(
            "mode_change", by=by,
            **{"from": pers.mode_name(*self._last_mode), "to": pers.mode_name(*cur)},
        )
        self._last_mode = cur
        self.mode_cause = None
