"""Drive the product's DynamicEstimator from the simulator (tests only; not collected).

Each physics tick: the FC's motor command (stamped at the FC update time, through the
product's inverse mixer), the IMU sample, the FC attitude estimate and, when delivered, the
motion-capture fix (stamped with its measurement time) go into the estimator.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dynest.companion.samples import AttitudeSample, MotorOutputSample, PositionSample
from dynest.companion.samples import ImuSample as ProductImu
from dynest.filters import DynamicEstimator, FilterConfig, commands_from_motor_outputs
from dynest.identification.parameters import VehicleModel
from dynest.tools.sim.config import SimConfig
from dynest.tools.sim.world import World, sim_lumped_parameters


def sim_config(trajectory: str = "figure_eight", *, seed: int = 3, calm: bool = False,
               mocap_rate_hz: float = 300.0) -> SimConfig:
    cfg = SimConfig(time_scale=0.0, seed=seed)
    tr = dataclasses.replace(cfg.trajectory, name=trajectory)
    cfg = dataclasses.replace(cfg, trajectory=tr,
                              truth=dataclasses.replace(cfg.truth, enabled=False),
                              mocap=dataclasses.replace(cfg.mocap, rate_hz=mocap_rate_hz))
    if calm:
        v = cfg.vehicle
        v = dataclasses.replace(v, wind=dataclasses.replace(v.wind, enabled=False),
                                battery=dataclasses.replace(v.battery, enabled=False),
                                motor_mismatch_std=0.0, blade_flapping=False, gyroscopic=False)
        imu = dataclasses.replace(cfg.imu, vibration=dataclasses.replace(
            cfg.imu.vibration, enabled=False))
        cfg = dataclasses.replace(cfg, vehicle=v, imu=imu)
    return cfg


def true_model(cfg: SimConfig) -> VehicleModel:
    lumped, _ = sim_lumped_parameters(cfg)
    return VehicleModel.from_simulator_truth(lumped.to_mapping())


def filter_config(cfg: SimConfig, **kw) -> FilterConfig:
    """Thrust delay = actuator + hold (the model's altitude tau) + IMU latency: :func:`run`
    stamps the IMU samples with their delivery time, the content is that much older."""
    thrust = true_model(cfg).altitude.tau_s + cfg.imu.latency_s
    return FilterConfig(thrust_input_delay_s=thrust, **kw)


def run(cfg: SimConfig, seconds: float, fcfg: FilterConfig | None = None, *,
        attitude: bool = True, position: bool = True, est: DynamicEstimator | None = None):
    """Returns (estimates list, truths list, estimator)."""
    w = World(cfg)
    est = est or DynamicEstimator(true_model(cfg), fcfg or filter_config(cfg))
    n = int(round(seconds / w.dt_s))
    ests, truths = [], []
    for _ in range(n):
        t_fc = w.t_us
        w.step()
        est.push_command(commands_from_motor_outputs(
            MotorOutputSample(t_fc, tuple(w.motor_command))))
        im = w.imu
        e = est.push_imu(ProductImu(w.t_us, im.accel_frd_m_s2, im.gyro_frd_rad_s))
        if attitude:
            est.push_attitude(AttitudeSample(w.attitude.t_us, w.attitude.q_ned_from_body))
        if position and w.mocap is not None:
            m = w.mocap
            est.push_position(PositionSample(m.t_measured_us, m.pos_ned_m))
        if e is not None:
            ests.append(e)
            truths.append(w.truth)
    return ests, truths, est


def arrays(ests, truths, field: str, truth_field: str | None = None):
    e = np.array([getattr(x, field) for x in ests])
    t = np.array([getattr(x, truth_field or field) for x in truths])
    return e, t


def rmse(ests, truths, field: str, truth_field: str | None = None, skip: int = 500):
    e, t = arrays(ests, truths, field, truth_field)
    return np.sqrt(np.mean((e[skip:] - t[skip:]) ** 2, axis=0))
