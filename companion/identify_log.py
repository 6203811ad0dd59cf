"""Offline identification of the service's relay segments in a recorded flight (issue 12,
item 4: ``dynest identify LOG``): pure logic, no I/O.

A tlog that ``dynest run`` recorded holds what the in-flight session
(:mod:`dynest.companion.identify_session`) said at every transition (its own STATUSTEXT,
``dynest: roll: settle (actuator, h 0.1)``, ``dynest: roll: excite``, ``... released``,
``ABORT``), interleaved in file order with the packets it received. The session creates the
loop's :class:`~dynest.identification.experiment.MrftExperiment` where it says ``excite``
(in a poll, so no sample is consumed there) and feeds it every decoded sample from then on
until it releases. The experiment is a pure function of that sample stream, so
:class:`ServiceSegments` re-creates it at the marker with the same configuration (the plan
loop, injection and ``h`` the ``settle`` marker names; the session's envelope, from the
same settings and the position interval over the last 400 fixes, :func:`loop_envelope`;
PX4's altitude hold from the altitude model the session had then), feeds it the same
decoded samples, and identifies the record with the product's own classifier and refinement
(:func:`~dynest.identification.plan.identify_record`). Same samples, same code: the same
models as the service wrote in flight (tested bit for bit).

The caller (``tools/replay/identify.py``) decodes the log through the service's own edge
(:class:`~dynest.companion.core.ServiceCore`) and hands every sample the session would have
seen to :meth:`ServiceSegments.on_sample`, every text the service sent to
:meth:`ServiceSegments.on_text` (:class:`TextAssembler` joins the chunks of long texts), in
file order, with the record stamps (seconds) as ``t_s``.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections import deque
from dataclasses import dataclass, field
from typing import Any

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
    MrftExperiment,
    Release,
    SafetyEnvelope,
)
from dynest.identification.plan import (
    SEQUENCE,
    LoopOutcome,
    LoopPlan,
    experiment_config,
    identify_record,
)

__all__ = ["TextAssembler", "Marker", "parse_marker", "loop_envelope", "LogSegment",
           "ServiceSegments", "SERVICE_PREFIX", "cycle_j", "SampleSeries", "data_segments"]

SERVICE_PREFIX = "dynest: "
_STATUSTEXT_CHUNK = 50
_POS_HISTORY = 400  # the session's position history (identify_session._Tracker.pos_hist)
_LOOPS = "|".join(SEQUENCE)
_MARKERS = (
    ("settle", re.compile(rf"^dynest: (?P<loop>{_LOOPS}): settle \((?P<injection>\w+), "
                          r"h (?P<h>[-+0-9.eE]+)\)")),
    ("excite", re.compile(rf"^dynest: (?P<loop>{_LOOPS}): excite$")),
    ("released", re.compile(rf"^dynest: (?P<loop>{_LOOPS}): released(?P<rest>.*)$")),
    ("refined", re.compile(rf"^dynest: (?P<loop>{_LOOPS}): refined \(")),
    ("abort", re.compile(r"^dynest: ABORT: (?P<rest>.*)$")),
    ("started", re.compile(r"^dynest: identification started")),
)


class TextAssembler:
    """STATUSTEXT chunks -> whole texts: ``id`` 0 is a text of its own; chunks of one ``id``
    (MAVLink 2's id / chunk_seq) are joined until a chunk shorter than 50 characters, a new
    id, or :meth:`flush`."""

    def __init__(self) -> None:
        self._id = 0
        self._t = 0.0
        self._parts: list[str] = []

    def feed(self, t_s: float, text: str, msg_id: int = 0) -> list[tuple[float, str]]:
        out: list[tuple[float, str]] = []
        text = text.rstrip("\x00")
        if msg_id != self._id and self._parts:
            out.extend(self.flush())
        if msg_id == 0:
            out.append((t_s, text))
            return out
        if not self._parts:
            self._id, self._t = msg_id, t_s
        self._parts.append(text)
        if len(text) < _STATUSTEXT_CHUNK:
            out.extend(self.flush())
        return out

    def flush(self) -> list[tuple[float, str]]:
        if not self._parts:
            return []
        out = [(self._t, "".join(self._parts))]
        self._parts, self._id = [], 0
        return out


@dataclass(frozen=True, slots=True)
class Marker:
    """One transition the service announced: ``kind`` settle | excite | released | refined |
    abort | started; ``loop`` ('' for abort / started)."""

    t_s: float
    kind: str
    loop: str = ""
    injection: str = ""
    h: float = math.nan
    text: str = ""


def parse_marker(t_s: float, text: str) -> Marker | None:
    """The marker a service text is, or None (other texts, other senders' words)."""
    if not text.startswith(SERVICE_PREFIX):
        return None
    for kind, rx in _MARKERS:
        m = rx.match(text)
        if m is None:
            continue
        g = m.groupdict()
        h = math.nan
        if "h" in g:
            try:
                h = float(g["h"])
            except ValueError:
                return None
        return Marker(t_s, kind, g.get("loop", "") or "", g.get("injection", "") or "", h,
                      text)
    return None


def loop_envelope(settings: IdentificationSettings, plan: LoopPlan,
                  position_interval_s: float | None, position_stale_s: float) -> SafetyEnvelope:
    """The envelope the session gives a loop's experiment (``IdentificationSession._envelope``;
    a test holds the two equal): the settings' limits; the sample-gap limit 0.05 s, for the
    position-driven loops (altitude, x, y) 3.5 position intervals (at least 0.05 s), never
    above the position source's stale timeout."""
    gap = 0.05
    if plan.loop in ("altitude", "x", "y"):
        iv = position_interval_s
        gap = max(0.05, 3.5 * iv) if iv else position_stale_s
    lim = {"actuator": 0.15, "thrust": 0.15, "rate": 1.0, "attitude": 0.2}[plan.injection]
    s = settings
    return SafetyEnvelope(max_angle_rad=math.radians(s.max_tilt_deg),
                          max_altitude_excursion_m=s.max_altitude_excursion_m,
                          max_lateral_excursion_m=s.max_lateral_excursion_m,
                          max_duration_s=s.max_loop_s, max_relay_amplitude=max(lim, plan.h),
                          max_sample_gap_s=min(gap, position_stale_s))


@dataclass
class LogSegment:
    """One relay segment of a log and what came of it. Times: ``t_start_s`` / ``t_end_s``
    the log's record stamps (s; a tlog's are Unix time) of the excitation's start marker and
    its release; ``fc_start_us`` / ``fc_end_us`` the autopilot clock of the first and last
    relay sample. ``found_by``: ``service markers`` or ``relay detection``. ``flight``: what
    the log says the service concluded (``released after N cycles`` / the abort reason)."""

    loop: str
    injection: str
    h: float
    t_start_s: float
    found_by: str
    t_end_s: float = math.nan
    fc_start_us: int | None = None
    fc_end_us: int | None = None
    outcome: LoopOutcome | None = None
    flight: str = ""
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return bool(self.outcome is not None and self.outcome.ok
                    and self.outcome.model is not None)

    @property
    def reason(self) -> str:
        """Why the loop was not identified ('' when it was)."""
        if self.ok:
            return ""
        if self.outcome is not None:
            return self.outcome.reason or "not identified"
        return "; ".join(self.notes) or "not identified"

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "loop": self.loop, "injection": self.injection, "h": self.h,
            "found_by": self.found_by, "t_start_s": self.t_start_s,
            "t_end_s": None if math.isnan(self.t_end_s) else self.t_end_s,
            "fc_start_s": None if self.fc_start_us is None else self.fc_start_us * 1e-6,
            "fc_end_s": None if self.fc_end_us is None else self.fc_end_us * 1e-6,
            "ok": self.ok, "flight": self.flight, "notes": list(self.notes)}
        if self.outcome is not None:
            out["outcome"] = self.outcome.summary()
            j = cycle_j(self.outcome)
            out["J"] = j if j is None or math.isfinite(j) else "inf"  # JSON has no inf
        if not self.ok:
            out["reason"] = self.reason
        return out


_SAMPLES = (AttitudeSample, PositionSample, CommandSample, ImuSample, TargetSample)


class ServiceSegments:
    """Re-runs the service's loop experiments of a log on its samples (module docstring).

    ``profile`` may be set after construction (the caller learns it from the autopilot's
    heartbeat); it is needed only where PX4's altitude hold comes in."""

    def __init__(self, settings: IdentificationSettings, *, position_stale_s: float,
                 profile: AutopilotProfile | None = None, refine: bool | None = None) -> None:
        self.s = settings
        self.position_stale_s = float(position_stale_s)
        self.profile = profile
        self.refine = settings.refine if refine is None else bool(refine)
        self.segments: list[LogSegment] = []
        self.markers: list[Marker] = []
        self._pos_t: deque[int] = deque(maxlen=_POS_HISTORY)
        self._plan: dict[str, LoopPlan] = {}  # loop -> plan of its last settle marker
        self._exp: MrftExperiment | None = None
        self._seg: LogSegment | None = None
        self._plan_now: LoopPlan | None = None
        self._refined_in_flight: set[str] = set()
        self._outcomes: dict[str, LoopOutcome] = {}  # loop -> the last offline outcome

    # ------------------------------------------------------------------ inputs
    def on_text(self, t_s: float, text: str) -> None:
        """A whole text the service sent."""
        mk = parse_marker(t_s, text)
        if mk is None:
            return
        self.markers.append(mk)
        if mk.kind == "started":
            self._refined_in_flight.clear()
        elif mk.kind == "settle":
            try:
                self._plan[mk.loop] = LoopPlan(mk.loop, mk.injection, mk.h)
            except ValueError as exc:  # ConfigError: a text this build cannot take
                self._plan.pop(mk.loop, None)
                self.segments.append(LogSegment(mk.loop, mk.injection, mk.h, t_s,
                                                "service markers",
                                                notes=[f"settle marker not usable: {exc}"]))
        elif mk.kind == "excite":
            self._start(mk)
        elif mk.kind == "released":
            self._flight_ended(mk, mk.text[len(SERVICE_PREFIX):])
        elif mk.kind == "abort":
            self._flight_ended(mk, "ABORT: " + mk.text[len(SERVICE_PREFIX) + 7:])
        elif mk.kind == "refined":
            self._refined_in_flight.add(mk.loop)

    def on_sample(self, t_s: float, s: Any) -> None:
        """A decoded sample, as the service's session would have received it."""
        if isinstance(s, PositionSample):
            self._pos_t.append(int(s.t_us))
        exp = self._exp
        if exp is None or not isinstance(s, _SAMPLES):
            return
        sp = exp.step(s)
        seg = self._seg
        assert seg is not None
        if seg.fc_start_us is None and exp.relay_sign != 0:  # the first relay tick
            seg.fc_start_us = int(s.t_us)
        if isinstance(sp, Release):
            self._released(t_s, sp.reason)

    def finish(self) -> list[LogSegment]:
        """End of the log: an experiment still running is reported as cut off."""
        if self._exp is not None and self._seg is not None:
            self._seg.notes.append("the log ends during this loop's excitation")
            self._exp.abort("the log ends during the excitation")
            self._conclude(math.nan, "the log ends during the excitation")
        return self.segments

    # ------------------------------------------------------------------ the machine
    def _start(self, mk: Marker) -> None:
        if self._exp is not None:  # a marker without its release: close the old one
            self._seg.notes.append("a new loop started before this one's release")
            self._exp.abort("superseded")
            self._conclude(mk.t_s, "superseded by the next loop's start")
        plan = self._plan.get(mk.loop)
        seg = LogSegment(mk.loop, plan.injection if plan else "", plan.h if plan else math.nan,
                         mk.t_s, "service markers")
        self.segments.append(seg)
        if plan is None:
            seg.notes.append(f"no settle marker naming {mk.loop}'s injection and relay "
                             "amplitude before its excitation")
            return
        try:
            h = len(self._pos_t)
            iv = ((self._pos_t[-1] - self._pos_t[0]) * 1e-6 / (h - 1)) if h >= 5 else None
            cfg = experiment_config(
                plan, envelope=loop_envelope(self.s, plan, iv, self.position_stale_s),
                **self._altitude_hold(plan))
        except Exception as exc:  # noqa: BLE001 - ConfigError / a missing classifier
            seg.outcome = LoopOutcome(plan.loop, plan.injection, False,
                                      reason=f"cannot run: {exc}")
            return
        self._seg, self._exp, self._plan_now = seg, MrftExperiment(cfg), plan

    def _altitude_hold(self, plan: LoopPlan) -> dict[str, Any]:
        """PX4's altitude hold (``IdentificationSession._altitude_hold``): from the altitude
        model the session had when this loop started (the refined one where the log says
        its refinement had come back, else the class model)."""
        p = self.profile
        if p is None or p.hold_thrust != "required" or plan.injection not in ("rate",
                                                                             "attitude"):
            return {}
        alt = self._outcomes.get("altitude")
        if alt is None or not alt.ok:
            raise ValueError(f"{p.name} needs the collective with every attitude setpoint, "
                             "and the altitude loop (whose model holds the height) was not "
                             "identified in this log")
        model = alt.model if "altitude" in self._refined_in_flight else (
            alt.class_model or alt.model)
        return {"altitude_hold": AltitudeHold.from_model(model)}

    def _flight_ended(self, mk: Marker, what: str) -> None:
        """The service says this loop ended (released / aborted)."""
        seg = self._seg if self._seg is not None else next(
            (s for s in reversed(self.segments) if s.loop == mk.loop and not s.flight), None)
        if seg is None or (mk.kind == "released" and seg.loop != mk.loop):
            return
        if seg.flight:
            return
        seg.flight = what
        if self._exp is None or self._seg is not seg:
            return
        # the flight ended where the replayed experiment did not: an abort the session
        # decided from its own checks (link, mode, operator), or samples that differ
        if mk.kind == "abort":
            self._exp.abort(what)
            self._conclude(mk.t_s, f"aborted in flight: {what[7:]}")
        else:
            seg.notes.append("the flight released this loop where the replayed experiment "
                             "did not (the log's samples differ from what the service saw)")
            self._exp.abort("released in flight")
            self._conclude(mk.t_s, "released in flight before the replayed experiment ended")

    def _released(self, t_s: float, reason: str) -> None:
        self._conclude(t_s, reason, aborted=bool(reason))

    def _conclude(self, t_s: float, reason: str, aborted: bool = True) -> None:
        exp, seg, plan = self._exp, self._seg, self._plan_now
        self._exp = self._seg = self._plan_now = None
        assert exp is not None and seg is not None and plan is not None
        seg.t_end_s = t_s
        try:
            rec = exp.record()
        except Exception:  # noqa: BLE001 - nothing recorded (ended while settling)
            rec = None
        if rec is not None and rec.y.size:
            seg.fc_end_us = int(rec.t_start_us + (rec.y.size - 1) * rec.dt_s * 1e6)
            if seg.fc_start_us is None:
                seg.fc_start_us = int(rec.t_start_us)
        if aborted or rec is None:
            seg.outcome = LoopOutcome(plan.loop, plan.injection, False,
                                      reason=reason if reason.startswith(("aborted", "released"))
                                      else f"aborted: {reason}",
                                      cycles=rec.cycles if rec is not None else 0)
            return
        try:
            out = identify_record(plan, rec, refine=self.refine)
        except Exception as exc:  # noqa: BLE001 - a log must never crash the tool
            out = LoopOutcome(plan.loop, plan.injection, False, cycles=rec.cycles,
                              reason=f"identification failed: {exc!r}")
        if out.ok and out.model is None:  # a rate loop without its open-loop model
            out = dataclasses.replace(out, ok=False, reason=out.reason or (
                "closed rate loop classified, the open-loop model not fitted (refinement "
                "off)"))
        seg.outcome = out
        self._outcomes[plan.loop] = out


def cycle_j(outcome: LoopOutcome | None) -> float | None:
    """The median joint cost J (paper Sec. III: the cost of controlling one class's process
    with the other's optimal controller, >= 1; inf: the other's controller does not
    stabilise it) between successive steady cycles' classes, from the loop's classifier;
    None where the loop has no classes (the lateral fit route)."""
    pv = getattr(getattr(outcome, "identified", None), "provenance", None)
    classes = getattr(pv, "cycle_classes", None)
    if outcome is None or not classes:
        return None
    try:
        from dynest.identification.plan import classifier_for

        kind = LoopPlan(outcome.loop, outcome.injection, 1.0).classifier_kind
        jk = classifier_for(kind).j_keys
    except Exception:  # noqa: BLE001 - no classifier shipped: no J
        return None
    if len(classes) < 2:
        return 1.0
    import numpy as np

    return float(np.median([jk[a, b] for a, b in zip(classes[:-1], classes[1:], strict=True)]))


class SampleSeries:
    """The decoded streams the data route needs, kept as they come, flat (``now``: the log's
    stamp of each): attitude ``(now, t_us, roll, pitch)``, height up ``(now, t_us, h)``,
    motor-output commands ``(now, t_us, thrust, roll, pitch)``, gyro ``(now, t_us, p, q,
    r)``."""

    def __init__(self) -> None:
        from array import array

        self.att, self.pos, self.cmd, self.gyro = (array("d"), array("d"), array("d"),
                                                   array("d"))

    def on_sample(self, now: float, s: Any, t_offset_us: int = 0) -> None:
        """``t_offset_us`` is added to the sample's stamp (a reboot's clock restart moved
        past the old boot's stamps)."""
        t = s.t_us + t_offset_us
        if isinstance(s, CommandSample):
            self.cmd.extend((now, t, s.thrust, s.roll, s.pitch))
        elif isinstance(s, ImuSample):
            g = s.gyro_frd_rad_s
            self.gyro.extend((now, t, g[0], g[1], g[2]))
        elif isinstance(s, AttitudeSample):
            q = s.q_ned_from_body
            n = math.sqrt(sum(c * c for c in q))
            if 0.5 < n < 1.5:
                r, p, _ = euler_from_quat(tuple(c / n for c in q))
                self.att.extend((now, t, r, p))
        elif isinstance(s, PositionSample):
            self.pos.extend((now, t, -float(s.pos_ned_m[2])))


def _stream(flat: Any, width: int) -> Any:
    """Rows sorted by FC stamp (stable), duplicates of a stamp dropped, non-finite dropped."""
    import numpy as np

    a = np.frombuffer(flat, dtype=float).reshape(-1, width) if len(flat) else np.zeros(
        (0, width))
    a = a[np.all(np.isfinite(a), axis=1)]
    a = a[np.argsort(a[:, 1], kind="stable")]
    keep = np.concatenate([[True], np.diff(a[:, 1]) > 0]) if len(a) else np.zeros(0, bool)
    return a[keep]


def data_segments(series: SampleSeries, *, refine: bool = True,
                  loops: tuple[str, ...] | None = None, config: Any = None) -> list[LogSegment]:
    """Relay-like segments of the roll, pitch and altitude inputs in the motor outputs
    (:mod:`dynest.identification.relay_segments`), identified with the loop's classifier and
    refinement. A loop whose streams are missing, or a run refused, is a segment with the
    reason (no run at all: nothing for that loop)."""
    import numpy as np

    from dynest.identification.plan import classifier_for
    from dynest.identification.relay_segments import (
        DATA_LOOPS,
        DetectConfig,
        align_switches,
        check_output,
        find_relay_runs,
        on_grid,
        record_from_run,
    )

    cfg = config or DetectConfig()
    cmd, att, pos, gyro = (_stream(series.cmd, 5), _stream(series.att, 4),
                           _stream(series.pos, 3), _stream(series.gyro, 5))
    out: list[LogSegment] = []
    if len(cmd) < 10:
        return out
    col = {"altitude": 2, "roll": 3, "pitch": 4}
    for loop in DATA_LOOPS:
        if loops is not None and loop not in loops:
            continue
        plan0 = LoopPlan(loop, "actuator", 0.1)
        try:
            clf = classifier_for(plan0.classifier_kind)
        except Exception as exc:  # noqa: BLE001 - a classifier not shipped
            out.append(LogSegment(loop, "actuator", math.nan, float(cmd[0, 0]),
                                  "relay detection", notes=[f"no classifier: {exc}"]))
            continue
        dt = 1.0 / clf.sample_rate_hz
        ticks = np.arange(cmd[0, 1], cmd[-1, 1], dt * 1e6)
        u = on_grid(cmd[:, 1], cmd[:, col[loop]], ticks)
        runs = find_relay_runs(u, dt, cfg)
        ysrc = pos if loop == "altitude" else att
        ycol = 2 if loop == "altitude" else (2 if loop == "roll" else 3)
        for run in runs:
            tk = ticks[run.i0:run.i1]
            t_s = float(np.interp(tk[0], cmd[:, 1], cmd[:, 0]))
            t_e = float(np.interp(tk[-1], cmd[:, 1], cmd[:, 0]))
            seg = LogSegment(loop, "actuator", run.h, t_s, "relay detection", t_end_s=t_e,
                             fc_start_us=int(tk[0]), fc_end_us=int(tk[-1]))
            out.append(seg)
            seg.flight = f"{run.cycles} relay cycles, h {run.h:.3g}, trim {run.trim:.3g}"
            if len(ysrc) < 10:
                what = "position" if loop == "altitude" else "attitude"
                seg.outcome = LoopOutcome(loop, "actuator", False, cycles=run.cycles,
                                          reason=f"no {what} stream: the output of the "
                                          "relay cannot be seen")
                continue
            y = on_grid(ysrc[:, 1], ysrc[:, ycol], tk, ahead=True)
            ua = u[run.i0:run.i1]
            sign = align_switches(np.where(ua >= run.trim, 1, -1), tk, ysrc[:, 1])
            yd, beta, why = check_output(y, sign, run, dt, cfg)
            if yd is None:
                seg.outcome = LoopOutcome(loop, "actuator", False, reason=why,
                                          cycles=run.cycles)
                continue
            if abs(beta - clf.beta) > cfg.beta_tolerance:
                seg.outcome = LoopOutcome(
                    loop, "actuator", False, cycles=run.cycles,
                    reason=f"the relay's beta is {beta:.2f} (from its switching points); the "
                    f"{plan0.classifier_kind} classifier is trained at {clf.beta:g}: a relay "
                    "this build cannot classify")
                continue
            seg.notes.append(f"beta estimated {beta:.2f} (classifier {clf.beta:g})")
            # the grid: the output minus its drift (in flight the drift hold moves the
            # relay's reference, and the record is the output minus it); the raw series:
            # minus one reference, as the experiment keeps it (the refinement models drift)
            ref = float(np.mean(y))
            t0, t1 = tk[0], tk[-1]

            def within(a: Any, lo: float = t0, hi: float = t1) -> Any:
                return a[(a[:, 1] >= lo) & (a[:, 1] <= hi)] if len(a) else a

            yr = within(ysrc)
            series_d = {
                "output": np.column_stack([yr[:, 1], yr[:, ycol] - ref])
                if len(yr) else np.zeros((0, 2)),
                "command": within(cmd)[:, 1:5] if len(cmd) else np.zeros((0, 4)),
                "gyro": within(gyro)[:, 1:5] if len(gyro) else np.zeros((0, 4))}
            rec = record_from_run(loop, run, tk, yd, ua, clf.relay, dt, beta=clf.beta,
                                  sign=sign, series=series_d,
                                  peak_band_fraction=clf.peak_band_fraction)
            try:
                plan = LoopPlan(loop, "actuator", run.h)
            except ValueError as exc:
                seg.outcome = LoopOutcome(loop, "actuator", False, reason=str(exc))
                continue
            try:
                seg.outcome = identify_record(plan, rec, refine=refine)
            except Exception as exc:  # noqa: BLE001 - a log must never crash the tool
                seg.outcome = LoopOutcome(loop, "actuator", False, cycles=run.cycles,
                                          reason=f"identification failed: {exc!r}")
    out.sort(key=lambda s: s.t_start_s)
    return out
