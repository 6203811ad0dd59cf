"""One simulated world: vehicle physics, sensors, the FC's estimator and controller.

``World(cfg).step()`` advances one physics tick (``1 / physics_rate_hz``)::

    FC update at t (latest IMU, FC attitude estimate, mocap delivered since the last update)
      -> actuator delay (ring buffer of FC outputs, round(actuator_delay_s / dt) ticks)
      -> physics step t -> t + dt -> ground contact -> truth(t + dt)
      -> IMU sample (when due at imu.rate_hz) -> mocap (delivered now or None)
      -> FC attitude estimator (on each IMU sample)

Start: airborne and hovering at ``trajectory.start_pos_ned_m`` (rotors at equilibrium,
battery loaded), attitude estimator converged (true attitude and true gyro bias), the FC's
position estimate initialised from one noiseless pose at t = 0, armed, LOITER; or AUTO
flying the configured trajectory (``trajectory.fly_auto``). The FC keeps its configured
(possibly stale) hover-thrust guess and learns it in flight.

Randomness: ``np.random.default_rng(seed).spawn(4)`` -> vehicle (motor scatter, wind), IMU,
mocap, spare (reserved), in that fixed order, so changing one module's draws never
shifts another's. Deterministic for a seed: nothing reads the wall clock.

Ground: with ``ground.enabled``, whenever the vehicle is at or below ``ground.z_ned_m``
it is held there (position clamped, horizontal velocity and body rates zeroed, downward
velocity zeroed, attitude levelled keeping the heading) and the truth shows the ground
reaction (accel 0, alpha 0, specific force ``R^T (0, 0, -g)``), so a disarmed or landed
vehicle rests and its IMU reads 1 g. Implemented with ``Quadrotor.set_state``.

``lumped``: the true lumped parameters (hover linearisation) with the measurement paths the
product sees: attitude tau = actuator delay + IMU latency (the FC's attitude estimate is
made from IMU samples delivered that late), altitude tau = actuator delay only, lateral tau =
motion-capture latency; roll / pitch / altitude plus half a physics tick for the zero-order
hold of the FC output and the ring buffer's rounding of the actuator delay to whole ticks
(see :attr:`World.lumped_note`). The altitude tau holds no motion-capture latency: the
product stamps the fixes with their measurement time and the filters fuse them there (the
latency compensated as measurement latency), so the command -> height delay they model is
the plant's; counting the delivery latency in tau as well counted it twice. A relay
switching on the delivered height sees that latency on top
(:func:`relay_altitude_delay_s`: what the MRFT identifies).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from dynest.tools.sim.fc.controller import FlightController
from dynest.tools.sim.fc.hint import hint_from_params
from dynest.tools.sim.fc.modes import FlightMode
from dynest.tools.sim.fc.trajectories import make_trajectory
from dynest.tools.sim.samples import (
    AttitudeEstimate,
    ImuSample,
    MocapSample,
    VehicleTruth,
)
from dynest.tools.sim.sensors.attitude_estimator import AttitudeEstimator
from dynest.tools.sim.sensors.imu import Imu
from dynest.tools.sim.sensors.mocap import Mocap
from dynest.tools.sim.vehicle.dynamics import Quadrotor
from dynest.tools.sim.vehicle.lumped import (
    TrueLumpedParameters,
    hover_point,
    true_lumped_parameters,
)
from dynest.tools.sim.vehicle.params import GRAVITY_M_S2

__all__ = ["World", "relay_altitude_delay_s", "sim_lumped_parameters"]

_ZERO3 = (0.0, 0.0, 0.0)


def sim_lumped_parameters(cfg) -> tuple[TrueLumpedParameters, str]:
    """True lumped parameters of the configured world, with the measurement paths the
    product sees (see the module docstring), and a note saying how tau is made up."""
    p = cfg.vehicle.params()
    dt_s = cfg.tick_us * 1e-6
    delay_ticks = int(round(p.actuator_delay_s / dt_s))
    zoh = 0.5 * dt_s
    rounding = delay_ticks * dt_s - p.actuator_delay_s
    att = cfg.imu.latency_s + zoh + rounding
    mocap = cfg.mocap.latency_s
    alt = zoh + rounding  # no mocap latency: the fixes are fused at their measurement time
    lumped = true_lumped_parameters(
        p, cfg.vehicle.battery,
        attitude_latency_s=max(0.0, att),
        altitude_latency_s=max(0.0, alt),
        lateral_latency_s=max(0.0, mocap),
    )
    note = (
        f"tau = actuator delay {p.actuator_delay_s * 1e3:.3g} ms "
        f"(realised as {delay_ticks} ticks of {dt_s * 1e3:.3g} ms) "
        f"+ measurement latency: attitude {cfg.imu.latency_s * 1e3:.3g} ms (IMU -> FC "
        f"attitude estimate), lateral {mocap * 1e3:.3g} ms (motion capture delivery); "
        f"roll/pitch/altitude also + {zoh * 1e3:.3g} ms zero-order hold of the FC output; "
        f"altitude without the motion-capture latency (fixes are fused at their measurement "
        f"time; a relay on the delivered height sees +{mocap * 1e3:.3g} ms); lateral x/y "
        f"has no actuator in its path"
    )
    return lumped, note


def relay_altitude_delay_s(cfg, lumped: TrueLumpedParameters | None = None) -> float:
    """The altitude loop's delay as an MRFT relay switching on the delivered height sees it
    (and identifies it): the plant's tau (:func:`sim_lumped_parameters`) plus the
    motion-capture delivery latency."""
    if lumped is None:
        lumped, _ = sim_lumped_parameters(cfg)
    return lumped.altitude.tau_s + cfg.mocap.latency_s


class World:
    """The simulation state and its one-tick update (see the module docstring)."""

    def __init__(self, cfg) -> None:
        self.cfg = cfg
        self.tick_us: int = cfg.tick_us
        self.dt_s: float = self.tick_us * 1e-6
        rng_vehicle, rng_imu, rng_mocap, _rng_spare = np.random.default_rng(cfg.seed).spawn(4)

        self.params = cfg.vehicle.params()
        self.vehicle = Quadrotor(self.params, cfg.vehicle, rng_vehicle)
        self.imu_model = Imu(cfg.imu, rng_imu)
        self.mocap_model = Mocap(cfg.mocap, rng_mocap)
        self.estimator = AttitudeEstimator(cfg.attitude_estimator)
        hp = hover_point(self.params, cfg.vehicle.battery)
        self.fc = FlightController(cfg.fc, hint_from_params(self.params, hp.voltage_ratio))

        # actuator delay, whole ticks
        self.actuator_delay_ticks = int(round(self.params.actuator_delay_s / self.dt_s))
        self._imu_interval_us = int(round(1e6 / cfg.imu.rate_hz))
        self._ground = cfg.ground.enabled
        self._ground_z = cfg.ground.z_ned_m
        self.on_ground = False
        self._ground_xy = (0.0, 0.0)

        # energy bookkeeping (BATTERY_STATUS / SYS_STATUS)
        self.battery_consumed_mah = 0.0
        self.battery_consumed_hj = 0.0
        self._soc0 = cfg.vehicle.battery.initial_soc
        self._capacity_mah = self.params.battery_capacity_ah * 1000.0

        self.lumped, self.lumped_note = sim_lumped_parameters(cfg)
        # scripted faults (scenario events; see dynest.tools.sim.scenario)
        self.pwm_min_us = 1000  # SERVO_OUTPUT_RAW mapping (the personality's PWM range)
        self.pwm_max_us = 2000
        self.mocap_blocked = False  # motion-capture dropout: samples not delivered
        self._k_thrust0 = self.vehicle.k_thrust_per_rotor
        self._k_moment0 = self.vehicle.k_moment_per_rotor
        self._hint = hint_from_params(self.params, hp.voltage_ratio)
        self._boot()

    # -- set-up ------------------------------------------------------------------------

    def _boot(self) -> None:
        cfg = self.cfg
        tr = cfg.trajectory
        start = tuple(float(v) for v in tr.start_pos_ned_m)
        on_ground = self._ground and start[2] >= self._ground_z
        self.vehicle.reset(start, tr.start_yaw_rad, hover=not on_ground)
        self.t_us = 0
        truth = self.vehicle.truth(0)
        truth = self._ground_contact(truth)
        self.truth: VehicleTruth = truth
        hover_u = self.vehicle.hover_command() if not self.on_ground else (0.0, 0.0, 0.0, 0.0)
        self._delay: deque[tuple[float, float, float, float]] = deque(
            [tuple(hover_u)] * self.actuator_delay_ticks  # type: ignore[list-item]
        )
        self.motor_command: tuple[float, float, float, float] = tuple(hover_u)  # type: ignore[assignment]
        # IMU and attitude estimator: converged (true attitude, true gyro bias)
        self.imu: ImuSample = self.imu_model.sample(truth)
        self._imu_new = True
        self._next_imu_us = self._imu_interval_us
        self.estimator.reset(truth.q_ned_from_body, self.imu_model.gyro_bias_frd_rad_s)
        self.attitude: AttitudeEstimate = self.estimator.update(self.imu, None)
        self.mocap: MocapSample | None = self.mocap_model.update(truth)  # schedule from t = 0
        self._mocap_for_fc: MocapSample | None = self.mocap
        self._mocap_for_est: MocapSample | None = None
        # FC: position estimate from one noiseless pose at t = 0, then arm in LOITER
        fc = self.fc
        boot_pose = MocapSample(0, 0, truth.pos_ned_m, truth.q_ned_from_body)
        fc.update(0, self.imu, self.attitude, boot_pose)
        self.boot_messages: list[str] = []
        if not self.on_ground:
            fc.set_mode(FlightMode.LOITER)
            ack = fc.arm()
            if not ack:
                ack = fc.arm(force=True)
            if not ack:  # pragma: no cover - the FC refuses even a forced arm
                self.boot_messages.append(f"arming at start refused: {ack.reason}")
            if tr.fly_auto and fc.armed:
                traj = make_trajectory(tr.name, start, tr.start_yaw_rad, config=tr)
                ack = fc.start_trajectory(traj, 0)
                if not ack:
                    self.boot_messages.append(f"AUTO at start refused: {ack.reason}")
        self.pop_status_texts()  # boot chatter is not news
        self._pwm = self._to_pwm(self.motor_command)

    # -- the tick ----------------------------------------------------------------------

    def step(self) -> None:
        """Advance one physics tick (see the module docstring)."""
        fc = self.fc
        t = self.t_us
        if self._imu_new:
            u = fc.update(t, self.imu, self.attitude, self._mocap_for_fc)
            self._mocap_for_fc = None
            self._imu_new = False
            self.motor_command = u
            if fc.armed:
                self._pwm = self._to_pwm(u)
            else:
                lo = self.pwm_min_us
                self._pwm = (lo, lo, lo, lo)
        else:
            u = self.motor_command
        d = self._delay
        if d:
            d.append(u)
            applied = d.popleft()
        else:
            applied = u
        self.vehicle.step(applied, self.dt_s)
        t += self.tick_us
        self.t_us = t
        truth = self.vehicle.truth(t)
        if self._ground:
            truth = self._ground_contact(truth)
        self.truth = truth
        # energy
        i = truth.battery_current_a
        self.battery_consumed_mah += i * self.dt_s / 3.6
        self.battery_consumed_hj += i * truth.battery_voltage_v * self.dt_s * 0.01
        # sensors
        if t >= self._next_imu_us:
            self._next_imu_us += self._imu_interval_us
            if self._next_imu_us <= t:
                self._next_imu_us = t + self._imu_interval_us
            self.imu = self.imu_model.sample(truth)
            self._imu_new = True
        m = self.mocap_model.update(truth)
        if m is not None and self.mocap_blocked:
            m = None
        self.mocap = m
        if m is not None:
            self._mocap_for_fc = m
            self._mocap_for_est = m
        if self._imu_new:
            self.attitude = self.estimator.update(self.imu, self._mocap_for_est)
            self._mocap_for_est = None

    def _ground_contact(self, truth: VehicleTruth) -> VehicleTruth:
        pz = truth.pos_ned_m[2]
        zg = self._ground_z
        if not self._ground or pz < zg or (pz == zg and truth.vel_ned_m_s[2] < 0.0):
            self.on_ground = False
            return truth
        if not self.on_ground:  # touchdown: the vehicle stays where it landed (friction)
            self._ground_xy = (truth.pos_ned_m[0], truth.pos_ned_m[1])
        self.on_ground = True
        vz = truth.vel_ned_m_s[2]
        vz = vz if vz < 0.0 else 0.0
        qw, _, _, qz = truth.q_ned_from_body
        n = math.sqrt(qw * qw + qz * qz)
        q = (qw / n, 0.0, 0.0, qz / n) if n > 1e-9 else (1.0, 0.0, 0.0, 0.0)
        pos = (self._ground_xy[0], self._ground_xy[1], zg)
        vel = (0.0, 0.0, vz)
        self.vehicle.set_state(pos_ned_m=pos, vel_ned_m_s=vel, q_ned_from_body=q,
                               omega_frd_rad_s=_ZERO3)
        return VehicleTruth(
            t_us=truth.t_us,
            pos_ned_m=pos,
            vel_ned_m_s=vel,
            accel_ned_m_s2=_ZERO3,
            q_ned_from_body=q,
            omega_frd_rad_s=_ZERO3,
            alpha_frd_rad_s2=_ZERO3,
            specific_force_frd_m_s2=(0.0, 0.0, -GRAVITY_M_S2),  # level: R^T (0, 0, -g)
            rotor_speed_rad_s=truth.rotor_speed_rad_s,
            motor_command=truth.motor_command,
            battery_voltage_v=truth.battery_voltage_v,
            battery_current_a=truth.battery_current_a,
            wind_ned_m_s=truth.wind_ned_m_s,
        )

    def _to_pwm(self, u) -> tuple[int, int, int, int]:
        lo = float(self.pwm_min_us)
        span = float(self.pwm_max_us) - lo
        out = []
        for c in u:
            c = 0.0 if not c > 0.0 else (1.0 if c > 1.0 else c)
            out.append(int(lo + span * c + 0.5))
        return out[0], out[1], out[2], out[3]

    # -- scripted faults ---------------------------------------------------------------

    def set_pwm_range(self, pwm_min_us: int, pwm_max_us: int) -> None:
        """PWM of command 0 and 1 in SERVO_OUTPUT_RAW (ArduPilot MOT_PWM_MIN/MAX, PX4
        PWM_MAIN_MINn/MAXn); disarmed outputs show ``pwm_min_us``."""
        lo, hi = int(pwm_min_us), int(pwm_max_us)
        if not 0 <= lo < hi <= 65535:
            raise ValueError(f"need 0 <= pwm_min < pwm_max, got {lo}, {hi}")
        self.pwm_min_us, self.pwm_max_us = lo, hi
        self._pwm = self._to_pwm(self.motor_command) if self.fc.armed else (lo, lo, lo, lo)

    def set_imu_rate(self, rate_hz: float) -> None:
        """The IMU sample rate (and with it the FC loop rate), from the next sample on."""
        r = float(rate_hz)
        if not (math.isfinite(r) and 10.0 <= r <= 1e6 / self.tick_us + 1e-9):
            raise ValueError(
                f"imu rate must be in [10, {1e6 / self.tick_us:g}] Hz (the physics rate), "
                f"got {rate_hz!r}"
            )
        self.imu_model.set_rate(r)
        self._imu_interval_us = int(round(1e6 / r))
        self._next_imu_us = self.t_us + self._imu_interval_us

    @property
    def imu_rate_hz(self) -> float:
        return 1e6 / self._imu_interval_us

    def set_gust(self, ned_m_s) -> None:
        """A scripted wind (NED m/s) on top of the configured wind; (0, 0, 0) ends it."""
        self.vehicle._wind.set_extra(tuple(ned_m_s))

    def set_motor_thrust_fraction(self, motor: int, fraction: float) -> None:
        """Motor ``motor`` (1..4) produces ``fraction`` of its thrust (and torque)."""
        i = int(motor) - 1
        f = float(fraction)
        if not 0 <= i < 4:
            raise ValueError(f"motor must be 1..4, got {motor!r}")
        if not (math.isfinite(f) and 0.0 <= f <= 1.0):
            raise ValueError(f"thrust_fraction must be in [0, 1], got {fraction!r}")
        kt = list(self.vehicle.k_thrust_per_rotor)
        km = list(self.vehicle.k_moment_per_rotor)
        # keep k > 0 so the rotor model stays defined; 1e-6 of thrust is "no thrust"
        kt[i] = self._k_thrust0[i] * max(f, 1e-6)
        km[i] = self._k_moment0[i] * max(f, 1e-6)
        self.vehicle.k_thrust_per_rotor = tuple(kt)
        self.vehicle.k_moment_per_rotor = tuple(km)

    def reboot_fc(self, *, stay_flying: bool = False) -> None:
        """A flight-controller reboot: a new FC (disarmed, initial mode, stale hover thrust,
        no setpoints), the attitude estimator re-initialised. The physics goes on: a
        vehicle in the air falls. ``stay_flying`` (what no real autopilot does, for tests
        of in-air recovery) comes back armed in LOITER at once."""
        fc = FlightController(self.cfg.fc, self._hint)
        self.fc = fc
        truth = self.truth
        self.estimator.reset(truth.q_ned_from_body, self.imu_model.gyro_bias_frd_rad_s)
        self.attitude = self.estimator.update(self.imu, None)
        pose = MocapSample(self.t_us, self.t_us, truth.pos_ned_m, truth.q_ned_from_body)
        fc.update(self.t_us, self.imu, self.attitude, pose)
        if stay_flying:
            fc.set_mode(FlightMode.LOITER)
            if not fc.arm():
                fc.arm(force=True)
        else:
            fc.disarm(force=True)
        fc.pop_status_texts()
        self._imu_new = True
        self.motor_command = fc.motor_commands
        lo = self.pwm_min_us
        self._pwm = self._to_pwm(self.motor_command) if fc.armed else (lo, lo, lo, lo)

    # -- what the link reads -----------------------------------------------------------

    @property
    def motor_pwm_us(self) -> tuple[int, int, int, int]:
        """SERVO_OUTPUT_RAW of motors 1-4: 1000 + 1000 u of the FC output; 1000 disarmed."""
        return self._pwm

    @property
    def armed(self) -> bool:
        return self.fc.armed

    @property
    def mode(self) -> int:
        return int(self.fc.mode)

    @property
    def position_estimate(self):
        """The FC's (pos_ned_m, vel_ned_m_s) estimate, None before it is initialised."""
        fc = self.fc
        if not fc.estimator.valid:
            return None
        return fc.position_estimate

    @property
    def external_position_active(self) -> bool:
        return self.fc.status.position_source_active == "external"

    @property
    def battery_remaining_pct(self) -> int:
        soc = self._soc0 - self.battery_consumed_mah / self._capacity_mah
        return int(round(100.0 * min(1.0, max(0.0, soc))))

    def pop_status_texts(self) -> list[tuple[int, str]]:
        return [(int(s.severity), s.text) for s in self.fc.pop_status_texts()]

    # -- commands (the link's view of the FC; timestamps = now) ------------------------

    def arm(self, force: bool = False):
        return self.fc.arm(force=force)

    def disarm(self, force: bool = False):
        return self.fc.disarm(force=force)

    def set_mode(self, mode: int):
        return self.fc.set_mode(mode)

    def set_attitude_target(self, q, body_rates, thrust, climb_rate_m_s=None):
        return self.fc.set_attitude_target(
            self.t_us, q, body_rates, thrust, climb_rate_m_s=climb_rate_m_s
        )

    def set_position_target(self, pos, vel, acc, yaw, yaw_rate):
        return self.fc.set_position_target(self.t_us, pos, vel, acc, yaw, yaw_rate)

    def set_actuator_controls(self, controls):
        return self.fc.set_actuator_controls(self.t_us, controls)

    def set_external_position(self, pos, vel, q):
        return self.fc.set_external_position(self.t_us, pos, vel, q)

    # -- reporting ---------------------------------------------------------------------

    def disturbances(self) -> dict:
        """The non-idealities switched on in this world (for benches and truth.yaml)."""
        c = self.cfg
        v = c.vehicle
        return {
            "wind": {
                "enabled": bool(v.wind.enabled),
                "mean_ned_m_s": list(v.wind.mean_ned_m_s),
                "gust_std_m_s": list(v.wind.gust_std_m_s),
            },
            "battery_sag": bool(v.battery.enabled),
            "motor_mismatch_std": float(v.motor_mismatch_std),
            "blade_flapping": bool(v.blade_flapping),
            "gyroscopic": bool(v.gyroscopic),
            "imu_vibration": bool(c.imu.vibration.enabled),
            "imu_noise": {
                "accel_noise_density": float(c.imu.accel_noise_density),
                "gyro_noise_density": float(c.imu.gyro_noise_density),
                "latency_s": float(c.imu.latency_s),
            },
            "mocap": {
                "enabled": bool(c.mocap.enabled),
                "rate_hz": float(c.mocap.rate_hz),
                "latency_s": float(c.mocap.latency_s),
                "noise_std_m": float(c.mocap.noise_std_m),
                "dropout_probability": float(c.mocap.dropout_probability),
            },
            "actuator_delay_s": float(self.params.actuator_delay_s),
        }
