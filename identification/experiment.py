"""One loop's MRFT experiment in flight: a pure, sample-driven state machine.

:class:`MrftExperiment` is fed the product's samples (:mod:`dynest.companion.samples`) in
arrival order and answers every sample with what to command *now*::

    SETTLE  -> Hold()              the autopilot flies; trim learned, wait for a quiet start
    EXCITE  -> ActuatorSetpoint    injection "actuator" (roll / pitch / altitude): relay on the
                                   differential command or the collective, NaN axes left to
                                   the autopilot (SET_ACTUATOR_CONTROL_TARGET group 0)
            -> RateSetpoint        injection "rate" (roll / pitch): relay on the body rate of
                                   the axis, the others zero (SET_ATTITUDE_TARGET, attitude
                                   ignored); the relay sees the autopilot's closed rate loop
            -> AttitudeSetpoint    injection "thrust" (altitude): attitude held, relay on the
                                   collective thrust; injection "attitude" (x / y): relay on
                                   the tilt angle, thrust None (the autopilot holds height)
    DONE / ABORTED -> Release      stop injecting and hand control back at once; it says what
                                   to send (clear the override, hold the position it names)

:mod:`dynest.identification.plan` pairs each loop with its injection and relay.

No I/O and no wall clock: time is the samples' ``t_us`` (measurement time).

**Loops and units.** The process output ``y`` is the Euler roll / pitch angle (rad, ZYX
from the attitude estimate; positive right wing down / nose up), the height up
``-z_ned`` (m) or the NED ``x`` / ``y`` position (m). The relay output ``u`` is in the unit
the lumped model's ``K`` is defined in (paper eqs. siso_attitude, siso_altitude,
siso_outer): the normalised differential command of the unit-factor quad-X mixer
(``m_i = T + ROLL_i u_roll + ...``, as the autopilot's mixer applies an actuator override),
the normalised collective, the body rate (rad/s, injection "rate": the angle is then the
integral of the closed rate loop's output) or the tilt angle (rad). What is applied is
``trim + s u`` with
``s = sign(K)`` of the loop (``x``: nose up accelerates backwards, ``K < 0``, so ``s = -1``),
so that the relay always sees a positive-gain process (the ``identification.processes``
convention); the recorded ``y`` is the output minus the reference: the output at the start of the
excitation (for roll / pitch its mean over the quiet window, i.e. the lean the autopilot
was holding, so that the relay does not set the vehicle drifting).

**Trim.** ``trim=None`` learns it in the settle phase: the mean of the autopilot's own
command of that axis (:class:`CommandSample`, from the motor outputs: differential command
or hover collective) for roll / pitch / altitude, the mean tilt angle for x / y (the lean
that holds the vehicle against the wind). Roll / pitch fall back to 0 when no command
sample arrived; altitude then aborts (the hover collective is not known). Injection "rate"
has trim 0 (zero body rate holds the attitude). Injection "thrust" takes the autopilot's own
collective setpoint (:class:`TargetSample`, ATTITUDE_TARGET's thrust: the unit
SET_ATTITUDE_TARGET's thrust is in) when it streams it, else the motor collective.

**Raw series.** Besides the relay grid, the record keeps what the streams delivered during
the excitation at their own stamps (:attr:`ExperimentRecord.output_series`,
``command_series``, ``gyro_series``): the refinement of the model fits the open-loop
response from them (on a stock autopilot the relay drives a setpoint, and the mixer command
the model is defined in is only seen in the motor outputs).

**Fixed-rate relay.** The relay runs on a fixed grid at ``rate_hz`` (the classifier's
training rate), anchored at the first sample of the excitation: a sample stamped ``t``
advances every grid tick ``t_k <= t`` with its value (sample-and-hold of the newest
measurement; samples at the grid rate give exactly one tick each, a slower or jittery stream
repeats the value). The recorded ``(y, u, sign)`` are on that grid, ``dt = 1 / rate_hz``, so
:func:`~dynest.identification.identify.identify_loop` gets the uniform record and the same
relay it will simulate. Running the relay at each sample instead would make the peak
confirmation and hold-off depend on the stream rate and leave a non-uniform record.

**Peak band.** The relay's peak band (:class:`~dynest.identification.relay.MrftConfig`) is
set from the data: ``peak_band_fraction`` of the last complete cycle's half peak-to-peak (the
classifier's manifest uses 0.1 of the amplitude), never below ``band_noise_factor`` times the
settle-phase noise (white-noise std from first differences), which is also the start value;
the final band is in :attr:`ExperimentRecord.relay` (the identification simulates with it).

**Done** when the steady-cycle detection of :mod:`~dynest.identification.cycles` (the
classifier's feature settings: ``skip_cycles`` start-up cycles, then ``steady_cycles``
cycles agreeing with their predecessor) finds a steady cycle and ``cycles_after_steady``
further cycles stay within its period / amplitude tolerances of it, as the identification
will check (or, with ``record_after_steady_s``, at least ``min_cycles_after_steady`` once the
run spans that long: the altitude loop, whose cycles last 0.5-1.2 s on the simulated
vehicles). A disturbed cycle (a gust) that breaks the run moves the window past it; the
record keeps everything and :meth:`ExperimentRecord.window` gives the part to identify
(``skip_cycles`` relay cycles before the steady run, so start-up is still skipped).

**Probe segment** (roll / pitch through body-rate setpoints, ``probe_beta``). The classified
segment gives the closed rate loop's class and one clean point of the open-loop response
(mixer command -> angle, from the motor outputs) at its fundamental; its higher harmonics are
weak in the motor outputs (the rate controller smooths the relay's square wave) and in gusts
dominated by the disturbance the relay locks onto (measured on the simulated vehicles: |G_3|
off by 1.2-1.8x, |G_5| by 1.4-6x in the default world, the fundamental within 4 %), so the
lag and the delay that the filters need cannot be told apart from one fundamental. Once the
classified segment is done, the relay goes on at ``probe_beta``: another oscillation
frequency (beta 0.3 after -0.3: about 0.7 times the first), a second clean fundamental
(``probe_skip_cycles`` start-up cycles, then ``probe_cycles`` cycles, at most
``probe_max_s``); the record's ``y`` / ``u`` / ``sign`` / ``relay`` stay the classified
segment's, :attr:`ExperimentRecord.probe_switches_s` gives the probe's cycles. The envelope
watches the probe as every other part of the excitation.

**Abort** (and release at once) when: a sample leaves the :class:`SafetyEnvelope` (tilt,
altitude or lateral excursion from the start, duration), a non-finite sample, a timestamp
going backwards or a gap longer than ``max_sample_gap_s`` on the loop's stream, a needed
stream missing for longer than that, no quiet start within ``max_settle_s``, the operator
(:meth:`abort`), or a mode change reported by the caller (:meth:`report_mode`). Every
setpoint stays inside the envelope: ``|u|`` is clamped to ``max_relay_amplitude`` (the bias
compensation is held to ``max_bias_compensation h`` and to ``max_relay_amplitude - h``, so
the clamp never cuts a relay level) and an injected tilt to ``max_angle_rad``.

**Lateral extras.** While the relay drives one tilt axis, the autopilot's position loop is
off: the other horizontal axis is held by a slow PD on its tilt (``off_axis_*``) from the
position samples. ``output_lpf_tc_s`` (default off) low-passes the loop's output before the
relay (for a noisy position source); the filter is then part of the identified loop (about
``tc`` more delay than the bare process). In wind (``disturbance_ff_bw_rad_s`` > 0, the
plan's default for x / y) a disturbance observer
(:mod:`~dynest.identification.lateral_observer`) estimates the acceleration the tilt does not
explain, and the relay's tilt (the other axis' hold too) cancels its change since the start
(gusts would hold the relay on one level for seconds and push the vehicle off); the relay
axis' tilt command stays ``tilt_command_margin_rad`` inside the envelope.
``excite_budget_s`` (x / y) ends the excitation at the first cycle end
after the budget, steady or not; the record then carries what the lateral fit
(:mod:`~dynest.identification.lateral_fit`) needs: the tilt command as applied
(``applied_series``) and the attitude (``tilt_series``), at their stamps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import Enum

import numpy as np
from numpy.typing import NDArray

from dynest.companion.errors import ConfigError, InputError
from dynest.companion.samples import (
    AttitudeSample,
    CommandSample,
    ImuSample,
    PositionSample,
    TargetSample,
)
from dynest.filters.quat import euler_from_quat, quat_from_euler
from dynest.identification.cycles import (
    CycleConfig,
    CycleError,
    detect_steady_cycle,
    held_stream_config,
    stream_rate_hz,
)
from dynest.identification.lateral_observer import LateralObserver
from dynest.identification.relay import MrftBatch, MrftConfig

__all__ = [
    "LOOPS",
    "LOOP_SIGN",
    "Phase",
    "SafetyEnvelope",
    "ExperimentConfig",
    "INJECTIONS",
    "ActuatorSetpoint",
    "RateSetpoint",
    "AttitudeSetpoint",
    "HoldTarget",
    "AltitudeHold",
    "Hold",
    "Release",
    "Setpoint",
    "ExperimentRecord",
    "MrftExperiment",
    "euler_from_quat",
    "quat_from_euler",
]

LOOPS = ("roll", "pitch", "altitude", "x", "y")
ATTITUDE_LOOPS = ("roll", "pitch")
LATERAL_LOOPS = ("x", "y")
INJECTIONS = ("actuator", "thrust", "rate", "attitude")
#: the injections each loop can take (the first is the default)
_LOOP_INJECTIONS = {"roll": ("actuator", "rate"), "pitch": ("actuator", "rate"),
                    "altitude": ("actuator", "thrust"), "x": ("attitude",),
                    "y": ("attitude",)}
#: sign of the lumped gain K of each loop (x: nose up accelerates backwards)
LOOP_SIGN = {"roll": 1, "pitch": 1, "altitude": 1, "x": -1, "y": 1}
_NAN = float("nan")
_G = 9.80665


class Phase(Enum):
    SETTLE = "settle"
    EXCITE = "excite"
    DONE = "done"
    ABORTED = "aborted"


@dataclass(frozen=True, slots=True)
class SafetyEnvelope:
    """Limits of one experiment; altitude and lateral excursions are from the position at
    the start of the excitation, tilt is from level."""

    max_angle_rad: float = 0.35  # |roll|, |pitch| of the attitude estimate, every loop
    max_altitude_excursion_m: float = 0.5
    max_lateral_excursion_m: float = 3.0  # horizontal distance
    max_duration_s: float = 30.0  # settle + excitation
    # |u| (relay level + bias compensation): command units, or rad of tilt for x / y
    max_relay_amplitude: float = 0.15
    max_sample_gap_s: float = 0.05  # on the loop's stream, and staleness of the others

    def __post_init__(self) -> None:
        for name in ("max_angle_rad", "max_altitude_excursion_m", "max_lateral_excursion_m",
                     "max_duration_s", "max_relay_amplitude", "max_sample_gap_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ConfigError(f"envelope.{name} must be finite and > 0, got {v!r}")


@dataclass(frozen=True, slots=True)
class AltitudeHold:
    """The service's own altitude hold while roll / pitch / x / y are injected through
    setpoints that must carry a collective thrust (PX4 attitude or rate setpoints; an
    ArduPilot thrust-as-thrust test): the identified altitude loop's PD (derivative on the
    measurement) around the hover collective learned in the settle phase, plus a slow
    integral on that hover collective::

        thrust = (hover + i + kc (z_up_ref - z_up) - kc td v_up) * c0 / c,
        di/dt  = kc (z_up_ref - z_up) / ti_s

    ``c = cos(roll) cos(pitch)`` (``c0`` at the start): the vertical share of the thrust kept
    as the vehicle tilts. ``|i + PD| <= max_correction``. ``kc`` (collective per m) and
    ``td_s`` come from :meth:`from_model` (the identified altitude model)."""

    kc: float  # normalised collective per m of height error
    td_s: float
    ti_s: float = 4.0  # integral time of the hover-collective correction
    max_correction: float = 0.15  # |collective - hover| at most
    min_cos: float = 0.7  # the tilt compensation stops here

    def __post_init__(self) -> None:
        for name in ("kc", "ti_s", "max_correction", "min_cos"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ConfigError(f"altitude_hold.{name} must be finite and > 0, got {v!r}")
        if not (math.isfinite(self.td_s) and self.td_s >= 0):
            raise ConfigError(f"altitude_hold.td_s must be finite and >= 0, got {self.td_s!r}")

    @classmethod
    def from_model(cls, model, bandwidth_rad_s: float = 3.0, **kw) -> AltitudeHold:
        """A gentle PD for the identified altitude model (a SOIPTD, collective -> height:
        paper eq. siso_altitude): crossover at ``bandwidth_rad_s``, the derivative time
        ``1.5 / bandwidth`` (56 deg of lead there), ``kc`` from the model's gain at the
        crossover. Not the class's optimal PD: that one is tuned for the relay's fast loop
        (the simulated vehicles': kc 12.8 collective per m, phase margin 12 deg) and, closed
        on a position source with its latency, it oscillated bang-bang at the correction
        limit on PX4, which kept the roll / pitch relays from steady cycles. At 3 rad/s a
        factor-2 gain error moves the crossover by 1.4x, far below the loop's delays."""
        w = float(bandwidth_rad_s)
        if not (math.isfinite(w) and w > 0):
            raise ConfigError(f"bandwidth_rad_s must be finite and > 0, got {w!r}")
        k = abs(float(model.K))
        if not (math.isfinite(k) and k > 0):
            raise ConfigError(f"the altitude model's gain must be finite and non-zero: {k!r}")
        td = 1.5 / w
        mag = k / (w * math.hypot(1.0, w * model.T_drag_s) * math.hypot(1.0, w * model.T_prop_s))
        return cls(kc=1.0 / (mag * math.hypot(1.0, w * td)), td_s=td, **kw)


@dataclass(frozen=True, slots=True)
class ExperimentConfig:
    """One loop's experiment; :meth:`for_loop` gives per-loop defaults."""

    loop: str
    relay: MrftConfig
    envelope: SafetyEnvelope = field(default_factory=SafetyEnvelope)
    injection: str = ""  # "" = the loop's default (actuator; attitude for x / y)
    trim: float | None = None  # None: learned in the settle phase (module docstring)
    rate_hz: float = 1000.0  # relay grid = the classifier's sample rate
    cycles: CycleConfig = field(default_factory=CycleConfig)  # steadiness (the manifest's)
    cycles_after_steady: int = 3  # further complete cycles recorded once steady
    # or fewer, at least min_cycles_after_steady, once the steady run spans this long (0 =
    # off): gusts average out over time, not over cycles, so a slow loop's few long cycles
    # hold as much of them as a fast loop's many short ones
    record_after_steady_s: float = 0.0
    min_cycles_after_steady: int = 3
    # the relay goes on, once its steady run is complete, until this much excitation is in
    # (0 = off): the refinement fits every cycle past the start-up, and in gusts a steady
    # run of a fast loop is over in 1-2 s (identification.plan)
    min_excite_s: float = 0.0
    # a horizontal drift past this fraction of the envelope's lateral excursion ends the
    # loop without ending the test (a gust the relay and the holds cannot stem: the loop
    # can be flown again); 0 = only the envelope's own, safety, abort
    drift_release_fraction: float = 2.0 / 3.0
    settle_min_s: float = 0.5  # quiet window: the output's peak-to-peak over it
    quiet_band: float = 0.02  # output units: max peak-to-peak over the quiet window
    max_settle_s: float = 5.0
    peak_band_fraction: float = 0.1  # of the last cycle's half peak-to-peak
    band_noise_factor: float = 3.0  # initial band (and floor): times the settle-phase noise (std)
    max_excite_cycles: int = 40  # no steady oscillation after this many cycles: abort
    max_bias_compensation: float = 0.5  # |relay bias compensation| <= this times h
    # x / y: position hold of the other horizontal axis (PD on its tilt), see _command
    off_axis_kp: float = 1.0  # (m/s^2) per m
    off_axis_kd: float = 1.5  # (m/s^2) per m/s
    off_axis_max_rad: float = 0.1
    velocity_tc_s: float = 0.05  # low-pass of the position differences (off-axis hold)
    # roll / pitch through body-rate setpoints: the other two axes get a rate from their
    # angle error (rad/s per rad; ArduCopter's ATC_ANG_*_P default 4.5), the other tilt's
    # reference from the same slow PD position hold: a zero rate there holds no angle, and
    # gusts would tilt the vehicle away
    off_axis_att_kp: float = 4.5
    # first-order low-pass of the loop's output before the relay (0 = off); it becomes part
    # of the identified loop (about tc more delay), see the module docstring
    output_lpf_tc_s: float = 0.0
    # roll / pitch: bound the drift along the relay axis (no position loop there while the
    # relay drives it): a slow PD on the position moves the relay's reference angle, at most
    # drift_hold_max_rad; its bandwidth (~sqrt(kp) rad/s) is far below the oscillation's, so
    # the identification sees a slow drift of the reference only. kp = 0: off
    # (kp 0.5 / kd 1.0 / 0.1 rad let the heavy preset's pitch drift 1.5 m in gusts with the
    # shift saturated: 2.0 / 2.4 / 0.2 identified it, the shift inside the tilt envelope)
    drift_hold_kp: float = 2.0  # (m/s^2) per m
    drift_hold_kd: float = 2.4  # (m/s^2) per m/s
    drift_hold_max_rad: float = 0.2
    drift_hold_tc_s: float = 0.5  # low-pass of the reference shift (keeps position noise out)
    # the service holds the altitude (thrust of Rate/AttitudeSetpoint) where the autopilot
    # does not: None = thrust None (the autopilot holds the height)
    altitude_hold: AltitudeHold | None = None
    # x / y: done at the first cycle end after excite_budget_s of excitation (at 1.5 times
    # it without one) once budget_min_cycles complete relay cycles are in, steady or not (in
    # gusts the position cycles of a relay on a near double integrator rarely agree;
    # identification.lateral_fit needs no steady cycles); done earlier when steady. 0 = off
    excite_budget_s: float = 0.0
    budget_min_cycles: int = 4
    # x / y: cancel the gusts on the relay's tilt: the disturbance observer's
    # (identification.lateral_observer, this bandwidth; 0 = off) acceleration beyond what the
    # trim balances, at most disturbance_ff_max_rad of tilt
    disturbance_ff_bw_rad_s: float = 0.0
    disturbance_ff_max_rad: float = 0.15
    # x / y: the relay axis' tilt command stays this far inside envelope.max_angle_rad (the
    # attitude loop overshoots a step a little; the envelope aborts on the measured tilt)
    tilt_command_margin_rad: float = 0.03
    # the release's hold: where the vehicle stops from its velocity at release, assuming
    # the autopilot's position P loop (about 1 / s on ArduPilot and PX4): pos + v * this
    release_stop_s: float = 1.0
    # roll / pitch through body-rate setpoints: once the classified segment is done, a
    # second relay segment at this beta (None = none): the same relay, another oscillation
    # frequency (ExperimentRecord.probe_switches_s; module docstring, "Probe segment")
    probe_beta: float | None = None
    probe_skip_cycles: int = 2  # start-up cycles of the probe (the new beta settling)
    probe_cycles: int = 6  # complete cycles recorded after them
    probe_max_s: float = 3.0  # the probe ends after this long, complete or not

    def __post_init__(self) -> None:
        if self.loop not in LOOPS:
            raise ConfigError(f"experiment.loop must be one of {LOOPS}, got {self.loop!r}")
        allowed = _LOOP_INJECTIONS[self.loop]
        if self.injection == "":
            object.__setattr__(self, "injection", allowed[0])
        elif self.injection not in allowed:
            raise ConfigError(f"experiment.injection for {self.loop} must be one of {allowed}, "
                              f"got {self.injection!r}")
        if not isinstance(self.relay, MrftConfig):
            raise ConfigError("experiment.relay must be an MrftConfig")
        if self.relay.h > self.envelope.max_relay_amplitude:
            raise ConfigError(f"experiment.relay.h = {self.relay.h:g} exceeds the envelope's "
                              f"max_relay_amplitude {self.envelope.max_relay_amplitude:g}")
        for name in ("rate_hz", "settle_min_s", "quiet_band", "max_settle_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"experiment.{name} must be finite and > 0, got {v!r}")
        if self.trim is not None and not math.isfinite(self.trim):
            raise ConfigError(f"experiment.trim must be finite or None, got {self.trim!r}")
        if self.cycles_after_steady < 0 or self.max_excite_cycles < 2:
            raise ConfigError("experiment: cycles_after_steady >= 0, max_excite_cycles >= 2")
        if not 0.0 <= self.drift_release_fraction < 1.0:
            raise ConfigError(f"experiment.drift_release_fraction must be in [0, 1), got "
                              f"{self.drift_release_fraction!r}")
        if not (math.isfinite(self.min_excite_s) and self.min_excite_s >= 0):
            raise ConfigError(f"experiment.min_excite_s must be finite and >= 0, got "
                              f"{self.min_excite_s!r}")
        if not (math.isfinite(self.record_after_steady_s) and self.record_after_steady_s >= 0
                and 0 <= self.min_cycles_after_steady <= self.cycles_after_steady):
            raise ConfigError("experiment: record_after_steady_s finite and >= 0, "
                              "0 <= min_cycles_after_steady <= cycles_after_steady")
        if not 0 <= self.peak_band_fraction < 1 or not self.band_noise_factor >= 0:
            raise ConfigError("experiment: 0 <= peak_band_fraction < 1, band_noise_factor >= 0")
        if not 0 <= self.max_bias_compensation <= 1:
            raise ConfigError("experiment.max_bias_compensation must be in [0, 1]")
        for name in ("off_axis_kp", "off_axis_kd", "off_axis_max_rad", "off_axis_att_kp",
                     "output_lpf_tc_s",
                     "drift_hold_kp", "drift_hold_kd", "drift_hold_max_rad", "release_stop_s",
                     "drift_hold_tc_s", "excite_budget_s", "disturbance_ff_bw_rad_s",
                     "disturbance_ff_max_rad", "tilt_command_margin_rad"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"experiment.{name} must be finite and >= 0, got {v!r}")
        if (self.excite_budget_s > 0 or self.disturbance_ff_bw_rad_s > 0) and \
                self.loop not in LATERAL_LOOPS:
            raise ConfigError("experiment.excite_budget_s and disturbance_ff_bw_rad_s are for "
                              "the lateral loops (x, y)")
        if self.budget_min_cycles < 2:
            raise ConfigError("experiment.budget_min_cycles must be >= 2")
        if self.altitude_hold is not None:
            if not isinstance(self.altitude_hold, AltitudeHold):
                raise ConfigError("experiment.altitude_hold must be an AltitudeHold or None")
            if self.injection not in ("rate", "attitude"):
                raise ConfigError(f"experiment.altitude_hold needs a rate or attitude "
                                  f"injection (the setpoint's thrust), not {self.injection!r}")
        if not (math.isfinite(self.velocity_tc_s) and self.velocity_tc_s > 0):
            raise ConfigError(f"experiment.velocity_tc_s must be > 0, got {self.velocity_tc_s!r}")
        if self.probe_beta is not None:
            if self.injection != "rate":
                raise ConfigError("experiment.probe_beta is for body-rate injection (the "
                                  f"open-loop fit from the motor outputs), not {self.injection!r}")
            if not (math.isfinite(self.probe_beta) and -1.0 < self.probe_beta < 1.0):
                raise ConfigError(f"experiment.probe_beta must be in (-1, 1), got "
                                  f"{self.probe_beta!r}")
            if self.probe_skip_cycles < 0 or self.probe_cycles < 2:
                raise ConfigError("experiment: probe_skip_cycles >= 0, probe_cycles >= 2")
            if not (math.isfinite(self.probe_max_s) and self.probe_max_s > 0):
                raise ConfigError(f"experiment.probe_max_s must be > 0, got {self.probe_max_s!r}")

    @classmethod
    def for_loop(cls, loop: str, relay: MrftConfig, **kw) -> ExperimentConfig:
        """Defaults per loop: the quiet band (peak-to-peak over the quiet window) is 0.03 rad
        for attitude, 0.05 m for altitude, 0.1 m for lateral; relay amplitude limit 0.15
        (command), 0.2 rad (tilt) or 1.0 rad/s (body rate)."""
        quiet = {"roll": 0.03, "pitch": 0.03, "altitude": 0.05, "x": 0.1, "y": 0.1}
        if loop in quiet:
            kw.setdefault("quiet_band", quiet[loop])
        if "envelope" not in kw and loop in LATERAL_LOOPS:
            kw["envelope"] = SafetyEnvelope(max_relay_amplitude=0.2)
        elif "envelope" not in kw and kw.get("injection") == "rate":
            kw["envelope"] = SafetyEnvelope(max_relay_amplitude=1.0)
        return cls(loop=loop, relay=relay, **kw)


# ---------------------------------------------------------------------------- outputs
@dataclass(frozen=True, slots=True)
class ActuatorSetpoint:
    """Normalised actuator controls (SET_ACTUATOR_CONTROL_TARGET group 0): roll, pitch, yaw
    in -1..1 (unit-factor mixer), thrust 0..1; NaN = left to the autopilot."""

    roll: float = _NAN
    pitch: float = _NAN
    yaw: float = _NAN
    thrust: float = _NAN

    def as_controls(self) -> tuple[float, float, float, float]:
        return (self.roll, self.pitch, self.yaw, self.thrust)


@dataclass(frozen=True, slots=True)
class RateSetpoint:
    """Body-rate target (SET_ATTITUDE_TARGET, attitude ignored, all three rates given);
    ``thrust=None``: the autopilot holds height."""

    body_rates_frd_rad_s: tuple[float, float, float]
    thrust: float | None = None


@dataclass(frozen=True, slots=True)
class AttitudeSetpoint:
    """Attitude target (SET_ATTITUDE_TARGET); ``thrust=None``: the autopilot holds height."""

    q_ned_from_body: tuple[float, float, float, float]
    thrust: float | None = None


@dataclass(frozen=True, slots=True)
class HoldTarget:
    """Where to hold after a release (world NED) and the heading: the position where the
    vehicle stops from its velocity at the release (``release_pos_ned_m +
    vel_ned_m_s * release_stop_s``, horizontal only), so that the autopilot's position loop
    starts with the velocity the vehicle has instead of braking it towards the release
    point."""

    pos_ned_m: tuple[float, float, float]
    yaw_rad: float
    vel_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)  # at the release
    release_pos_ned_m: tuple[float, float, float] | None = None


@dataclass(frozen=True, slots=True)
class Hold:
    """Inject nothing: the autopilot flies (settle phase)."""


@dataclass(frozen=True, slots=True)
class Release:
    """Stop injecting and hand control back now; ``reason`` is '' when done.

    What the caller must send, so that no caller improvises it: ``clear_override`` (an
    actuator override was injected: send one with every channel NaN), then a position hold
    at ``hold`` (None: no position is known, level the attitude and hold the height).
    ``safety``: the abort ends the whole test (an envelope breach, a mode change, data that
    cannot be trusted), not just this loop (no steady oscillation, no quiet start, the
    duration spent: the next loop may still run)."""

    reason: str = ""
    clear_override: bool = False
    hold: HoldTarget | None = None
    safety: bool = False


Setpoint = ActuatorSetpoint | RateSetpoint | AttitudeSetpoint | Hold | Release


@dataclass(frozen=True)
class ExperimentRecord:
    """What identification needs, on the relay grid: ``y`` (output minus reference), ``u``
    (relay output as applied, before trim and loop sign), relay ``sign``, ``dt_s``, and the
    relay settings as they ran (final peak band)."""

    loop: str
    y: NDArray[np.float64]
    u: NDArray[np.float64]
    sign: NDArray[np.int8]
    dt_s: float
    relay: MrftConfig
    loop_sign: int  # applied input = trim + loop_sign * u
    trim: float
    reference: float
    t_start_us: int  # first grid tick (sample time)
    cycles: int  # complete relay cycles
    steady_cycle: int | None  # cycles recorded up to the first steady one
    excite_s: float
    settle_s: float
    # tilt (rad), altitude (m), lateral (m) over the run; reference_offset_rad: the largest
    # shift of the relay's reference angle by the drift hold (roll / pitch)
    max_excursion: dict[str, float]
    window_start: int = 0  # sample index: identification window (see :meth:`window`)
    injection: str = "actuator"
    # raw streams during the excitation, at their own stamps (module docstring):
    # (t_us, output - reference); (t_us, thrust, roll, pitch) unmixed motor outputs;
    # (t_us, p, q, r) body rates of the IMU
    output_series: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    command_series: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 4)))
    gyro_series: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 4)))
    # x / y: (t_us, roll, pitch) of the attitude estimate during the excitation (the
    # lateral fit's inner-loop output and the tilt that drives the position)
    tilt_series: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
    budget_done: bool = False  # x / y: ended by excite_budget_s (not by steady cycles)
    # x / y: (t_us, tilt) the relay axis' tilt command (trim + loop_sign u + the gust
    # feedforward, clamped) at the stamp of each sample that set it: the lateral fit's
    # inner-loop input, a staircase
    applied_series: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    # the probe segment (rate injection; module docstring): its beta and the times (s, the
    # stamps' clock) of its -h -> +h switches, start-up cycles included; y / u / sign and
    # relay are the classified segment's only, the raw series above span both
    probe_beta: float | None = None
    probe_switches_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))

    def window(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int8]]:
        """``(y, u, sign)`` from ``window_start`` on: the steady-cycle detection of the
        identification finds the run the experiment completed on as its first (the cycles
        before a disturbed one are cut, the relay's start-up cycles kept in front)."""
        k = self.window_start
        return self.y[k:], self.u[k:], self.sign[k:]


# ---------------------------------------------------------------------------- helpers
def _finite(*vals: float) -> bool:
    return all(v - v == 0.0 for v in vals)


# ---------------------------------------------------------------------------- the machine
class MrftExperiment:
    """The experiment of one loop (see the module docstring)."""

    def __init__(self, config: ExperimentConfig) -> None:
        self.config = config
        c = config
        self.loop = c.loop
        self.injection = c.injection
        self.loop_sign = LOOP_SIGN[c.loop]
        self.dt_s = 1.0 / c.rate_hz
        self._dt_us = 1e6 / c.rate_hz
        env = c.envelope
        limit = env.max_relay_amplitude
        if c.relay.output_limit > 0:
            limit = min(limit, c.relay.output_limit)
        self._relay_cfg = replace(c.relay, output_limit=limit)
        # |comp| + h <= the output limit: the clamp never cuts a relay level (the classifier
        # and the identification's simulation expect two levels 2 h apart)
        self._comp_max = max(0.0, min(c.max_bias_compensation * c.relay.h, limit - c.relay.h))
        self._gap_us = env.max_sample_gap_s * 1e6
        self.phase = Phase.SETTLE
        self.reason = ""
        self._out: Setpoint = Hold()
        # stream state: last time per stream, last values
        self._last_t: dict[str, int] = {}
        self._t_first: int | None = None
        self._att: tuple[float, float, float] | None = None  # roll, pitch, yaw
        self._pos: tuple[float, float, float] | None = None
        self._pos_t: int | None = None
        self._lpf: float | None = None
        self._lpf_t: int | None = None
        self._vel: tuple[float, ...] = (0.0, 0.0, 0.0)  # NED, low-passed differences
        self._start_pos: tuple[float, float, float] | None = None
        # settle statistics
        self._win: list[tuple[int, float]] = []  # (t_us, y) over the quiet window
        self._cmd: list[tuple[int, float]] = []  # (t_us, autopilot command of the axis)
        self._target_thrust: list[tuple[int, float]] = []  # (t_us, ATTITUDE_TARGET thrust)
        # raw series during the excitation (ExperimentRecord.output_series ...)
        self._out_series: list[tuple[float, float]] = []
        self._cmd_series: list[tuple[float, float, float, float]] = []
        self._gyro_series: list[tuple[float, float, float, float]] = []
        self._tilt_series: list[tuple[float, float, float]] = []
        self._budget_done = False
        self._applied: list[tuple[float, float]] = []  # (t_us, relay axis tilt command)
        self._last_tilt = 0.0
        # x / y gust feedforward (config.disturbance_ff_bw_rad_s > 0)
        # (and on the other horizontal axis, added to its position hold)
        self._obs: LateralObserver | None = None
        self._obs_off: LateralObserver | None = None
        if c.loop in LATERAL_LOOPS and c.disturbance_ff_bw_rad_s > 0:
            ax = 0 if c.loop == "x" else 1
            self._obs = LateralObserver(ax, c.disturbance_ff_bw_rad_s)
            self._obs_off = LateralObserver(1 - ax, c.disturbance_ff_bw_rad_s)
        self._d0 = self._d0_off = 0.0  # the disturbances the trim / hold angles balance
        self._ff = 0.0  # feedforward tilt on the relay axis, rad
        self._ff_off = 0.0  # feedforward acceleration / g on the other axis (world)
        self._max_ff = 0.0
        self._tilt: list[tuple[int, float, float]] = []  # (t_us, roll, pitch) for x / y trim
        # excitation
        self._relay: MrftBatch | None = None
        # the probe segment: grid index of its first tick, its up-switch indices, and the
        # classified segment's relay settings (the record's)
        self._probe_k0: int | None = None
        self._probe_ups: list[int] = []
        self._main_relay_cfg: MrftConfig | None = None
        self._main_cycles = 0
        self._y: list[float] = []
        self._u: list[float] = []
        self._sign: list[int] = []
        self._t0: int = 0
        self._k = 0
        self.trim = _NAN
        self.reference = _NAN
        self._hold_angles = (0.0, 0.0, 0.0)
        self._ups: list[int] = []  # sample index of each -h -> +h switch
        self._periods: list[float] = []  # per complete cycle
        self._amps: list[float] = []
        self._win_cycle = 0  # first cycle of the identification window
        self._run_complete = False  # the window's steady run is in (min_excite_s pending)
        self._band_floor = 0.0
        self._cycles_seen = 0
        self._steady_at: int | None = None
        self._max = {"tilt_rad": 0.0, "altitude_m": 0.0, "lateral_m": 0.0}
        # drift hold (roll / pitch): offset of the relay's reference angle, rad
        self._ref_off = 0.0
        self._drift_t: int | None = None
        self._max_ref_off = 0.0
        # altitude hold (config.altitude_hold): hover collective, integral, tilt at start
        self._coll: list[tuple[int, float]] = []  # (t_us, motor collective) in settle
        self._hover = _NAN
        self._alt_i = 0.0
        self._alt_t: int | None = None
        self._c0 = 1.0

    # ------------------------------------------------------------------ operator / caller
    @property
    def active(self) -> bool:
        return self.phase in (Phase.SETTLE, Phase.EXCITE)

    @property
    def excursions(self) -> dict[str, float]:
        """Largest tilt (rad), altitude and lateral excursion (m) so far (live)."""
        return self._max

    @property
    def setpoint(self) -> Setpoint:
        """The current command (what the last sample returned)."""
        return self._out

    def abort(self, reason: str = "operator abort") -> Release:
        """Abort at once (operator); returns the release."""
        return self._abort(reason or "operator abort", safety=False)

    def report_mode(self, guided: bool, mode: str = "") -> Setpoint:
        """The caller reports the autopilot mode; leaving the external-control mode aborts."""
        if self.active and not guided:
            return self._abort(f"mode change: autopilot left the external-control mode"
                               f"{' (' + mode + ')' if mode else ''}")
        return self._out

    # ------------------------------------------------------------------ samples
    def step(self, sample) -> Setpoint:
        """Feed one sample; returns the setpoint to apply now."""
        if not self.active:
            return self._out
        if isinstance(sample, AttitudeSample):
            return self._on_attitude(sample)
        if isinstance(sample, PositionSample):
            return self._on_position(sample)
        if isinstance(sample, CommandSample):
            return self._on_command(sample)
        if isinstance(sample, ImuSample):
            if self.phase == Phase.EXCITE:
                g = sample.gyro_frd_rad_s
                if _finite(*g):
                    self._gyro_series.append((float(sample.t_us), float(g[0]), float(g[1]),
                                              float(g[2])))
            return self._out  # not used by the relay
        if isinstance(sample, TargetSample):
            if self.phase == Phase.SETTLE and _finite(sample.thrust):
                self._target_thrust.append((int(sample.t_us), float(sample.thrust)))
            return self._out
        raise InputError(f"experiment: unsupported sample type {type(sample).__name__}")

    def _clock(self, stream: str, t_us: int) -> bool:
        """Per-stream time checks; False when the experiment aborted."""
        try:
            t = int(t_us)
        except (TypeError, ValueError):
            self._abort(f"{stream} sample with a bad timestamp {t_us!r}")
            return False
        last = self._last_t.get(stream)
        if last is not None:
            if t < last:
                self._abort(f"{stream} timestamps went backwards ({last} -> {t} us)")
                return False
            if t - last > self._gap_us and self._is_primary(stream):
                self._abort(f"{stream} sample gap {(t - last) * 1e-3:.1f} ms > "
                            f"{self._gap_us * 1e-3:.1f} ms")
                return False
        self._last_t[stream] = t
        if self._t_first is None:
            self._t_first = t
        elif (t - self._t_first) * 1e-6 > self.config.envelope.max_duration_s:
            self._abort(f"max duration {self.config.envelope.max_duration_s:g} s exceeded",
                        safety=False)
            return False
        return True

    def _is_primary(self, stream: str) -> bool:
        return stream == ("attitude" if self.loop in ATTITUDE_LOOPS else "position")

    def _on_attitude(self, s: AttitudeSample) -> Setpoint:
        q = s.q_ned_from_body
        if len(q) != 4 or not _finite(*q):
            return self._abort("non-finite attitude sample")
        n = math.sqrt(sum(c * c for c in q))
        if not 0.5 < n < 1.5:
            return self._abort(f"attitude sample is not a unit quaternion (norm {n:.3g})")
        if not self._clock("attitude", s.t_us):
            return self._out
        att = euler_from_quat(tuple(c / n for c in q))
        self._att = att
        tilt = max(abs(att[0]), abs(att[1]))
        self._max["tilt_rad"] = max(self._max["tilt_rad"], tilt)
        if tilt > self.config.envelope.max_angle_rad:
            return self._abort(f"tilt {math.degrees(tilt):.1f} deg beyond the envelope "
                               f"{math.degrees(self.config.envelope.max_angle_rad):.1f} deg")
        if self.loop in LATERAL_LOOPS:
            if self.phase == Phase.SETTLE:
                self._tilt.append((int(s.t_us), att[0], att[1]))
            elif self.phase == Phase.EXCITE:
                self._tilt_series.append((float(s.t_us), att[0], att[1]))
            if self._obs is not None and self._obs_off is not None:
                qn = tuple(c / n for c in q)
                self._obs.on_attitude(int(s.t_us), qn)
                self._obs_off.on_attitude(int(s.t_us), qn)
        if self.loop in ATTITUDE_LOOPS:
            return self._on_output(int(s.t_us), att[0] if self.loop == "roll" else att[1])
        return self._check_stale(int(s.t_us))

    def _on_position(self, s: PositionSample) -> Setpoint:
        p = s.pos_ned_m
        if len(p) != 3 or not _finite(*p):
            return self._abort("non-finite position sample")
        if not self._clock("position", s.t_us):
            return self._out
        p = (float(p[0]), float(p[1]), float(p[2]))
        prev, t_prev = self._pos, self._pos_t
        if prev is not None and t_prev is not None and s.t_us > t_prev:
            dt = (s.t_us - t_prev) * 1e-6
            a = dt / (self.config.velocity_tc_s + dt)
            self._vel = tuple(v + a * ((pn - po) / dt - v)
                              for v, pn, po in zip(self._vel, p, prev, strict=True))
        self._pos, self._pos_t = p, int(s.t_us)
        if self._start_pos is not None:
            env = self.config.envelope
            dz = abs(p[2] - self._start_pos[2])
            dxy = math.hypot(p[0] - self._start_pos[0], p[1] - self._start_pos[1])
            self._max["altitude_m"] = max(self._max["altitude_m"], dz)
            self._max["lateral_m"] = max(self._max["lateral_m"], dxy)
            if dz > env.max_altitude_excursion_m:
                return self._abort(f"altitude excursion {dz:.2f} m beyond the envelope "
                                   f"{env.max_altitude_excursion_m:g} m")
            if dxy > env.max_lateral_excursion_m:
                return self._abort(f"lateral excursion {dxy:.2f} m beyond the envelope "
                                   f"{env.max_lateral_excursion_m:g} m")
            soft = self.config.drift_release_fraction * env.max_lateral_excursion_m
            if soft > 0 and dxy > soft and self.phase == Phase.EXCITE:
                return self._abort(f"drifted {dxy:.2f} m in the wind (the envelope's "
                                   f"{env.max_lateral_excursion_m:g} m is near): released "
                                   "before it", safety=False)
            if self.phase == Phase.EXCITE:
                self._update_holds(int(s.t_us))
        if self.loop == "altitude":
            return self._on_output(int(s.t_us), -p[2])
        if self.loop in LATERAL_LOOPS:
            if self._obs is not None and self._obs_off is not None:
                self._obs.on_position(int(s.t_us), p[self._obs.axis])
                self._obs_off.on_position(int(s.t_us), p[self._obs_off.axis])
                self._update_ff()
            return self._on_output(int(s.t_us), p[0] if self.loop == "x" else p[1])
        return self._check_stale(int(s.t_us))

    def _update_ff(self) -> None:
        """The gust feedforward: the tilt that cancels the observer's disturbance beyond
        what the trim's lean balances (+pitch accelerates -x, +roll accelerates +y)."""
        if self.phase != Phase.EXCITE or self._obs is None:
            return
        dd = self._obs.disturbance - self._d0  # wanted: -dd of acceleration
        ff = dd / _G if self.loop == "x" else -dd / _G
        lim = self.config.disturbance_ff_max_rad
        self._ff = lim if ff > lim else (-lim if ff < -lim else ff)
        self._max_ff = max(self._max_ff, abs(self._ff))
        if self._obs_off is not None:  # the other axis: wanted acceleration -dd, over g
            off = -(self._obs_off.disturbance - self._d0_off) / _G
            self._ff_off = lim if off > lim else (-lim if off < -lim else off)
            self._max_ff = max(self._max_ff, abs(self._ff_off))

    def _on_command(self, s: CommandSample) -> Setpoint:
        if self.phase == Phase.EXCITE:
            if _finite(s.thrust, s.roll, s.pitch):
                self._cmd_series.append((float(s.t_us), float(s.thrust), float(s.roll),
                                         float(s.pitch)))
            return self._out
        if self.phase != Phase.SETTLE:
            return self._out
        if self.config.altitude_hold is not None and _finite(s.thrust):
            self._coll.append((int(s.t_us), float(s.thrust)))
        if self.loop in LATERAL_LOOPS:
            return self._out
        v = {"roll": s.roll, "pitch": s.pitch, "altitude": s.thrust}[self.loop]
        if not _finite(v):
            return self._abort("non-finite command sample")
        self._cmd.append((int(s.t_us), float(v)))
        return self._out

    def _update_holds(self, t_us: int) -> None:
        """Per position sample while excited: the relay axis' drift hold (roll / pitch) and
        the altitude hold's integral."""
        c = self.config
        p, p0 = self._pos, self._start_pos
        assert p is not None and p0 is not None
        if self.loop in ATTITUDE_LOOPS and c.drift_hold_kp > 0:
            # +roll accelerates +y (east), +pitch accelerates -x (north)
            i, s = (1, 1.0) if self.loop == "roll" else (0, -1.0)
            acc = c.drift_hold_kp * (p0[i] - p[i]) - c.drift_hold_kd * self._vel[i]
            lim = c.drift_hold_max_rad
            off = s * acc / _G
            off = lim if off > lim else (-lim if off < -lim else off)
            if self._drift_t is not None and t_us > self._drift_t:
                dt = (t_us - self._drift_t) * 1e-6
                a = 1.0 - math.exp(-dt / c.drift_hold_tc_s) if c.drift_hold_tc_s > 0 else 1.0
                self._ref_off += a * (off - self._ref_off)
            self._drift_t = t_us
            self._max_ref_off = max(self._max_ref_off, abs(self._ref_off))
        hold = c.altitude_hold
        if hold is not None:
            if self._alt_t is not None and t_us > self._alt_t:
                e = p[2] - p0[2]  # height error up = (-z_ref) - (-z) = z - z_ref (NED)
                i = self._alt_i + hold.kc * e * (t_us - self._alt_t) * 1e-6 / hold.ti_s
                m = hold.max_correction
                self._alt_i = m if i > m else (-m if i < -m else i)
            self._alt_t = t_us

    def _hold_thrust(self) -> float | None:
        """The altitude hold's collective (:class:`AltitudeHold`), None without one."""
        hold = self.config.altitude_hold
        if hold is None:
            return None
        p, p0 = self._pos, self._start_pos
        corr = self._alt_i
        if p is not None and p0 is not None:
            # height up error and vertical velocity up (NED z down)
            corr += hold.kc * (p[2] - p0[2]) + hold.kc * hold.td_s * self._vel[2]
        m = hold.max_correction
        corr = m if corr > m else (-m if corr < -m else corr)
        cos_now = 1.0
        if self._att is not None:
            cos_now = max(hold.min_cos, math.cos(self._att[0]) * math.cos(self._att[1]))
        return min(1.0, max(0.0, (self._hover + corr) * self._c0 / cos_now))

    def _check_stale(self, t_us: int) -> Setpoint:
        """The streams the loop needs must stay fresh while the relay runs."""
        if self.phase != Phase.EXCITE:
            return self._out
        need = ["attitude", "position"]
        for stream in need:
            last = self._last_t.get(stream)
            if last is None or t_us - last > self._gap_us:
                if last is None and stream == "position" and self.loop in ATTITUDE_LOOPS:
                    continue  # attitude loops run without a position source
                return self._abort(f"{stream} samples missing for more than "
                                   f"{self._gap_us * 1e-3:.0f} ms")
        return self._out

    # ------------------------------------------------------------------ the loop output
    def _on_output(self, t_us: int, y: float) -> Setpoint:
        if self.phase == Phase.EXCITE:
            self._out_series.append((float(t_us), y - self.reference))
        tc = self.config.output_lpf_tc_s
        if tc > 0:  # first-order low-pass of the loop's output (exact for the sample interval)
            last = self._lpf_t
            if self._lpf is None or last is None:
                self._lpf = y
            elif t_us > last:
                self._lpf += (1.0 - math.exp(-(t_us - last) * 1e-6 / tc)) * (y - self._lpf)
            self._lpf_t = t_us
            y = self._lpf
        if self.phase == Phase.SETTLE:
            return self._settle(t_us, y)
        stale = self._check_stale(t_us)
        if not self.active:
            return stale
        return self._excite(t_us, y)

    def _settle(self, t_us: int, y: float) -> Setpoint:
        c = self.config
        self._win.append((t_us, y))
        win_us = c.settle_min_s * 1e6
        while self._win and t_us - self._win[0][0] > win_us:
            self._win.pop(0)
        assert self._t_first is not None
        elapsed = (t_us - self._t_first) * 1e-6
        if elapsed < c.settle_min_s:
            return self._out
        ys = np.array([v for _, v in self._win])
        if np.ptp(ys) <= c.quiet_band and self._start_ready():
            self._start(t_us, y, ys)
            return self._out
        if elapsed > c.max_settle_s:
            return self._abort(f"no quiet start within {c.max_settle_s:g} s (output "
                               f"peak-to-peak {np.ptp(ys):.3g} > {c.quiet_band:g} over "
                               f"{c.settle_min_s:g} s)", safety=False)
        return self._out

    def _start_ready(self) -> bool:
        if self._att is None:
            return False
        return self._pos is not None or self.loop in ATTITUDE_LOOPS

    def _start(self, t_us: int, y: float, ys: NDArray) -> None:
        c = self.config
        t_lo = t_us - c.settle_min_s * 1e6
        if c.trim is not None:
            trim = float(c.trim)
        elif self.injection == "rate":
            trim = 0.0  # zero body rate holds the attitude
        elif self.injection == "thrust" and self._target_thrust:
            tt = [v for t, v in self._target_thrust if t >= t_lo] or [
                v for _, v in self._target_thrust]
            trim = float(np.mean(tt))
        elif self.loop in LATERAL_LOOPS:
            tl = [(r, p) for t, r, p in self._tilt if t >= t_lo] or [self._att[:2]]
            arr = np.array(tl)
            trim = float(np.mean(arr[:, 1] if self.loop == "x" else arr[:, 0]))
        else:
            cmd = [v for t, v in self._cmd if t >= t_lo] or [v for _, v in self._cmd]
            if cmd:
                trim = float(np.mean(cmd))
            elif self.loop == "altitude":
                self._abort("no command samples to learn the hover collective (trim); "
                            "give experiment.trim", safety=False)
                return
            else:
                trim = 0.0
        self.trim = trim
        if c.altitude_hold is not None:
            tt = [v for t, v in self._target_thrust if t >= t_lo] or [
                v for _, v in self._target_thrust]
            if not tt:  # no ATTITUDE_TARGET thrust: the motor collective
                tt = [v for t, v in self._coll if t >= t_lo] or [v for _, v in self._coll]
            if not tt:
                self._abort("altitude hold: no thrust target or command samples to learn "
                            "the hover collective in the settle phase", safety=False)
                return
            self._hover = float(np.mean(tt))
            if self._pos is None:
                self._abort("altitude hold: no position samples", safety=False)
                return
        # attitude: the mean angle over the quiet window (the lean the autopilot holds, so
        # the relay does not start the vehicle drifting); position: the last sample
        self.reference = float(np.mean(ys)) if self.loop in ATTITUDE_LOOPS else y
        assert self._att is not None
        roll, pitch, yaw = self._att
        if self.loop in LATERAL_LOOPS:
            tl = [(r, p) for t, r, p in self._tilt if t >= t_lo] or [(roll, pitch)]
            arr = np.array(tl)
            self._hold_angles = (float(np.mean(arr[:, 0])), float(np.mean(arr[:, 1])), yaw)
        else:
            self._hold_angles = (roll, pitch, yaw)
        # initial peak band from the settle-phase noise (detrended by first differences)
        noise = float(np.std(np.diff(ys)) / math.sqrt(2)) if ys.size > 2 else 0.0
        band = c.band_noise_factor * noise
        self._band_floor = band  # the adapted band never drops below the noise (chatter)
        self._relay_cfg = replace(self._relay_cfg, peak_noise_band=band)
        self._relay = MrftBatch(self._relay_cfg, 1, self.dt_s)
        self._start_pos = self._pos if self._pos is not None else None
        if self._obs is not None:  # the disturbances the trim's and the hold's leans balance
            self._d0 = _G * math.tan(trim) * (1.0 if self.loop == "x" else -1.0)
            h_roll, h_pitch, _ = self._hold_angles
            self._d0_off = (-_G * math.tan(h_roll) if self.loop == "x"
                            else _G * math.tan(h_pitch))
        self._c0 = max(0.7, math.cos(roll) * math.cos(pitch))
        self._t0 = t_us
        self._k = 0
        self.phase = Phase.EXCITE
        self._excite(t_us, y)

    def _excite(self, t_us: int, y: float) -> Setpoint:
        relay = self._relay
        assert relay is not None
        c = self.config
        e_sign = 1.0  # relay on e = r - y of the positive-gain loop (input carries the sign)
        u = 0.0
        ticks = 0
        while self._t0 + self._k * self._dt_us <= t_us + 1e-6:
            yr = y - self.reference - self._ref_off  # the drift hold moves the reference
            u = float(relay.step(e_sign * -yr)[0])
            # the bias compensation integrates the duty cycle: a disturbance larger than the
            # relay (a gust) would wind it past h and the relay could no longer reverse
            cmax = self._comp_max
            if abs(relay.compensation[0]) > cmax:
                relay.compensation[0] = cmax if relay.compensation[0] > 0 else -cmax
                # this tick's output too: a cycle's levels are one constant each (the
                # features and the identification's simulation expect two levels)
                u = float(relay.compensation[0] + relay.config.h * relay.sign[0])
            self._y.append(yr)
            self._u.append(u)

            self._sign.append(int(relay.sign[0]))
            self._k += 1
            ticks += 1
            if len(self._sign) >= 2 and self._sign[-2] < 0 < self._sign[-1]:
                self._on_up_switch()
                if not self.active:
                    return self._out
        if ticks == 0:
            return self._out
        if relay.abort[0]:
            return self._abort(f"relay aborted: {relay.abort_reasons[0]}")
        self._out = self._command(u)
        if self.loop in LATERAL_LOOPS and isinstance(self._out, AttitudeSetpoint):
            # the tilt as commanded now, at the stamp of the sample it answers (a slow
            # position source applies the relay's switches late: the grid would not say)
            self._applied.append((float(t_us), self._last_tilt))
        if (c.excite_budget_s > 0 and self._k * self.dt_s >= 1.5 * c.excite_budget_s
                and self._cycles_seen >= c.budget_min_cycles):
            return self._end_on_budget()  # no cycle end came within half the budget more
        if self._probe_k0 is not None:
            if (self._k - self._probe_k0) * self.dt_s >= c.probe_max_s:
                return self._finish()  # the probe's time is up: what it recorded is kept
        elif self._cycles_seen >= c.max_excite_cycles:
            return self._abort(f"no {c.cycles_after_steady + 1} steady cycles in a row after "
                               f"{self._cycles_seen} relay cycles (disturbed or not periodic)",
                               safety=False)
        return self._out

    def _on_up_switch(self) -> None:
        """A -h -> +h switch (the newest sample): a cycle boundary. Update the peak band and
        look for an identifiable window."""
        c = self.config
        if self._probe_k0 is not None:
            self._probe_ups.append(len(self._sign) - 1)
            if len(self._probe_ups) - 1 >= c.probe_skip_cycles + c.probe_cycles:
                self._finish()
            return
        self._ups.append(len(self._sign) - 1)
        self._cycles_seen = len(self._ups) - 1
        if len(self._ups) < 2:
            return
        a, b = self._ups[-2], self._ups[-1]
        seg = np.asarray(self._y[a:b])
        amp = 0.5 * float(np.ptp(seg))
        self._periods.append((b - a) * self.dt_s)
        self._amps.append(amp)
        assert self._relay is not None
        if c.peak_band_fraction > 0 and amp > 0:
            band = max(self._band_floor, c.peak_band_fraction * amp)
            self._relay_cfg = replace(self._relay_cfg, peak_noise_band=band)
            self._relay.config = self._relay_cfg
        if (c.excite_budget_s > 0 and self._k * self.dt_s >= c.excite_budget_s
                and self._cycles_seen >= c.budget_min_cycles):
            self._end_on_budget()  # at a cycle's end: the fit gets complete cycles
            return
        if self._run_complete:  # the window is fixed; more cycles for the refinement
            if self._k * self.dt_s >= c.min_excite_s:
                self._done_exciting()
            return
        self._find_window()

    def _done_exciting(self) -> None:
        """The classified segment is complete: the probe next, if any, else done."""
        if self.config.probe_beta is not None:
            self._start_probe()
        else:
            self._finish()

    def _end_on_budget(self) -> Release:
        """x / y: the excitation budget is spent: done with the whole record as the window
        (the start-up cycles included; the lateral fit skips what it needs)."""
        self.phase = Phase.DONE
        self.reason = ""
        self._budget_done = True
        self._win_cycle = 0
        self._out = self._release("")
        return self._out

    def _find_window(self) -> None:
        """The identification's steady-cycle run on the cycles from the window's start:
        :func:`~dynest.identification.cycles.detect_steady_cycle`, then the following cycles
        while they stay within the period / amplitude tolerances of the first steady one (as
        ``identify.steady_cycle_run``). A cycle that breaks the run moves the window so that
        the next cycle is its first compared one. Done once ``cycles_after_steady + 1``
        cycles of one run are in, or ``min_cycles_after_steady + 1`` spanning
        ``record_after_steady_s``."""
        c = self.config
        cc = c.cycles
        if len(self._periods) - self._win_cycle < cc.skip_cycles + cc.steady_cycles + 1:
            return
        # a held output stream moves each switch by up to a sample (as the identification
        # will widen its check: identify.steady_cycle_run)
        stamps = [t for t, _ in self._out_series[-256:]]
        cc = held_stream_config(cc, stream_rate_hz(stamps), float(np.median(self._periods)))
        k0 = max(0, self._ups[self._win_cycle] - 1)  # keep the -h sample before the switch
        try:
            st = detect_steady_cycle(np.asarray(self._y[k0:]), np.asarray(self._sign[k0:]),
                                     self.dt_s, cc)
        except CycleError:
            return
        if self._steady_at is None:
            self._steady_at = self._win_cycle + st.cycles_to_steady
        first = st.cycles_to_steady - 1  # index of the steady cycle within the window
        per, amp = st.periods_s, st.amplitudes
        count = 1
        for k in range(first + 1, per.size):
            if (abs(per[k] / per[first] - 1) > cc.period_tolerance
                    or abs(amp[k] / amp[first] - 1) > cc.amplitude_tolerance):
                self._win_cycle = max(self._win_cycle + 1,
                                      self._win_cycle + k + 1 - cc.skip_cycles)
                self._find_window()
                return
            count += 1
        span_s = float(np.sum(per[first:first + count]))
        if count >= c.cycles_after_steady + 1 or (
                c.record_after_steady_s > 0 and count >= c.min_cycles_after_steady + 1
                and span_s >= c.record_after_steady_s):
            if self._k * self.dt_s < c.min_excite_s:
                self._run_complete = True  # keep the window; go on to min_excite_s
                return
            self._done_exciting()

    def _finish(self) -> Release:
        """Done: release (the excitation's end)."""
        self.phase = Phase.DONE
        self.reason = ""
        self._out = self._release("")
        return self._out

    def _start_probe(self) -> None:
        """The classified segment is complete: keep its relay settings for the record and go
        on with the probe's beta (module docstring, "Probe segment")."""
        assert self._relay is not None and self.config.probe_beta is not None
        self._main_relay_cfg = self._relay_cfg
        self._main_cycles = self._cycles_seen
        self._probe_k0 = len(self._sign)
        self._probe_ups = [len(self._sign) - 1]  # this -h -> +h switch starts its first cycle
        self._relay_cfg = replace(self._relay_cfg, beta=self.config.probe_beta)
        self._relay.config = self._relay_cfg

    def _command(self, u: float) -> Setpoint:
        """The setpoint for relay output ``u`` (already within +/- max_relay_amplitude)."""
        lim = self.config.envelope.max_relay_amplitude
        u = lim if u > lim else (-lim if u < -lim else u)
        v = self.trim + self.loop_sign * u
        inj = self.injection
        if inj == "rate":
            return RateSetpoint(self._rates_with_held_axes(v), self._hold_thrust())
        if inj == "thrust":
            # attitude held, plus the same slow PD position hold as the lateral loops' other
            # axis on both horizontal axes (with the attitude commanded the autopilot's
            # position loop is off, and a held lean drifts away in wind)
            roll, pitch, yaw = self._hold_angles
            ax, ay = self._hold_acc(0), self._hold_acc(1)
            amax = self.config.envelope.max_angle_rad
            pitch = min(amax, max(-amax, pitch - ax / _G))  # +pitch accelerates -x (north)
            roll = min(amax, max(-amax, roll + ay / _G))  # +roll accelerates +y (east)
            return AttitudeSetpoint(quat_from_euler(roll, pitch, yaw), min(1.0, max(0.0, v)))
        if self.loop == "roll":
            return ActuatorSetpoint(roll=min(1.0, max(-1.0, v)))
        if self.loop == "pitch":
            return ActuatorSetpoint(pitch=min(1.0, max(-1.0, v)))
        if self.loop == "altitude":
            return ActuatorSetpoint(thrust=min(1.0, max(0.0, v)))
        amax = self.config.envelope.max_angle_rad
        v = self._last_tilt = self._tilt_command(u)
        roll, pitch, yaw = self._hold_angles
        # the other horizontal axis: a slow PD position hold on its tilt (the autopilot's
        # position loop is off while the attitude is commanded), at most off_axis_max_rad
        c = self.config
        off = 0.0
        if self._pos is not None and self._start_pos is not None and c.off_axis_kp > 0:
            i = 1 if self.loop == "x" else 0
            acc = (c.off_axis_kp * (self._start_pos[i] - self._pos[i])
                   - c.off_axis_kd * self._vel[i])  # wanted acceleration, m/s^2
            off = acc / _G
            off = min(c.off_axis_max_rad, max(-c.off_axis_max_rad, off))
        off += self._ff_off  # the gust feedforward (0 when off)
        if self.loop == "x":
            pitch = v
            roll = min(amax, max(-amax, roll + off))  # +roll accelerates +y (east)
        else:
            roll = v
            pitch = min(amax, max(-amax, pitch - off))  # +pitch accelerates -x (north)
        return AttitudeSetpoint(quat_from_euler(roll, pitch, yaw), self._hold_thrust())

    def _tilt_command(self, u: float) -> float:
        """x / y: the relay axis' tilt for relay output ``u`` (already clamped to the relay
        amplitude): trim, loop sign, gust feedforward, inside the envelope's tilt by the
        margin."""
        c = self.config
        lim = max(0.0, c.envelope.max_angle_rad - c.tilt_command_margin_rad)
        v = self.trim + self.loop_sign * u + self._ff
        return lim if v > lim else (-lim if v < -lim else v)

    def _rates_with_held_axes(self, v: float) -> tuple[float, float, float]:
        """Body rates (FRD): ``v`` on the relay axis; the other tilt and the heading held by
        a P on their angle error (``off_axis_att_kp``), the other tilt's reference shifted by
        the slow position hold of its horizontal axis (small angles: body rate ~ Euler rate)."""
        kp = self.config.off_axis_att_kp
        att = self._att
        if att is None or kp <= 0:
            return (v, 0.0, 0.0) if self.loop == "roll" else (0.0, v, 0.0)
        roll0, pitch0, yaw0 = self._hold_angles
        amax = self.config.envelope.max_angle_rad
        dyaw = (yaw0 - att[2] + math.pi) % (2 * math.pi) - math.pi
        r_yaw = kp * dyaw
        if self.loop == "roll":
            ref = min(amax, max(-amax, pitch0 - self._hold_acc(0) / _G))  # +pitch: -x
            return (v, kp * (ref - att[1]), r_yaw)
        ref = min(amax, max(-amax, roll0 + self._hold_acc(1) / _G))  # +roll: +y
        return (kp * (ref - att[0]), v, r_yaw)

    def _hold_acc(self, i: int) -> float:
        """Wanted acceleration (m/s^2, NED axis ``i``) of the slow PD position hold back to
        the start of the excitation, at most ``off_axis_max_rad`` of tilt."""
        c = self.config
        if self._pos is None or self._start_pos is None or c.off_axis_kp <= 0:
            return 0.0
        acc = c.off_axis_kp * (self._start_pos[i] - self._pos[i]) - c.off_axis_kd * self._vel[i]
        lim = c.off_axis_max_rad * _G
        return lim if acc > lim else (-lim if acc < -lim else acc)

    @property
    def relay_sign(self) -> int:
        """The relay's current level (+1 / -1; 0 before the excitation)."""
        return self._sign[-1] if self._sign else 0

    def _release(self, reason: str, safety: bool = False) -> Release:
        hold = None
        if self._pos is not None:
            yaw = self._att[2] if self._att is not None else 0.0
            p, v, ts = self._pos, self._vel, self.config.release_stop_s
            stop = (p[0] + v[0] * ts, p[1] + v[1] * ts, p[2])  # height: where it is
            hold = HoldTarget(stop, float(yaw), (float(v[0]), float(v[1]), float(v[2])), p)
        # an override was sent once the excitation produced its first output
        return Release(reason, clear_override=self.injection == "actuator" and bool(self._u),
                       hold=hold, safety=safety)

    def _abort(self, reason: str, safety: bool = True) -> Release:
        """Abort; ``safety`` (the default: an envelope breach, a mode change, data that cannot
        be trusted) ends the whole test, not only this loop (:attr:`Release.safety`)."""
        if self.active:
            self.phase = Phase.ABORTED
            self.reason = reason
            self._out = self._release(reason, safety)
        return self._out  # type: ignore[return-value]

    # ------------------------------------------------------------------ the result
    def record(self) -> ExperimentRecord:
        """The recorded run (after DONE; also available after an abort, for diagnosis)."""
        if self.phase == Phase.SETTLE or not self._y:
            raise InputError(f"experiment ({self.loop}): nothing recorded "
                             f"({self.phase.value}{': ' + self.reason if self.reason else ''})")
        n = len(self._y)
        t_first = self._t_first or self._t0
        k1 = n if self._probe_k0 is None else self._probe_k0  # the classified segment's end
        probe = np.asarray(self._probe_ups, dtype=float)
        return ExperimentRecord(
            loop=self.loop, y=np.asarray(self._y[:k1], dtype=float),
            u=np.asarray(self._u[:k1], dtype=float),
            sign=np.asarray(self._sign[:k1], dtype=np.int8), dt_s=self.dt_s,
            relay=self._main_relay_cfg or self._relay_cfg, loop_sign=self.loop_sign,
            trim=self.trim, reference=self.reference, t_start_us=self._t0,
            cycles=self._main_cycles if self._probe_k0 is not None else self._cycles_seen,
            steady_cycle=self._steady_at, excite_s=n * self.dt_s,
            settle_s=(self._t0 - t_first) * 1e-6,
            max_excursion=dict(self._max, reference_offset_rad=self._max_ref_off,
                               gust_feedforward_rad=self._max_ff),
            window_start=max(0, self._ups[self._win_cycle] - 1) if self._ups else 0,
            injection=self.injection,
            output_series=np.asarray(self._out_series, dtype=float).reshape(-1, 2),
            command_series=np.asarray(self._cmd_series, dtype=float).reshape(-1, 4),
            gyro_series=np.asarray(self._gyro_series, dtype=float).reshape(-1, 4),
            tilt_series=np.asarray(self._tilt_series, dtype=float).reshape(-1, 3),
            budget_done=self._budget_done,
            applied_series=np.asarray(self._applied, dtype=float).reshape(-1, 2),
            probe_beta=None if self._probe_k0 is None else self.config.probe_beta,
            probe_switches_s=self._t0 * 1e-6 + probe * self.dt_s)
