"""``SimConfig``: the ``sim:`` section, composing every simulator module's configuration.

::

    sim:
      seed: 1
      physics_rate_hz: 1000
      time_scale: 1.0          # 1 = real time, 4 = 4x, 0 = lockstep as fast as possible
      vehicle: {preset: small_1kg, wind: {enabled: true}, ...}
      imu: {...}               # dynest.tools.sim.sensors.imu.ImuConfig
      mocap: {...}             # dynest.tools.sim.sensors.mocap.MocapConfig
      attitude_estimator: {...}
      fc: {...}                # dynest.tools.sim.fc.config.FcConfig
      trajectory: {name: hover, start_pos_ned_m: [0, 0, -1.5], auto_start: null, ...}
      ground: {z_ned_m: 0.0}
      mavlink: {peer: "127.0.0.1:14550", bind: "127.0.0.1:0", streams: {...}}
      truth: {enabled: true, out_dir: runs/sim}

Every field has a default that works out of the box; :func:`load_sim_config` reads the
``sim`` section of a configuration file, skips the other registered sections (they belong to
the product) and refuses unknown top-level keys.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from dynest.companion.config import load_sections, load_yaml
from dynest.tools.sim.fc.config import FcConfig
from dynest.tools.sim.fc.trajectories import TrajectoryConfig
from dynest.tools.sim.link.config import MavlinkConfig, StreamRatesConfig, TruthConfig
from dynest.tools.sim.sensors.attitude_estimator import AttitudeEstimatorConfig
from dynest.tools.sim.sensors.imu import ImuConfig
from dynest.tools.sim.sensors.mocap import MocapConfig
from dynest.tools.sim.vehicle.config import VehicleConfig

__all__ = [
    "SimConfig",
    "SimTrajectoryConfig",
    "GroundConfig",
    "MavlinkConfig",
    "StreamRatesConfig",
    "TruthConfig",
    "load_sim_config",
    "SECTION",
]

SECTION = "sim"


@dataclass(frozen=True)
class SimTrajectoryConfig(TrajectoryConfig):
    """Where the vehicle starts and what it flies (shape parameters: ``TrajectoryConfig``).

    The vehicle starts airborne at ``start_pos_ned_m`` (hovering, armed, as if it had just
    taken off). ``auto_start`` True flies ``name`` in AUTO from t = 0 (LOITER at its end);
    False holds the start in LOITER; None (default) = AUTO unless ``name`` is ``hover``.
    """

    name: Literal["hover", "figure_eight", "ramp_z"] = "hover"
    start_pos_ned_m: tuple[float, float, float] = (0.0, 0.0, -1.5)
    start_yaw_rad: float = 0.0
    auto_start: bool | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if not all(math.isfinite(v) for v in self.start_pos_ned_m):
            raise ValueError(f"start_pos_ned_m must be finite, got {self.start_pos_ned_m}")
        if not math.isfinite(self.start_yaw_rad):
            raise ValueError(f"start_yaw_rad must be finite, got {self.start_yaw_rad}")

    @property
    def fly_auto(self) -> bool:
        return self.name != "hover" if self.auto_start is None else bool(self.auto_start)


@dataclass(frozen=True)
class GroundConfig:
    """A flat ground at ``z_ned_m`` (NED, so 0 = the origin's height; -2 = 2 m up).

    Below it the vehicle is held: position clamped, velocity and body rate zeroed, attitude
    levelled (heading kept); the truth then shows the ground reaction (accel 0, specific
    force -g up), so the simulated IMU reads a vehicle at rest.
    """

    enabled: bool = True
    z_ned_m: float = 0.0

    def __post_init__(self) -> None:
        if not math.isfinite(self.z_ned_m):
            raise ValueError(f"z_ned_m must be finite, got {self.z_ned_m}")


@dataclass(frozen=True)
class SimConfig:
    """The simulated world and its MAVLink endpoint (see the module docstring)."""

    seed: int = 1
    physics_rate_hz: float = 1000.0
    time_scale: float = 1.0
    batch_s: float = 0.002  # wall-clock wake-up period of the real-time pacing
    max_lag_s: float = 0.25  # re-anchor the pacing when this far behind (sim seconds)
    lockstep_batch_ticks: int = 5  # ticks between event-loop yields at time_scale 0
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    mocap: MocapConfig = field(default_factory=MocapConfig)
    attitude_estimator: AttitudeEstimatorConfig = field(default_factory=AttitudeEstimatorConfig)
    fc: FcConfig = field(default_factory=FcConfig)
    trajectory: SimTrajectoryConfig = field(default_factory=SimTrajectoryConfig)
    ground: GroundConfig = field(default_factory=GroundConfig)
    mavlink: MavlinkConfig = field(default_factory=MavlinkConfig)
    truth: TruthConfig = field(default_factory=TruthConfig)

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")
        r = self.physics_rate_hz
        if not (math.isfinite(r) and 100.0 <= r <= 10_000.0):
            raise ValueError(f"physics_rate_hz must be in [100, 10000], got {r}")
        tick = 1e6 / r
        if abs(tick - round(tick)) > 1e-6:
            raise ValueError(
                f"physics_rate_hz must give a whole number of microseconds per tick "
                f"(1e6 / {r} = {tick:g} us)"
            )
        if not (math.isfinite(self.time_scale) and 0.0 <= self.time_scale <= 1000.0):
            raise ValueError(
                f"time_scale must be in [0, 1000] (0 = as fast as possible), got {self.time_scale}"
            )
        if not (math.isfinite(self.batch_s) and 0.0005 <= self.batch_s <= 0.1):
            raise ValueError(f"batch_s must be in [0.0005, 0.1] s, got {self.batch_s}")
        if not (math.isfinite(self.max_lag_s) and self.max_lag_s > 0.0):
            raise ValueError(f"max_lag_s must be > 0, got {self.max_lag_s}")
        if not 1 <= self.lockstep_batch_ticks <= 1000:
            raise ValueError(
                f"lockstep_batch_ticks must be in 1..1000, got {self.lockstep_batch_ticks}"
            )
        if self.imu.rate_hz > r + 1e-9:
            raise ValueError(
                f"imu.rate_hz ({self.imu.rate_hz}) must not exceed physics_rate_hz ({r})"
            )

    @property
    def tick_us(self) -> int:
        return int(round(1e6 / self.physics_rate_hz))


def load_sim_config(path: str | Path) -> SimConfig:
    """The ``sim`` section of the YAML file at ``path``; the other registered sections are
    not checked here (they belong to the product), an unknown top-level key is an error. A
    missing section gives the defaults."""
    return load_sections(load_yaml(path), {SECTION: SimConfig}, source=path)[SECTION]
