"""``FilterConfig``: every tuning knob of the dynamic filters, validated, frozen.

Buildable by :func:`dynest.companion.config.from_mapping` (simple field types, all with
defaults), so a ``filters:`` section of ``config.yaml`` only names what it changes.

Process noise is given as continuous-time power spectral densities (PSD, unit^2 / s of the
driven state's derivative); the discrete covariance is built from them exactly (Van Loan)
for the nominal step. Measurement noise is 1-sigma per axis. Gates are in sigmas: a sample
is rejected when ``innov^2 / (gate^2 * S) > 1``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

__all__ = ["FilterConfig"]


@dataclass(frozen=True, slots=True)
class FilterConfig:
    """Tuning of the RDEKF, TDEKF, their measurement sources and the input handling."""

    # -- timing ---------------------------------------------------------------------------
    imu_rate_hz: float = 1000.0  # nominal IMU rate: the precomputed discretisation's step
    max_gap_s: float = 0.1  # longer IMU gaps re-inflate the covariance (counted "gap_reset")
    history_s: float = 0.3  # TDEKF state history for delayed position fusion
    position_latency_s: float = 0.0  # extra latency if the source stamps arrival, not capture
    attitude_max_age_s: float = 0.05  # older attitude samples are rejected ("stale")
    attitude_input_delay_s: float | None = None  # None: mean of roll/pitch tau_s
    thrust_input_delay_s: float | None = None  # None: altitude.tau_s
    # -- RDEKF process noise (PSD) ---------------------------------------------------------
    rot_angle_psd: float = 1e-6  # attitude error random walk (rad^2/s), incl. gyro-z noise
    # RDEKF Q: weighted toward the command-driven model so the ~7 Hz airframe mode on the
    # gyro is attenuated (omega RMSE 0.054 -> 0.039 rad/s on the bench); smaller Q lowers the
    # RMSE further (0.031 at 0.5 / 1.0) but the model then leads the truth by ~6 ms
    rot_alpha_t_psd: float = 5.0  # thrust-moment noise ((rad/s^2)^2 / s)
    rot_alpha_dist_psd: float = 10.0  # unmodelled angular-acceleration disturbance
    rot_alpha_dist_tau_s: float = 0.05  # its correlation time
    rot_u_bias_psd: float = 1e-6  # differential-command bias random walk (1/s)
    # -- TDEKF process noise (PSD) ---------------------------------------------------------
    # unmodelled world acceleration on the velocity ((m/s^2)^2 / s): lets position fixes
    # move the velocity without going through the (lagged) body-force states. Chosen on a
    # calibration flight (figure-eight, seed 2; 1e-4 .. 3e-2), as the kinematic baseline's
    # q_a: the position and velocity RMSE minimum at 10 and 300 Hz fixes (10 Hz position
    # 1.08 -> 0.79 mm there, acceleration +2 %)
    trans_vel_psd: float = 3e-3
    trans_dist_psd: float = 0.5  # body specific-acceleration disturbance
    trans_dist_tau_s: float = 0.5  # its correlation time
    # thrust noise on a_T ((m/s^2)^2 / s): the propulsion model carries the thrust; at 5.0 the
    # accelerometer's z noise (rotor lines) leaked through (bench: acc z RMSE 0.174 -> 0.135
    # m/s^2 at 1.0; on the climb-and-descend ramp the z lag against the raw sensor +0.8 ms)
    trans_thrust_psd: float = 1.0
    trans_u_bias_psd: float = 1e-6  # collective-command bias random walk (1/s)
    # tilt error of the attitude source (rad^2/s random walk): the autopilot's attitude
    # leans toward the apparent vertical in accelerated flight; position fixes observe it
    trans_tilt_psd: float = 1e-5
    # the same tilt error driven by the horizontal acceleration: the attitude source leans
    # toward the apparent vertical at its accelerometer-correction gain k (rad/s per rad), a
    # lean rate k a_h / g of correlation time tau: PSD k^2 tau (a_h / g)^2 added to
    # trans_tilt_psd each step (rad^2/s per (a_h/g)^2). Prior: k = 0.5 rad/s (a complementary
    # filter's typical gain), tau = 0.2 s; scaled in flight with trans_tilt_psd
    # (adapt_tilt_noise). Measured on the family bench's 0.57 kg member: the autopilot's
    # attitude 0.1 rad off within 0.3 s of a 4.5 m/s^2 turn, which the 1e-5 random walk
    # alone (3 mrad per sqrt(s)) could not follow: 7 fixes gated out, one reset
    trans_tilt_accel_psd: float = 0.05
    # -- airframe mode ---------------------------------------------------------------------
    # model the identified airframe mode (VehicleModel.airframe_mode) as a measurement
    # disturbance (filters.resonator) of the gyro x/y and of the accelerometer; no effect
    # without one. Removing the band also removes true motion in it: on the bench (figure-
    # eight, 300 Hz) omega RMSE 0.039 -> 0.026 rad/s and acc 0.18 -> 0.15 m/s^2, but the
    # acceleration's cross-correlation lag against truth grows by ~3 ms (accel part)
    airframe_mode_gyro: bool = True
    airframe_mode_accel: bool = True
    # -- measurement noise (1 sigma) ------------------------------------------------------
    gyro_std_rad_s: float = 0.1
    attitude_std_rad: float = 0.02
    accel_std_m_s2: float = 0.8
    # the model's measured per-axis IMU noise (VehicleModel.imu_noise, from a hover) replaces
    # gyro_std_rad_s / accel_std_m_s2 when present; those two then only apply without one
    use_measured_imu_noise: bool = True
    position_std_m: float = 0.001  # used when the sample carries no std_m (mocap class)
    # the model's measured position noise and stamp jitter (VehicleModel.position_noise,
    # from a hover's fixes) replace position_std_m when present: variance
    # std_m^2 + (stamp_jitter_std_s max_i |v_i|)^2 per fix (filters.noise)
    use_measured_position_noise: bool = True
    # -- innovation gates (sigmas) ---------------------------------------------------------
    gyro_gate: float = 5.0
    attitude_gate: float = 5.0
    accel_gate: float = 5.0
    position_gate: float = 5.0
    # -- position reset on a gate lock-out (as EKF2's reset on a fusion timeout) --------------
    # An overconfident filter (e.g. low process noise, slow fixes) can reject every fix and
    # never recover. After ``position_reset_timeout_s`` of continuous gate rejections (and at
    # least ``position_reset_min_rejections`` of them, so one outlier after a dropout cannot
    # trigger it) the position is reset to the fix, its velocity variance inflated by
    # ``init_vel_std_m_s**2``; counted in the position status' ``reset_counter``.
    position_reset_timeout_s: float = 0.5
    position_reset_min_rejections: int = 3
    # -- in-flight noise adaptation (filters.adaptation; issue 13 item 1) ---------------------
    # windowed innovation covariance matching, each window NIS-tested first; frozen on a
    # gate rejection, a position reset or a fault; every scale bounded (P stays positive
    # definite). The tilt PSD from the horizontal position innovations, the accelerometer
    # variances (x the measured ones) from the accelerometer innovations.
    adapt_tilt_noise: bool = True
    adapt_accel_noise: bool = True
    adapt_window_s: float = 1.0  # window (fix measurement time / IMU samples)
    adapt_min_fixes: int = 5  # fused fixes a tilt window needs
    adapt_nis_sigmas: float = 2.0  # NIS band: 1 +- this x sqrt(2 / dof)
    adapt_q_scale_min: float = 0.1  # trans_tilt_psd x [min, max]
    adapt_q_scale_max: float = 1000.0
    adapt_r_scale_min: float = 0.25  # measured accelerometer variance x [min, max]
    adapt_r_scale_max: float = 4.0
    accel_stuck_samples: int = 8  # identical consecutive samples: "accel_stuck", not fused
    accel_fault_samples: int = 50  # consecutive gate rejections: "accel_rejected" fault
    # fixes repeating the last fused one exactly this many times, once the gate rejects
    # them: "position_stuck", refused until one differs (no lock-out reset onto a frozen
    # tracker; repeats the gate accepts are fused as usual)
    position_stuck_fixes: int = 5
    # -- in-flight model refinement (filters.refinement; issue 13 item 2) -------------------
    # least squares of the filters' disturbance slots on the signals a wrong drag or gain
    # leaves there, per window, with a forgetting memory; a parameter moves only where the
    # fit is significant and pinned, bounded around the identified value
    refine_translational: bool = True  # lateral / vertical drag, thrust per collective
    refine_attitude: bool = True  # roll / pitch T_drag, the attitude input delay
    # the gains the relay does observe (K / T_drag of roll, pitch and altitude: battery
    # sag, payload); off: on the family's member 1:0 the fit ran the thrust scale to its
    # bound with the true model (the collective's bias state and the thrust state absorb
    # the same error)
    refine_gains: bool = False
    refine_rate_hz: float = 50.0  # samples collected per second (decimated IMU)
    refine_window_s: float = 2.0
    refine_memory_s: float = 20.0  # the fits' forgetting time
    refine_significance: float = 3.0  # |slope| > this x its standard error
    refine_rel_se: float = 0.25  # standard error within this of the parameter
    # x [min, max] of the identified value: a parameter the relay did not observe, one it did
    refine_bounds_unobserved: tuple[float, float] = (0.1, 10.0)
    refine_bounds_observed: tuple[float, float] = (0.8, 1.25)
    # the attitude input delay: the relay's loop delay is not the motor-output-to-gyro delay
    # the filter needs (the override's path, the attitude's stamp); per window at most, and
    # around the identified value at most
    refine_delay_step_s: float = 0.002
    refine_delay_bound_s: float = 0.015
    # -- initial 1-sigma ------------------------------------------------------------------
    init_angle_std_rad: float = 0.05
    init_omega_std_rad_s: float = 0.1
    init_alpha_std_rad_s2: float = 1.0
    init_alpha_t_std_rad_s2: float = 1.0
    init_u_m_bias_std: float = 0.01
    init_pos_std_m: float = 0.1
    init_vel_std_m_s: float = 0.1
    init_dist_std_m_s2: float = 0.3
    init_thrust_std_m_s2: float = 0.5
    init_u_t_bias_std: float = 0.02
    init_tilt_std_rad: float = 0.02
    # -- orientation source ---------------------------------------------------------------
    orientation_source: Literal["autopilot", "mahony"] = "autopilot"
    mahony_kp: float = 1.0
    mahony_ki: float = 0.05
    mahony_decimation: int = 10  # fuse the Mahony attitude every n-th IMU sample

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int | float):
                continue
            if not math.isfinite(v):
                raise ValueError(f"{f.name} must be finite, got {v!r}")
            nonneg = f.name in ("position_latency_s", "mahony_ki")
            if nonneg and v < 0.0:
                raise ValueError(f"{f.name} must be >= 0, got {v!r}")
            if not nonneg and v <= 0.0:
                raise ValueError(f"{f.name} must be > 0, got {v!r}")
        for name in ("attitude_input_delay_s", "thrust_input_delay_s"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"{name} must be None or in [0, 1] s, got {v!r}")
        for lo, hi in (("adapt_q_scale_min", "adapt_q_scale_max"),
                       ("adapt_r_scale_min", "adapt_r_scale_max")):
            if not getattr(self, lo) <= 1.0 <= getattr(self, hi):
                raise ValueError(f"{lo} must be <= 1 <= {hi}")
        for name in ("refine_bounds_unobserved", "refine_bounds_observed"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo <= 1.0 <= hi):
                raise ValueError(f"{name} must be (min, max) with 0 < min <= 1 <= max")
        if self.accel_stuck_samples < 2:
            raise ValueError("accel_stuck_samples must be >= 2")
        if self.position_stuck_fixes < 2:
            raise ValueError("position_stuck_fixes must be >= 2")
        if self.max_gap_s * self.imu_rate_hz < 2.0:
            raise ValueError("max_gap_s must cover at least two nominal IMU steps")
        if self.history_s * self.imu_rate_hz < 4.0:
            raise ValueError("history_s must cover at least four nominal IMU steps")

    @property
    def imu_dt_s(self) -> float:
        return 1.0 / self.imu_rate_hz
