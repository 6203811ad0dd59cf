"""``service:`` and ``filters:`` sections of ``config.yaml``: the daemon's validated settings.

::

    service:
      link: {endpoint: "udpin:127.0.0.1:14550", system_id: 1, component_id: 197}
      flight_controller: {system_id: null, heartbeat_timeout_s: 3.0}
      profile: auto                # auto (from the FC's HEARTBEAT), loopback, ardupilot, px4
      streams: {imu_hz: 1000, attitude_hz: 250, actuator_hz: null, min_imu_hz: 100}
      position: {source: att_pos_mocap, clock: fc, latency_s: 0.0, stale_timeout_s: 0.5}
      publish: {rate_hz: 50, message: auto, accel: true}
      record: {enabled: true, directory: runs/tlogs}
      parameters_file: parameters.yaml
      journal_file: param-journal.jsonl   # autopilot parameters to restore (companion/journal.py)
      control: {enabled: true, socket: dynest.sock}   # `dynest ctl` (companion/control.py)
    filters: {...}                 # dynest.filters.config.FilterConfig (imu_rate_hz is measured)

Every key has a default that works against the built-in simulated vehicle (``dynest sim``
streams to 127.0.0.1:14550, where the service listens). Ranges are validated here, at start,
so the running daemon never meets a bad value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from dynest.companion.config import from_mapping, load_sections, load_yaml
from dynest.companion.errors import ConfigError
from dynest.filters.config import FilterConfig

__all__ = [
    "LinkSettings",
    "SigningSettings",
    "FlightControllerSettings",
    "StreamSettings",
    "PositionSettings",
    "OriginSettings",
    "PublishSettings",
    "RecordSettings",
    "ControlSettings",
    "RelayAmplitudes",
    "IdentificationSettings",
    "ServiceSettings",
    "load_service_config",
    "PROFILE_NAMES",
]

PROFILE_NAMES = ("loopback", "ardupilot", "px4")


def _positive(name: str, v: float) -> None:
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{name} must be > 0, got {v!r}")


def _nonneg(name: str, v: float) -> None:
    if not (math.isfinite(v) and v >= 0.0):
        raise ValueError(f"{name} must be >= 0, got {v!r}")


def _id(name: str, v: int | None, lo: int = 1) -> None:
    if v is not None and not lo <= v <= 255:
        raise ValueError(f"{name} must be in {lo}..255, got {v}")


@dataclass(frozen=True, slots=True)
class SigningSettings:
    """MAVLink2 signing: off when ``key_file`` is empty. The key file holds 32 raw bytes or
    64 hex characters; with signing on, unsigned input is refused unless ``allow_unsigned``."""

    key_file: str = ""
    link_id: int = 0
    allow_unsigned: bool = False

    def __post_init__(self) -> None:
        if not 0 <= self.link_id <= 255:
            raise ValueError(f"link_id must be in 0..255, got {self.link_id}")

    @property
    def enabled(self) -> bool:
        return bool(self.key_file)


@dataclass(frozen=True, slots=True)
class LinkSettings:
    """Where the flight controller is and who we are on the link.

    ``endpoint`` as pymavlink / MAVProxy spell it: ``udpin:HOST:PORT`` (listen; replies go
    to the sender), ``udpout:HOST:PORT``, ``tcp:HOST:PORT``, a serial device
    ``/dev/ttyACM0:921600``, or ``tlog:PATH``. Our own ids: system 1 (the vehicle's, as
    companion computers use), component 197 (MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY).
    """

    endpoint: str = "udpin:127.0.0.1:14550"
    system_id: int = 1
    component_id: int = 197
    heartbeat_hz: float = 1.0
    signing: SigningSettings = field(default_factory=SigningSettings)

    def __post_init__(self) -> None:
        if not self.endpoint.strip():
            raise ValueError("endpoint must not be empty")
        _id("system_id", self.system_id)
        _id("component_id", self.component_id)
        _positive("heartbeat_hz", self.heartbeat_hz)


@dataclass(frozen=True, slots=True)
class FlightControllerSettings:
    """Which flight controller to follow: the first autopilot HEARTBEAT (``system_id``
    null) or a given system; lost after ``heartbeat_timeout_s`` without any message."""

    system_id: int | None = None
    component_id: int = 1
    heartbeat_timeout_s: float = 3.0

    def __post_init__(self) -> None:
        _id("system_id", self.system_id)
        _id("component_id", self.component_id)
        _positive("heartbeat_timeout_s", self.heartbeat_timeout_s)


@dataclass(frozen=True, slots=True)
class StreamSettings:
    """Stream rates requested with MAV_CMD_SET_MESSAGE_INTERVAL (Hz).

    ``actuator_hz`` null = the IMU rate. The filters are configured from the *achieved* IMU
    rate, measured over ``rate_window_s`` of flight-controller time; below ``min_imu_hz``
    the service refuses to estimate (a clear error, not a silently degraded filter).
    ``request`` false leaves the autopilot's own stream configuration alone.
    """

    request: bool = True
    imu_hz: float = 1000.0
    attitude_hz: float = 250.0
    actuator_hz: float | None = None
    local_position_hz: float = 0.0  # only requested as the position source (then 50 Hz)
    min_imu_hz: float = 100.0
    rate_window_s: float = 1.0
    request_retry_s: float = 1.0
    request_retries: int = 5

    def __post_init__(self) -> None:
        for name in ("imu_hz", "attitude_hz", "min_imu_hz", "rate_window_s", "request_retry_s"):
            _positive(name, getattr(self, name))
        if self.actuator_hz is not None:
            _positive("actuator_hz", self.actuator_hz)
        _nonneg("local_position_hz", self.local_position_hz)
        if self.request_retries < 0:
            raise ValueError(f"request_retries must be >= 0, got {self.request_retries}")


@dataclass(frozen=True, slots=True)
class PositionSettings:
    """The one position source the filters fuse.

    ``source``: ``att_pos_mocap``, ``vision_position_estimate`` or ``odometry`` (from another
    component, e.g. a motion-capture bridge), ``local_position_ned`` (the autopilot's own
    estimate, e.g. GPS), or ``none`` (no fixes: position and velocity drift; not published).
    ``system_id`` / ``component_id`` null: any sender but the flight controller and us.

    ``clock`` says what the message's time field is: ``fc`` (the flight controller's boot
    time, as the simulator's mocap bridge stamps), ``companion`` (this computer's monotonic
    clock; mapped through TIMESYNC), ``unix`` (epoch µs; mapped through SYSTEM_TIME), or
    ``arrival`` (ignored: the fix is taken as measured at its arrival on the FC clock).
    ``latency_s`` is then subtracted (the source's own delay past its stamp).
    ``std_m`` overrides the source's stated 1-sigma (null: from the message's covariance,
    else ``filters.position_std_m``).
    """

    source: Literal[
        "att_pos_mocap", "vision_position_estimate", "odometry", "local_position_ned", "none"
    ] = "att_pos_mocap"
    system_id: int | None = None
    component_id: int | None = None
    clock: Literal["fc", "companion", "unix", "arrival"] = "fc"
    latency_s: float = 0.0
    std_m: float | None = None
    stale_timeout_s: float = 0.5

    def __post_init__(self) -> None:
        _id("system_id", self.system_id)
        _id("component_id", self.component_id, lo=0)
        if not (math.isfinite(self.latency_s) and 0.0 <= self.latency_s <= 1.0):
            raise ValueError(f"latency_s must be in [0, 1] s, got {self.latency_s!r}")
        if self.std_m is not None:
            _positive("std_m", self.std_m)
        _positive("stale_timeout_s", self.stale_timeout_s)


@dataclass(frozen=True, slots=True)
class OriginSettings:
    """The EKF origin sent with SET_GPS_GLOBAL_ORIGIN where the profile needs one (ArduPilot
    without GPS); ``send`` null = as the profile says."""

    send: bool | None = None
    latitude_deg: float = 0.0
    longitude_deg: float = 0.0
    altitude_m: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.latitude_deg) and -90.0 <= self.latitude_deg <= 90.0):
            raise ValueError(f"latitude_deg must be in [-90, 90], got {self.latitude_deg!r}")
        if not (math.isfinite(self.longitude_deg) and -180.0 <= self.longitude_deg <= 180.0):
            raise ValueError(f"longitude_deg must be in [-180, 180], got {self.longitude_deg!r}")
        if not math.isfinite(self.altitude_m):
            raise ValueError(f"altitude_m must be finite, got {self.altitude_m!r}")


@dataclass(frozen=True, slots=True)
class PublishSettings:
    """What goes back to the autopilot, at ``rate_hz`` of flight-controller time.

    ``message``: ``auto`` (the profile's choice: ODOMETRY LOCAL_FRD / BODY_FRD), ``odometry``,
    ``vision`` (VISION_POSITION_ESTIMATE + VISION_SPEED_ESTIMATE), or ``none``. ``accel``
    publishes the filtered inertial acceleration as LOCAL_POSITION_NED_COV to the autopilot
    link or, when ``accel_endpoint`` is set, to that second endpoint (e.g. a controller on
    the companion). Odometry stops when the position source has been silent for
    ``position.stale_timeout_s`` and resumes with ``reset_counter`` + 1.
    """

    rate_hz: float = 50.0
    message: Literal["auto", "odometry", "vision", "none"] = "auto"
    accel: bool = True
    accel_rate_hz: float | None = None  # null = rate_hz
    accel_endpoint: str = ""
    origin: OriginSettings = field(default_factory=OriginSettings)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and 1.0 <= self.rate_hz <= 1000.0):
            raise ValueError(f"rate_hz must be in [1, 1000], got {self.rate_hz!r}")
        if self.accel_rate_hz is not None and not (
            math.isfinite(self.accel_rate_hz) and 1.0 <= self.accel_rate_hz <= 1000.0
        ):
            raise ValueError(f"accel_rate_hz must be in [1, 1000], got {self.accel_rate_hz!r}")


@dataclass(frozen=True, slots=True)
class RecordSettings:
    """A tlog of everything received and sent, rotated by size (MAVProxy / mavlogdump
    read it; ``dynest replay`` will)."""

    enabled: bool = True
    directory: str = "runs/tlogs"
    max_bytes: int = 64 * 1024 * 1024
    max_files: int = 20

    def __post_init__(self) -> None:
        if not self.directory:
            raise ValueError("directory must be a non-empty path")
        if self.max_bytes < 64 * 1024:
            raise ValueError(f"max_bytes must be >= 65536, got {self.max_bytes}")
        if self.max_files < 1:
            raise ValueError(f"max_files must be >= 1, got {self.max_files}")


@dataclass(frozen=True, slots=True)
class ControlSettings:
    """The operator's control socket (``dynest ctl identify | abort | status``), a Unix
    stream socket of mode 0660. A relative ``socket`` goes to ``$RUNTIME_DIRECTORY``
    (systemd's RuntimeDirectory=, ``/run/dynest``), else ``$STATE_DIRECTORY``, else the
    working directory."""

    enabled: bool = True
    socket: str = "dynest.sock"

    def __post_init__(self) -> None:
        if not self.socket.strip() or "\0" in self.socket:
            raise ValueError(f"socket must be a non-empty path, got {self.socket!r}")
        if len(self.socket.encode()) > 107:
            raise ValueError(f"socket path must be at most 107 bytes, got {self.socket!r}")


@dataclass(frozen=True, slots=True)
class RelayAmplitudes:
    """Relay amplitude h per loop (None: the flight plan's default for the injection:
    ``dynest.identification.plan.DEFAULT_H``)."""

    altitude: float | None = None
    roll: float | None = None
    pitch: float | None = None
    x: float | None = None
    y: float | None = None

    def __post_init__(self) -> None:
        for name in ("altitude", "roll", "pitch", "x", "y"):
            v = getattr(self, name)
            if v is not None:
                _positive(name, v)

    def overrides(self) -> dict[str, float]:
        return {k: v for k in ("altitude", "roll", "pitch", "x", "y")
                if (v := getattr(self, k)) is not None}


_LOOP_NAMES = ("altitude", "roll", "pitch", "x", "y")


@dataclass(frozen=True, slots=True)
class IdentificationSettings:
    """``service.identification``: the in-flight identification (companion/README.md).

    Started only on an operator's request (MAV_CMD_DO_AUTOTUNE_ENABLE to the service's
    component, or ``dynest ctl identify``), and only armed, hovering (speed below
    ``max_speed_m_s``, height up above ``min_height_m`` in the position source's frame) with
    a healthy position source. Every injected setpoint stays inside the envelope below."""

    enabled: bool = True
    loops: tuple[str, ...] = _LOOP_NAMES  # run in the paper's order whatever the order here
    relay_h: RelayAmplitudes = field(default_factory=RelayAmplitudes)
    min_height_m: float = 0.5
    max_speed_m_s: float = 0.3
    # position hold before each loop (then the vehicle must be quiet: speed, tilt)
    settle_s: float = 1.5
    # position hold after each release, the class identified meanwhile (the next loop's
    # settle holds again and checks the vehicle is quiet before its relay)
    hold_after_s: float = 0.5
    max_flight_s: float = 120.0  # trigger to the last release, at most
    max_loop_s: float = 30.0  # one loop's experiment (settle + excitation)
    max_tilt_deg: float = 25.0
    max_altitude_excursion_m: float = 0.5
    max_lateral_excursion_m: float = 1.5
    link_timeout_s: float = 0.5  # no message from the autopilot for this long: abort
    heartbeat_timeout_s: float = 2.5  # (heartbeats come at 1 Hz)
    stream_timeout_s: float = 0.1  # attitude / position silent for this long: abort
    guided_timeout_s: float = 0.4  # ArduPilot GUID_TIMEOUT during the test (restored after)
    refresh_s: float = 0.1  # setpoints re-sent at least this often
    command_timeout_s: float = 2.0  # mode switch / parameter set not confirmed: abort
    # the refinement of each classified model (identification.refine: the slow fit for
    # estimation-grade parameters) runs in the background while the next loops fly; after
    # the hand-back the results wait for it at most this long (then: the class models)
    refine: bool = True
    refine_timeout_s: float = 120.0
    # a loop that failed without a safety abort (no steady oscillation, a refused class or
    # fit) is flown again after the sequence, at most this many times (0: never); the
    # background refinements are waited for first, in the hold, since they may refuse one
    retry_failed: int = 1

    def __post_init__(self) -> None:
        if not self.loops or any(lp not in _LOOP_NAMES for lp in self.loops):
            raise ValueError(f"loops must be a non-empty subset of {list(_LOOP_NAMES)}, got "
                             f"{list(self.loops)}")
        if len(set(self.loops)) != len(self.loops):
            raise ValueError(f"loops has duplicates: {list(self.loops)}")
        for name in ("max_speed_m_s", "max_flight_s", "max_loop_s", "max_tilt_deg",
                     "max_altitude_excursion_m", "max_lateral_excursion_m", "link_timeout_s",
                     "heartbeat_timeout_s", "stream_timeout_s", "refresh_s",
                     "command_timeout_s", "refine_timeout_s"):
            _positive(name, getattr(self, name))
        for name in ("min_height_m", "settle_s", "hold_after_s"):
            _nonneg(name, getattr(self, name))
        if not (isinstance(self.retry_failed, int) and 0 <= self.retry_failed <= 3):
            raise ValueError(f"retry_failed must be an integer in [0, 3], got "
                             f"{self.retry_failed!r}")
        if not 0.1 <= self.guided_timeout_s <= 3.0:
            raise ValueError(f"guided_timeout_s must be in [0.1, 3] s, got "
                             f"{self.guided_timeout_s!r}")
        if self.max_tilt_deg >= 60.0:
            raise ValueError(f"max_tilt_deg must be < 60, got {self.max_tilt_deg!r}")
        if self.refresh_s > 0.4:
            raise ValueError(f"refresh_s must be <= 0.4 s (autopilot setpoint timeouts), got "
                             f"{self.refresh_s!r}")


@dataclass(frozen=True, slots=True)
class ServiceSettings:
    """The ``service:`` section (see the module docstring)."""

    link: LinkSettings = field(default_factory=LinkSettings)
    flight_controller: FlightControllerSettings = field(
        default_factory=FlightControllerSettings)
    profile: Literal["auto", "loopback", "ardupilot", "px4"] = "auto"
    # PWM range used where the autopilot's parameters do not give one (loopback, or a
    # parameter read that failed)
    pwm_min_us: float = 1000.0
    pwm_max_us: float = 2000.0
    streams: StreamSettings = field(default_factory=StreamSettings)
    position: PositionSettings = field(default_factory=PositionSettings)
    publish: PublishSettings = field(default_factory=PublishSettings)
    record: RecordSettings = field(default_factory=RecordSettings)
    identification: IdentificationSettings = field(default_factory=IdentificationSettings)
    parameters_file: str = "parameters.yaml"
    status_interval_s: float = 10.0
    journal_file: str = "param-journal.jsonl"
    control: ControlSettings = field(default_factory=ControlSettings)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.pwm_min_us) and math.isfinite(self.pwm_max_us)
                and 500.0 <= self.pwm_min_us < self.pwm_max_us <= 2500.0):
            raise ValueError(
                f"pwm_min_us / pwm_max_us must satisfy 500 <= min < max <= 2500, got "
                f"{self.pwm_min_us} / {self.pwm_max_us}")
        if not self.parameters_file:
            raise ValueError("parameters_file must be a non-empty path")
        _positive("status_interval_s", self.status_interval_s)
        if not self.journal_file:
            raise ValueError("journal_file must be a non-empty path")


def load_service_config(
    path: str | Path | None,
) -> tuple[ServiceSettings, FilterConfig]:
    """``(service, filters)`` from the YAML file at ``path`` (None: the defaults).

    The ``sim`` section belongs to the simulator and is not validated here."""
    data: dict[str, Any] = {} if path is None else load_yaml(path)
    try:
        out = load_sections(
            data, {"service": ServiceSettings, "filters": FilterConfig, "sim": None})
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}" if path is not None else str(exc)) from exc
    return out["service"], out["filters"]


def service_from_mapping(data: Any) -> ServiceSettings:
    """``ServiceSettings`` from a mapping (tests)."""
    return from_mapping(ServiceSettings, data, "service")
