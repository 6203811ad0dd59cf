"""Configuration of the simulated vehicle (the ``sim.vehicle`` section).

Frozen dataclasses of simple types with working defaults, built from YAML by
``dynest.companion.config.from_mapping``. The defaults are the unkind world: gusty wind,
battery sag and motor-to-motor scatter are all on. Tests that need a clean plant switch
them off explicitly (see :func:`.check.ideal_config`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from dynest.tools.sim.vehicle.airframe import AirframeConfig
from dynest.tools.sim.vehicle.params import VehicleParams
from dynest.tools.sim.vehicle.presets import PRESETS

__all__ = ["WindConfig", "BatteryConfig", "VehicleConfig"]


def _finite_triple(name: str, value: tuple[float, ...], minimum: float | None = None) -> None:
    if not isinstance(value, tuple) or len(value) != 3:
        raise ValueError(f"{name} must be a list of 3 numbers, got {value!r}")
    for v in value:
        if not (isinstance(v, int | float) and math.isfinite(v)):
            raise ValueError(f"{name} must hold finite numbers, got {value!r}")
        if minimum is not None and v < minimum:
            raise ValueError(f"{name} entries must be >= {minimum}, got {value!r}")


@dataclass(frozen=True, slots=True)
class WindConfig:
    """Mean wind plus first-order Gauss-Markov gusts, independent per NED axis.

    Each gust component follows ``g[k+1] = phi g[k] + std sqrt(1 - phi^2) n[k]`` with
    ``phi = exp(-dt / gust_time_constant_s)`` and ``n`` standard normal: the exact
    discretisation of ``T dg/dt = -g + noise``, stationary with standard deviation
    ``gust_std_m_s``. This is the Dryden longitudinal spectrum at a fixed advection speed
    (``T = L / V``); a hovering vehicle sees the gusts advected past it by the mean wind.
    """

    enabled: bool = True
    mean_ned_m_s: tuple[float, float, float] = (1.0, 0.5, 0.0)
    gust_std_m_s: tuple[float, float, float] = (0.7, 0.7, 0.3)
    gust_time_constant_s: float = 2.0

    def __post_init__(self) -> None:
        _finite_triple("mean_ned_m_s", self.mean_ned_m_s)
        _finite_triple("gust_std_m_s", self.gust_std_m_s, minimum=0.0)
        t = self.gust_time_constant_s
        if not (isinstance(t, int | float) and math.isfinite(t) and t > 0.0):
            raise ValueError(f"gust_time_constant_s must be > 0, got {t!r}")


@dataclass(frozen=True, slots=True)
class BatteryConfig:
    """Battery behaviour: ``enabled`` turns on sag (R0, polarisation RC) and drain.

    Disabled, the pack is an ideal source at the open-circuit voltage of ``initial_soc``.
    """

    enabled: bool = True
    initial_soc: float = 0.9

    def __post_init__(self) -> None:
        s = self.initial_soc
        if not (isinstance(s, int | float) and math.isfinite(s) and 0.0 <= s <= 1.0):
            raise ValueError(f"initial_soc must be in [0, 1], got {s!r}")


@dataclass(frozen=True, slots=True)
class VehicleConfig:
    """Which airframe to fly and which non-idealities to simulate.

    ``motor_mismatch_std`` is the relative standard deviation of each rotor's k_T (and,
    proportionally, k_m) about the preset value, drawn once per vehicle from its generator.
    ``gyroscopic`` switches the gyroscopic moments: rigid body omega x I omega
    (eq. moments_gyroscopic) and rotor angular momentum omega x h_r.
    ``blade_flapping`` switches the flapping moment of eq. (moments_flapping).
    ``airframe``: an airframe given in full (:class:`.airframe.AirframeConfig`, e.g. a
    member of the vehicle family); when set it replaces ``preset``.
    """

    preset: str = "small_1kg"
    airframe: AirframeConfig | None = None
    blade_flapping: bool = True
    motor_mismatch_std: float = 0.03
    gyroscopic: bool = True
    wind: WindConfig = field(default_factory=WindConfig)
    battery: BatteryConfig = field(default_factory=BatteryConfig)

    def __post_init__(self) -> None:
        if not isinstance(self.preset, str) or not self.preset:
            raise ValueError(f"preset must be a non-empty string, got {self.preset!r}")
        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; available: {sorted(PRESETS)}")
        m = self.motor_mismatch_std
        if not (isinstance(m, int | float) and math.isfinite(m) and 0.0 <= m <= 0.2):
            raise ValueError(f"motor_mismatch_std must be in [0, 0.2], got {m!r}")

    def params(self) -> VehicleParams:
        """The physical parameters flown: ``airframe``'s when set, else the preset's."""
        if self.airframe is not None:
            return self.airframe.params()
        return PRESETS[self.preset]

    @property
    def name(self) -> str:
        """The airframe's name (the preset's, or ``airframe.name``)."""
        return self.airframe.name if self.airframe is not None else self.preset
