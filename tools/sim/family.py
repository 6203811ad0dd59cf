"""A seeded family of varied vehicles and sensors: full simulator configurations.

``family_member(seed, k)`` draws member ``k`` of family ``seed``: an airframe
(:class:`~dynest.tools.sim.vehicle.airframe.AirframeConfig`: mass, inertia, arm, rotor
coefficients, motor lag, actuator delay, drag, battery), its vibration (rotor-line levels and
harmonics, the main body mode and up to two further modes at other frequencies and
dampings), its IMU (rate 200 / 400 / 1000 Hz, noise, scale error, misalignment, latency),
motion capture (latency, noise, stamp jitter, drops) and wind, every value from
:class:`FamilyRanges`. The result is a plain :class:`~dynest.tools.sim.config.SimConfig`
(``dynest sim --family-member SEED:K`` flies it, ``dynest sim family --write DIR`` writes
it as a configuration file) and its true lumped parameters come from
:func:`~dynest.tools.sim.world.sim_lumped_parameters`, as for a preset.

Physical consistency:

- scaling laws tie the draws together (arm ~ mass^(1/3), inertia = c m L^2, drag grows with
  size, the rotor inertia follows the motor lag as in the presets: a fast motor has a light
  rotor, else its spin-up reaction torque would swamp the yaw loop); the rotor speed per
  command ``k_C`` is solved so the hover command on the fresh, loaded pack is the drawn
  ``hover_command``;
- the damping targets must be reachable with the drawn profile drag
  (:func:`~dynest.tools.sim.vehicle.presets.airframe_from_targets`);
- the simulated FC's gains are derived from the airframe as for the presets (the world gives
  the FC :func:`~dynest.tools.sim.fc.hint.hint_from_params`), and a short hover in the drawn
  world (:func:`hover_stability`) must stay level and in place. A draw that fails any of
  these is redrawn (``attempt`` counts the draws, ``rejected`` says why each failed).

Deterministic: draw ``a`` of member ``k`` uses ``np.random.default_rng([seed, k, a])``, so a
member does not depend on how many others are drawn.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dynest.tools.sim.sensors.imu import GRAVITY_M_S2, ImuConfig
from dynest.tools.sim.sensors.vibration import BodyModeConfig, VibrationConfig
from dynest.tools.sim.vehicle.airframe import AirframeConfig
from dynest.tools.sim.vehicle.lumped import TrueLumpedParameters, hover_point

__all__ = [
    "FamilyRanges",
    "FamilyMember",
    "HoverStability",
    "family",
    "family_member",
    "hover_stability",
    "parse_member_ref",
]

Range = tuple[float, float]


@dataclass(frozen=True)
class FamilyRanges:
    """Where each drawn quantity lies (SI units; uniform unless marked log-uniform)."""

    mass_kg: Range = (0.5, 5.0)  # log-uniform
    arm_length_m: Range = (0.10, 0.45)  # 0.17 m^(1/3) x U(0.85, 1.15), clipped
    inertia_factor: Range = (0.15, 0.35)  # I_xx / (m L^2)
    hover_command: Range = (0.35, 0.65)  # on the fresh, loaded pack
    hover_rotor_speed_rad_s: Range = (300.0, 800.0)  # 500 m^-0.15 x U(0.8, 1.2), clipped
    motor_time_constant_s: Range = (0.005, 0.060)  # log-uniform
    actuator_delay_s: Range = (0.0, 0.008)
    t_gamma_s: Range = (0.15, 0.40)
    t_lambda_z_s: Range = (0.40, 1.00)
    t_lambda_xy_s: Range = (0.80, 2.50)
    imu_rates_hz: tuple[float, ...] = (200.0, 400.0, 1000.0)
    imu_latency_s: Range = (0.0, 0.003)
    imu_noise_scale: Range = (0.5, 2.0)  # x the BMI160-class densities
    imu_scale_error: Range = (-0.02, 0.02)  # per axis, accel and gyro
    imu_misalignment_rad: Range = (-0.01, 0.01)  # per axis (rotation vector)
    vibration_scale: Range = (0.3, 2.0)  # x the default rotor-line and body-mode levels
    harmonic_weight: Range = (0.1, 1.0)  # 2x, 3x relative to 1x
    body_mode_freq_hz: Range = (5.0, 30.0)
    body_mode_damping: Range = (0.02, 0.20)
    extra_body_modes: tuple[int, int] = (0, 2)
    extra_body_mode_freq_hz: Range = (10.0, 80.0)  # and at most imu rate / 5
    mocap_latency_s: Range = (0.002, 0.015)
    mocap_noise_std_m: Range = (0.0001, 0.001)
    mocap_stamp_jitter_std_s: Range = (0.0, 0.001)
    mocap_dropout_probability: Range = (0.0, 0.05)
    wind_mean_m_s: Range = (0.0, 2.0)  # horizontal speed, random direction
    wind_gust_std_m_s: Range = (0.0, 1.0)  # horizontal; vertical 0.4x
    wind_gust_time_constant_s: Range = (1.0, 4.0)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "imu_rates_hz":
                if not v or any(r not in (200.0, 250.0, 400.0, 500.0, 1000.0) for r in v):
                    raise ValueError(f"imu_rates_hz must divide the 1 kHz physics, got {v}")
                continue
            if not (len(v) == 2 and v[0] <= v[1]):
                raise ValueError(f"{f.name} must be (low, high) with low <= high, got {v}")


@dataclass(frozen=True)
class HoverStability:
    """A short hover in the drawn world: what it reached, and whether that is stable."""

    ok: bool
    duration_s: float
    max_tilt_deg: float
    max_rate_rad_s: float
    max_pos_error_m: float
    late_rate_rms_rad_s: float  # body-rate RMS above ~3 Hz over the last second
    mean_command: float  # over the last second
    reason: str

    # thresholds: a hover that stays within these is "stable" (the presets, gusty world:
    # tilt up to 18 deg while they lean into the start's wind; a loop near instability rings
    # at its crossover, 5-30 Hz, which the late high-passed body-rate RMS measures)
    MAX_TILT_DEG = 30.0
    MAX_RATE_RAD_S = 3.0
    MAX_POS_ERROR_M = 1.0
    MAX_LATE_RATE_RMS_RAD_S = 0.35  # presets: 0.03-0.13 at 1 kHz, 0.06-0.27 at 200 Hz


def hover_stability(cfg, duration_s: float = 3.0) -> HoverStability:
    """Fly ``cfg`` hovering (LOITER at its start) for ``duration_s`` and judge it."""
    from dynest.tools.sim.world import World

    r = dataclasses.replace
    cfg = r(cfg, trajectory=r(cfg.trajectory, name="hover", auto_start=None),
            truth=r(cfg.truth, enabled=False), time_scale=0.0)
    w = World(cfg)
    start = w.truth.pos_ned_m
    n = int(round(duration_s * 1e6 / w.tick_us))
    last_s = int(round(1.0 * 1e6 / w.tick_us))
    tilt = rate = pos = 0.0
    cmd_sum, cmd_n, rate2 = 0.0, 0, 0.0
    lp = [0.0, 0.0, 0.0]  # first-order low-pass of the body rate at ~3 Hz
    a_lp = 1.0 - math.exp(-2.0 * math.pi * 3.0 * w.tick_us * 1e-6)
    reason = ""
    for i in range(n):
        w.step()
        x = w.truth
        qw, qx, qy, qz = x.q_ned_from_body
        c33 = 1.0 - 2.0 * (qx * qx + qy * qy)  # cos(tilt): body z against NED z
        vals = (*x.pos_ned_m, *x.omega_frd_rad_s, c33)
        if not all(math.isfinite(v) for v in vals):
            reason = f"non-finite state at {w.t_us * 1e-6:.3f} s"
            break
        tilt = max(tilt, math.degrees(math.acos(max(-1.0, min(1.0, c33)))))
        om = x.omega_frd_rad_s
        r2 = 0.0
        for j in range(3):
            lp[j] += a_lp * (om[j] - lp[j])
            r2 += (om[j] - lp[j]) ** 2
        rate = max(rate, math.sqrt(sum(v * v for v in om)))
        pos = max(pos, math.dist(x.pos_ned_m, start))
        if i >= n - last_s:
            cmd_sum += sum(w.motor_command) / 4.0
            rate2 += r2
            cmd_n += 1
    mean_cmd = cmd_sum / cmd_n if cmd_n else math.nan
    late = math.sqrt(rate2 / cmd_n) if cmd_n else math.nan
    if not reason:
        h = HoverStability
        if tilt > h.MAX_TILT_DEG:
            reason = f"tilt {tilt:.1f} deg > {h.MAX_TILT_DEG}"
        elif rate > h.MAX_RATE_RAD_S:
            reason = f"body rate {rate:.2f} rad/s > {h.MAX_RATE_RAD_S}"
        elif not late <= h.MAX_LATE_RATE_RMS_RAD_S:
            reason = f"late body-rate RMS {late:.2f} rad/s > {h.MAX_LATE_RATE_RMS_RAD_S}"
        elif pos > h.MAX_POS_ERROR_M:
            reason = f"position error {pos:.2f} m > {h.MAX_POS_ERROR_M}"
        elif not 0.1 < mean_cmd < 0.9:
            reason = f"mean command {mean_cmd:.2f} outside (0.1, 0.9)"
    return HoverStability(ok=not reason, duration_s=float(duration_s), max_tilt_deg=tilt,
                          max_rate_rad_s=rate, max_pos_error_m=pos,
                          late_rate_rms_rad_s=late, mean_command=mean_cmd,
                          reason=reason or "stable")


@dataclass(frozen=True)
class FamilyMember:
    """One generated vehicle: its configuration, what was drawn, its true lumped model."""

    seed: int
    index: int
    attempt: int  # draws made (1 = the first was accepted)
    config: Any  # SimConfig
    draw: dict[str, Any]  # the drawn quantities, by the names of FamilyRanges
    lumped: TrueLumpedParameters
    lumped_note: str
    stability: HoverStability | None
    rejected: tuple[str, ...] = field(default_factory=tuple)

    @property
    def name(self) -> str:
        return f"family{self.seed}-{self.index}"

    def summary(self) -> dict[str, Any]:
        """The member in a few numbers (for reports)."""
        d, c = self.draw, self.config
        return {
            "member": f"{self.seed}:{self.index}",
            "mass_kg": round(d["mass_kg"], 3),
            "hover_command": round(self.lumped.hover_command, 3),
            "motor_time_constant_s": round(d["motor_time_constant_s"], 4),
            "actuator_delay_s": round(d["actuator_delay_s"], 4),
            "imu_rate_hz": c.imu.rate_hz,
            "body_modes_hz": [round(f, 1) for f in d["body_mode_freqs_hz"]],
            "mocap_latency_s": round(d["mocap_latency_s"], 4),
            "wind_mean_m_s": round(d["wind_mean_m_s"], 2),
            "wind_gust_std_m_s": round(d["wind_gust_std_m_s"], 2),
            "attempt": self.attempt,
        }


def _u(rng: np.random.Generator, r: Range) -> float:
    return float(rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])


def _log_u(rng: np.random.Generator, r: Range) -> float:
    if r[1] <= r[0]:
        return float(r[0])
    return float(math.exp(rng.uniform(math.log(r[0]), math.log(r[1]))))


def _clip(v: float, r: Range) -> float:
    return min(max(v, r[0]), r[1])


def _draw(rng: np.random.Generator, rg: FamilyRanges, base):
    """One draw: ``(SimConfig, draw record)``; ``ValueError`` for an impossible airframe."""
    r = dataclasses.replace
    d: dict[str, Any] = {}
    m = d["mass_kg"] = _log_u(rng, rg.mass_kg)
    arm = d["arm_length_m"] = _clip(0.17 * m ** (1 / 3) * rng.uniform(0.85, 1.15),
                                    rg.arm_length_m)
    c = d["inertia_factor"] = _u(rng, rg.inertia_factor)
    ixx = c * m * arm * arm
    iyy = ixx * float(rng.uniform(1.0, 1.15))
    izz = (ixx + iyy) * float(rng.uniform(0.8, 0.95))
    mu0 = d["hover_rotor_speed_rad_s"] = _clip(
        500.0 * m ** -0.15 * rng.uniform(0.8, 1.2), rg.hover_rotor_speed_rad_s)
    k_t = m * GRAVITY_M_S2 / (4.0 * mu0 * mu0)
    h = d["hover_command"] = _u(rng, rg.hover_command)
    tau_m = d["motor_time_constant_s"] = _log_u(rng, rg.motor_time_constant_s)
    delay = d["actuator_delay_s"] = _u(rng, rg.actuator_delay_s)
    for name in ("t_lambda_z_s", "t_lambda_xy_s"):
        d[name] = _u(rng, getattr(rg, name))
    lam = 0.15 * m ** (2 / 3) * float(rng.uniform(0.7, 1.3))
    k_m = k_t * float(rng.uniform(0.012, 0.025))
    # rotor inertia tied to the motor lag: tau = J_r / (2 k_m mu0) / ratio, the ratio (the
    # ESC's speed loop beating the aerodynamic damping) as in the presets (2.4 and 6.3), so
    # the yaw reaction of a spin-up keeps the presets' proportion to the steady torque
    j_r = float(rng.uniform(2.4, 6.3)) * tau_m * 2.0 * k_m * mu0
    # roll damping: the rotors' inflow damping 2 c_r mu0 L^2 alone bounds T_gamma above
    c_r = (m / d["t_lambda_z_s"] - 1.3 * lam) / (4.0 * mu0)
    t_gamma_max = ixx / (2.0 * c_r * mu0 * arm * arm) if c_r > 0.0 else math.inf
    hi = min(rg.t_gamma_s[1], 0.95 * t_gamma_max)
    if hi < rg.t_gamma_s[0]:
        raise ValueError(f"T_gamma range {rg.t_gamma_s} not reachable (inflow damping alone "
                         f"gives {t_gamma_max:.3g} s)")
    d["t_gamma_s"] = _u(rng, (rg.t_gamma_s[0], hi))
    cells = int(rng.choice((3, 4)) if m < 1.5 else rng.choice((4, 6)) if m < 3.0 else 6)
    airframe = AirframeConfig(
        name="family",
        mass_kg=m,
        inertia_kg_m2=(ixx, iyy, izz),
        arm_length_m=arm,
        k_thrust_n_per_rad2_s2=k_t,
        k_moment_nm_per_rad2_s2=k_m,
        rotor_speed_per_command_rad_s=mu0 / h,  # corrected for the loaded pack below
        rotor_speed_min_rad_s=0.2 * mu0,
        motor_time_constant_s=tau_m,
        actuator_delay_s=delay,
        profile_drag_n_per_m_s=(lam, lam, 1.3 * lam),
        yaw_drag_nm_per_rad_s=0.01 * m ** 1.2,
        t_lambda_z_s=d["t_lambda_z_s"],
        t_lambda_xy_s=d["t_lambda_xy_s"],
        t_gamma_s=d["t_gamma_s"],
        flapping_moment_per_m_s=0.02 * m * float(rng.uniform(0.5, 1.5)),
        rotor_inertia_kg_m2=j_r,
        battery_cells=cells,
        battery_capacity_ah=1.5 * m,
        battery_internal_resistance_ohm=0.04 / math.sqrt(m),
        battery_polarization_resistance_ohm=0.02 / math.sqrt(m),
        battery_polarization_capacitance_f=1500.0 * math.sqrt(m),
        motor_efficiency=float(rng.uniform(0.65, 0.80)),
        avionics_current_a=0.5,
    )
    # the hover command on the loaded pack: mu0 / (k_C V / V_ref); V does not depend on k_C
    vr = hover_point(airframe.params(), base.vehicle.battery).voltage_ratio
    airframe = r(airframe, rotor_speed_per_command_rad_s=mu0 / (h * vr))

    # IMU and vibration
    rate = d["imu_rate_hz"] = float(rng.choice(rg.imu_rates_hz))
    vib0 = VibrationConfig()
    sv = d["vibration_scale"] = _u(rng, rg.vibration_scale)
    n_h = int(rng.integers(2, 4))
    weights = (1.0, *(_u(rng, rg.harmonic_weight) for _ in range(n_h - 1)))
    f0 = _u(rng, rg.body_mode_freq_hz)
    z0 = _u(rng, rg.body_mode_damping)
    n_extra = int(rng.integers(rg.extra_body_modes[0], rg.extra_body_modes[1] + 1))
    f_hi = min(rg.extra_body_mode_freq_hz[1], rate / 5.0)
    extra = []
    for _ in range(n_extra):
        fe = _u(rng, (rg.extra_body_mode_freq_hz[0], max(rg.extra_body_mode_freq_hz[0], f_hi)))
        ze = _u(rng, rg.body_mode_damping)
        se = float(rng.uniform(0.2, 1.0)) * sv
        extra.append(BodyModeConfig(
            freq_hz=fe, damping=ze,
            accel_rms_m_s2=tuple(se * v for v in vib0.body_mode_accel_rms_m_s2),
            gyro_rms_rad_s=tuple(se * v for v in vib0.body_mode_gyro_rms_rad_s)))
    d["body_mode_freqs_hz"] = [f0] + [e.freq_hz for e in extra]
    d["body_mode_dampings"] = [z0] + [e.damping for e in extra]
    d["harmonic_weights"] = list(weights)
    vib = r(
        vib0,
        reference_rotor_speed_rad_s=mu0,  # the levels hold at this vehicle's hover
        rotor_accel_rms_m_s2=tuple(sv * v for v in vib0.rotor_accel_rms_m_s2),
        rotor_gyro_rms_rad_s=tuple(sv * v for v in vib0.rotor_gyro_rms_rad_s),
        harmonic_weights=weights,
        motor_imbalance_spread=float(rng.uniform(0.1, 0.5)),
        rotor_phase_noise_rad_sqrt_s=float(rng.uniform(0.5, 4.0)),
        body_mode_freq_hz=f0,
        body_mode_damping=z0,
        body_mode_accel_rms_m_s2=tuple(sv * v for v in vib0.body_mode_accel_rms_m_s2),
        body_mode_gyro_rms_rad_s=tuple(sv * v for v in vib0.body_mode_gyro_rms_rad_s),
        extra_body_modes=tuple(extra),
        enabled=base.imu.vibration.enabled,
    )
    imu0 = ImuConfig()
    sn = d["imu_noise_scale"] = _u(rng, rg.imu_noise_scale)

    def trip(rng_range: Range) -> tuple[float, float, float]:
        return (_u(rng, rng_range), _u(rng, rng_range), _u(rng, rng_range))

    d["imu_accel_scale_error"] = list(trip(rg.imu_scale_error))
    d["imu_gyro_scale_error"] = list(trip(rg.imu_scale_error))
    d["imu_misalignment_rad"] = list(trip(rg.imu_misalignment_rad))
    d["imu_latency_s"] = _u(rng, rg.imu_latency_s)
    imu = r(
        base.imu,
        rate_hz=rate,
        latency_s=d["imu_latency_s"],
        accel_noise_density=imu0.accel_noise_density * sn,
        gyro_noise_density=imu0.gyro_noise_density * sn,
        accel_scale_error=tuple(d["imu_accel_scale_error"]),
        gyro_scale_error=tuple(d["imu_gyro_scale_error"]),
        misalignment_rad=tuple(d["imu_misalignment_rad"]),
        vibration=vib,
    )
    # motion capture
    for name in ("mocap_latency_s", "mocap_noise_std_m", "mocap_stamp_jitter_std_s",
                 "mocap_dropout_probability"):
        d[name] = _u(rng, getattr(rg, name))
    mocap = r(base.mocap, latency_s=d["mocap_latency_s"], noise_std_m=d["mocap_noise_std_m"],
              stamp_jitter_std_s=d["mocap_stamp_jitter_std_s"],
              dropout_probability=d["mocap_dropout_probability"])
    # wind
    v = base.vehicle
    wm = d["wind_mean_m_s"] = _u(rng, rg.wind_mean_m_s)
    wg = d["wind_gust_std_m_s"] = _u(rng, rg.wind_gust_std_m_s)
    d["wind_gust_time_constant_s"] = _u(rng, rg.wind_gust_time_constant_s)
    psi = float(rng.uniform(0.0, 2.0 * math.pi))
    wind = r(v.wind, mean_ned_m_s=(wm * math.cos(psi), wm * math.sin(psi), 0.0),
             gust_std_m_s=(wg, wg, 0.4 * wg),
             gust_time_constant_s=d["wind_gust_time_constant_s"])
    streams = base.mavlink.streams
    streams = r(streams, highres_imu_hz=rate, servo_output_raw_hz=None,
                attitude_quaternion_hz=min(streams.attitude_quaternion_hz, rate))
    cfg = r(
        base,
        seed=int(rng.integers(0, 2**31 - 1)),
        vehicle=r(v, airframe=airframe, wind=wind),
        imu=imu,
        mocap=mocap,
        mavlink=r(base.mavlink, streams=streams),
    )
    return cfg, d


def family_member(seed: int, index: int, ranges: FamilyRanges | None = None, *,
                  base=None, check: bool = True, max_attempts: int = 20,
                  check_duration_s: float = 3.0) -> FamilyMember:
    """Member ``index`` of family ``seed`` (see the module docstring).

    ``base``: the :class:`SimConfig` whose other sections (trajectory, FC, link, truth,
    disturbance switches) the member keeps. ``check``: fly the stability hover and redraw
    an unstable vehicle (False: the first physically valid draw, not flown)."""
    from dynest.tools.sim.config import SimConfig
    from dynest.tools.sim.world import sim_lumped_parameters

    rg = ranges or FamilyRanges()
    base = base if base is not None else SimConfig()
    rejected: list[str] = []
    for attempt in range(max_attempts):
        rng = np.random.default_rng([int(seed), int(index), attempt])
        try:
            cfg, d = _draw(rng, rg, base)
        except ValueError as exc:  # an airframe that cannot be built
            rejected.append(f"draw {attempt + 1}: {exc}")
            continue
        lumped, note = sim_lumped_parameters(cfg)
        stab = hover_stability(cfg, check_duration_s) if check else None
        if stab is not None and not stab.ok:
            rejected.append(f"draw {attempt + 1}: unstable hover: {stab.reason}")
            continue
        cfg = dataclasses.replace(cfg, vehicle=dataclasses.replace(
            cfg.vehicle, airframe=dataclasses.replace(
                cfg.vehicle.airframe, name=f"family{seed}-{index}")))
        return FamilyMember(seed=int(seed), index=int(index), attempt=attempt + 1, config=cfg,
                            draw=d, lumped=lumped, lumped_note=note, stability=stab,
                            rejected=tuple(rejected))
    raise RuntimeError(f"family {seed} member {index}: no acceptable draw in {max_attempts}: "
                       + "; ".join(rejected[-3:]))


def family(seed: int, n: int = 12, ranges: FamilyRanges | None = None, **kw) -> list[FamilyMember]:
    """Members ``0 .. n-1`` of family ``seed`` (keywords: :func:`family_member`'s)."""
    return [family_member(seed, k, ranges, **kw) for k in range(n)]


def parse_member_ref(text: str) -> tuple[int, int]:
    """``"SEED:K"`` -> ``(seed, k)``; ``ValueError`` with the expected form otherwise."""
    parts = str(text).split(":")
    try:
        seed, k = (int(p) for p in parts)
    except ValueError:
        raise ValueError(f"expected SEED:K (two integers >= 0), got {text!r}") from None
    if seed < 0 or k < 0:
        raise ValueError(f"expected SEED:K (two integers >= 0), got {text!r}")
    return seed, k
