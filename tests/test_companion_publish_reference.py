"""ODOMETRY and LOCAL_POSITION_NED_COV against the numpy formulation they replaced.

Given seeded random estimates and covariances (symmetric, as ``covariances()`` returns them,
and also asymmetric, tiny, negative and NaN variances), when the builder makes the messages
(with the covariances passed in and fetched itself), then every field equals the previous
formulation's (block matrices, ``_floor``, ``upper_triangle``) to rounding, NaN where it had
NaN.
"""

from __future__ import annotations

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from dynest.companion.profiles import PROFILES
from dynest.companion.publish import (
    OdometryBuilder,
    OdometryState,
    _floor,
    _rotation,
    upper_triangle,
)
from dynest.filters.estimator import Estimate
from dynest.filters.layout import Rot, Trans


class _Filters:
    """What the builder reads of a DynamicEstimator."""

    def __init__(self, P_rot, P_tr, hv):
        self.P_rot, self.P_tr = P_rot, P_tr
        self.trans = type("T", (), {"hv": hv})()
        self.calls = 0

    def covariances(self):
        self.calls += 1
        return self.P_rot.copy(), self.P_tr.copy()


def _reference_odometry(b, est, f):
    P_rot, P_tr = f.covariances()
    R = _rotation(est.q_ned_from_body)
    pose = np.zeros((6, 6))
    pose[:3, :3] = P_tr[Trans.POS, Trans.POS]
    pose[3:, 3:] = P_rot[Rot.THETA, Rot.THETA]
    v_body = R.T @ np.array(est.vel_ned_m_s)
    twist = np.zeros((6, 6))
    twist[:3, :3] = R.T @ P_tr[Trans.VEL, Trans.VEL] @ R
    twist[3:5, 3:5] = P_rot[Rot.OMEGA, Rot.OMEGA]
    twist[5, 5] = b.yaw_rate_var
    return (v_body.tolist(), upper_triangle(_floor(pose)), upper_triangle(_floor(twist)))


def _reference_lpn_cov(est, f):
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
    return upper_triangle(_floor(cov))


def _case(rng, symmetric: bool):
    def cov(n, scale):
        A = rng.normal(size=(n, n))
        P = scale * (A @ A.T / n + 0.1 * np.eye(n))
        if not symmetric:
            P += 1e-9 * scale * rng.normal(size=(n, n))
            P[rng.integers(0, n), rng.integers(0, n)] = rng.choice([-1e-3, 1e-15, np.nan])
        return P

    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    v3 = lambda: tuple(rng.normal(size=3).tolist())  # noqa: E731
    est = Estimate(123456, tuple(q.tolist()), v3(), v3(), v3(), v3(), v3(), v3(), v3(), v3())
    hv = tuple((-0.3 * rng.random(9)).tolist())
    return est, _Filters(cov(Rot.N, 1e-3), cov(Trans.N, 1e-2), hv)


def _close(a, b):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-20)


def test_publish_messages_match_the_previous_formulation():
    rng = np.random.default_rng(21)
    b = OdometryBuilder(PROFILES["ardupilot"])
    st = OdometryState(reset_counter=3, quality=90)
    for k in range(60):
        est, f = _case(rng, symmetric=k % 3 != 0)
        v_ref, pose_ref, twist_ref = _reference_odometry(b, est, f)
        lpn_ref = _reference_lpn_cov(est, f)
        for cov in (None, f.covariances()):
            m = b.odometry(est, f, st, cov)
            _close([m.vx, m.vy, m.vz], v_ref)
            _close(m.pose_covariance, pose_ref)
            _close(m.velocity_covariance, twist_ref)
            assert (m.x, m.y, m.z, m.q, m.reset_counter, m.quality) == (
                *est.pos_ned_m, list(est.q_ned_from_body), 3, 90)
            _close(b.local_position_ned_cov(est, f, cov).covariance, lpn_ref)
        m.pack(M.MAVLink(None))  # the lists pack as the message's float arrays
