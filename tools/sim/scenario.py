"""Scenario scripts: faults and events on the simulated clock, applied by the endpoint.

A scenario is an ordered list of events, each at ``at_s`` seconds of simulated time since
the start, with a ``kind`` and its parameters. YAML (``dynest sim --scenario FILE``)::

    name: mocap_loss
    description: motion capture lost for 5 s, then back
    events:
      - {at_s: 2.0, kind: mocap_dropout, duration_s: 5.0}

and the same from Python (tests)::

    sc = Scenario.from_mapping({"events": [{"at_s": 1.0, "kind": "reboot"}]})
    sc = Scenario([ScenarioEvent(1.0, "gust", {"velocity_ned_m_s": [3, 0, 0],
                                              "duration_s": 2.0})])
    ep = SimEndpoint(cfg, scenario=sc, paced=False)

Event kinds and parameters (``*`` = required; durations end the fault, ``null`` = never):

==================  =====================================================================
heartbeat_loss      duration_s*, scope: ``all`` (default: the link is cut, nothing in or
                    out, like a cable pulled), ``output`` (the autopilot goes silent but
                    still hears), ``heartbeat`` (only its HEARTBEAT stops)
mode_change         mode* (the personality's name, e.g. LOITER, GUIDED, POSCTL, OFFBOARD,
                    or its custom_mode number); recorded ``by: scenario``
arm / disarm        force (default: disarm true = even in the air, arm false)
stream_rate         message* (name, e.g. HIGHRES_IMU), rate_hz* (0 = off); as
                    SET_MESSAGE_INTERVAL (ArduPilot's rate cap applies)
imu_rate            rate_hz* (e.g. 200, 400, 1000): the IMU sample rate and the FC loop
mocap_dropout       duration_s*: no motion-capture samples (ATT_POS_MOCAP and the FC's
                    mocap fusion stop)
reboot              down_s (1.0: silent while booting), stay_flying (false: comes back
                    disarmed and the vehicle falls, as a real FC; true: armed in LOITER at
                    once, which no autopilot does, for in-air recovery tests). Boot time,
                    sequence numbers and the default streams restart; parameters persist.
link_fault          duration_s*, direction (out / in / both, default both), duplicate,
                    reorder, garbage (probabilities per datagram), delay_s
gust                velocity_ned_m_s* ([n, e, d] m/s added to the wind), duration_s*
motor_loss          motor* (1..4), thrust_fraction* (0..1), duration_s (null = for good)
param_set           name*, value*: as a PARAM_SET from a ground station
==================  =====================================================================

Every applied event (and the end of a duration) is recorded as a ``scenario`` vehicle event.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dynest.companion.config import load_yaml
from dynest.companion.errors import ConfigError

__all__ = ["Scenario", "ScenarioEvent", "ScenarioRunner", "load_scenario", "EVENT_SPECS",
           "shipped_scenarios", "SCENARIO_DIR"]

SCENARIO_DIR = Path(__file__).parent / "scenarios"

_REQ = object()
# kind -> {param: default (``_REQ`` = required)}
EVENT_SPECS: dict[str, dict[str, Any]] = {
    "heartbeat_loss": {"duration_s": _REQ, "scope": "all"},
    "mode_change": {"mode": _REQ},
    "arm": {"force": False},
    "disarm": {"force": True},
    "stream_rate": {"message": _REQ, "rate_hz": _REQ},
    "imu_rate": {"rate_hz": _REQ},
    "mocap_dropout": {"duration_s": _REQ},
    "reboot": {"down_s": 1.0, "stay_flying": False},
    "link_fault": {"duration_s": _REQ, "direction": "both", "duplicate": 0.0, "reorder": 0.0,
                   "delay_s": 0.0, "garbage": 0.0},
    "gust": {"velocity_ned_m_s": _REQ, "duration_s": _REQ},
    "motor_loss": {"motor": _REQ, "thrust_fraction": _REQ, "duration_s": None},
    "param_set": {"name": _REQ, "value": _REQ},
}


def _num(where: str, v: Any, *, lo: float | None = None, hi: float | None = None,
         allow_none: bool = False) -> float | None:
    if v is None and allow_none:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"{where}: expected a finite number, got {v!r}")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise ConfigError(f"{where}: {v!r} outside [{lo}, {hi}]")
    return float(v)


def _check(where: str, kind: str, p: dict[str, Any]) -> None:
    """Validate the parameters of one event (ConfigError naming ``where.key``)."""
    for key in ("duration_s", "down_s", "delay_s"):
        if key in p:
            _num(f"{where}.{key}", p[key], lo=0.0, allow_none=key == "duration_s"
                 and kind == "motor_loss")
    for key in ("duplicate", "reorder", "garbage", "thrust_fraction"):
        if key in p:
            _num(f"{where}.{key}", p[key], lo=0.0, hi=1.0)
    if kind == "heartbeat_loss" and p["scope"] not in ("all", "output", "heartbeat"):
        raise ConfigError(f"{where}.scope: 'all', 'output' or 'heartbeat', got {p['scope']!r}")
    if kind == "link_fault" and p["direction"] not in ("out", "in", "both"):
        raise ConfigError(f"{where}.direction: 'out', 'in' or 'both', got {p['direction']!r}")
    if kind in ("stream_rate", "imu_rate"):
        _num(f"{where}.rate_hz", p["rate_hz"], lo=0.0 if kind == "stream_rate" else 10.0,
             hi=10_000.0)
    if kind == "stream_rate":
        from dynest.tools.sim.link.codec import mavlink2

        if not hasattr(mavlink2, f"MAVLINK_MSG_ID_{str(p['message']).upper()}"):
            raise ConfigError(f"{where}.message: unknown message {p['message']!r}")
    if kind == "gust":
        v = p["velocity_ned_m_s"]
        if not (isinstance(v, Sequence) and len(v) == 3):
            raise ConfigError(f"{where}.velocity_ned_m_s: expected [n, e, d], got {v!r}")
        for i, c in enumerate(v):
            _num(f"{where}.velocity_ned_m_s[{i}]", c, lo=-50.0, hi=50.0)
    if kind == "motor_loss":
        m = p["motor"]
        if isinstance(m, bool) or m not in (1, 2, 3, 4):
            raise ConfigError(f"{where}.motor: expected 1..4, got {m!r}")
    if kind == "mode_change" and not isinstance(p["mode"], (str, int)):
        raise ConfigError(f"{where}.mode: expected a mode name or number, got {p['mode']!r}")
    if kind == "param_set":
        if not isinstance(p["name"], str):
            raise ConfigError(f"{where}.name: expected a parameter name, got {p['name']!r}")
        _num(f"{where}.value", p["value"])
    for key in ("force", "stay_flying"):
        if key in p and not isinstance(p[key], bool):
            raise ConfigError(f"{where}.{key}: expected true or false, got {p[key]!r}")


@dataclass(frozen=True)
class ScenarioEvent:
    """One event: ``at_s`` simulated seconds after the start, a ``kind``, its parameters
    (defaults filled in, validated)."""

    at_s: float
    kind: str
    params: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        where = f"event {self.kind!r}"
        _num(f"{where}.at_s", self.at_s, lo=0.0)
        spec = EVENT_SPECS.get(self.kind)
        if spec is None:
            raise ConfigError(f"{where}: unknown kind; kinds are {sorted(EVENT_SPECS)}")
        given = dict(self.params)
        unknown = sorted(set(given) - set(spec))
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {unknown}; valid keys are "
                              f"{sorted(['at_s', 'kind', *spec])}")
        full = {}
        for k, default in spec.items():
            if k in given:
                full[k] = given[k]
            elif default is _REQ:
                raise ConfigError(f"{where}.{k}: required")
            else:
                full[k] = default
        _check(where, self.kind, full)
        object.__setattr__(self, "params", full)

    def as_mapping(self) -> dict[str, Any]:
        return {"at_s": self.at_s, "kind": self.kind, **self.params}


@dataclass(frozen=True)
class Scenario:
    """Ordered events (stable by ``at_s``), with an optional name and description."""

    events: tuple[ScenarioEvent, ...] = ()
    name: str = ""
    description: str = ""

    def __post_init__(self) -> None:
        evs = tuple(sorted(self.events, key=lambda e: e.at_s))
        object.__setattr__(self, "events", evs)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any] | Sequence[Any], where: str = "scenario"
                     ) -> Scenario:
        """``{name, description, events: [...]}`` or a bare list of events; each event a
        mapping ``{at_s, kind, ...params}``. ConfigError names the event index and key."""
        if isinstance(data, Mapping):
            unknown = sorted(set(map(str, data)) - {"name", "description", "events"})
            if unknown:
                raise ConfigError(f"{where}: unknown key(s) {unknown}; valid keys are "
                                  "['description', 'events', 'name']")
            events = data.get("events") or []
            name, desc = str(data.get("name") or ""), str(data.get("description") or "")
        elif isinstance(data, Sequence) and not isinstance(data, str):
            events, name, desc = data, "", ""
        else:
            raise ConfigError(f"{where}: expected a mapping with 'events' or a list")
        if not isinstance(events, Sequence) or isinstance(events, str):
            raise ConfigError(f"{where}.events: expected a list of events")
        out = []
        for i, ev in enumerate(events):
            w = f"{where}.events[{i}]"
            if not isinstance(ev, Mapping):
                raise ConfigError(f"{w}: expected a mapping, got {type(ev).__name__}")
            ev = dict(ev)
            if "at_s" not in ev:
                raise ConfigError(f"{w}.at_s: required")
            if "kind" not in ev:
                raise ConfigError(f"{w}.kind: required")
            at_s, kind = ev.pop("at_s"), ev.pop("kind")
            try:
                out.append(ScenarioEvent(at_s, str(kind), ev))
            except ConfigError as exc:
                msg = str(exc).replace(f"event {str(kind)!r}", w, 1)
                raise ConfigError(msg) from None
        return cls(tuple(out), name, desc)

    def as_mapping(self) -> dict[str, Any]:
        return {"name": self.name, "description": self.description,
                "events": [e.as_mapping() for e in self.events]}

    @property
    def duration_s(self) -> float:
        """When the last event (including its duration) is over."""
        end = 0.0
        for e in self.events:
            d = e.params.get("duration_s") or e.params.get("down_s") or 0.0
            end = max(end, e.at_s + float(d))
        return end


def load_scenario(path: str | Path) -> Scenario:
    """A scenario from YAML (a shipped example's name, e.g. ``mocap_loss``, also works)."""
    p = Path(path)
    if not p.exists() and (SCENARIO_DIR / f"{p}.yaml").exists():
        p = SCENARIO_DIR / f"{p}.yaml"
    data = load_yaml(p)
    return Scenario.from_mapping(data, where=str(p))


def shipped_scenarios() -> dict[str, Path]:
    """The example scenarios shipped in the package (name -> path)."""
    return {f.stem: f for f in sorted(SCENARIO_DIR.glob("*.yaml"))}


class ScenarioRunner:
    """Applies a scenario to a running endpoint at the right ticks (used by SimEndpoint)."""

    def __init__(self, scenario: Scenario, endpoint: Any, *, start_us: int = 0) -> None:
        self.scenario = scenario
        self.ep = endpoint
        self._queue: list[tuple[int, int, int, Any, str, dict[str, Any]]] = []
        self._seq = 0
        for ev in scenario.events:
            self._push(start_us + int(round(ev.at_s * 1e6)), self._start, ev, "start")
        self.next_us = self._queue[0][0] if self._queue else None

    def _push(self, t_us: int, fn: Any, ev: ScenarioEvent, phase: str) -> None:
        import heapq

        self._seq += 1
        # at the same instant a fault's end goes before the next event's start
        heapq.heappush(self._queue, (t_us, 0 if phase == "end" else 1, self._seq, fn, phase,
                                     {"ev": ev}))
        self.next_us = self._queue[0][0]

    def step(self, t_us: int) -> None:
        import heapq

        q = self._queue
        while q and q[0][0] <= t_us:
            _, _, _, fn, phase, d = heapq.heappop(q)
            ev = d["ev"]
            detail = fn(ev)
            self.ep.link.events.record(
                "scenario", event=ev.kind, at_s=ev.at_s, phase=phase, **ev.params,
                **(detail or {}),
            )
        self.next_us = q[0][0] if q else None

    # -- the events --------------------------------------------------------------------

    def _end_after(self, ev: ScenarioEvent, seconds: float | None, fn: Any) -> None:
        if seconds is None:
            return
        self._push(self.ep.world.t_us + int(round(seconds * 1e6)), fn, ev, "end")

    def _start(self, ev: ScenarioEvent) -> dict[str, Any] | None:
        ep = self.ep
        link = ep.link
        w = ep.world
        p = ev.params
        k = ev.kind
        if k == "heartbeat_loss":
            self._set_silence(p["scope"], True)
            self._end_after(ev, p["duration_s"], lambda e: self._set_silence(p["scope"], False))
        elif k == "mode_change":
            from dynest.tools.sim.link.codec import mavlink2 as M

            mode = p["mode"]
            r = link.set_mode(mode if isinstance(mode, int) else str(mode), by="scenario")
            return {"result": M.enums["MAV_RESULT"][r].name}
        elif k == "arm":
            return {"ok": bool(w.arm(force=p["force"]))}
        elif k == "disarm":
            return {"ok": bool(w.disarm(force=p["force"]))}
        elif k == "stream_rate":
            from dynest.tools.sim.link.codec import mavlink2 as M

            mid = getattr(M, f"MAVLINK_MSG_ID_{str(p['message']).upper()}")
            rate = float(p["rate_hz"])
            iv = -1 if rate <= 0 else 1e6 / rate
            r = link.set_stream_interval(mid, iv)
            return {"result": M.enums["MAV_RESULT"][r].name}
        elif k == "imu_rate":
            w.set_imu_rate(p["rate_hz"])
        elif k == "mocap_dropout":
            w.mocap_blocked = True
            self._end_after(ev, p["duration_s"], lambda e: setattr(w, "mocap_blocked", False))
        elif k == "reboot":
            link.schedule_reboot(by="scenario", down_s=p["down_s"], stay_flying=p["stay_flying"])
        elif k == "link_fault":
            from dynest.tools.sim.link.faults import FaultSpec

            spec = FaultSpec(p["duplicate"], p["reorder"], p["delay_s"], p["garbage"])
            ep.faults.set(p["direction"], spec)
            self._end_after(ev, p["duration_s"], lambda e: ep.faults.set(p["direction"], None))
        elif k == "gust":
            w.set_gust(tuple(float(c) for c in p["velocity_ned_m_s"]))
            self._end_after(ev, p["duration_s"], lambda e: w.set_gust((0.0, 0.0, 0.0)))
        elif k == "motor_loss":
            w.set_motor_thrust_fraction(p["motor"], p["thrust_fraction"])
            self._end_after(
                ev, p["duration_s"], lambda e: w.set_motor_thrust_fraction(p["motor"], 1.0)
            )
        elif k == "param_set":
            try:
                link.set_param(p["name"], p["value"])
            except KeyError:
                return {"result": "unknown parameter"}
        return None

    def _set_silence(self, scope: str, on: bool) -> None:
        link = self.ep.link
        if scope == "heartbeat":
            link.heartbeat_muted = on
        else:
            link.output_muted = on
            if scope == "all":
                link.input_muted = on
