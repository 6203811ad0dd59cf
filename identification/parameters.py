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
    position_noise: {std_m: ..., stamp_jitter_std_s: ...}
                                  # optional: the position source's noise, measured at hover
    provenance:                   # optional: where identified parameters came from
      date: "2025-06-01T12:00:00+00:00"     # ISO-8601 with a UTC offset
      vehicle_system_id: 1
      autopilot_profile: ardupilot           # loopback | ardupilot | px4
      loops:                                 # each optional
        roll: {model: refined, cycles: 6, j_confidence: 1.03, agreement: 0.83}
        x:    {model: refined, cycles: 5, j_confidence: 1.05, agreement: 1.0,
               observed: {T_s: false}}       # the relay could not see the lateral drag

Conventions (the same as the simulator's true lumped parameters): roll / pitch input is the
normalised differential command of the quad-X mixer (u_roll, u_pitch), output the Euler angle
(rad); altitude input the collective u_T, output height up (m); x input pitch angle, output
north (K < 0: nose up accelerates south); y input roll angle, output east. K in output units
per input unit per second (the loops are integrating). The filters use T_prop, T_drag (the
paper's T_gamma, T_lambda), tau, and K / T_drag (the acceleration per command).

Per loop, ``model`` says which model the values are: ``refined`` (fitted to the recorded
steady cycles; what the filters want) or ``class`` (the classifier's key process with the
recovered gain; control-grade); ``j_confidence`` is the joint cost J between the successive
cycles' classifications (>= 1), ``agreement`` the fraction of steady cycles classified alike,
``cycles`` how many steady cycles were used; ``observed`` marks with ``false`` what the relay
could not see (all ``true`` by default), which the filters refine in flight.

Loading validates every value (finite, time constants > 0, delays >= 0) and names the bad key;
a corrupt file never yields a half-read model. Files without ``provenance`` load as before.

Writing: :func:`save_parameters` replaces a file durably (temporary file in the same
directory, fsync, rename, fsync of the directory); :func:`write_parameters`, for results of
an identification, also keeps the previous file as ``<name>.prev`` and refuses to replace a
file that does not load as a parameters file (see there for the exact rule).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import math
import os
import secrets
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from dynest.companion.config import from_mapping, load_yaml, to_mapping
from dynest.companion.errors import ConfigError, DynestError

__all__ = [
    "FORMAT",
    "SoiptdModel",
    "FoiptdModel",
    "AirframeMode",
    "ImuNoise",
    "PositionNoise",
    "VehicleModel",
    "SoiptdObserved",
    "FoiptdObserved",
    "SoiptdLoopProvenance",
    "FoiptdLoopProvenance",
    "LoopsProvenance",
    "Provenance",
    "ParametersFileRefused",
    "load_parameters",
    "save_parameters",
    "write_parameters",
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
class PositionNoise:
    """The position source's (motion capture's) noise as the filters see it: the white
    position noise per fix and axis, and the white error of its stamps about the source's
    regular capture grid (which a moving vehicle turns into a position error of
    ``speed x jitter``). Measured from the fixes of a hover
    (:func:`dynest.identification.position_noise.measure_position_noise`); the filters use
    ``std_m^2 + (v_i stamp_jitter_std_s)^2`` as a fix's variance when it states none
    (``FilterConfig.use_measured_position_noise``)."""

    std_m: float
    stamp_jitter_std_s: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.std_m) and 0.0 < self.std_m <= 10.0):
            raise ValueError(f"std_m must be in (0, 10] m, got {self.std_m!r}")
        j = self.stamp_jitter_std_s
        if not (math.isfinite(j) and 0.0 <= j <= 0.1):
            raise ValueError(f"stamp_jitter_std_s must be in [0, 0.1] s, got {j!r}")


@dataclass(frozen=True, slots=True)
class SoiptdObserved:
    """Which parameters of a SOIPTD loop the relay test saw (false: left at a prior /
    refined by the filters in flight)."""

    K: bool = True  # noqa: N815
    T_prop_s: bool = True  # noqa: N815
    T_drag_s: bool = True  # noqa: N815
    tau_s: bool = True


@dataclass(frozen=True, slots=True)
class FoiptdObserved:
    """Which parameters of a FOIPTD (lateral) loop the relay test saw; the lateral drag
    ``T_s`` has its pole far below the oscillation frequency, often unseen."""

    K: bool = True  # noqa: N815
    T_s: bool = True  # noqa: N815
    tau_s: bool = True


def _check_loop_provenance(p: Any) -> None:
    if not 1 <= p.cycles <= 100_000:
        raise ValueError(f"cycles must be in 1..100000, got {p.cycles}")
    if p.j_confidence is not None and not (math.isfinite(p.j_confidence)
                                           and p.j_confidence >= 1.0):
        raise ValueError(f"j_confidence must be finite and >= 1 (a joint cost), got "
                         f"{p.j_confidence!r}")
    if p.agreement is not None and not (math.isfinite(p.agreement)
                                        and 0.0 <= p.agreement <= 1.0):
        raise ValueError(f"agreement must be in [0, 1], got {p.agreement!r}")


@dataclass(frozen=True, slots=True)
class SoiptdLoopProvenance:
    """How one SOIPTD loop (roll, pitch, altitude) was identified (module docstring)."""

    model: Literal["refined", "class"]
    cycles: int
    j_confidence: float | None = None
    agreement: float | None = None
    observed: SoiptdObserved = field(default_factory=SoiptdObserved)
    note: str = ""

    def __post_init__(self) -> None:
        _check_loop_provenance(self)

    @property
    def unobserved(self) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(self.observed)
                     if not getattr(self.observed, f.name))


@dataclass(frozen=True, slots=True)
class FoiptdLoopProvenance:
    """How one lateral loop (x, y) was identified (module docstring)."""

    model: Literal["refined", "class"]
    cycles: int
    j_confidence: float | None = None
    agreement: float | None = None
    observed: FoiptdObserved = field(default_factory=FoiptdObserved)
    note: str = ""

    def __post_init__(self) -> None:
        _check_loop_provenance(self)

    @property
    def unobserved(self) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(self.observed)
                     if not getattr(self.observed, f.name))


@dataclass(frozen=True, slots=True)
class LoopsProvenance:
    """Per loop; a loop absent here was not identified in this run (its values came from
    elsewhere, e.g. the previous file)."""

    roll: SoiptdLoopProvenance | None = None
    pitch: SoiptdLoopProvenance | None = None
    altitude: SoiptdLoopProvenance | None = None
    x: FoiptdLoopProvenance | None = None
    y: FoiptdLoopProvenance | None = None


@dataclass(frozen=True, slots=True)
class Provenance:
    """Where an identified model came from. ``date`` is ISO-8601 with a UTC offset, made
    from a caller-given timestamp (:meth:`at`): this module reads no clock."""

    date: str
    vehicle_system_id: int | None = None
    autopilot_profile: Literal["loopback", "ardupilot", "px4"] | None = None
    loops: LoopsProvenance = field(default_factory=LoopsProvenance)

    def __post_init__(self) -> None:
        try:
            d = _dt.datetime.fromisoformat(self.date)
        except (TypeError, ValueError):
            raise ValueError(f"date must be ISO-8601 (2025-06-01T12:00:00+00:00), got "
                             f"{self.date!r}") from None
        if d.tzinfo is None:
            raise ValueError(f"date must carry a UTC offset (…+00:00), got {self.date!r}")
        if self.vehicle_system_id is not None and not 1 <= self.vehicle_system_id <= 255:
            raise ValueError(f"vehicle_system_id must be in 1..255, got "
                             f"{self.vehicle_system_id}")

    @classmethod
    def at(cls, unix_time_s: float, **kw: Any) -> Provenance:
        """Dated ``unix_time_s`` (seconds since the epoch, UTC), to the second."""
        if not math.isfinite(unix_time_s):
            raise ValueError(f"unix_time_s must be finite, got {unix_time_s!r}")
        d = _dt.datetime.fromtimestamp(unix_time_s, tz=_dt.UTC)
        return cls(date=d.isoformat(timespec="seconds"), **kw)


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
    position_noise: PositionNoise | None = None
    source: Literal["identified", "simulator_truth", "manual"] = "manual"
    format: str = FORMAT
    notes: str = ""
    provenance: Provenance | None = None

    def __post_init__(self) -> None:
        if self.format != FORMAT:
            raise ValueError(f"format must be {FORMAT!r}, got {self.format!r}")
        if self.hover_command is not None and not (0.0 < self.hover_command < 1.0):
            raise ValueError(f"hover_command must be in (0, 1), got {self.hover_command!r}")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], path: str = "") -> VehicleModel:
        """Validated construction; errors name the key (``roll.T_prop_s: ...``)."""
        prov = data.get("provenance") if isinstance(data, Mapping) else None
        if isinstance(prov, Mapping) and isinstance(prov.get("date"), _dt.date):
            # an unquoted date in a hand-edited file: YAML made it a datetime
            data = {**data, "provenance": {**prov, "date": prov["date"].isoformat()}}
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
        if out.get("provenance") is None:
            out.pop("provenance", None)  # files without it stay as they were
        return {"format": out.pop("format"), **out}


def load_parameters(path: str | Path) -> VehicleModel:
    """Read and validate a parameters file; any problem is a ConfigError naming file and key."""
    data = load_yaml(path)
    try:
        return VehicleModel.from_mapping(data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:  # pragma: no cover - a platform without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - some filesystems refuse fsync on a directory
        pass
    finally:
        os.close(fd)


def _write_temp(directory: Path, name: str, data: bytes) -> Path:
    """``data`` in a new temporary file beside ``name``, fsynced; mode 0644 minus the umask."""
    tmp = directory / f".{name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    except BaseException:
        os.close(fd)
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    os.close(fd)
    return tmp


def _replace_durably(path: Path, data: bytes) -> None:
    """Temporary file in the same directory, fsync, rename over ``path``, fsync the
    directory: after a crash ``path`` is the old file or the new one, whole."""
    tmp = _write_temp(path.parent, path.name, data)
    try:
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def _remove_stale_temporaries(path: Path) -> None:
    """Temporary files a crashed writer left beside ``path``."""
    for stale in path.parent.glob(f".{path.name}.*.tmp"):
        with contextlib.suppress(OSError):
            stale.unlink()


def _dump(model: VehicleModel) -> bytes:
    return yaml.safe_dump(model.to_mapping(), sort_keys=False).encode("utf-8")


def save_parameters(model: VehicleModel, path: str | Path) -> None:
    """Write durably (temporary file, fsync, rename, fsync of the directory): a crash never
    leaves a truncated file. Replaces whatever is at ``path``; identification results go
    through :func:`write_parameters`."""
    _replace_durably(Path(path), _dump(model))


class ParametersFileRefused(DynestError):
    """:func:`write_parameters` did not replace ``path`` (it does not load as a parameters
    file); the new results are in ``written``."""

    def __init__(self, message: str, path: Path, written: Path) -> None:
        super().__init__(message)
        self.path = path
        self.written = written


def write_parameters(model: VehicleModel, path: str | Path,
                     provenance: Provenance | None = None) -> Path:
    """Persist identification results; returns the file written (``path``).

    The rule:

    - ``path`` absent: the new file is written (durably, as :func:`save_parameters`).
    - ``path`` loads as a parameters file: its bytes are first copied (durably) to
      ``<name>.prev``, replacing an older ``.prev``, and only then is the new file renamed
      over ``path``; the new file is complete (fsynced) before either rename, so after a
      crash ``path`` holds the old or the new model, whole, and ``.prev`` the old one. A new
      file identical to the old one rotates nothing.
    - ``path`` exists but does not load (corrupt, truncated, hand-edited wrong, a directory,
      unreadable): it is left exactly as it is, the new results are written to
      ``<name>.new`` (replacing an older ``.new``), and :class:`ParametersFileRefused` is
      raised naming both files and the problem. A person decides: fix or remove ``path``,
      or move ``<name>.new`` over it.

    ``provenance`` (when given) replaces the model's. Temporary files a crashed writer left
    beside ``path`` are removed. OSError (a full disk, a read-only directory) propagates;
    ``path`` is then untouched.
    """
    p = Path(path)
    if provenance is not None:
        model = dataclasses.replace(model, provenance=provenance)
    data = _dump(model)
    _remove_stale_temporaries(p)
    if not (p.exists() or p.is_symlink()):
        _replace_durably(p, data)
        return p
    try:
        load_parameters(p)
        old = p.read_bytes()
    except (ConfigError, OSError, ValueError) as exc:
        new = p.with_name(p.name + ".new")
        _replace_durably(new, data)
        raise ParametersFileRefused(
            f"parameters file {p} does not load as a parameters file ({exc}); it was left as "
            f"it is and the new parameters were written to {new}: fix or remove {p}, or move "
            f"{new} over it", p, new) from exc
    if old == data:
        return p
    tmp = _write_temp(p.parent, p.name, data)
    try:
        prev = p.with_name(p.name + ".prev")
        _replace_durably(prev, old)
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_dir(p.parent)
    return p
