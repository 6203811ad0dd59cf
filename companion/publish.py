"""Estimates -> MAVLink for the autopilot: ODOMETRY or VISION_*, and LOCAL_POSITION_NED_COV.

ODOMETRY (331), as ArduPilot requires and PX4 EKF2 fuses::

    time_usec       the estimate's own time (the IMU sample's, FC clock)
    frame_id        MAV_FRAME_LOCAL_FRD (20)   pose: NED position, q NED <- FRD
    child_frame_id  MAV_FRAME_BODY_FRD (12)    twist: velocity rotated into body FRD, body rate
    pose_covariance       x, y, z (TDEKF), roll, pitch, yaw (RDEKF attitude error), 21 upper-
                          triangular; velocity_covariance likewise (velocity rotated into the
                          body frame, rates from the RDEKF, yaw rate from the gyro noise)
    reset_counter   +1 at every discontinuity (filter reset or rebuild, position source back
                    after a timeout, the estimator's own gate-lock-out resets)
    estimator_type  MAV_ESTIMATOR_TYPE_VISION (PX4 drops MOCAP-typed ODOMETRY from EKF2)
    quality         100 while fixes are fused, falling with the age of the last fused fix

VISION_POSITION_ESTIMATE + VISION_SPEED_ESTIMATE (NED velocity) carry the same content for
autopilots configured for them. LOCAL_POSITION_NED_COV carries the filtered inertial
acceleration (NED, dv/dt) with position and velocity, for acceleration-feedback control.

Every covariance is finite and positive definite (variances floored at ``_VAR_FLOOR``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from dynest.companion.profiles import AutopilotProfile
from dynest.filters.estimator import DynamicEstimator, Estimate
from dynest.filters.layout import Rot, Trans

__all__ = ["OdometryBuilder", "upper_triangle", "quat_to_euler", "OdometryState"]

_VAR_FLOOR = 1e-12
_IU6 = np.triu_indices(6)
_IU9 = np.triu_indices(9)
_IU3 = np.triu_indices(3)


def upper_triangle(cov: np.ndarray) -> list[float]:
    """Row-major upper triangle of a square covariance (MAVLink's covariance layout)."""
    n = cov.shape[0]
    iu = _IU6 if n == 6 else (_IU9 if n == 9 else (_IU3 if n == 3 else np.triu_indices(n)))
    return cov[iu].tolist()


def quat_to_euler(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """(w, x, y, z) -> ZYX Euler roll, pitch, yaw (rad)."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = 2.0 * (w * y - z * x)
    pitch = math.asin(-1.0 if s < -1.0 else (1.0 if s > 1.0 else s))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def _rotation(q: tuple[float, float, float, float]) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _floor(c: np.ndarray) -> np.ndarray:
    c = 0.5 * (c + c.T)
    d = c.reshape(-1)[:: c.shape[0] + 1]  # the diagonal, a strided view (c is new)
    np.maximum(d, _VAR_FLOOR, out=d)
    return c


@dataclass(slots=True)
class OdometryState:
    """What the publisher keeps between messages: the reset counter and the quality."""

    reset_counter: int = 0
    quality: int = 0


class OdometryBuilder:
    """Builds the outgoing messages from one estimator's state (module doc)."""

    def __init__(self, profile: AutopilotProfile, yaw_rate_var: float = 0.01) -> None:
        self.profile = profile
        self.yaw_rate_var = yaw_rate_var

    def _blocks(self, est: Estimate, f: DynamicEstimator):
        P_rot, P_tr = f.covariances()
        R = _rotation(est.q_ned_from_body)
        pose = np.zeros((6, 6))
        pose[:3, :3] = P_tr[Trans.POS, Trans.POS]
        pose[3:, 3:] = P_rot[Rot.THETA, Rot.THETA]
        return P_rot, P_tr, R, _floor(pose)

    def odometry(self, est: Estimate, f: DynamicEstimator, st: OdometryState) -> M.MAVLink_message:
        P_rot, P_tr, R, pose = self._blocks(est, f)
        v_ned = np.array(est.vel_ned_m_s)
        v_body = R.T @ v_ned
        twist = np.zeros((6, 6))
        twist[:3, :3] = R.T @ P_tr[Trans.VEL, Trans.VEL] @ R
        twist[3:5, 3:5] = P_rot[Rot.OMEGA, Rot.OMEGA]
        twist[5, 5] = self.yaw_rate_var
        p, w = est.pos_ned_m, est.omega_frd_rad_s
        p_ = self.profile
        return M.MAVLink_odometry_message(
            est.t_us, p_.odometry_frame_id, p_.odometry_child_frame_id,
            p[0], p[1], p[2], list(est.q_ned_from_body),
            float(v_body[0]), float(v_body[1]), float(v_body[2]), w[0], w[1], w[2],
            upper_triangle(pose), upper_triangle(_floor(twist)),
            st.reset_counter & 0xFF, p_.estimator_type, st.quality,
        )

    def vision(self, est: Estimate, f: DynamicEstimator, st: OdometryState
               ) -> tuple[M.MAVLink_message, M.MAVLink_message]:
        _, P_tr, _, pose = self._blocks(est, f)
        p, v = est.pos_ned_m, est.vel_ned_m_s
        r, pi, y = quat_to_euler(est.q_ned_from_body)
        rc = st.reset_counter & 0xFF
        pos = M.MAVLink_vision_position_estimate_message(
            est.t_us, p[0], p[1], p[2], r, pi, y, upper_triangle(pose), rc)
        vcov = _floor(P_tr[Trans.VEL, Trans.VEL].copy())
        speed = M.MAVLink_vision_speed_estimate_message(
            est.t_us, v[0], v[1], v[2], vcov.reshape(-1).tolist(), rc)
        return pos, speed

    def local_position_ned_cov(self, est: Estimate, f: DynamicEstimator) -> M.MAVLink_message:
        """Position, velocity and the filtered inertial acceleration (NED) with their
        covariance: acceleration = R (H v + d - a_T e_z) + g, propagated from the TDEKF's
        velocity, disturbance and thrust states (first order)."""
        _, P_tr = f.covariances()
        R = _rotation(est.q_ned_from_body)
        H = np.array(f.trans.hv, dtype=float).reshape(3, 3)
        J = np.zeros((3, Trans.N))
        J[:, Trans.VEL] = R @ H
        J[:, Trans.DIST] = R
        J[:, Trans.A_T] = -R[:, 2]
        cov = np.zeros((9, 9))
        cov[:6, :6] = P_tr[:6, :6]
        cov[6:, 6:] = J @ P_tr @ J.T
        cov[6:, :6] = J @ P_tr[:, :6]
        cov[:6, 6:] = cov[6:, :6].T
        p, v, a = est.pos_ned_m, est.vel_ned_m_s, est.accel_ned_m_s2
        return M.MAVLink_local_position_ned_cov_message(
            est.t_us, M.MAV_ESTIMATOR_TYPE_VISION, p[0], p[1], p[2], v[0], v[1], v[2],
            a[0], a[1], a[2], upper_triangle(_floor(cov)),
        )
