"""Simulated scenarios recorded as the product would receive them, and replay into estimators.

:func:`record_scenario` flies the simulator's :class:`~dynest.tools.sim.world.World` (a
trajectory, a motion-capture rate, a seed; **every disturbance on by default**: wind gusts,
battery sag, motor mismatch, blade flapping, IMU vibration, sensor and actuator latency) and
keeps, in memory as numpy arrays:

- the product-side streams exactly as the companion decodes them from MAVLink, at the link's
  configured stream rates (``sim.mavlink.streams``, scheduled with the link's own
  :class:`~dynest.tools.sim.link.streams.StreamScheduler`):

  ========  ==================  ===========================================================
  stream    message             sample
  ========  ==================  ===========================================================
  IMU       HIGHRES_IMU         ``ImuSample``: float32 accel / gyro; ``t_us`` = time_usec
                                (the simulator stamps its delivery time; the content is
                                ``imu.latency_s`` older)
  command   SERVO_OUTPUT_RAW    ``CommandSample``: PWM -> the product's ``OutputMap`` (the
                                simulator's 1000-2000 us range) -> inverse
                                quad-X mixer (unit factors); ``t_us`` = time_usec
  attitude  ATTITUDE_QUATERNION ``AttitudeSample``: the FC's estimate (not truth), float32,
                                ``t_us`` = time_boot_ms * 1000
  position  ATT_POS_MOCAP       ``PositionSample``: float32, ``t_us`` = the measurement time,
                                delivered ``mocap.latency_s`` later (``pos_arrival_us``)
  ========  ==================  ===========================================================

- the truth at every physics tick (pos, vel, inertial accel NED, q, omega, alpha, specific
  force).

Deterministic for a seed (the simulator reads no clock). :func:`replay` feeds the streams to
any estimator with the push_* API in arrival order (ties in the link's emission order: IMU,
servo, attitude, then motion capture, as one tick's datagrams arrive) and collects its
estimates at the IMU rate.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from dynest.companion.profiles import OutputMap
from dynest.companion.samples import (
    AttitudeSample,
    CommandSample,
    ImuSample,
    MotorOutputSample,
    PositionSample,
)

__all__ = [
    "ScenarioSpec",
    "ScenarioRecord",
    "EstimateArrays",
    "scenario_config",
    "record_scenario",
    "replay",
    "commands_from_pwm",
    "product_inverse_mixer",
    "unit_inverse_mixer",
]

_ROLL = (-1.0, 1.0, 1.0, -1.0)  # the documented quad-X unit factors (motor order 1..4)
_PITCH = (1.0, -1.0, 1.0, -1.0)
_YAW = (1.0, 1.0, -1.0, -1.0)

# emission order of one tick's packets (tools/sim/link/vehicle_link.py: outputs())
KIND_IMU, KIND_COMMAND, KIND_ATTITUDE, KIND_POSITION = 0, 1, 2, 3


def unit_inverse_mixer(s: MotorOutputSample) -> CommandSample:
    """Per-motor outputs (0..1, motor order 1..4) -> collective and differential commands
    with unit mixer factors: ``u_T = mean(u)``, ``u_roll = mean(ROLL * u)``, ... (the
    convention of :class:`~dynest.companion.samples.CommandSample`); the stand-in for
    ``dynest.filters.mixer.commands_from_motor_outputs`` when the filter core is absent."""
    u0, u1, u2, u3 = s.outputs
    return CommandSample(
        t_us=int(s.t_us),
        thrust=0.25 * (u0 + u1 + u2 + u3),
        roll=0.25 * (_ROLL[0] * u0 + _ROLL[1] * u1 + _ROLL[2] * u2 + _ROLL[3] * u3),
        pitch=0.25 * (_PITCH[0] * u0 + _PITCH[1] * u1 + _PITCH[2] * u2 + _PITCH[3] * u3),
        yaw=0.25 * (_YAW[0] * u0 + _YAW[1] * u1 + _YAW[2] * u2 + _YAW[3] * u3),
    )


def product_inverse_mixer() -> Callable[[MotorOutputSample], CommandSample]:
    """``dynest.filters.mixer.commands_from_motor_outputs``, or the unit stand-in."""
    try:
        from dynest.filters.mixer import commands_from_motor_outputs
    except ModuleNotFoundError as exc:
        if exc.name != "dynest.filters.mixer":
            raise
        return unit_inverse_mixer
    return commands_from_motor_outputs


_SIM_OUTPUTS = OutputMap.uniform(1000.0, 2000.0)  # the loopback vehicle's PWM range


def commands_from_pwm(t_us: int, pwm_us, mixer=None) -> CommandSample:
    """SERVO_OUTPUT_RAW PWM (us) -> 0..1 through the product's :class:`OutputMap` -> inverse
    mixer (:func:`product_inverse_mixer` unless ``mixer`` is given)."""
    mix = mixer or product_inverse_mixer()
    return mix(MotorOutputSample(int(t_us), _SIM_OUTPUTS.normalise(pwm_us)))


@dataclass(frozen=True)
class ScenarioSpec:
    """What to fly: a trajectory, the position-source rate, a seed, the disturbances."""

    trajectory: Literal["hover", "figure_eight", "ramp_z"] = "figure_eight"
    mocap_rate_hz: float = 300.0
    seed: int = 1
    duration_s: float | None = None  # None: the trajectory's duration + tail_s
    tail_s: float = 0.5
    disturbances: bool = True  # False: calm, ideal vehicle (latencies and noise stay)


def scenario_config(spec: ScenarioSpec, base=None):
    """The :class:`SimConfig` of a scenario (``dataclasses.replace`` on ``base``)."""
    from dynest.tools.sim.config import SimConfig

    cfg = base if base is not None else SimConfig()
    r = dataclasses.replace
    cfg = r(
        cfg,
        seed=spec.seed,
        time_scale=0.0,
        mocap=r(cfg.mocap, rate_hz=float(spec.mocap_rate_hz)),
        trajectory=r(cfg.trajectory, name=spec.trajectory, auto_start=None),
        truth=r(cfg.truth, enabled=False),
    )
    if not spec.disturbances:
        v = cfg.vehicle
        cfg = r(
            cfg,
            vehicle=r(
                v,
                wind=r(v.wind, enabled=False),
                battery=r(v.battery, enabled=False),
                motor_mismatch_std=0.0,
                blade_flapping=False,
            ),
            imu=r(cfg.imu, vibration=r(cfg.imu.vibration, enabled=False)),
        )
    return cfg


@dataclass
class ScenarioRecord:
    """One recorded flight (see the module docstring). Arrays are float64 / int64."""

    spec: ScenarioSpec
    cfg: Any  # SimConfig
    duration_s: float
    trajectory_duration_s: float
    lumped: dict[str, Any]  # sim_lumped_parameters(cfg)[0].to_mapping()
    lumped_note: str
    disturbances: dict[str, Any]
    imu_t_us: np.ndarray
    imu_accel: np.ndarray  # (N, 3) FRD m/s^2
    imu_gyro: np.ndarray  # (N, 3) FRD rad/s
    cmd_t_us: np.ndarray
    cmd: np.ndarray  # (K, 4) thrust, roll, pitch, yaw
    cmd_pwm: np.ndarray  # (K, 4) as received
    att_t_us: np.ndarray  # stamp (ms resolution)
    att_arrival_us: np.ndarray
    att_q: np.ndarray  # (M, 4)
    pos_t_us: np.ndarray  # measurement time
    pos_arrival_us: np.ndarray
    pos: np.ndarray  # (P, 3)
    truth_t_us: np.ndarray
    truth_pos: np.ndarray
    truth_vel: np.ndarray
    truth_accel: np.ndarray  # inertial dv/dt NED
    truth_q: np.ndarray
    truth_omega: np.ndarray
    truth_alpha: np.ndarray
    truth_specific_force: np.ndarray
    wall_s: float = 0.0

    def lumped_model(self):
        """The product's :class:`VehicleModel` of the true lumped parameters."""
        from dynest.identification.parameters import VehicleModel

        return VehicleModel.from_simulator_truth(self.lumped)


def _f32(v) -> tuple[float, ...]:
    return tuple(float(x) for x in np.asarray(v, dtype=np.float32))


def record_scenario(spec: ScenarioSpec | None = None, *, base_config=None) -> ScenarioRecord:
    """Fly ``spec`` in the simulator and record it (see the module docstring)."""
    from dynest.tools.sim.fc.trajectories import make_trajectory
    from dynest.tools.sim.link.streams import EventStream, StreamScheduler, interval_us_from_rate
    from dynest.tools.sim.world import World

    spec = spec or ScenarioSpec()
    cfg = scenario_config(spec, base_config)
    tr = cfg.trajectory
    traj_s = make_trajectory(tr.name, tuple(tr.start_pos_ned_m), tr.start_yaw_rad,
                             config=tr).duration_s
    duration_s = spec.duration_s if spec.duration_s is not None else traj_s + spec.tail_s
    if not duration_s > 0.0:
        raise ValueError(f"duration_s must be > 0, got {duration_s!r}")
    t0 = time.perf_counter()
    w = World(cfg)
    s = cfg.mavlink.streams
    imu_iv = interval_us_from_rate(s.highres_imu_hz)
    servo_iv = imu_iv if s.servo_output_raw_hz is None else interval_us_from_rate(
        s.servo_output_raw_hz)
    sched = StreamScheduler(
        {KIND_IMU: imu_iv, KIND_COMMAND: servo_iv,
         KIND_ATTITUDE: interval_us_from_rate(s.attitude_quaternion_hz)},
        w.tick_us,
    )
    mocap_stream = EventStream(
        0 if s.att_pos_mocap_hz is None else interval_us_from_rate(s.att_pos_mocap_hz))
    mixer = product_inverse_mixer()
    imu_t, imu_a, imu_g = [], [], []
    cmd_t, cmd, pwm = [], [], []
    att_t, att_arr, att_q = [], [], []
    pos_t, pos_arr, pos = [], [], []
    tt, tp, tv, ta, tq, tw, tal, tf = [], [], [], [], [], [], [], []
    last_imu = last_att = None
    n_ticks = int(round(duration_s * 1e6 / w.tick_us))
    for i in range(n_ticks + 1):
        if i:
            w.step()
        t = w.t_us
        x = w.truth
        tt.append(x.t_us)
        tp.append(x.pos_ned_m)
        tv.append(x.vel_ned_m_s)
        ta.append(x.accel_ned_m_s2)
        tq.append(x.q_ned_from_body)
        tw.append(x.omega_frd_rad_s)
        tal.append(x.alpha_frd_rad_s2)
        tf.append(x.specific_force_frd_m_s2)
        for kind in sched.due(t):
            if kind == KIND_IMU:
                imu = w.imu
                if imu is None or imu.t_us == last_imu:
                    continue
                last_imu = imu.t_us
                imu_t.append(imu.t_us)
                imu_a.append(_f32(imu.accel_frd_m_s2))
                imu_g.append(_f32(imu.gyro_frd_rad_s))
            elif kind == KIND_COMMAND:
                p = w.motor_pwm_us
                c = commands_from_pwm(t & 0xFFFFFFFF, p, mixer)
                cmd_t.append(c.t_us)
                cmd.append((c.thrust, c.roll, c.pitch, c.yaw))
                pwm.append(p)
            else:
                att = w.attitude
                if att is None or att.t_us == last_att:
                    continue
                last_att = att.t_us
                att_t.append((att.t_us // 1000) * 1000)
                att_arr.append(t)
                att_q.append(_f32(att.q_ned_from_body))
        m = w.mocap
        if m is not None and mocap_stream.accept(m.t_us):
            pos_t.append(m.t_measured_us)
            pos_arr.append(t)
            pos.append(_f32(m.pos_ned_m))
    i64 = np.int64

    def arr(v, width):
        return np.asarray(v, dtype=float).reshape(-1, width)

    lumped, note = w.lumped, w.lumped_note
    return ScenarioRecord(
        spec=spec, cfg=cfg, duration_s=float(duration_s), trajectory_duration_s=float(traj_s),
        lumped=lumped.to_mapping(), lumped_note=note, disturbances=w.disturbances(),
        imu_t_us=np.asarray(imu_t, i64), imu_accel=arr(imu_a, 3), imu_gyro=arr(imu_g, 3),
        cmd_t_us=np.asarray(cmd_t, i64), cmd=arr(cmd, 4), cmd_pwm=arr(pwm, 4),
        att_t_us=np.asarray(att_t, i64), att_arrival_us=np.asarray(att_arr, i64),
        att_q=arr(att_q, 4),
        pos_t_us=np.asarray(pos_t, i64), pos_arrival_us=np.asarray(pos_arr, i64),
        pos=arr(pos, 3),
        truth_t_us=np.asarray(tt, i64), truth_pos=arr(tp, 3), truth_vel=arr(tv, 3),
        truth_accel=arr(ta, 3), truth_q=arr(tq, 4), truth_omega=arr(tw, 3),
        truth_alpha=arr(tal, 3), truth_specific_force=arr(tf, 3),
        wall_s=time.perf_counter() - t0,
    )


@dataclass
class EstimateArrays:
    """An estimator's outputs over a replay, one row per returned Estimate."""

    name: str
    t_us: np.ndarray
    q_ned_from_body: np.ndarray  # (N, 4)
    omega_frd_rad_s: np.ndarray
    alpha_frd_rad_s2: np.ndarray
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    accel_ned_m_s2: np.ndarray
    specific_force_frd_m_s2: np.ndarray
    pos_var_ned_m2: np.ndarray
    vel_var_ned_m2_s2: np.ndarray
    imu_samples: int = 0  # IMU samples pushed
    wall_s: float = 0.0  # replay wall time (all push_* calls)

    @property
    def us_per_imu_sample(self) -> float:
        return 1e6 * self.wall_s / max(1, self.imu_samples)


def _event_order(rec: ScenarioRecord) -> tuple[np.ndarray, np.ndarray]:
    n = (len(rec.imu_t_us), len(rec.cmd_t_us), len(rec.att_t_us), len(rec.pos_t_us))
    arrival = np.concatenate([rec.imu_t_us, rec.cmd_t_us, rec.att_arrival_us,
                              rec.pos_arrival_us])
    kind = np.concatenate([np.full(k, i, dtype=np.int64) for i, k in enumerate(n)])
    index = np.concatenate([np.arange(k, dtype=np.int64) for k in n])
    order = np.lexsort((index, kind, arrival))
    return kind[order], index[order]


def replay(rec: ScenarioRecord, estimator_factory: Callable[[], Any],
           name: str | None = None) -> EstimateArrays:
    """Feed ``rec``'s streams to ``estimator_factory()`` in arrival order; collect estimates.

    Each ``push_imu`` that returns an Estimate adds a row (so rows are at the IMU rate once
    the estimator has initialised). Wall time covers the push_* calls only (samples are built
    before the clock starts).
    """
    est = estimator_factory()
    kinds, idx = _event_order(rec)
    imu = [ImuSample(int(t), tuple(a), tuple(g)) for t, a, g in
           zip(rec.imu_t_us.tolist(), rec.imu_accel.tolist(), rec.imu_gyro.tolist(),
               strict=True)]
    cmd = [CommandSample(int(t), *c) for t, c in
           zip(rec.cmd_t_us.tolist(), rec.cmd.tolist(), strict=True)]
    att = [AttitudeSample(int(t), tuple(q)) for t, q in
           zip(rec.att_t_us.tolist(), rec.att_q.tolist(), strict=True)]
    pos = [PositionSample(int(t), tuple(p)) for t, p in
           zip(rec.pos_t_us.tolist(), rec.pos.tolist(), strict=True)]
    streams = (imu, cmd, att, pos)
    push = (est.push_imu, est.push_command, est.push_attitude, est.push_position)
    out = []
    t0 = time.perf_counter()
    for k, i in zip(kinds.tolist(), idx.tolist(), strict=True):
        if k == KIND_IMU:
            e = push[0](streams[0][i])
            if e is not None:
                out.append(e)
        else:
            push[k](streams[k][i])
    wall = time.perf_counter() - t0
    return _to_arrays(name or getattr(est, "name", type(est).__name__), out, len(imu), wall)


def _to_arrays(name: str, out: list, n_imu: int, wall: float) -> EstimateArrays:
    def col(attr: str, width: int) -> np.ndarray:
        return np.asarray([getattr(e, attr) for e in out], dtype=float).reshape(-1, width)

    return EstimateArrays(
        name=name,
        t_us=np.asarray([e.t_us for e in out], dtype=np.int64),
        q_ned_from_body=col("q_ned_from_body", 4),
        omega_frd_rad_s=col("omega_frd_rad_s", 3),
        alpha_frd_rad_s2=col("alpha_frd_rad_s2", 3),
        pos_ned_m=col("pos_ned_m", 3),
        vel_ned_m_s=col("vel_ned_m_s", 3),
        accel_ned_m_s2=col("accel_ned_m_s2", 3),
        specific_force_frd_m_s2=col("specific_force_frd_m_s2", 3),
        pos_var_ned_m2=col("pos_var_ned_m2", 3),
        vel_var_ned_m2_s2=col("vel_var_ned_m2_s2", 3),
        imu_samples=n_imu,
        wall_s=wall,
    )


def identified_hover_imu(seed: int, *, base_config=None, duration_s: float = 10.0,
                         skip_s: float = 1.0):
    """The airframe mode and the IMU noise as the product would learn them: a separate
    ``duration_s`` hover of the same airframe (seed ``seed + 1000``, every disturbance on),
    from its IMU samples alone after ``skip_s`` of take-over
    (:func:`dynest.identification.airframe_mode.identify_airframe_mode`, 4 s segments, and
    :func:`dynest.identification.imu_noise.measure_imu_noise`), and the position source's
    noise and stamp jitter from the same hover's fixes
    (:func:`dynest.identification.position_noise.measure_position_noise`; in
    ``info["position_noise"]``, read it with :func:`hover_position_noise`). Returns
    ``(mode_fit, noise, info)``."""
    from dynest.identification.airframe_mode import AirframeModeConfig, identify_airframe_mode
    from dynest.identification.imu_noise import measure_imu_noise

    hover_seed = seed + 1000
    rec = record_scenario(ScenarioSpec(trajectory="hover", seed=hover_seed,
                                       duration_s=duration_s), base_config=base_config)
    m = rec.imu_t_us >= int(round(skip_s * 1e6))
    t, acc, gyr = rec.imu_t_us[m], rec.imu_accel[m], rec.imu_gyro[m]
    fit = identify_airframe_mode(t, acc, gyr, AirframeModeConfig(segment_s=4.0))
    noise = measure_imu_noise(t, acc, gyr, fit.mode)
    mode = fit.mode
    from dynest.identification.classifier import IdentificationError
    from dynest.identification.position_noise import measure_position_noise

    mp = rec.pos_t_us >= int(round(skip_s * 1e6))
    try:
        pn = measure_position_noise(rec.pos_t_us[mp], rec.pos[mp])
        pos_info: dict = {"std_m": pn.std_m, "stamp_jitter_std_s": pn.stamp_jitter_std_s,
                          "source": f"the hover's {int(mp.sum())} position fixes"}
    except IdentificationError as exc:
        pos_info = {"error": str(exc)}
    info = {
        "freq_hz": round(mode.freq_hz, 3),
        "damping": round(mode.damping, 4),
        "accel_rms_m_s2": [round(v, 4) for v in mode.accel_rms_m_s2],
        "gyro_rms_rad_s": [round(v, 4) for v in mode.gyro_rms_rad_s],
        "prominence": round(fit.prominence, 1),
        "resolution_limited": fit.resolution_limited,
        "imu_noise": {"accel_std_m_s2": [round(v, 4) for v in noise.accel_std_m_s2],
                      "gyro_std_rad_s": [round(v, 4) for v in noise.gyro_std_rad_s]},
        "position_noise": pos_info,
        "source": (f"identified from the IMU of a {fit.duration_s:.1f} s hover "
                   f"(seed {hover_seed}, disturbances on)"),
    }
    return fit, noise, info


def hover_position_noise(info: dict | None):
    """The :class:`~dynest.identification.parameters.PositionNoise` that
    :func:`identified_hover_imu` measured (None when it could not)."""
    from dynest.identification.parameters import PositionNoise

    d = (info or {}).get("position_noise") or {}
    if "std_m" not in d:
        return None
    return PositionNoise(std_m=d["std_m"], stamp_jitter_std_s=d["stamp_jitter_std_s"])
