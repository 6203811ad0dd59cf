"""Analytic Jacobians of the dynamic filters against finite differences.

Given a filter state, when one error-state component is perturbed and the mean is
propagated one step, then the change matches that column of the analytic transition F.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from dynest.filters import FilterConfig
from dynest.filters.layout import Rot, Trans
from dynest.filters.quat import qerror, qexp_mul, qnormalize, rotmat
from dynest.filters.rotational.filter import RotationalFilter
from dynest.filters.translational.filter import TranslationalFilter
from dynest.filters.translational.model import accel_h, continuous_A, continuous_f
from dynest.filters.update import ScalarFuser, joseph_general
from dynest.identification.parameters import FoiptdModel, SoiptdModel, VehicleModel

ATT = SoiptdModel(K=146.0, T_prop_s=0.03, T_drag_s=0.25, tau_s=0.0035)
MODEL = VehicleModel(
    roll=ATT, pitch=SoiptdModel(K=120.0, T_prop_s=0.035, T_drag_s=0.3, tau_s=0.0035),
    altitude=SoiptdModel(K=22.8, T_prop_s=0.0285, T_drag_s=0.58, tau_s=0.0065),
    x=FoiptdModel(K=-11.4, T_s=1.16, tau_s=0.004), y=FoiptdModel(K=11.4, T_s=0.9, tau_s=0.004),
    hover_command=0.474,
)
CFG = FilterConfig()
Q0 = qnormalize((0.95, 0.12, -0.2, 0.21))


def _rot_filter() -> RotationalFilter:
    f = RotationalFilter(MODEL, CFG, Q0)
    f.xk[:] = [0.8, -0.5, 3.0, -2.0, 2.5, -1.5, 0.01, -0.02]
    return f


def _rot_error(a: RotationalFilter, b: RotationalFilter) -> np.ndarray:
    d = np.zeros(Rot.N)
    d[Rot.THETA] = qerror(a.q, b.q)
    d[Rot.KIN] = b.xk - a.xk
    return d


def test_rdekf_transition_matches_finite_differences():
    base = _rot_filter()
    u, gz = (0.05, -0.03), 0.4
    nominal = copy.deepcopy(base)
    nominal.predict(1000, *u, gz)
    F = nominal.F
    eps = 1e-6
    for i in range(Rot.N):
        p = copy.deepcopy(base)
        if i < 3:
            r = [0.0, 0.0, 0.0]
            r[i] = eps
            p.q = qexp_mul(p.q, *r)
        else:
            p.xk[i - Rot.KIN0] += eps
        p.predict(1000, *u, gz)
        col = _rot_error(nominal, p) / eps
        np.testing.assert_allclose(col, F[:, i], atol=2e-6, err_msg=Rot.NAMES[i])


def _R(q=Q0) -> np.ndarray:
    return np.array(rotmat(q))


def test_tdekf_continuous_jacobian_and_accel_rows():
    R = _R()
    eps = 1e-6
    for tilt in ((0.0, 0.0), (0.01, -0.02)):  # the tilt error makes v' bilinear
        x = np.array([1.0, -2.0, -3.0, 1.5, -0.7, 0.4, 0.2, -0.1, 0.3, 10.2, 0.48, *tilt])
        A = continuous_A(MODEL, CFG, R, x)
        f0 = continuous_f(MODEL, CFG, x, 0.5, R)
        for i in range(Trans.N):
            dx = np.zeros(Trans.N)
            dx[i] = eps
            col = (continuous_f(MODEL, CFG, x + dx, 0.5, R) - f0) / eps
            np.testing.assert_allclose(col, A[:, i], atol=1e-6, err_msg=Trans.NAMES[i])
    # accelerometer: a_bs = R^T (v' - g) from the physics (no tilt error) equals H x
    x[Trans.TILT] = 0.0
    f0 = continuous_f(MODEL, CFG, x, 0.5, R)
    H = accel_h(MODEL, R)
    a_bs = R.T @ (f0[Trans.VEL] - np.array([0.0, 0.0, 9.80665]))
    np.testing.assert_allclose(H @ x, a_bs, atol=1e-12)
    f = TranslationalFilter(MODEL, CFG)
    f.fuse_accel(0, tuple(map(tuple, R)), (0.0, 0.0, -9.8))  # sets the rows
    np.testing.assert_allclose(f.H, H, atol=1e-15)


def test_tdekf_discrete_transition_matches_finite_differences():
    R = tuple(map(tuple, _R()))
    x = np.array([1.0, -2.0, -3.0, 1.5, -0.7, 0.4, 0.2, -0.1, 0.3, 10.2, 0.48, 0.0, 0.0])
    base = TranslationalFilter(MODEL, CFG)
    base.x[:] = x
    nominal = copy.deepcopy(base)
    nominal.predict(1000, R, 0.52)
    eps = 1e-6
    for i in range(Trans.N):
        p = copy.deepcopy(base)
        p.x[i] += eps
        p.predict(1000, R, 0.52)
        col = (p.x - nominal.x) / eps
        np.testing.assert_allclose(col, nominal.F[:, i], atol=1e-7, err_msg=Trans.NAMES[i])


def test_tdekf_discrete_step_matches_integrated_physics():
    """One step against an RK4 integration of the continuous model (fine sub-steps)."""
    Rm = _R()
    R = tuple(map(tuple, Rm))
    x = np.array([1.0, -2.0, -3.0, 1.5, -0.7, 0.4, 0.2, -0.1, 0.3, 10.2, 0.48, 0.0, 0.0])
    f = TranslationalFilter(MODEL, CFG)
    f.x[:] = x
    f.predict(1000, R, 0.52)
    y = x.copy()
    h = 1e-3 / 50
    for _ in range(50):
        k1 = continuous_f(MODEL, CFG, y, 0.52, Rm)
        k2 = continuous_f(MODEL, CFG, y + h / 2 * k1, 0.52, Rm)
        k3 = continuous_f(MODEL, CFG, y + h / 2 * k2, 0.52, Rm)
        k4 = continuous_f(MODEL, CFG, y + h * k3, 0.52, Rm)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    # exact but for the drag's O(dt^2 |M|^2 |v|) ~ 2e-6 m/s (see translational.predict)
    np.testing.assert_allclose(f.x, y, atol=5e-6)
    np.testing.assert_allclose(f.x[Trans.THRUST], y[Trans.THRUST], atol=1e-10)


@pytest.mark.parametrize("seed", [0, 1])
def test_scalar_update_equals_general_joseph(seed):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(11, 11))
    P = A @ A.T + 0.1 * np.eye(11)
    h = rng.normal(size=11)
    r = 0.3
    fu = ScalarFuser(11)
    Pf = P.copy()
    x = np.zeros(11)
    S = fu.prepare_row(Pf, h, r)
    K = fu.fuse(Pf, x, 1.0, S).copy()
    ref = joseph_general(P, h, r, K)
    np.testing.assert_allclose(Pf, ref, atol=1e-10)
    assert np.array_equal(Pf, Pf.T)
    np.linalg.cholesky(Pf)


def test_quaternion_error_roundtrip():
    r = (0.01, -0.02, 0.03)
    q2 = qexp_mul(Q0, *r)
    np.testing.assert_allclose(qerror(Q0, q2), r, atol=1e-12)
