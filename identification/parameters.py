"""The identified-parameters file: the contract between identification, filters and service.

One YAML document holds the lumped model of every loop (paper Section II-B) and where it came
from::

    format: dynest-parameters/1
    source: identified            # identified | simulator_truth | manual
    roll:     {K: ..., T_prop_s: ..., T_drag_s: ..., tau_s: ...}   # eq. siso_attitude
    pitch:    {K: ..., T_prop_s: ..., T_drag_s: ..., tau_s: ...}
    altitude: {K: ..., T_prop_s: ..., T_drag_s: ..., tau_s: ...}   # eq. siso_altitude
    x:        {K: ..., T_s: ..., tau_s: ...}                       # eq. siso_outer
    y:        {K: ..., T_s: ..., tau_s: ...}
    hover_command: 0.47           # optional: collective at hover, if known
    airframe_mode: {freq_hz: ..., damping: ..., accel_rms_m_s2: [..], gyro_rms_rad_s: [..]}
                                  # optional: the low-frequency airframe vibration mode
    imu_noise: {accel_std_m_s2: [x, y, z], gyro_std_rad_s: [x, y, z]}
                                  # optional: the IMU's noise per axis, measured at hover

Conventions (the same as the simulator's true lumped parameters): roll / pitch input is the
normalised differential command of the quad-X mixer (u_roll, u_pitch), output the Euler angle
(rad); altitude input the collective u_T, output height up (m); x input pitch angle, output
north (K < 0: nose up accelerates south); y input roll angle, output east. K in output units
per input unit per second (the loops are integrating). The filters use T_prop, T_drag (the
paper's T_gamma, T_lambda), tau, and K / T_drag (the acceleration per command).

Loading validates every value (finite, time constants > 0, delays >= 0) and names the bad key;
a corrupt file never yields a half-read model.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import yaml

from dynest.companion.config import from_mapping, load_yaml, to_mapping
from dynest.companion.errors import ConfigError

__all__ = [
    "FORMAT",
    "SoiptdModel",
    "FoiptdModel",
    "AirframeMode",
    "ImuNoise",
    "VehicleModel",
    "load_parameters",
    "save_parameters",
]

FORMAT = "dynest-parameters/1"


def _check_positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")


def _check_delay(value: float) -> None:
    if not (math.isfinite(value) and value >= 0.0):
        raise ValueError(f"tau_s must be finite and >= 0, got {value!r}")


@dataclass(frozen=True, slots=True)
class SoiptdModel:
    """``K e^{-tau s} / ((T_prop s + 1)(T_drag s + 1) s)`` (eqs. siso_attitude, siso_altitude)."""

    K: float  # noqa: N815 - the paper's symbol
    T_prop_s: float  # noqa: N815
    T_drag_s: float  # noqa: N815
    tau_s: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.K) and self.K != 0.0):
            raise ValueError(f"K must be finite and non-zero, got {self.K!r}")
        _check_positive("T_prop_s", self.T_prop_s)
        _check_positive("T_drag_s", self.T_drag_s)
        _check_delay(self.tau_s)

    @property
    def accel_per_command(self) -> float:
        """Steady acceleration per unit command, K / T_drag (rad/s^2 or m/s^2)."""
        return self.K / self.T_drag_s


@dataclass(frozen=True, slots=True)
class FoiptdModel:
    """``K e^{-tau s} / ((T s + 1) s)`` (eq. siso_outer)."""

    K: float  # noqa: N815
    T_s: float  # noqa: N815
    tau_s: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.K) and self.K != 0.0):
            raise ValueError(f"K must be finite and non-zero, got {self.K!r}")
        _check_positive("T_s", self.T_s)
        _check_delay(self.tau_s)


@dataclass(frozen=True, slots=True)
class AirframeMode:
    """A lightly damped airframe vibration mode as the IMU sees it (the paper's ~7 Hz "low
    frequency body vibrations", Sec. V-B): a 2nd-order resonance at ``freq_hz`` with damping
    ratio ``damping``, and its RMS on each accelerometer axis (body FRD x, y, z) and on the
    gyro's x and y axes. Identified from IMU samples at hover
    (:mod:`dynest.identification.airframe_mode`); the filters model it as a measurement
    disturbance (:mod:`dynest.filters.resonator`)."""

    freq_hz: float
    damping: float
    accel_rms_m_s2: tuple[float, float, float]
    gyro_rms_rad_s: tuple[float, float]

    def __post_init__(self) -> None:
        if not (math.isfinite(self.freq_hz) and 0.5 <= self.freq_hz <= 200.0):
            raise ValueError(f"freq_hz must be in [0.5, 200], got {self.freq_hz!r}")
        if not (math.isfinite(self.damping) and 0.0 < self.damping < 1.0):
            raise ValueError(f"damping must be in (0, 1), got {self.damping!r}")
        for name in ("accel_rms_m_s2", "gyro_rms_rad_s"):
            for v in getattr(self, name):
                if not (math.isfinite(v) and v >= 0.0):
                    raise ValueError(f"{name} entries must be finite and >= 0, got {v!r}")


@dataclass(frozen=True, slots=True)
class ImuNoise:
    """The IMU's measurement noise per body FRD axis as the filters see it: the standard
    deviation of everything in the samples that is neither the vehicle's motion nor the
    :class:`AirframeMode` (rotor lines, broadband vibration, sensor noise), per sample at
    the IMU's rate. Measured from IMU samples at hover
    (:func:`dynest.identification.imu_noise.measure_imu_noise`); the filters use it as the
    accelerometer and gyro measurement noise (``FilterConfig.use_measured_imu_noise``)."""

    accel_std_m_s2: tuple[float, float, float]
    gyro_std_rad_s: tuple[float, float, float]

    def __post_init__(self) -> None:
        for name in ("accel_std_m_s2", "gyro_std_rad_s"):
            v = getattr(self, name)
            if len(v) != 3:
                raise ValueError(f"{name} must have 3 entries (x, y, z), got {len(v)}")
            for e in v:
                if not (math.isfinite(e) and e > 0.0):
                    raise ValueError(f"{name} entries must be finite and > 0, got {e!r}")


@dataclass(frozen=True, slots=True)
class VehicleModel:
    """Lumped models of all five loops, as the filters and the service consume them."""

    roll: SoiptdModel
    pitch: SoiptdModel
    altitude: SoiptdModel
    x: FoiptdModel
    y: FoiptdModel
    hover_command: float | None = None
    airframe_mode: AirframeMode | None = None
    imu_noise: ImuNoise | None = None
    source: Literal["identified", "simulator_truth", "manual"] = "manual"
    format: str = FORMAT
    notes: str = ""

    def __post_init__(self) -> None:
        if self.format != FORMAT:
            raise ValueError(f"format must be {FORMAT!r}, got {self.format!r}")
        if self.hover_command is not None and not (0.0 < self.hover_command < 1.0):
            raise ValueError(f"hover_command must be in (0, 1), got {self.hover_command!r}")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], path: str = "") -> VehicleModel:
        """Validated construction; errors name the key (``roll.T_prop_s: ...``)."""
        return from_mapping(cls, data, path)

    @classmethod
    def from_simulator_truth(cls, lumped: Mapping[str, Any]) -> VehicleModel:
        """From the simulator's ``true_lumped_parameters`` mapping (truth.yaml)."""
        keys = {f.name for f in dataclasses.fields(cls)}
        picked = {k: v for k, v in lumped.items() if k in keys}
        picked["source"] = "simulator_truth"
        return from_mapping(cls, picked, "true_lumped_parameters")

    def to_mapping(self) -> dict[str, Any]:
        out = to_mapping(self)
        return {"format": out.pop("format"), **out}


def load_parameters(path: str | Path) -> VehicleModel:
    """Read and validate a parameters file; any problem is a ConfigError naming file and key."""
    data = load_yaml(path)
    try:
        return VehicleModel.from_mapping(data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc


def save_parameters(model: VehicleModel, path: str | Path) -> None:
    """Write atomically (temporary file + rename): a crash never leaves a truncated file."""
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(yaml.safe_dump(model.to_mapping(), sort_keys=False), encoding="utf-8")
    tmp.replace(p)


