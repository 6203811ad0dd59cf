"""The service's logic without I/O: messages in, messages out, on an injected clock.

:class:`ServiceCore` is what ``dynest run`` wraps in asyncio and what replay and the tests
drive directly. :meth:`ServiceCore.handle` takes each received MAVLink message and
:meth:`ServiceCore.poll` runs the periodic work (about 10 Hz); both return the messages to
send as ``(destination, message)`` pairs, destination ``"fc"`` (the autopilot link) or
``"accel"`` (the optional second endpoint for the acceleration).

Life cycle::

    waiting for the FC ──HEARTBEAT──> connected: read PWM parameters, request streams,
      (autopilot type -> profile)        set the EKF origin (ArduPilot), TIMESYNC
    connected ── IMU rate measured over rate_window_s, parameters file loaded ──> estimating:
      every IMU sample -> DynamicEstimator; publish at publish.rate_hz of FC time
    estimating ── no fix for stale_timeout_s ──> odometry paused (covariance grows);
      the next fix resumes it with reset_counter + 1
    any ── FC clock jumps back ──> reboot: filters rebuilt, streams requested again
    any ── no FC message for heartbeat_timeout_s ──> lost; its return = connected again

``now`` is seconds of a monotonic clock (``time.monotonic`` in the daemon, the simulated
time in lockstep tests); it only times protocol retries and link loss. Every estimate is on
the flight controller's clock, from the messages' own stamps. Input never raises out of
:meth:`handle`: a message that cannot be used is counted (``counters``) and dropped.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as M

from dynest.companion.clock import HELD, FcClock, TimeSync
from dynest.companion.decode import POSITION_MESSAGES, EdgeDecoder
from dynest.companion.estimation import EstimationPath
from dynest.companion.errors import ConfigError
from dynest.companion.fc_protocol import ParamReader, StreamRequest, StreamRequester
from dynest.companion.profiles import (
    AutopilotProfile,
    OutputMap,
    decode_param_value,
    profile_for,
)
from dynest.companion.publish import OdometryBuilder, OdometryState
from dynest.companion.identify_session import IdentificationSession
from dynest.companion.samples import AttitudeSample, ImuSample, MotorOutputSample, TargetSample
from dynest.companion.settings import ServiceSettings
from dynest.filters.config import FilterConfig
from dynest.filters.estimator import DynamicEstimator, Estimate
from dynest.identification.parameters import VehicleModel, load_parameters

__all__ = ["ServiceCore", "FcIdentity", "Outgoing"]

log = logging.getLogger("dynest.service")

Outgoing = list[tuple[str, Any]]

_GCS_TYPES = frozenset({M.MAV_TYPE_GCS, M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_TYPE_GIMBAL,
                        M.MAV_TYPE_ADSB, M.MAV_TYPE_CAMERA})
_ID = {name: getattr(M, f"MAVLINK_MSG_ID_{name}") for name in (
    "HEARTBEAT", "HIGHRES_IMU", "SCALED_IMU", "RAW_IMU", "ATTITUDE_QUATERNION", "ATTITUDE",
    "SERVO_OUTPUT_RAW", "ACTUATOR_OUTPUT_STATUS", "ATT_POS_MOCAP", "VISION_POSITION_ESTIMATE",
    "ODOMETRY", "LOCAL_POSITION_NED", "TIMESYNC", "COMMAND_ACK", "PARAM_VALUE", "STATUSTEXT",
    "SYSTEM_TIME", "GPS_GLOBAL_ORIGIN", "COMMAND_LONG", "ATTITUDE_TARGET")}
_HEARTBEAT = _ID["HEARTBEAT"]
_COMMAND_LONG = _ID["COMMAND_LONG"]
_RATE_LADDER = (1000.0, 500.0, 400.0, 250.0, 200.0, 100.0, 50.0)
_FIX_MAX_AHEAD_US = 200_000  # a fix stamped later than the FC's newest time by more
_FIX_MAX_AGE_US = 2_000_000  # or older than this is on another clock
_CLOCK_MISMATCH_N = 10
_IMU_SILENT_S = 1.0  # no IMU for this long while the FC speaks: its streams are requested again
_RE_REQUEST_S = 5.0  # and again at this interval while it stays silent


@dataclass(frozen=True, slots=True)
class FcIdentity:
    system_id: int
    component_id: int
    autopilot: int
    vehicle_type: int
    profile: AutopilotProfile


class ServiceCore:
    """See the module docstring."""

    def __init__(
        self,
        settings: ServiceSettings,
        filters: FilterConfig,
        *,
        model: VehicleModel | None = None,
        load_model: bool = True,
        clock: Callable[[], float] = time.monotonic,
        watch_model: bool = True,
    ) -> None:
        self.s = settings
        self.filters = filters
        self.clock = clock
        self.counters: Counter[str] = Counter()
        self.fc: FcIdentity | None = None
        self.connected = False
        self.fc_clock = FcClock()
        self.timesync = TimeSync()
        # decoded samples -> the filters: the one path the service and replay share
        self.path = EstimationPath(filters, rate_window_s=settings.streams.rate_window_s,
                                   min_imu_hz=settings.streams.min_imu_hz, model=model,
                                   log=log)
        self.path.outputs_ready = False
        self.model_error: str | None = None
        self._model_path = Path(settings.parameters_file)
        self._model_checked = -math.inf
        # look for the parameters file while none is loaded (off: replaying a log)
        self._watch_model = watch_model
        if model is None and load_model:
            self._try_load_model(startup=True)
        self.decoder: EdgeDecoder | None = None
        self.params: ParamReader | None = None
        self.streams: StreamRequester | None = None
        self.builder: OdometryBuilder | None = None
        self.odom = OdometryState()
        self._returns = 0
        self._last_msg_s = -math.inf
        self._last_hb_in = -math.inf
        self._hb_missing = False
        self._last_imu_s = -math.inf  # companion time of the last IMU message from the FC
        self._last_re_request_s = -math.inf
        self._last_hb_out = -math.inf
        self._last_ts_out = -math.inf
        self._origin_tries = 0
        self._origin_sent = -math.inf
        self.origin_confirmed = False
        self._next_pub_us = 0
        self._next_acc_us = 0
        self._pub_us = int(round(1e6 / settings.publish.rate_hz))
        acc_hz = settings.publish.accel_rate_hz or settings.publish.rate_hz
        self._acc_us = int(round(1e6 / acc_hz))
        self._last_fix_us: int | None = None
        self._clock_mismatch = 0
        self.position_stale = False
        self._pos_msg = POSITION_MESSAGES.get(settings.position.source)
        # from a sender other than the FC (LOCAL_POSITION_NED is the FC's own estimate)
        self._ext_pos_msg = (None if settings.position.source == "local_position_ned"
                             else self._pos_msg)
        self._ext_pos_id = (None if self._ext_pos_msg is None
                            else _ID[self._ext_pos_msg])
        self._own = (settings.link.system_id, settings.link.component_id)
        self.published = Counter()
        self.ready = False  # the FC's streams flow (systemd READY=1)
        self.last_estimate: Estimate | None = None
        self.fc_status_texts: deque[str] = deque(maxlen=20)
        self._handlers = self._build_handlers()
        self.rx_counts: Counter[str] = Counter()
        self._rx_counts_at_status: Counter[str] = Counter()
        self._fc_t_at_status: int | None = None
        self.rates_hz: dict[str, float] = {}
        # in-flight identification (created with the FC session: it needs the profile)
        self.ident: IdentificationSession | None = None
        self.journal: Any = None  # the parameter-restore journal (None: in memory)
        self._queued: Outgoing = []  # produced outside handle / poll (operator requests)

    # -- the estimation path's state, as the service shows it ---------------------------
    @property
    def model(self) -> VehicleModel | None:
        return self.path.model

    @model.setter
    def model(self, value: VehicleModel | None) -> None:
        self.path.model = value

    @property
    def outputs_ready(self) -> bool:
        return self.path.outputs_ready

    @outputs_ready.setter
    def outputs_ready(self, value: bool) -> None:
        self.path.outputs_ready = value

    @property
    def estimator(self) -> DynamicEstimator | None:
        return self.path.estimator

    @property
    def estimator_rate_hz(self) -> float | None:
        return self.path.rate_hz

    @property
    def rate_error(self) -> str | None:
        return self.path.rate_error

    @property
    def imu_rate(self):
        return self.path.imu_rate

    # -- model -------------------------------------------------------------------------
    def _try_load_model(self, startup: bool = False) -> None:
        p = self._model_path
        self._model_checked = self.clock()
        if not p.exists():
            msg = (f"no parameters file at {p}: estimation waits until one exists "
                   "(identify the vehicle, or `dynest sim lumped --write FILE` for the simulator)")
            if self.model_error != msg:
                log.warning(msg)
            self.model_error = msg
            return
        try:
            self.model = load_parameters(p)
        except (ConfigError, OSError, ValueError) as exc:
            if startup:
                raise ConfigError(f"parameters file {p}: {exc}") from exc
            msg = f"parameters file {p} unusable: {exc}"
            if self.model_error != msg:
                log.error(msg)
            self.model_error = msg
            return
        self.model_error = None
        log.info("vehicle model loaded from %s", p)

    # -- entry points ------------------------------------------------------------------
    def _build_handlers(self) -> dict[int, Callable[[Any, float], Outgoing | None]]:
        return {
            # one handler per message (the decoder method it needs): no chains of checks
            _ID["HIGHRES_IMU"]: self._highres_imu, _ID["SCALED_IMU"]: self._scaled_imu,
            _ID["RAW_IMU"]: self._raw_imu,
            _ID["ATTITUDE_QUATERNION"]: self._attitude_quaternion,
            _ID["ATTITUDE"]: self._attitude_euler,
            _ID["SERVO_OUTPUT_RAW"]: self._servo_output_raw,
            _ID["ACTUATOR_OUTPUT_STATUS"]: self._actuator_output_status,
            _ID["TIMESYNC"]: self._timesync, _ID["COMMAND_ACK"]: self._command_ack,
            _ID["PARAM_VALUE"]: self._param_value, _ID["STATUSTEXT"]: self._statustext,
            _ID["SYSTEM_TIME"]: self._system_time, _ID["LOCAL_POSITION_NED"]: self._local_pos,
            _ID["GPS_GLOBAL_ORIGIN"]: self._gps_origin,
            _ID["ATTITUDE_TARGET"]: self._attitude_target,
        }

    def handle(self, msg: Any, now: float | None = None) -> Outgoing:
        """One received message; returns what to send. Never raises on the message."""
        if now is None:
            now = self.clock()
        try:
            out = self._handle(msg, now) or []
            if self._queued:
                out, self._queued = self._queued + out, []
            return out
        except Exception as exc:  # noqa: BLE001 - input from the link must not kill us
            self.counters["handler_error"] += 1
            key = f"handler_error_{type(exc).__name__}"
            if self.counters[key] == 0:
                log.warning("error handling %s: %r (logged once per kind)",
                            getattr(msg, "get_type", lambda: "?")(), exc, exc_info=True)
            self.counters[key] += 1
            return []

    def _handle(self, msg: Any, now: float) -> Outgoing | None:
        hdr = msg._header  # get_srcSystem() etc. read it (hot path: one lookup)
        src_sys = hdr.srcSystem
        src_comp = hdr.srcComponent
        own_sys, own_comp = self._own
        if src_sys == own_sys and src_comp == own_comp:
            self.counters["own_echo"] += 1
            return None
        mid = hdr.msgId
        if mid == _COMMAND_LONG:
            return self._command_long(msg, now)
        fc = self.fc
        if fc is None:
            if mid == _HEARTBEAT:
                return self._discover(msg, now)
            self.counters["before_fc"] += 1
            return None
        self.rx_counts[msg._type] += 1
        if src_sys == fc.system_id and src_comp == fc.component_id:
            self._last_msg_s = now
            ident = self.ident
            if ident is not None:
                ident.on_fc_message(now)
            if not self.connected:
                return self._reconnected(now)
            if mid == _HEARTBEAT:
                self._last_hb_in = now
                if self._hb_missing:
                    self._hb_missing = False
                    log.info("flight controller heartbeat back")
                if ident is not None:
                    return self.to_fc(ident.on_heartbeat(now, msg.base_mode, msg.custom_mode))
                return None
            h = self._handlers.get(mid)
            return h(msg, now) if h is not None else None
        if mid == self._ext_pos_id:
            return self._position(msg, src_sys, src_comp)
        if src_sys != fc.system_id:
            self.counters["foreign_system"] += 1
        else:
            self.counters["other_component"] += 1
        return None

    def poll(self, now: float | None = None) -> Outgoing:
        """Periodic work (call at ~10 Hz): heartbeat, link loss, requests, status."""
        if now is None:
            now = self.clock()
        out: Outgoing = []
        ls = self.s.link
        if now - self._last_hb_out >= 1.0 / ls.heartbeat_hz:
            self._last_hb_out = now
            state = M.MAV_STATE_ACTIVE if self.estimator is not None else M.MAV_STATE_STANDBY
            out.append(("fc", M.MAVLink_heartbeat_message(
                M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, state, 3)))
        if self.fc is None:
            return out
        timeout = self.s.flight_controller.heartbeat_timeout_s
        if self.connected and now - self._last_msg_s > timeout:
            self._lost(now)
        elif (self.connected and not self._hb_missing and now - self._last_hb_in > timeout
              and now - self._last_msg_s < 0.25):
            self._hb_missing = True
            self.counters["fc_heartbeat_missing"] += 1
            log.warning("no HEARTBEAT from the flight controller for %.1f s (its streams still "
                        "flow; a GCS would call the link lost)", now - self._last_hb_in)
        elif (self.connected and now - self._last_imu_s > _IMU_SILENT_S
              and now - self._last_msg_s < 0.25 and (self.streams is None or self.streams.done)
              and now - self._last_re_request_s >= _RE_REQUEST_S):
            # it speaks but its IMU stream stopped (or never came): a reboot shorter than
            # the heartbeat timeout (the requested intervals are lost; ArduCopter streams no
            # IMU by default), or someone else changed the rates. Ask again, every
            # _RE_REQUEST_S while it stays silent; a reboot is then seen on the returning
            # IMU stamps.
            first = self._last_re_request_s < self._last_imu_s
            self._last_re_request_s = now
            self.ready = False
            self.counters["imu_stream_lost"] += 1
            log.log(logging.WARNING if first else logging.DEBUG,
                    "flight controller speaks but no IMU from it for %.1f s: requesting its "
                    "streams again", now - self._last_imu_s)
            out.extend(self._start_session(now))
            return out
        if not self.connected:
            return out
        if self.params is not None:
            out.extend(("fc", m) for m in self.params.poll(now))
            if self.params.done and not self.outputs_ready:
                self._apply_params()
        if self.streams is not None:
            out.extend(("fc", m) for m in self.streams.poll(now))
        if now - self._last_ts_out >= 1.0:
            self._last_ts_out = now
            out.append(("fc", M.MAVLink_timesync_message(0, self.timesync.request(now))))
        out.extend(self._origin(now))
        if self.ident is not None:
            out.extend(self.to_fc(self.ident.poll(now)))
        if self.model is None and self._watch_model and now - self._model_checked >= 5.0:
            self._try_load_model()
        if self._queued:
            out, self._queued = self._queued + out, []
        return out

    # -- flight controller session -----------------------------------------------------
    def _discover(self, m: Any, now: float) -> Outgoing | None:
        fcs = self.s.flight_controller
        if m.autopilot == M.MAV_AUTOPILOT_INVALID or m.type in _GCS_TYPES:
            return None
        if fcs.system_id is not None and m.get_srcSystem() != fcs.system_id:
            self.counters["foreign_system"] += 1
            return None
        if m.get_srcComponent() != fcs.component_id:
            return None
        try:
            profile = profile_for(self.s.profile, m.autopilot)
        except ValueError as exc:  # pragma: no cover - settings validate the name
            log.error("%s", exc)
            return None
        self.fc = FcIdentity(m.get_srcSystem(), m.get_srcComponent(), m.autopilot, m.type,
                             profile)
        log.info("flight controller found: system %d component %d, autopilot type %d, "
                 "vehicle type %d: profile %s", self.fc.system_id, self.fc.component_id,
                 m.autopilot, m.type, profile.name)
        self.builder = OdometryBuilder(profile)
        self.ident = IdentificationSession(
            self.s.identification, profile, self.fc.system_id, self.fc.component_id,
            position_stale_s=self.s.position.stale_timeout_s, journal=self.journal,
            write_results=self._write_results, fc_time_us=lambda: self.fc_clock.t_us)
        self.ident.on_heartbeat(now, m.base_mode, m.custom_mode)  # armed / mode from the start
        self.decoder = EdgeDecoder(
            profile, OutputMap.uniform(self.s.pwm_min_us, self.s.pwm_max_us),
            self.s.position, self.fc_clock, self.timesync)
        return self._reconnected(now)

    def _reconnected(self, now: float) -> Outgoing:
        fc = self.fc
        assert fc is not None
        was = self.counters["connections"]
        self.counters["connections"] += 1
        self.connected = True
        self._last_msg_s = now
        self._last_hb_in = now
        self._hb_missing = False
        self._last_imu_s = now  # the streams are requested now: give them time
        if was:
            log.warning("flight controller back (system %d): requesting its streams again",
                        fc.system_id)
        return self._start_session(now)

    def _start_session(self, now: float) -> Outgoing:
        """Parameters, stream rates and origin, from the start (connect, return, reboot)."""
        fc = self.fc
        assert fc is not None
        prof = fc.profile
        st = self.s.streams
        self.outputs_ready = not prof.pwm_parameters
        if prof.pwm_parameters:
            # a name the autopilot lacks is never answered (ArduPilot): 3 tries 0.5 s apart
            self.params = ParamReader(fc.system_id, fc.component_id, prof.pwm_parameters,
                                      retry_s=0.5 * st.request_retry_s)
        self.streams = StreamRequester(fc.system_id, fc.component_id,
                                       retry_s=st.request_retry_s, retries=st.request_retries,
                                       log=log.info)
        if st.request:
            self.streams.request(self._stream_requests())
        self._origin_tries = 0
        self._origin_sent = -math.inf
        self.origin_confirmed = False
        if self.ident is not None:
            # parameters a crashed or cut-off test left changed (the journal) go back first
            self._queued.extend(self.to_fc(self.ident.restore_pending(now)))
        return self.poll(now)

    def _stream_requests(self) -> list[StreamRequest]:
        """IMU, attitude and actuator outputs at the configured rates; on refusal the same
        message at the next lower rate of the ladder, then the profile's fall-back message
        (ArduPilot refuses rates above SCHED_LOOP_RATE / 2, PX4 caps the IMU at its loop)."""
        fc = self.fc
        assert fc is not None
        prof = fc.profile
        st = self.s.streams

        def req(names: tuple[str, ...], hz: float, floor: float) -> StreamRequest:
            ids = [_ID[n] for n in names]
            ladder = [r for r in _RATE_LADDER if r < hz and r >= floor]
            fall = [(ids[0], r) for r in ladder]
            for other in ids[1:]:
                fall += [(other, hz)] + [(other, r) for r in ladder]
            return StreamRequest(ids[0], hz, fall)

        imu_hz = st.imu_hz
        reqs = [
            req(prof.imu_messages, imu_hz, st.min_imu_hz),
            req(prof.attitude_messages, st.attitude_hz, min(st.attitude_hz, 50.0)),
            req(prof.actuator_messages, st.actuator_hz or imu_hz,
                min(st.actuator_hz or imu_hz, st.min_imu_hz)),
        ]
        if self.s.position.source == "local_position_ned":
            reqs.append(StreamRequest(_ID["LOCAL_POSITION_NED"], st.local_position_hz or 50.0))
        if self.s.position.clock == "unix":
            reqs.append(StreamRequest(_ID["SYSTEM_TIME"], 1.0))
        return reqs

    def _apply_params(self) -> None:
        fc, dec, pr = self.fc, self.decoder, self.params
        assert fc is not None and dec is not None and pr is not None
        vals = {n: decode_param_value(fc.profile, v, t) for n, (v, t) in pr.values.items()}
        om = fc.profile.output_map(vals, self.s.pwm_min_us, self.s.pwm_max_us)
        dec.set_outputs(om)
        self.outputs_ready = True
        lvl = logging.INFO if om.source == "parameters" else logging.WARNING
        log.log(lvl, "motor outputs: channels %s, PWM %s..%s us (%s%s)", om.channels,
                om.pwm_min[0], om.pwm_max[0], om.source,
                "" if om.source == "parameters" else
                f"; not read from the autopilot: {', '.join(pr.missing) or 'none'} missing")

    def _lost(self, now: float) -> None:
        self.connected = False
        self.ready = False
        self.counters["fc_lost"] += 1
        log.warning("flight controller lost: no message for %.1f s; odometry stopped, "
                    "waiting for it", now - self._last_msg_s)

    def _reboot(self) -> None:
        self.counters["fc_reboot"] += 1
        log.warning("flight controller rebooted (its clock went back): filters reset, "
                    "streams requested again")
        self.path.reset()
        self._last_fix_us = None
        self._next_pub_us = self._next_acc_us = 0  # the schedule is on the FC clock
        self.timesync.reset()  # its offset was to the old boot's clock
        if self.decoder is not None:
            self.decoder.reset()

    def _drop_estimator(self) -> None:
        self.path.drop()

    def _origin(self, now: float) -> Outgoing:
        fc = self.fc
        o = self.s.publish.origin
        if fc is None:
            return []
        send = fc.profile.needs_origin if o.send is None else o.send
        # every 2 s, after 10 tries every 10 s: until it answers (README)
        if (not send or self.origin_confirmed
                or now - self._origin_sent < (2.0 if self._origin_tries < 10 else 10.0)):
            return []
        self._origin_tries += 1
        self._origin_sent = now
        fc_t = self.fc_clock.t_us or 0
        return [("fc", M.MAVLink_set_gps_global_origin_message(
            fc.system_id, int(round(o.latitude_deg * 1e7)), int(round(o.longitude_deg * 1e7)),
            int(round(o.altitude_m * 1000.0)), fc_t))]

    # -- handlers ----------------------------------------------------------------------
    def _highres_imu(self, m: Any, now: float) -> Outgoing | None:
        return self._imu(self.decoder.highres_imu(m), now)

    def _scaled_imu(self, m: Any, now: float) -> Outgoing | None:
        return self._imu(self.decoder.scaled_imu(m), now)

    def _raw_imu(self, m: Any, now: float) -> Outgoing | None:
        return self._imu(self.decoder.raw_imu(m), now)

    def _imu(self, s: ImuSample | None, now: float) -> Outgoing | None:
        if s is None:
            return None
        self._last_imu_s = now
        seen = self.fc_clock.observe(s.t_us, now)
        if seen:
            if seen == HELD:
                self.counters["imu_time_discontinuity_held"] += 1
                return None
            self._reboot()
            return self._start_session(now)
        ident = self.ident
        if ident is not None and ident.state == "experiment":
            self._queued.extend(self.to_fc(ident.on_sample(now, s)))
        if not self.ready:
            self.ready = True
            log.info("flight controller streams flowing")
        path = self.path
        e = path.imu(s)
        if e is None:
            return None
        self.last_estimate = e
        if e.t_us >= self._next_pub_us or e.t_us >= self._next_acc_us:
            return self._publish(e, path.estimator)
        return None

    def _attitude_quaternion(self, m: Any, now: float) -> Outgoing | None:
        return self._attitude(self.decoder.attitude_quaternion(m), now)

    def _attitude_euler(self, m: Any, now: float) -> Outgoing | None:
        return self._attitude(self.decoder.attitude(m), now)

    def _attitude(self, s: AttitudeSample | None, now: float) -> Outgoing | None:
        if s is None:
            return None
        self.path.attitude(s)
        if self.ident is not None:
            return self.to_fc(self.ident.on_sample(now, s))
        return None

    def _servo_output_raw(self, m: Any, now: float) -> Outgoing | None:
        if not self.path.outputs_ready:
            return None
        return self._actuators(self.decoder.servo_output_raw(m), now)

    def _actuator_output_status(self, m: Any, now: float) -> Outgoing | None:
        if not self.path.outputs_ready:
            return None
        return self._actuators(self.decoder.actuator_output_status(m), now)

    def _actuators(self, s: MotorOutputSample | None, now: float) -> Outgoing | None:
        if s is None:
            return None
        ident = self.ident
        if self.path.estimator is None and (ident is None or ident.state != "experiment"):
            return None
        c = self.path.command(s)
        if ident is not None and ident.state == "experiment":
            return self.to_fc(ident.on_sample(now, c))
        return None

    def _position(self, m: Any, src_sys: int, src_comp: int) -> None:
        ps = self.s.position
        if (ps.system_id is not None and src_sys != ps.system_id) or (
                ps.component_id is not None and src_comp != ps.component_id):
            self.counters["position_other_sender"] += 1
            return
        dec = self.decoder
        fc_now = self.fc_clock.t_us
        mid = m.get_msgId()
        if mid == _ID["ATT_POS_MOCAP"]:
            s = dec.att_pos_mocap(m, fc_now)
        elif mid == _ID["VISION_POSITION_ESTIMATE"]:
            s = dec.vision_position_estimate(m, fc_now)
        else:
            s = dec.odometry(m, fc_now)
        self._fix(s)

    def _local_pos(self, m: Any, now: float) -> None:
        if self.s.position.source == "local_position_ned":
            self._fix(self.decoder.local_position_ned(m, self.fc_clock.t_us))

    def _fix(self, s) -> None:
        if s is None:
            return
        fc_now = self.fc_clock.t_us
        if fc_now is not None and not self._fix_time_plausible(s.t_us, fc_now):
            return
        self.counters["position_fixes"] += 1
        if self.position_stale:
            self.position_stale = False
            self._returns += 1
            log.warning("position source back: odometry resumes (reset_counter %d)",
                        self._reset_counter())
        # freshness is when a fix arrives (on the FC clock), whatever its own stamp says
        self._last_fix_us = fc_now if fc_now is not None else s.t_us
        self.path.position(s)
        if self.ident is not None:
            self._queued.extend(self.to_fc(self.ident.on_sample(self.clock(), s)))

    def _fix_time_plausible(self, t_us: int, fc_now_us: int) -> bool:
        """A fix stamped far from the FC's clock (a source that does not stamp on it, or the
        FC rebooted and its clock restarted while the source's went on) is refused; after
        ``_CLOCK_MISMATCH_N`` in a row the decoder takes fixes at their arrival instead
        (``position.clock: arrival``), and says so."""
        d = t_us - fc_now_us
        if -_FIX_MAX_AGE_US <= d <= _FIX_MAX_AHEAD_US:
            self._clock_mismatch = 0
            return True
        self._clock_mismatch += 1
        self.counters["position_clock_mismatch"] += 1
        if d > 0:  # ahead: it would count as fresh long after the source stopped
            self.counters["position_future"] += 1
        dec = self.decoder
        if self._clock_mismatch == 1:
            log.warning("position fix stamped %+.3f s from the flight controller's clock: "
                        "refused (service.position.clock is %r)", d * 1e-6, dec.clock_mode)
        if self._clock_mismatch >= _CLOCK_MISMATCH_N and dec.clock_mode != "arrival":
            dec.clock_mode = "arrival"
            log.warning("the position source does not stamp on the flight controller's clock: "
                        "fixes are now taken at their arrival minus position.latency_s (set "
                        "service.position.clock: arrival or companion to say so)")
        return False
    def _timesync(self, m: Any, now: float) -> Outgoing | None:
        fc_now = self.fc_clock.now_us(now)
        tc1 = self.timesync.on_timesync(int(m.tc1), int(m.ts1), now, fc_now)
        if tc1 is None:
            return None
        return [("fc", M.MAVLink_timesync_message(tc1, int(m.ts1)))]

    def _command_ack(self, m: Any, now: float) -> Outgoing | None:
        if self.streams is not None:
            self.streams.on_ack(m.command, m.result, now)
        if self.ident is not None:
            return self.to_fc(self.ident.on_command_ack(now, int(m.command), int(m.result)))
        return None

    def _param_value(self, m: Any, now: float) -> Outgoing | None:
        name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode(errors="replace")
        name = name.rstrip("\x00")
        if self.params is not None:
            self.params.on_param_value(name, float(m.param_value), int(m.param_type))
        if self.ident is not None and self.fc is not None:
            v = decode_param_value(self.fc.profile, float(m.param_value), int(m.param_type))
            return self.to_fc(self.ident.on_param_value(now, name, v, int(m.param_type)))
        return None

    def _attitude_target(self, m: Any, now: float) -> Outgoing | None:
        ident = self.ident
        if ident is None or ident.state != "experiment":
            return None
        thrust = float(m.thrust)
        if not math.isfinite(thrust):
            self.counters["attitude_target_bad"] += 1
            return None
        return self.to_fc(ident.on_sample(now, TargetSample(int(m.time_boot_ms) * 1000,
                                                              thrust)))

    # -- identification ----------------------------------------------------------------
    @staticmethod
    def to_fc(msgs: list[Any]) -> Outgoing:
        return [("fc", m) for m in msgs]

    def _command_long(self, m: Any, now: float) -> Outgoing | None:
        """MAV_CMD_DO_AUTOTUNE_ENABLE to this component: param1 1 starts the in-flight
        identification, 0 aborts it; answered with COMMAND_ACK (and the reason as
        STATUSTEXT)."""
        ls = self.s.link
        if m.target_component != ls.component_id or m.target_system not in (0, ls.system_id):
            return None
        cmd = int(m.command)
        ack = M.MAV_RESULT_UNSUPPORTED
        reason = ""
        if cmd == M.MAV_CMD_DO_AUTOTUNE_ENABLE:
            src = f"MAVLink {m.get_srcSystem()}/{m.get_srcComponent()}"
            if m.param1 >= 0.5:
                ok, reason = self.request_identification(src, now)
                ack = M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_DENIED
            else:
                ok, reason = self.abort_identification(src, now)
                ack = M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_FAILED
        out: Outgoing = [("fc", M.MAVLink_command_ack_message(
            cmd, ack, 0, 0, m.get_srcSystem(), m.get_srcComponent()))]
        if reason and ack != M.MAV_RESULT_ACCEPTED:
            out.append(("fc", M.MAVLink_statustext_message(
                M.MAV_SEVERITY_WARNING, f"dynest: {reason}"[:50].encode(), 0, 0)))
        return out

    def request_identification(self, source: str = "operator",
                               now: float | None = None) -> tuple[bool, str]:
        """Start the in-flight identification (``dynest ctl identify``, MAVLink)."""
        if self.ident is None or not self.connected:
            return False, "refused: no flight controller connected"
        ok, reason = self.ident.request(self.clock() if now is None else now, source)
        self._queued.extend(self.to_fc(self.ident.flush()))
        return ok, reason

    def abort_identification(self, source: str = "operator",
                             now: float | None = None) -> tuple[bool, str]:
        if self.ident is None:
            return False, "no identification running"
        ok, reason = self.ident.abort(self.clock() if now is None else now,
                                      f"operator abort ({source})")
        self._queued.extend(self.to_fc(self.ident.flush()))
        return ok, reason

    def identification_status(self) -> dict[str, Any]:
        if self.ident is None:
            return {"state": "unavailable", "reason": "no flight controller connected"}
        return self.ident.status()

    def shutdown(self, now: float | None = None) -> Outgoing:
        """The service stops: an identification in progress is aborted (its hold and
        parameter restores are what this returns)."""
        if self.ident is None:
            return []
        out = self.to_fc(self.ident.shutdown(self.clock() if now is None else now))
        return out

    def _write_results(self, outcomes: list, status: dict[str, Any]) -> str:
        """The identified loops, with the stored model for the others, to the parameters
        file with their provenance (:func:`~dynest.companion.results.write_identified`:
        atomic, the previous file kept as ``.prev``, a corrupt file never overwritten); the
        filters restart on the new model."""
        from dynest.companion.results import write_identified

        fc = self.fc
        path, model = write_identified(
            outcomes, self.model, self._model_path, unix_time_s=time.time(),
            vehicle_system_id=fc.system_id if fc else None,
            autopilot_profile=fc.profile.name if fc else None)
        self.model = model
        self.model_error = None
        self._drop_estimator()
        log.info("identified parameters written to %s; filters restart on them", path)
        return str(path)

    def _statustext(self, m: Any, now: float) -> None:
        text = m.text if isinstance(m.text, str) else m.text.decode(errors="replace")
        text = text.rstrip("\x00")
        self.fc_status_texts.append(text)
        log.info("autopilot says: %s", text)

    def _system_time(self, m: Any, now: float) -> None:
        self.decoder.system_time(m)

    def _gps_origin(self, m: Any, now: float) -> None:
        if not self.origin_confirmed:
            self.origin_confirmed = True
            log.info("EKF origin set on the autopilot (GPS_GLOBAL_ORIGIN received)")

    # -- publishing --------------------------------------------------------------------
    def _reset_counter(self) -> int:
        return self.path.reset_counter + self._returns

    def _publish(self, e: Estimate, est: DynamicEstimator) -> Outgoing:
        out: Outgoing = []
        builder = self.builder
        pub = self.s.publish
        t = e.t_us
        cov = None  # DynamicEstimator.covariances(), symmetrised copies: idempotent
        if t >= self._next_pub_us:
            self._next_pub_us = max(self._next_pub_us + self._pub_us, t + self._pub_us // 2)
            if self._last_fix_us is None or not self.path.has_fix:
                self.counters["publish_no_fix"] += 1
            elif t - self._last_fix_us > self.s.position.stale_timeout_s * 1e6:
                if not self.position_stale:
                    self.position_stale = True
                    log.warning("position source stale: no fix for %.2f s; odometry paused",
                                (t - self._last_fix_us) * 1e-6)
                self.counters["publish_stale"] += 1
            elif pub.message != "none" and self.s.position.source != "none":
                st = self.odom
                age = (t - self._last_fix_us) / (self.s.position.stale_timeout_s * 1e6)
                st.quality = max(1, min(100, int(round(100.0 * (1.25 - age)))))
                st.reset_counter = self._reset_counter()
                kind = pub.message if pub.message != "auto" else self.fc.profile.odometry_message
                cov = est.covariances()  # once per tick for every message built
                if kind == "vision":
                    for msg in builder.vision(e, est, st, cov):
                        out.append(("fc", msg))
                    self.published["VISION_POSITION_ESTIMATE"] += 1
                else:
                    out.append(("fc", builder.odometry(e, est, st, cov)))
                    self.published["ODOMETRY"] += 1
        # before the first fix the position and velocity it carries are unconstrained
        if pub.accel and t >= self._next_acc_us and (
                self.path.has_fix or self.s.position.source == "none"):
            self._next_acc_us = max(self._next_acc_us + self._acc_us, t + self._acc_us // 2)
            dest = "accel" if pub.accel_endpoint else "fc"
            out.append((dest, builder.local_position_ned_cov(e, est, cov)))
            self.published["LOCAL_POSITION_NED_COV"] += 1
        return out

    @property
    def reset_counter(self) -> int:
        return self._reset_counter()

    # -- status ------------------------------------------------------------------------
    def update_rates(self) -> dict[str, float]:
        """Received message rates (Hz of FC time) since the last call."""
        t = self.fc_clock.t_us
        t0 = self._fc_t_at_status
        if t is not None and t0 is not None and t > t0:
            dt = (t - t0) * 1e-6
            self.rates_hz = {k: (v - self._rx_counts_at_status.get(k, 0)) / dt
                             for k, v in self.rx_counts.items()}
        self._fc_t_at_status = t
        self._rx_counts_at_status = Counter(self.rx_counts)
        return self.rates_hz

    def health(self) -> str:
        if self.fc is None:
            return "waiting for a flight controller heartbeat"
        if not self.connected:
            return "flight controller lost"
        if self.model is None:
            return "no vehicle model (parameters file)"
        if self.rate_error:
            return "IMU rate too low"
        if self.estimator is None:
            return "starting filters"
        if not self.ready:
            return "IMU stream stopped"
        if self.position_stale:
            return "position source stale"
        return "ok"

    def status_line(self) -> str:
        r = self.update_rates()
        fc = self.fc
        parts = [self.health()]
        if fc is not None:
            parts.append(f"fc sys {fc.system_id} ({fc.profile.name})")
        if r:
            keys = ("HIGHRES_IMU", "SCALED_IMU", "ATTITUDE_QUATERNION", "ATTITUDE",
                    "SERVO_OUTPUT_RAW", "ACTUATOR_OUTPUT_STATUS", self._pos_msg or "")
            parts.append("rx " + " ".join(f"{k} {r[k]:.0f}Hz" for k in keys if k in r))
        est = self.estimator
        if est is not None:
            rej = {k: v for k, v in est.rejections.items() if v}
            parts.append(f"filters {self.estimator_rate_hz:.0f}Hz reset_counter "
                         f"{self._reset_counter()}")
            if rej:
                parts.append("rejected " + ",".join(f"{k}={v}" for k, v in sorted(rej.items())))
        if self.published:
            parts.append("published " + ",".join(f"{k}={v}" for k, v in
                                                 sorted(self.published.items())))
        dropped = {k: v for k, v in self.counters.items()
                   if k in ("foreign_system", "handler_error", "position_other_sender",
                            "position_future") and v}
        if self.decoder is not None:
            dropped.update({k: v for k, v in self.decoder.rejected.items() if v})
        if dropped:
            parts.append("dropped " + ",".join(f"{k}={v}" for k, v in sorted(dropped.items())))
        return " | ".join(parts)
