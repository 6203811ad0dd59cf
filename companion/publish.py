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

from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from dynest.companion.profiles import AutopilotProfile
from dynest.filters.estimator import DynamicEstimator, Estimate
from dynest.filters.layout import Rot, Trans
from dynest.filters.quat import euler_from_quat, rotmat

__all__ = ["OdometryBuilder", "upper_triangle", "OdometryState"]

_VAR_FLOOR = 1e-12
_IU6 = np.triu_indices(6)
_IU9 = np.triu_indices(9)
_IU3 = np.triu_indices(3)


def upper_triangle(cov: np.ndarray) -> list[float]:
    """Row-major upper triangle of a square covariance (MAVLink's covariance layout)."""
    n = cov.shape[0]
    iu = _IU6 if n == 6 else (_IU9 if n == 9 else (_IU3 if n == 3 else np.triu_indices(n)))
    return cov[iu].tolist()


def _rotation(q: tuple[float, float, float, float]) -> np.ndarray:
    return np.array(rotmat(q))


def _floor(c: np.ndarray) -> np.ndarray:
    c = 0.5 * (c + c.T)
    d = c.reshape(-1)[:: c.shape[0] + 1]  # the diagonal, a strided view (c is new)
    np.maximum(d, _VAR_FLOOR, out=d)
    return c


def _floor_diag(v: float) -> float:
    """A diagonal entry as ``_floor`` makes it (as ``np.maximum``, NaN stays NaN)."""
    return _VAR_FLOOR if v < _VAR_FLOOR else v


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

    def _blocks(self, est: Estimate, f: DynamicEstimator, cov=None):
        P_rot, P_tr = f.covariances() if cov is None else cov
        R = _rotation(est.q_ned_from_body)
        pose = np.zeros((6, 6))
        pose[:3, :3] = P_tr[Trans.POS, Trans.POS]
        pose[3:, 3:] = P_rot[Rot.THETA, Rot.THETA]
        return P_rot, P_tr, R, _floor(pose)

    def odometry(self, est: Estimate, f: DynamicEstimator, st: OdometryState,
                 cov: tuple[np.ndarray, np.ndarray] | None = None) -> M.MAVLink_message:
        """``cov``: ``f.covariances()`` when the caller has them already (one publish tick).

        The two 6x6 covariances are block diagonal: their upper triangles are assembled
        from the blocks in floats (``_floor`` of the 6x6, element by element), a numpy call
        per block instead of a dozen per matrix (50 Hz, the IMU tick's budget).
        """
        P_rot, P_tr = f.covariances() if cov is None else cov
        R = _rotation(est.q_ned_from_body)
        RT = R.T
        v_body = RT @ np.array(est.vel_ned_m_s)
        (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = P_tr[:3, :3].tolist()
        (b00, b01, b02), (b10, b11, b12), (b20, b21, b22) = P_rot[:3, :3].tolist()
        (c00, c01, c02), (c10, c11, c12), (c20, c21, c22) = (
            RT @ P_tr[Trans.VEL, Trans.VEL] @ R).tolist()
        (d00, d01), (d10, d11) = P_rot[Rot.OMEGA, Rot.OMEGA].tolist()
        fl = _floor_diag
        pose = [fl(a00), 0.5 * (a01 + a10), 0.5 * (a02 + a20), 0.0, 0.0, 0.0,
                fl(a11), 0.5 * (a12 + a21), 0.0, 0.0, 0.0,
                fl(a22), 0.0, 0.0, 0.0,
                fl(b00), 0.5 * (b01 + b10), 0.5 * (b02 + b20),
                fl(b11), 0.5 * (b12 + b21),
                fl(b22)]
        twist = [fl(c00), 0.5 * (c01 + c10), 0.5 * (c02 + c20), 0.0, 0.0, 0.0,
                 fl(c11), 0.5 * (c12 + c21), 0.0, 0.0, 0.0,
                 fl(c22), 0.0, 0.0, 0.0,
                 fl(d00), 0.5 * (d01 + d10), 0.0,
                 fl(d11), 0.0,
                 fl(self.yaw_rate_var)]
        vb0, vb1, vb2 = v_body.tolist()
        p, w = est.pos_ned_m, est.omega_frd_rad_s
        p_ = self.profile
        return M.MAVLink_odometry_message(
            est.t_us, p_.odometry_frame_id, p_.odometry_child_frame_id,
            p[0], p[1], p[2], list(est.q_ned_from_body),
            vb0, vb1, vb2, w[0], w[1], w[2], pose, twist,
            st.reset_counter & 0xFF, p_.estimator_type, st.quality,
        )

    def vision(self, est: Estimate, f: DynamicEstimator, st: OdometryState,
               cov: tuple[np.ndarray, np.ndarray] | None = None,
               ) -> tuple[M.MAVLink_message, M.MAVLink_message]:
        _, P_tr, _, pose = self._blocks(est, f, cov)
        p, v = est.pos_ned_m, est.vel_ned_m_s
        r, pi, y = euler_from_quat(est.q_ned_from_body)
        rc = st.reset_counter & 0xFF
        pos = M.MAVLink_vision_position_estimate_message(
            est.t_us, p[0], p[1], p[2], r, pi, y, upper_triangle(pose), rc)
        vcov = _floor(P_tr[Trans.VEL, Trans.VEL].copy())
        speed = M.MAVLink_vision_speed_estimate_message(
            est.t_us, v[0], v[1], v[2], vcov.reshape(-1).tolist(), rc)
        return pos, speed

    def local_position_ned_cov(self, est: Estimate, f: DynamicEstimator,
                               cov: tuple[np.ndarray, np.ndarray] | None = None,
                               ) -> M.MAVLink_message:
        """Position, velocity and the filtered inertial acceleration (NED) with their
        covariance: acceleration = R (H v + d - a_T e_z) + g, propagated from the TDEKF's
        velocity, disturbance and thrust states (first order)."""
        _, P_tr = f.covariances() if cov is None else cov
        R = _rotation(est.q_ned_from_body)
        H = np.array(f.trans.hv, dtype=float).reshape(3, 3)
        J = np.zeros((3, Trans.N))
        J[:, Trans.VEL] = R @ H
        J[:, Trans.DIST] = R
        J[:, Trans.A_T] = -R[:, 2]
        JP = J @ P_tr
        cov = np.empty((9, 9))
        cov[:6, :6] = P_tr[:6, :6]
        cov[6:, 6:] = JP @ J.T
        cov[6:, :6] = JP[:, :6]
        cov[:6, 6:] = JP[:, :6].T
        p, v, a = est.pos_ned_m, est.vel_ned_m_s, est.accel_ned_m_s2
        return M.MAVLink_local_position_ned_cov_message(
            est.t_us, M.MAV_ESTIMATOR_TYPE_VISION, p[0], p[1], p[2], v[0], v[1], v[2],
            a[0], a[1], a[2], upper_triangle(_floor(cov)),
        )
