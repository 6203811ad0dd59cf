"""Configuration of the MAVLink endpoint and the ground-truth writer.

``sim.mavlink`` and ``sim.truth`` sections; frozen dataclasses with defaults that work out of
the box (see :mod:`dynest.tools.sim.config` for the composed ``sim`` section).

Component ids (MAV_COMPONENT):

- ``autopilot_component_id`` = 1 (MAV_COMP_ID_AUTOPILOT1): HEARTBEAT, IMU, attitude,
  servo, position, battery, time, STATUSTEXT, COMMAND_ACK, TIMESYNC.
- ``mocap_component_id`` = 158 (MAV_COMP_ID_PERIPHERAL, "generic autopilot peripheral ...
  devices that do not implement the parameter microservice"): the motion-capture bridge
  sending ATT_POS_MOCAP. Deliberately *not* 191 (ONBOARD_COMPUTER) or 197
  (VISUAL_INERTIAL_ODOMETRY): those are what the dynest companion itself uses, and the
  product must be able to tell its own traffic from the mocap bridge's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

__all__ = ["StreamRatesConfig", "MavlinkConfig", "TruthConfig", "parse_host_port"]


def parse_host_port(text: str, what: str) -> tuple[str, int]:
    """``"host:port"`` -> ``(host, port)``; ValueError naming ``what`` otherwise."""
    if not isinstance(text, str) or ":" not in text:
        raise ValueError(f"{what} must be 'host:port', got {text!r}")
    host, _, port_s = text.rpartition(":")
    host = host.strip("[]")
    try:
        port = int(port_s)
    except ValueError:
        raise ValueError(f"{what}: port must be an integer, got {text!r}") from None
    if not host or not 0 <= port <= 65535:
        raise ValueError(f"{what} must be 'host:port' with port 0..65535, got {text!r}")
    return host, port


def _rate(name: str, value: float | None, *, allow_none: bool = False) -> None:
    if value is None:
        if allow_none:
            return
        raise ValueError(f"{name} must be a number of Hz (0 = off)")
    if not (math.isfinite(value) and 0.0 <= value <= 10_000.0):
        raise ValueError(f"{name} must be in 0..10000 Hz (0 = off), got {value!r}")


@dataclass(frozen=True, slots=True)
class StreamRatesConfig:
    """Default stream rates in Hz of simulated time; 0 = off (a GCS may change them with
    MAV_CMD_SET_MESSAGE_INTERVAL; param2 = 0 restores these). Rates above the physics rate
    are clamped to one message per physics tick."""

    heartbeat_hz: float = 1.0
    highres_imu_hz: float = 1000.0
    attitude_quaternion_hz: float = 250.0
    attitude_hz: float = 0.0  # ATTITUDE (Euler), off by default
    servo_output_raw_hz: float | None = None  # None = the HIGHRES_IMU rate
    att_pos_mocap_hz: float | None = None  # None = every motion-capture sample
    local_position_ned_hz: float = 50.0
    system_time_hz: float = 1.0
    sys_status_hz: float = 1.0
    battery_status_hz: float = 1.0
    timesync_hz: float = 1.0  # our own TIMESYNC requests
    mocap_heartbeat_hz: float = 1.0  # HEARTBEAT of the mocap component

    def __post_init__(self) -> None:
        for name in (
            "heartbeat_hz", "highres_imu_hz", "attitude_quaternion_hz", "attitude_hz",
            "local_position_ned_hz", "system_time_hz", "sys_status_hz", "battery_status_hz",
            "timesync_hz", "mocap_heartbeat_hz",
        ):
            _rate(name, getattr(self, name))
        _rate("servo_output_raw_hz", self.servo_output_raw_hz, allow_none=True)
        _rate("att_pos_mocap_hz", self.att_pos_mocap_hz, allow_none=True)


@dataclass(frozen=True, slots=True)
class MavlinkConfig:
    """The simulated vehicle's MAVLink2 UDP endpoint.

    Output goes to ``peer`` (like SITL's ``--out``; ``""`` = none) and, when
    ``reply_to_last_sender``, also to whichever address last sent a valid MAVLink packet
    (like ``udpin``). ``bind`` is the local socket (port 0 = any free port; the bound
    address is reported). ``unix_time_at_boot_us`` is the SYSTEM_TIME epoch at boot (None:
    the wall clock at start; set it for byte-identical runs).
    """

    peer: str = "127.0.0.1:14550"
    bind: str = "127.0.0.1:0"
    reply_to_last_sender: bool = True
    system_id: int = 1
    autopilot_component_id: int = 1
    mocap_component_id: int = 158
    streams: StreamRatesConfig = field(default_factory=StreamRatesConfig)
    unix_time_at_boot_us: int | None = None
    max_tx_buffer_bytes: int = 1 << 20  # drop output (counted) beyond this much queued
    # which autopilot the vehicle behaves like on MAVLink (link/personality.py)
    personality: Literal["loopback", "ardupilot", "px4"] = "loopback"

    def __post_init__(self) -> None:
        if self.peer:
            parse_host_port(self.peer, "peer")
        parse_host_port(self.bind, "bind")
        for name in ("system_id", "autopilot_component_id", "mocap_component_id"):
            v = getattr(self, name)
            if not 1 <= v <= 255:
                raise ValueError(f"{name} must be in 1..255, got {v}")
        if self.autopilot_component_id == self.mocap_component_id:
            raise ValueError("mocap_component_id must differ from autopilot_component_id")
        if self.unix_time_at_boot_us is not None and self.unix_time_at_boot_us < 0:
            raise ValueError(f"unix_time_at_boot_us must be >= 0, got {self.unix_time_at_boot_us}")
        if self.personality not in ("loopback", "ardupilot", "px4"):
            raise ValueError(
                f"personality must be 'loopback', 'ardupilot' or 'px4', got {self.personality!r}"
            )
        if self.max_tx_buffer_bytes < 1024:
            raise ValueError(f"max_tx_buffer_bytes must be >= 1024, got {self.max_tx_buffer_bytes}")

    @property
    def peer_address(self) -> tuple[str, int] | None:
        return parse_host_port(self.peer, "peer") if self.peer else None

    @property
    def bind_address(self) -> tuple[str, int]:
        return parse_host_port(self.bind, "bind")


@dataclass(frozen=True, slots=True)
class TruthConfig:
    """Ground-truth files (``truth.npz`` + ``truth.yaml``) in ``out_dir``.

    ``rate_hz`` None = every physics tick. ``chunk_rows`` rows are buffered before a part
    file is flushed (memory bound and crash safety)."""

    enabled: bool = True
    out_dir: str = "runs/sim"
    rate_hz: float | None = None
    chunk_rows: int = 5_000

    def __post_init__(self) -> None:
        if not self.out_dir:
            raise ValueError("out_dir must be a non-empty path")
        if self.rate_hz is not None and not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0 (or null = every tick), got {self.rate_hz}")
        if self.chunk_rows < 100:
            raise ValueError(f"chunk_rows must be >= 100, got {self.chunk_rows}")
