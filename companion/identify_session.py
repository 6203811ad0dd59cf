"""The in-flight identification as the service runs it: trigger, sequence, safety, results.

:class:`IdentificationSession` is pure logic on the service's clock (``now``, seconds of a
monotonic clock, for protocol timeouts) and the autopilot's sample stamps (for the
experiment); :class:`~dynest.companion.core.ServiceCore` feeds it and sends what it returns.

Life cycle (STATUSTEXT ``dynest: ...`` at every transition)::

    idle ──request (armed, hovering, position healthy)──> preparing: read the autopilot
      parameters the test changes, note them in the journal, set the test values
      (ArduPilot: GUID_TIMEOUT shortened) ──confirmed──> entering: the external-control
      mode (PX4: setpoints streamed for setpoint_prestream_s first) ──heartbeat shows it──>
    loop k (altitude, roll, pitch, x, y: identification.plan):
      settle: position hold at the start point for settle_s (ArduPilot altitude:
        GUID_OPTIONS bit 3 set first, cleared after) ──> experiment (MrftExperiment: its
        own settle, then the relay) ──release──> hold where the Release says for
        hold_after_s while the record is classified (a job: ``take_jobs`` / ``job_done``,
        so the daemon runs it off its event loop) ──> loop k + 1; the refinement of the
        classified model (the slow fit, ``identification.plan.refine_outcome``) goes on as
        a background job while the next loops fly
    ──last loop──> finishing: parameters restored, the profile's holding mode commanded
      ──> refining: the vehicle is the autopilot's again; waits for the background
      refinements (at most refine_timeout_s; past it the class models are written)
      ──> results written (``write_results``) ──> done
    any ──abort──> the hold sent at once (the override cleared first), parameters restored,
      holding mode commanded unless someone else changed the mode ──> aborted

**Abort conditions** (checked on every sample and every poll): the experiment's envelope
(tilt, altitude and lateral excursion, duration, sample gaps, non-finite data), the whole
test's ``max_flight_s``, a mode change or a disarm seen in the heartbeat, no message from the
autopilot for ``link_timeout_s`` or no heartbeat for ``heartbeat_timeout_s``, attitude older
than ``stream_timeout_s`` or position older than the position source's stale timeout, an
operator request (:meth:`abort`), service shutdown, a mode switch or parameter write the
autopilot does not confirm within ``command_timeout_s``, a setpoint the autopilot cannot take.
Injection stops on the sample or poll that sees the condition: nothing relay-driven goes out
after it.

**Parameters** the test changes are written to the journal (``journal.record``) before the
PARAM_SET goes out and marked restored when the autopilot echoes the original value
(``journal.restored``); a journal left with entries by a crash is restored at the next
connection (:meth:`restore_pending`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as M

from dynest.companion.injection import InjectionError, Injector
from dynest.companion.profiles import AutopilotProfile
from dynest.companion.samples import (
    AttitudeSample,
    CommandSample,
    ImuSample,
    PositionSample,
    TargetSample,
)
from dynest.companion.settings import IdentificationSettings
from dynest.filters.quat import euler_from_quat
from dynest.identification.experiment import (
    AltitudeHold,
    Hold,
    HoldTarget,
    MrftExperiment,
    Release,
    SafetyEnvelope,
)
from dynest.identification.plan import (
    LoopOutcome,
    LoopPlan,
    classify_record,
    experiment_config,
    flight_plan,
    needs_refinement,
    refine_outcome,
)

__all__ = ["IdentificationSession", "MemoryJournal", "Job", "STATES"]

log = logging.getLogger("dynest.identify")

STATES = ("idle", "preparing", "entering", "settle", "experiment", "hold", "finishing",
          "refining", "done", "aborted")
_THRUST_AS_THRUST_BIT = 8  # ArduCopter GUID_OPTIONS bit 3
_PARAM_TRIES = 4
#: the reason of a loop that cannot run for want of the altitude model (it is retried once
#: that is identified)
_NEEDS_ALTITUDE = "the altitude loop (whose model holds the height) was not identified"
_SETTLE_WAIT_S = 10.0  # after settle_s, the vehicle must be quiet within this




class MemoryJournal:
    """The journal interface in memory (tests; a daemon without a state directory)."""

    def __init__(self) -> None:
        self.entries: dict[tuple[int, str], tuple[float, int]] = {}

    def record(self, system_id: int, name: str, original_value: float,
               param_type: int) -> None:
        self.entries.setdefault((int(system_id), name), (float(original_value),
                                                         int(param_type)))

    def restored(self, name: str, system_id: int | None = None) -> None:
        for key in [k for k in self.entries if k[1] == name
                    and (system_id is None or k[0] == system_id)]:
            del self.entries[key]

    def pending(self) -> list[tuple[int, str, float, int]]:
        return [(s, n, v, t) for (s, n), (v, t) in self.entries.items()]


@dataclass
class Job:
    """Work to run off the event loop (identification of a record): ``fn()`` -> result,
    handed back with :meth:`IdentificationSession.job_done`. ``background``: the sequence
    does not wait for it (a refinement); only the results file does."""

    id: int
    loop: str
    fn: Callable[[], Any]
    background: bool = False


@dataclass
class _ParamOp:
    name: str
    value: float
    param_type: int
    restore: bool  # restoring an original (journal entry cleared on confirmation)
    sent: float = -math.inf
    tries: int = 0


@dataclass
class _Tracker:
    """Freshness and the last values of the streams (companion time of arrival)."""

    att: AttitudeSample | None = None
    att_s: float = -math.inf
    pos: PositionSample | None = None
    pos_s: float = -math.inf
    pos_hist: deque = field(default_factory=lambda: deque(maxlen=400))  # (t_us, pos)
    yaw: float = 0.0
    tilt: float = 0.0

    def speed_m_s(self, window_us: int = 500_000) -> float | None:
        h = self.pos_hist
        if len(h) < 2:
            return None
        t1, p1 = h[-1]
        old = next(((t, p) for t, p in reversed(h) if t1 - t >= window_us), None)
        if old is None:
            return None
        return math.dist(old[1], p1) / ((t1 - old[0]) * 1e-6)

    def interval_s(self) -> float | None:
        h = self.pos_hist
        if len(h) < 5:
            return None
        return (h[-1][0] - h[0][0]) * 1e-6 / (len(h) - 1)


class IdentificationSession:
    """See the module docstring. ``send`` results are lists of MAVLink messages for the
    autopilot link."""

    def __init__(self, settings: IdentificationSettings, profile: AutopilotProfile,
                 target_system: int, target_component: int, *,
                 position_stale_s: float = 0.5,
                 journal: Any = None,
                 write_results: Callable[[list[LoopOutcome], dict[str, Any]], str] | None = None,
                 identify: Callable[[LoopPlan, Any], LoopOutcome] = classify_record,
                 refine: Callable[[LoopOutcome, Any], LoopOutcome] | None = refine_outcome,
                 fc_time_us: Callable[[], int | None] = lambda: None) -> None:
        self.s = settings
        self.profile = profile
        self.ts, self.tc = int(target_system), int(target_component)
        self.position_stale_s = float(position_stale_s)
        self.journal = journal if journal is not None else MemoryJournal()
        self.write_results = write_results
        self.identify = identify
        self.refine = refine if settings.refine else None
        self.fc_time_us = fc_time_us
        self.inj = Injector(profile, target_system, target_component, refresh_s=settings.refresh_s)
        self._base_plan: tuple[LoopPlan, ...] = flight_plan(
            profile.actuator_override, settings.loops, settings.relay_h.overrides())
        self.plan = self._base_plan  # plus the retries of failed loops, in flight
        self._retries: dict[str, int] = {}
        self.state = "idle"
        self.reason = ""
        self.source = ""
        self.trk = _Tracker()
        self.armed: bool | None = None
        self.custom_mode: int | None = None
        self._last_hb_s = -math.inf
        self._last_fc_s = -math.inf
        self._k = -1  # current loop index
        self._exp: MrftExperiment | None = None
        self._state_s = -math.inf  # when the state was entered
        self._start_s = -math.inf
        self._hold: HoldTarget | None = None
        self._ops: deque[_ParamOp] = deque()
        self._originals: dict[str, tuple[float, int]] = {}
        self._reads: dict[str, float] = {}  # name -> sent time of the PARAM_REQUEST_READ
        self._mode_sent = -math.inf
        self._mode_tries = 0
        self._jobs: list[Job] = []
        self._job_ids = 0
        self._waiting_job: int | None = None
        self._refining: dict[int, Any] = {}  # background job id -> its loop's record
        self._aborted_at_finish = False
        self.outcomes: list[LoopOutcome] = []
        self.records: dict[str, Any] = {}
        self.result_file = ""
        self.max_tilt_rad = 0.0
        self.max_altitude_excursion_m = 0.0
        self.events: deque[tuple[float, str]] = deque(maxlen=500)  # (now, STATUSTEXT sent)
        self._params_set = False  # the test values were queued (preparing)
        self._relay_sign = 0  # the relay level last sent (a change goes out at once)
        self._aborting = False
        self._recovering = False
        self._out: list[Any] = []
        self._in_control = False
        self._handback_mode_sent = False
        self.abort_s: float | None = None  # when the last abort was decided

    # ------------------------------------------------------------------ operator
    @property
    def active(self) -> bool:
        """In flight: the test commands the vehicle, or is about to (not while refining: the
        vehicle is the autopilot's again by then)."""
        return self.state not in ("idle", "done", "aborted", "refining")

    def request(self, now: float, source: str = "operator") -> tuple[bool, str]:
        """Start if the preconditions hold; ``(accepted, reason)``."""
        if not self.s.enabled:
            return False, "identification is disabled (service.identification.enabled)"
        if self.active:
            return False, f"identification already running ({self._where()})"
        if self.state == "refining":
            return False, ("the last test's models are still being refined "
                           f"({len(self._refining)} loop(s)); try again shortly")
        why = self._preconditions(now)
        if why:
            return False, why
        self.source = source
        self.plan = self._base_plan
        self._retries = {}
        self.outcomes = []
        self.records = {}
        self.result_file = ""
        self.reason = ""
        self.max_tilt_rad = self.max_altitude_excursion_m = 0.0
        self.abort_s = None
        self._start_s = now
        p = self.trk.pos
        assert p is not None
        self._hold = HoldTarget(tuple(float(c) for c in p.pos_ned_m), self.trk.yaw)
        self._k = -1
        self._handback_mode_sent = False
        loops = ", ".join(lp.loop for lp in self.plan)
        self._say(now, f"identification started ({source}): {loops}", M.MAV_SEVERITY_NOTICE)
        self._to(now, "preparing")
        self._prepare(now)
        return True, f"identification started: {loops}"

    def abort(self, now: float, reason: str = "operator abort") -> tuple[bool, str]:
        if self.state == "refining":
            self._say(now, f"refinement cut short ({reason}): the class models are written "
                      "for the loops not refined yet", M.MAV_SEVERITY_WARNING)
            self._conclude(now)
            return True, f"refinement cut short: {reason}"
        if not self.active:
            return False, "no identification running"
        self._abort(now, reason or "operator abort")
        return True, f"aborted: {reason}"

    def _preconditions(self, now: float) -> str:
        t = self.trk
        if self.armed is not True:
            return "refused: the vehicle is not armed"
        if now - self._last_hb_s > self.s.heartbeat_timeout_s:
            return "refused: no heartbeat from the autopilot"
        if t.att is None or now - t.att_s > self.s.stream_timeout_s:
            return "refused: no fresh attitude from the autopilot"
        if t.pos is None or now - t.pos_s > self.position_stale_s:
            return "refused: the position source is not healthy (no fresh fix)"
        height = -t.pos.pos_ned_m[2]
        if height < self.s.min_height_m:
            return (f"refused: not hovering: height {height:.2f} m below "
                    f"min_height_m {self.s.min_height_m:g} m")
        v = t.speed_m_s()
        if v is None:
            return "refused: not enough position fixes yet to see the vehicle hover"
        if v > self.s.max_speed_m_s:
            return (f"refused: not hovering: speed {v:.2f} m/s above max_speed_m_s "
                    f"{self.s.max_speed_m_s:g}")
        tilt = max(abs(a) for a in euler_from_quat(t.att.q_ned_from_body)[:2])
        if math.degrees(tilt) > 0.75 * self.s.max_tilt_deg:
            return f"refused: not hovering: tilt {math.degrees(tilt):.1f} deg"
        return ""

    # ------------------------------------------------------------------ inputs
    def on_heartbeat(self, now: float, base_mode: int, custom_mode: int) -> list[Any]:
        self._last_hb_s = now
        self._last_fc_s = now
        self.armed = bool(base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        prev, self.custom_mode = self.custom_mode, int(custom_mode)
        if not self.active:
            return []
        if not self.armed:
            self._abort(now, "the vehicle was disarmed", command_mode=False)
        elif self._in_control and self.custom_mode != self.profile.control_mode:
            self._abort(now, f"mode changed to {self.profile.mode_name(self.custom_mode)} "
                        "(not by dynest): control left to it", command_mode=False)
        elif (self.state == "entering" and self.custom_mode == self.profile.control_mode
              and prev is not None):
            self._in_control = True
            self._say(now, f"in {self.profile.mode_name(self.custom_mode)}")
            self._next_loop(now)
        return self.flush()

    def on_fc_message(self, now: float) -> None:
        """Any message from the autopilot (link liveness)."""
        self._last_fc_s = now

    def on_param_value(self, now: float, name: str, value: float, param_type: int) -> list[Any]:
        if name in self._reads:
            del self._reads[name]
            self._originals[name] = (float(value), int(param_type))
        op = self._ops[0] if self._ops else None
        if op is not None and op.name == name and math.isclose(value, op.value, rel_tol=1e-6,
                                                                 abs_tol=1e-6):
            self._ops.popleft()
            if op.restore:
                self.journal.restored(name, self.ts)
            if name == self.profile.thrust_as_thrust_param:
                self.inj.thrust_as_thrust = bool(int(op.value) & _THRUST_AS_THRUST_BIT)
            self._advance(now)
        return self.flush()

    def on_command_ack(self, now: float, command: int, result: int) -> list[Any]:
        if command != M.MAV_CMD_DO_SET_MODE or not self.active or self.state != "entering":
            return self.flush()
        if result == M.MAV_RESULT_ACCEPTED and self._mode_sent > -math.inf:
            # ArduPilot and PX4 acknowledge DO_SET_MODE once the mode has changed; the
            # heartbeat that shows it comes up to a second later (1 Hz). Every heartbeat
            # after this ACK on the link must show the mode, else the test aborts
            self._in_control = True
            self._say(now, f"in {self.profile.mode_name(self.profile.control_mode)} "
                      "(acknowledged)")
            self._next_loop(now)
        elif result not in (M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_IN_PROGRESS):
            self._abort(now, f"the autopilot refused the mode switch (result {result})",
                        command_mode=False)
        return self.flush()

    def on_sample(self, now: float, s: Any) -> list[Any]:
        """A decoded sample (attitude, position, command, IMU, target)."""
        t = self.trk
        if isinstance(s, AttitudeSample):
            t.att, t.att_s = s, now
            roll, pitch, t.yaw = euler_from_quat(s.q_ned_from_body)
            t.tilt = max(abs(roll), abs(pitch))
            if self.active and t.tilt > math.radians(self.s.max_tilt_deg) and self._in_control:
                # the envelope holds between the experiments too (hold, settle)
                self._abort(now, f"tilt {math.degrees(t.tilt):.1f} deg beyond the envelope "
                            f"{self.s.max_tilt_deg:g} deg")
                return self.flush()
        elif isinstance(s, PositionSample):
            t.pos, t.pos_s = s, now
            t.pos_hist.append((s.t_us, tuple(float(c) for c in s.pos_ned_m)))
        elif (isinstance(s, CommandSample) and self._in_control and self.active
              and s.thrust <= 0.0):
            # every motor output at or below its minimum: disarmed (the heartbeat that
            # says so comes up to a second later)
            self._abort(now, "motor outputs at zero: the vehicle was disarmed",
                        command_mode=False)
            return self.flush()
        if not self.active:
            return []
        exp = self._exp
        if self.state == "experiment" and exp is not None and isinstance(
                s, AttitudeSample | PositionSample | CommandSample | ImuSample | TargetSample):
            sp = exp.step(s)
            self._track_excursions(exp)
            if isinstance(sp, Release):
                self._released(now, sp)
            elif isinstance(sp, Hold):  # the experiment's own settle: the autopilot holds
                self._inject(now, self._hold)
            else:
                sign = exp.relay_sign
                self._inject(now, sp, urgent=sign != self._relay_sign)
                self._relay_sign = sign
        return self.flush()

    # ------------------------------------------------------------------ periodic
    def poll(self, now: float) -> list[Any]:
        if self.state == "refining":
            if not self._refining:
                self._conclude(now)
            elif now - self._state_s > self.s.refine_timeout_s:
                self._say(now, f"refinement not done within {self.s.refine_timeout_s:g} s: "
                          "the class models are written for the loops not refined",
                          M.MAV_SEVERITY_WARNING)
                self._conclude(now)
            return self.flush()
        if not self.active:
            return self.flush()
        s = self.s
        why = ""
        if now - self._last_fc_s > s.link_timeout_s:
            why = f"link lost: no message from the autopilot for {now - self._last_fc_s:.2f} s"
        elif now - self._last_hb_s > s.heartbeat_timeout_s:
            why = f"no heartbeat from the autopilot for {now - self._last_hb_s:.1f} s"
        elif now - self._start_s > s.max_flight_s:
            why = f"max_flight_s {s.max_flight_s:g} s exceeded"
        elif self.state in ("settle", "experiment", "hold"):
            if now - self.trk.att_s > s.stream_timeout_s:
                why = f"attitude stream stale ({now - self.trk.att_s:.2f} s)"
            elif now - self.trk.pos_s > self.position_stale_s:
                why = f"position source stale ({now - self.trk.pos_s:.2f} s)"
        if why:
            self._abort(now, why, command_mode=not why.startswith(("link lost", "no heartbeat")))
            return self.flush()
        self._advance(now)
        return self.flush()

    def shutdown(self, now: float) -> list[Any]:
        """The service stops: abort and return what must still go out (the results of a
        refinement still running are written with the class models)."""
        if self.active:
            self._abort(now, "service shutdown")
        if self.state == "refining":
            self._conclude(now)
        return self.flush()

    # ------------------------------------------------------------------ jobs
    def take_jobs(self) -> list[Job]:
        jobs, self._jobs = self._jobs, []
        return jobs

    def job_done(self, now: float, job_id: int, result: Any) -> list[Any]:
        if job_id in self._refining:
            self._refined(now, job_id, result)
            return self.flush()
        if job_id != self._waiting_job:
            return self.flush()
        self._waiting_job = None
        plan = self.plan[self._k]
        if isinstance(result, BaseException):
            result = LoopOutcome(plan.loop, plan.injection, False,
                                 reason=f"identification failed: {result!r}")
        self._put_outcome(result)
        self._retry_altitude_now(now, result)
        record = self.records.get(result.loop)
        if self.refine is not None and record is not None and needs_refinement(result):
            self._say(now, f"{result.loop}: classified, refining in the background")
            self._job_ids += 1
            self._refining[self._job_ids] = record
            self._jobs.append(Job(self._job_ids, result.loop,
                                  partial(self.refine, result, record), background=True))
        elif result.ok and result.model is None:  # a rate loop without its open-loop model
            self.outcomes[-1] = dataclasses.replace(
                result, ok=False, reason="closed rate loop classified, the open-loop model "
                "not fitted (refinement off)")
            self._say(now, f"{result.loop}: not identified: refinement off",
                      M.MAV_SEVERITY_WARNING)
        elif result.ok:
            self._say(now, f"{result.loop}: identified")
        else:
            self._say(now, f"{result.loop}: not identified: {result.reason}"[:200],
                      M.MAV_SEVERITY_WARNING)
        self._advance(now)
        return self.flush()

    def _refined(self, now: float, job_id: int, result: Any) -> None:
        """A background refinement came back: its outcome replaces the classified one."""
        self._refining.pop(job_id)
        if isinstance(result, BaseException):
            self._say(now, f"refinement failed: {result!r}"[:200], M.MAV_SEVERITY_WARNING)
            return
        for i, o in enumerate(self.outcomes):
            if o.loop == result.loop:
                self.outcomes[i] = result
                break
        if result.ok and result.refined is not None:
            seen = [k for k, v in result.refined.observed.items() if v]
            self._say(now, f"{result.loop}: refined ({', '.join(seen) or 'nothing'} "
                      "observed)")
        elif not result.ok:
            self._say(now, f"{result.loop}: not identified: {result.reason}"[:200],
                      M.MAV_SEVERITY_WARNING)
        else:
            self._say(now, f"{result.loop}: class model kept: {result.refine_note}"[:200])
        if self.state == "refining" and not self._refining:
            self._conclude(now)

    # ------------------------------------------------------------------ the machine
    def _to(self, now: float, state: str) -> None:
        self.state = state
        self._state_s = now

    def _where(self) -> str:
        if 0 <= self._k < len(self.plan) and self.state in ("settle", "experiment", "hold"):
            return f"{self.plan[self._k].loop}: {self.state}"
        return self.state

    def _prepare(self, now: float) -> None:
        """Read the originals of what the test changes, then set the test values."""
        p = self.profile
        for name in (p.guided_timeout_param, p.thrust_as_thrust_param):
            if name:
                self._reads[name] = -math.inf
        self._advance(now)

    def _advance(self, now: float) -> None:
        """Protocol steps of the current state (retries, timeouts, transitions)."""
        s = self.s
        st = self.state
        if st == "preparing":
            if self._reads:
                for name, sent in list(self._reads.items()):
                    if now - sent >= 0.5:
                        if sent > -math.inf and now - self._state_s > s.command_timeout_s:
                            self._abort(now, f"the autopilot does not answer for parameter "
                                        f"{name} ({self.profile.name} profile; against "
                                        "`dynest sim`'s loopback personality set "
                                        "service.profile: loopback)", command_mode=False)
                            return
                        self._reads[name] = now
                        self._out.append(M.MAVLink_param_request_read_message(
                            self.ts, self.tc, name.encode(), -1))
                return
            if not self._params_set:
                self._params_set = True
                if self.profile.guided_timeout_param:
                    try:
                        self._set_param(self.profile.guided_timeout_param, s.guided_timeout_s)
                    except Exception as exc:  # noqa: BLE001 - the journal cannot be written
                        self._abort(now, f"cannot journal the parameters the test changes, "
                                    f"so none is changed: {exc}", command_mode=False)
                        return
            if self._ops_pending(now):
                return
            self._params_set = False
            self._to(now, "entering")
            self._mode_tries = 0
            self._mode_sent = -math.inf
            self.inj.reset()
        if self.state == "entering":
            if self.custom_mode == self.profile.control_mode and self.profile.setpoint_prestream_s \
                    == 0.0 and self._mode_sent == -math.inf:
                self._in_control = True  # already there (a GCS put it in GUIDED)
                self._next_loop(now)
                return
            pre = self.profile.setpoint_prestream_s
            if pre > 0.0 or self._mode_sent > -math.inf:
                self._inject(now, self._hold)
            if now - self._state_s < pre:
                return
            if self._mode_sent == -math.inf or now - self._mode_sent > 1.0:
                if self._mode_tries * 1.0 > s.command_timeout_s:
                    self._abort(now, "the autopilot did not enter "
                                f"{self.profile.mode_name(self.profile.control_mode)}",
                                command_mode=False)
                    return
                self._mode_tries += 1
                self._mode_sent = now
                self._out.append(self.inj.set_mode(self.profile.control_mode))
            return
        if self.state == "settle":
            self._inject(now, self._hold)
            if self._ops_pending(now):
                return
            if now - self._state_s >= s.settle_s:
                v = self.trk.speed_m_s()
                quiet = (v is not None and v <= s.max_speed_m_s
                         and self.trk.tilt <= 0.5 * math.radians(s.max_tilt_deg))
                if quiet:
                    self._start_experiment(now)
                elif now - self._state_s > s.settle_s + _SETTLE_WAIT_S:
                    self._abort(now, f"the vehicle did not settle within "
                                f"{s.settle_s + _SETTLE_WAIT_S:g} s (speed "
                                f"{v if v is not None else float('nan'):.2f} m/s, tilt "
                                f"{math.degrees(self.trk.tilt):.1f} deg)")
            return
        if self.state == "experiment":
            return  # driven by the samples; the poll's checks above guard it
        if self.state == "hold":
            self._inject(now, self._hold)
            if self._ops_pending(now):
                return
            if self._waiting_job is None and now - self._state_s >= s.hold_after_s:
                self._next_loop(now)
            return
        if self.state == "finishing":
            if self._in_control:
                self._inject(now, self._hold)
            if self._ops_pending(now, aborting=True):
                return
            self._finish(now)

    def _ops_pending(self, now: float, aborting: bool = False) -> bool:
        """Send / retry the queued parameter writes; True while some are unconfirmed."""
        if not self._ops:
            return False
        op = self._ops[0]
        if now - op.sent >= self.s.command_timeout_s / _PARAM_TRIES:
            if op.tries >= _PARAM_TRIES:
                self._ops.popleft()
                msg = (f"parameter {op.name} not confirmed by the autopilot after "
                       f"{op.tries} tries")
                if op.restore or aborting:
                    # left in the journal: restored at the next connection
                    self._say(now, msg + ": restore it by hand or let dynest retry at the "
                              "next connection", M.MAV_SEVERITY_ERROR)
                    return bool(self._ops)
                self._abort(now, msg)
                return True
            op.tries += 1
            op.sent = now
            self._out.append(M.MAVLink_param_set_message(
                self.ts, self.tc, op.name.encode(), float(op.value), op.param_type))
        return True

    def _set_param(self, name: str, value: float) -> None:
        orig = self._originals.get(name)
        ptype = orig[1] if orig else M.MAV_PARAM_TYPE_REAL32
        if orig is not None:
            # durably noted before the autopilot is changed (a failure raises: no change)
            self.journal.record(self.ts, name, orig[0], ptype)
        self._ops.append(_ParamOp(name, float(value), ptype, restore=False))

    def _restore_params(self) -> None:
        """Queue the originals of everything the journal holds for this autopilot."""
        self._ops.clear()
        for sys_id, name, value, ptype in self.journal.pending():
            if sys_id == self.ts:
                self._ops.append(_ParamOp(name, value, ptype, restore=True))

    def restore_pending(self, now: float) -> list[Any]:
        """At connection: restore what a crashed run left in the journal."""
        if self.active:
            return []
        pend = [p for p in self.journal.pending() if p[0] == self.ts]
        if not pend:
            return []
        self._say(now, "restoring autopilot parameters left by an interrupted test: "
                  + ", ".join(p[1] for p in pend), M.MAV_SEVERITY_WARNING)
        # called as the autopilot (re)connects: it speaks now, whatever came before
        self._last_hb_s = max(self._last_hb_s, now)
        self._last_fc_s = max(self._last_fc_s, now)
        self._restore_params()
        self._to(now, "finishing")
        self._in_control = False
        self._start_s = now
        self._recovering = True
        self._aborting = False
        self._advance(now)
        return self.flush()

    def _put_outcome(self, o: LoopOutcome) -> None:
        """One outcome per loop: a retry's replaces the failed attempt's."""
        for i, old in enumerate(self.outcomes):
            if old.loop == o.loop:
                self.outcomes[i] = o
                return
        self.outcomes.append(o)

    def _deciding(self) -> bool:
        """A background refinement that decides whether its loop failed is running: behind
        a rate loop the open-loop model is the refinement's only (elsewhere a refinement
        that fails keeps the class model), and the loop may still be retried."""
        injection = {p.loop: p.injection for p in self._base_plan}
        for rec in self._refining.values():
            lp = getattr(rec, "loop", "")
            if injection.get(lp) == "rate" and self._retries.get(lp, 0) < self.s.retry_failed:
                return True
        return False

    def _retries_due(self) -> list[tuple[LoopPlan, str]]:
        """The failed loops to fly again (in the sequence's order) and why they failed; a
        loop that could not run for want of the altitude model only once that is there."""
        failed = {o.loop: o.reason for o in self.outcomes if not o.ok}
        have_altitude = any(o.ok and o.loop == "altitude" for o in self.outcomes)
        out = []
        for p in self._base_plan:
            why = failed.get(p.loop)
            if why is None or self._retries.get(p.loop, 0) >= self.s.retry_failed:
                continue
            if why.startswith("cannot run") and not (have_altitude and _NEEDS_ALTITUDE in why):
                continue
            out.append((p, why))
        return out

    def _retry_altitude_now(self, now: float, outcome: LoopOutcome) -> None:
        """Where the service holds the height (PX4: every setpoint carries the collective)
        the later loops cannot run without the altitude model: a failed altitude loop is
        flown again at once, not after them."""
        if (outcome.loop != "altitude" or outcome.ok or self.profile.hold_thrust != "required"
                or self._retries.get("altitude", 0) >= self.s.retry_failed or not self.active):
            return
        self._retries["altitude"] = self._retries.get("altitude", 0) + 1
        self._say(now, f"altitude: flying it again (attempt {self._retries['altitude'] + 1}, "
                  f"the next loops need it): {outcome.reason}"[:200], M.MAV_SEVERITY_NOTICE)
        alt = next(p for p in self._base_plan if p.loop == "altitude")
        k = self._k + 1
        self.plan = self.plan[:k] + (alt,) + self.plan[k:]

    def _next_loop(self, now: float) -> None:
        if self._k + 1 >= len(self.plan) and self.s.retry_failed > 0 and self.active:
            if self._deciding() and now - self._state_s < self.s.refine_timeout_s:
                if self.state != "hold":
                    self._to(now, "hold")
                return  # a background fit still decides whether a loop failed: hold, wait
            due = self._retries_due()
            for p, why in due:
                self._retries[p.loop] = self._retries.get(p.loop, 0) + 1
                self._say(now, f"{p.loop}: flying it again (attempt "
                          f"{self._retries[p.loop] + 1}): {why}"[:200], M.MAV_SEVERITY_NOTICE)
            self.plan = self.plan + tuple(p for p, _ in due)
        self._k += 1
        self._exp = None
        if self._k >= len(self.plan):
            self._say(now, "all loops done: handing control back")
            self._to(now, "finishing")
            self._restore_params()
            self._advance(now)
            return
        plan = self.plan[self._k]
        self._to(now, "settle")
        # hold where the last release left the vehicle: a jump back to the start point
        # would be a position step the autopilot brakes into hard
        self.inj.reset()
        p = self.profile
        # ArduPilot: thrust is the collective only with GUID_OPTIONS bit 3 (altitude test)
        if p.thrust_as_thrust_param and p.thrust_as_thrust_param in self._originals:
            orig = int(self._originals[p.thrust_as_thrust_param][0])
            want = (orig | _THRUST_AS_THRUST_BIT) if plan.injection == "thrust" else (
                orig & ~_THRUST_AS_THRUST_BIT)
            current = (orig | _THRUST_AS_THRUST_BIT) if self.inj.thrust_as_thrust else (
                orig & ~_THRUST_AS_THRUST_BIT)
            if want != current:
                if want == orig:
                    self._ops.append(_ParamOp(p.thrust_as_thrust_param, float(want),
                                              self._originals[p.thrust_as_thrust_param][1],
                                              restore=True))
                else:
                    try:
                        self._set_param(p.thrust_as_thrust_param, float(want))
                    except Exception as exc:  # noqa: BLE001 - the journal cannot be written
                        self._abort(now, f"cannot journal {p.thrust_as_thrust_param}, so it "
                                    f"is not changed: {exc}")
                        return
        self._say(now, f"{plan.loop}: settle ({plan.injection}, h {plan.h:g})")
        self._advance(now)

    def _envelope(self, plan: LoopPlan) -> SafetyEnvelope:
        s = self.s
        gap = 0.05
        if plan.loop in ("altitude", "x", "y"):
            iv = self.trk.interval_s()
            gap = max(0.05, 3.5 * iv) if iv else self.position_stale_s
        lim = {"actuator": 0.15, "thrust": 0.15, "rate": 1.0, "attitude": 0.2}[plan.injection]
        return SafetyEnvelope(max_angle_rad=math.radians(s.max_tilt_deg),
                              max_altitude_excursion_m=s.max_altitude_excursion_m,
                              max_lateral_excursion_m=s.max_lateral_excursion_m,
                              max_duration_s=s.max_loop_s, max_relay_amplitude=max(lim, plan.h),
                              max_sample_gap_s=min(gap, self.position_stale_s))

    def _altitude_hold(self, plan: LoopPlan) -> dict[str, Any]:
        """PX4 takes the collective with every attitude or rate setpoint: the service holds
        the height itself with a gentle PD on the identified altitude model (the paper's
        order identifies altitude first for this; :meth:`AltitudeHold.from_model`). Raises
        ValueError when there is none."""
        if self.profile.hold_thrust != "required" or plan.injection not in ("rate", "attitude"):
            return {}
        alt = next((o for o in self.outcomes if o.loop == "altitude" and o.ok), None)
        model = getattr(alt, "model", None)
        if model is None:
            raise ValueError(f"{self.profile.name} needs the collective with every attitude "
                             f"setpoint, and {_NEEDS_ALTITUDE}")
        return {"altitude_hold": AltitudeHold.from_model(model)}

    def _start_experiment(self, now: float) -> None:
        plan = self.plan[self._k]
        try:
            cfg = experiment_config(plan, envelope=self._envelope(plan),
                                    **self._altitude_hold(plan))
        except Exception as exc:  # noqa: BLE001 - a missing classifier is a loop failure
            self._put_outcome(LoopOutcome(plan.loop, plan.injection, False,
                                          reason=f"cannot run: {exc}"))
            self._say(now, f"{plan.loop}: cannot run: {exc}"[:200], M.MAV_SEVERITY_WARNING)
            self._to(now, "hold")
            return
        self._exp = MrftExperiment(cfg)
        self._to(now, "experiment")
        self._say(now, f"{plan.loop}: excite")

    def _released(self, now: float, rel: Release) -> None:
        plan = self.plan[self._k]
        exp = self._exp
        assert exp is not None
        fc_ms = self._fc_ms()
        if rel.clear_override:
            self._out.extend(self.inj.clear_override(fc_ms))
        self._hold = rel.hold or self._hold
        self.inj.reset()
        self._inject(now, self._hold)
        try:
            rec = exp.record()
        except Exception:  # noqa: BLE001 - nothing recorded (aborted while settling)
            rec = None
        self.records[plan.loop] = rec
        self._to(now, "hold")
        if rel.reason:
            failed = LoopOutcome(plan.loop, plan.injection, False,
                                 reason=f"aborted: {rel.reason}",
                                 cycles=rec.cycles if rec else 0)
            self._put_outcome(failed)
            if not rel.safety:
                self._retry_altitude_now(now, failed)
            self._say(now, f"{plan.loop}: released, aborted: {rel.reason}"[:200],
                      M.MAV_SEVERITY_WARNING)
            if rel.safety:
                # the vehicle left its safe state, or the data cannot be trusted: the whole
                # test ends (the other loops' results are kept)
                self._abort(now, f"{plan.loop}: {rel.reason}", already_released=True)
            return
        self._say(now, f"{plan.loop}: released after {rec.cycles} cycles, identifying")
        self._job_ids += 1
        self._waiting_job = self._job_ids
        self._jobs.append(Job(self._job_ids, plan.loop, partial(self.identify, plan, rec)))

    def _abort(self, now: float, reason: str, *, command_mode: bool = True,
               already_released: bool = False) -> None:
        if not self.active:
            return
        self.abort_s = now
        self.reason = reason
        exp = self._exp
        if exp is not None and not already_released and exp.active:
            rel = exp.abort(reason)
            if rel.clear_override:
                self._out.extend(self.inj.clear_override(self._fc_ms()))
            self._hold = rel.hold or self._hold
            try:
                self.records[self.plan[self._k].loop] = exp.record()
            except Exception:  # noqa: BLE001
                pass
        self._exp = None
        self._waiting_job = None
        self._say(now, f"ABORT: {reason}"[:200], M.MAV_SEVERITY_WARNING)
        if command_mode and self._in_control:
            self.inj.reset()
            self._inject(now, self._hold)
        else:
            self._in_control = False
        self._aborting = True
        self._to(now, "finishing")
        self._restore_params()
        self._advance(now)

    def _finish(self, now: float) -> None:
        p = self.profile
        if self._in_control and p.hold_mode is not None and not self._handback_mode_sent:
            self._handback_mode_sent = True
            self._out.append(self.inj.set_mode(p.hold_mode))
            self._say(now, f"handing back: {p.mode_name(p.hold_mode)}")
        elif self._in_control:
            self._say(now, f"handing back: {p.mode_name(p.control_mode)} holding position")
        self._in_control = False
        recovering, self._recovering = self._recovering, False
        aborted, self._aborting = self._aborting, False
        if recovering:
            self._to(now, "idle")
            return
        self._aborted_at_finish = aborted
        if self._refining:
            self._to(now, "refining")
            self._say(now, f"vehicle handed back; refining {len(self._refining)} loop(s)")
            return
        self._conclude(now)

    def _conclude(self, now: float) -> None:
        """Write the results (refined where the refinement came back) and end."""
        aborted = self._aborted_at_finish
        self._refining.clear()  # results of refinements still running are ignored
        for i, o in enumerate(self.outcomes):
            if o.ok and o.model is None:  # a rate loop whose open-loop fit never came back
                self.outcomes[i] = dataclasses.replace(
                    o, ok=False, reason="closed rate loop classified, the open-loop model "
                    "not fitted in time")
        if self.write_results is not None and any(o.ok for o in self.outcomes):
            try:
                self.result_file = self.write_results(self.outcomes, self.status())
            except Exception as exc:  # noqa: BLE001 - reported, the vehicle is safe
                self._say(now, f"results not written: {exc}", M.MAV_SEVERITY_ERROR)
        ok = sum(o.ok for o in self.outcomes)
        self._to(now, "aborted" if aborted else "done")
        self._say(now, f"identification {'aborted' if aborted else 'done'}: {ok} of "
                  f"{len(self._base_plan)} loops identified"
                  + (f", parameters in {self.result_file}" if self.result_file else ""),
                  M.MAV_SEVERITY_WARNING if aborted else M.MAV_SEVERITY_NOTICE)

    # ------------------------------------------------------------------ output
    def _fc_ms(self) -> int:
        t = self.fc_time_us()
        return int(t // 1000) & 0xFFFFFFFF if t is not None else 0

    def _inject(self, now: float, sp: Any, urgent: bool = False) -> None:
        if sp is None:
            return
        try:
            msgs = self.inj.setpoint(sp, now, self._fc_ms(), urgent=urgent)
        except InjectionError as exc:
            self._abort(now, f"setpoint refused by the profile: {exc}")
            return
        self._out.extend(msgs)

    def _track_excursions(self, exp: MrftExperiment) -> None:
        m = exp.excursions
        self.max_tilt_rad = max(self.max_tilt_rad, m["tilt_rad"])
        self.max_altitude_excursion_m = max(self.max_altitude_excursion_m, m["altitude_m"])

    def _say(self, now: float, text: str, severity: int = M.MAV_SEVERITY_INFO) -> None:
        full = f"dynest: {text}"
        self.events.append((now, full))
        log.log(logging.WARNING if severity <= M.MAV_SEVERITY_WARNING else logging.INFO, "%s",
                full)
        # STATUSTEXT carries 50 characters; longer texts go as chunks (MAVLink 2 id/seq)
        chunks = [full[i:i + 50] for i in range(0, len(full), 50)] or [""]
        msg_id = (len(self.events) % 65535) + 1 if len(chunks) > 1 else 0
        for seq, c in enumerate(chunks):
            self._out.append(M.MAVLink_statustext_message(severity, c.encode(), msg_id, seq))

    def flush(self) -> list[Any]:
        out, self._out = self._out, []
        return out

    def status(self) -> dict[str, Any]:
        return {
            "state": self.state,
            "where": self._where(),
            "reason": self.reason,
            "source": self.source,
            "loops": [p.loop for p in self._base_plan],
            "injections": {p.loop: p.injection for p in self._base_plan},
            "retries": dict(self._retries),
            "outcomes": [o.summary() for o in self.outcomes],
            "result_file": self.result_file,
            "max_tilt_deg": round(math.degrees(self.max_tilt_rad), 2),
            "max_altitude_excursion_m": round(self.max_altitude_excursion_m, 3),
            "pending_restores": [p[1] for p in self.journal.pending() if p[0] == self.ts],
        }
