"""A minimal closed loop for FC tests and tuning: real physics, ideal sensors.

``IdealLoop`` wires :class:`FlightController` to the :class:`Quadrotor` with the world's
call order (FC -> actuator delay line -> physics -> sensors) but builds the FC inputs from
truth: the IMU is the exact specific force and body rate, the attitude estimate is the true
attitude, and motion capture is the true position at ``mocap_rate_hz`` with
``mocap_latency_s``. It deliberately does not use ``sensors/`` (the world does), so FC
behaviour can be checked in isolation.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from dynest.tools.sim.fc.config import FcConfig
from dynest.tools.sim.fc.controller import FlightController
from dynest.tools.sim.fc.hint import hint_from_params
from dynest.tools.sim.samples import AttitudeEstimate, ImuSample, MocapSample, VehicleTruth

__all__ = ["IdealLoop", "LoopLog"]


@dataclass
class LoopLog:
    """Per-tick records kept by :meth:`IdealLoop.run` (lists of floats / tuples)."""

    t_s: list[float] = field(default_factory=list)
    pos: list[tuple[float, float, float]] = field(default_factory=list)
    vel: list[tuple[float, float, float]] = field(default_factory=list)
    q: list[tuple[float, float, float, float]] = field(default_factory=list)
    omega: list[tuple[float, float, float]] = field(default_factory=list)
    motors: list[tuple[float, float, float, float]] = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            "t_s": np.asarray(self.t_s),
            "pos": np.asarray(self.pos),
            "vel": np.asarray(self.vel),
            "q": np.asarray(self.q),
            "omega": np.asarray(self.omega),
            "motors": np.asarray(self.motors),
        }


class IdealLoop:
    """FC + physics with truth-derived measurements (see the module docstring)."""

    def __init__(
        self,
        preset: str = "small_1kg",
        fc_config: FcConfig | None = None,
        *,
        start_pos_ned_m: tuple[float, float, float] = (0.0, 0.0, -1.5),
        dt_s: float = 0.001,
        mocap_rate_hz: float = 100.0,
        mocap_latency_s: float = 0.01,
        use_hint: bool = True,
        seed: int = 0,
        vehicle_config=None,
        arm: bool = True,
    ) -> None:
        from dynest.tools.sim.vehicle.check import ideal_config
        from dynest.tools.sim.vehicle.dynamics import Quadrotor
        from dynest.tools.sim.vehicle.presets import get_preset

        self.params = get_preset(preset)
        cfg = vehicle_config or ideal_config(self.params)
        self.quad = Quadrotor(self.params, cfg, np.random.default_rng(seed))
        self.quad.reset(start_pos_ned_m, 0.0, hover=True)
        hint = hint_from_params(self.params) if use_hint else None
        self.fc = FlightController(fc_config or FcConfig(), hint)
        self.dt_s = dt_s
        self.tick_us = int(round(dt_s * 1e6))
        self.t_us = 0
        self._hover_cmd = self.quad.hover_command()
        self.hold_until_armed = True
        self._delay = deque([self._hover_cmd] * max(0, round(self.params.actuator_delay_s / dt_s)))
        self._mocap_period_us = int(round(1e6 / mocap_rate_hz))
        self._mocap_latency_us = int(round(mocap_latency_s * 1e6))
        self._mocap_next_us = 0
        self._mocap_queue: deque[MocapSample] = deque()
        self.truth: VehicleTruth = self.quad.truth(0)
        self.log = LoopLog()
        self.on_tick = None  # optional callable(loop) before each FC update
        # a few ticks (vehicle held at hover) until the first mocap fix, then arm
        if arm:
            self.step()
            while not self.fc.estimator.valid:
                self.step()
            ok, reason = self.fc.arm()
            if not ok:
                raise RuntimeError(f"arming failed: {reason}")

    # -- measurements from truth ------------------------------------------------------
    def _measurements(self) -> tuple[ImuSample, AttitudeEstimate, MocapSample | None]:
        tr = self.truth
        t = self.t_us
        imu = ImuSample(t, tr.specific_force_frd_m_s2, tr.omega_frd_rad_s)
        att = AttitudeEstimate(t, tr.q_ned_from_body, tr.omega_frd_rad_s)
        if t >= self._mocap_next_us:
            self._mocap_next_us += self._mocap_period_us
            self._mocap_queue.append(
                MocapSample(t + self._mocap_latency_us, t, tr.pos_ned_m, tr.q_ned_from_body)
            )
        mocap = None
        if self._mocap_queue and self._mocap_queue[0].t_us <= t:
            mocap = self._mocap_queue.popleft()
        return imu, att, mocap

    def step(self) -> tuple[float, float, float, float]:
        """One tick: FC on the current measurements, delay, physics, new truth."""
        if self.on_tick is not None:
            self.on_tick(self)
        imu, att, mocap = self._measurements()
        cmd = self.fc.update(self.t_us, imu, att, mocap)
        for c in cmd:
            if not (0.0 <= c <= 1.0) or math.isnan(c):
                raise AssertionError(f"motor command out of range: {cmd}")
        if not self.fc.armed and self.hold_until_armed:
            cmd = self._hover_cmd  # the world holds the vehicle until the FC takes over
        if self._delay:
            self._delay.append(cmd)
            applied = self._delay.popleft()
        else:
            applied = cmd
        self.quad.step(applied, self.dt_s)
        self.t_us += self.tick_us
        self.truth = self.quad.truth(self.t_us)
        return cmd

    def run(self, duration_s: float, log: bool = True) -> LoopLog:
        n = int(round(duration_s / self.dt_s))
        lg = self.log
        for _ in range(n):
            self.step()
            if log:
                tr = self.truth
                lg.t_s.append(self.t_us * 1e-6)
                lg.pos.append(tr.pos_ned_m)
                lg.vel.append(tr.vel_ned_m_s)
                lg.q.append(tr.q_ned_from_body)
                lg.omega.append(tr.omega_frd_rad_s)
                lg.motors.append(self.fc.motor_commands)
        return lg

    @property
    def t_s(self) -> float:
        return self.t_us * 1e-6
