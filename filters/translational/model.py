"""TDEKF process model: closed forms from the lumped altitude and lateral models.

Thrust (eq. siso_altitude, input the collective u_T). Identification gives the slope at
hover, ``K_acc_z = K_z / T_lambda_z`` (m/s^2 per command; ``K_eq_z = K_prop_z K_z``), not
the absolute thrust, which at hover equals ``g``. The mass-normalised thrust magnitude
(paper's ``a_T``, thrust along ``-b_z`` in FRD) follows the propulsion lag::

    a_T' = (g + K_acc_z (u_T(t - tau_z) - u_T_bias) - a_T) / T_prop_z

so ``u_T_bias`` is the hover command (initialised from ``VehicleModel.hover_command`` or
the first command) and drifts with battery sag, as the paper's bias does.

Body specific acceleration (eqs. forces, forces_drag, accelerometer model): thrust plus
linear drag on the body velocity ``v_B = R^T v_W`` with ``T_Lambda = diag(T_x, T_y,
T_lambda_z)`` (``x.T_s``, ``y.T_s``, ``altitude.T_drag_s``; eq. siso_outer's
``T_lambda_i``)::

    a_bs_B = model + d,  model = -T_Lambda^-1 R^T v_W - a_T e_z,   d' = -d / T_d + w_d

Choice: the paper lists ``a_bs`` as a state. A state that tracks the model through a
first-order lag would delay the acceleration by that lag; a pure random walk ignores the
model. We keep the slot but store ``d``, the deviation of the specific force from the
model (wind, flapping, unmodelled drag), a Gauss-Markov process; ``a_bs`` is then the
model plus ``d``: lag-free, and it carries the model's information. Kinematics::

    v_W' = R a_bs_B + g_W,   p_W' = v_W       (g_W = (0, 0, g) in NED)

Tilt error (our addition; the paper's TDEKF takes ``R`` as exact). The attitude the TDEKF is
given (the RDEKF's, i.e. the autopilot's) leans toward the apparent vertical in accelerated
flight; a tilt error ``psi`` rotates the ~g of thrust into a horizontal acceleration error
``g psi``, which the position fixes observe (as in an INS aligned by position aiding). With
``R_true = exp([psi x]) R``, ``psi = (psi_N, psi_E, 0)`` a random walk::

    v_W' = (I + [psi x]) R a_bs_B + g_W = R a_bs_B - [a_W x] psi + g_W,   a_W = R a_bs_B

(first order in ``psi``; yaw error is left to the attitude source). The published
acceleration and attitude are corrected by ``psi``.

Linear in the state for a given ``R`` and ``a_W`` (``R`` an input from the RDEKF, as the
paper's TDEKF; ``a_W`` from the current estimate).
Discretisation: the thrust chain ``[a_T, u_T_bias]`` is LTI and is discretised exactly
once (``expm`` of the augmented matrix, input ``[u_T, 1]``); the ``p, v, d`` block depends
on ``R`` and is re-linearised every step to second order in ``dt``
(:mod:`.predict`). Process noise is Van Loan's at ``R = I`` (exact for the thrust chain;
``Q_vv`` and ``Q_dd`` are rotation invariant, the neglected R-dependent cross terms are
O(dt^2)), computed once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dynest.filters.config import FilterConfig
from dynest.filters.discretise import van_loan, zoh
from dynest.filters.layout import Trans
from dynest.identification.parameters import VehicleModel

__all__ = ["GRAVITY_M_S2", "TranslationalModel", "continuous_A", "continuous_f", "accel_h"]

GRAVITY_M_S2 = 9.80665

_P, _V, _D, _TILT = Trans.POS, Trans.VEL, Trans.DIST, Trans.TILT
_HOVER_A_W = np.array([0.0, 0.0, -GRAVITY_M_S2])


def drag_rates(vehicle: VehicleModel) -> tuple[float, float, float]:
    """``T_Lambda^-1`` diagonal (1/s)."""
    return (1.0 / vehicle.x.T_s, 1.0 / vehicle.y.T_s, 1.0 / vehicle.altitude.T_drag_s)


def _skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def _tilt(x: np.ndarray) -> np.ndarray:
    return np.array([x[Trans.TILT_N], x[Trans.TILT_E], 0.0])


def continuous_A(vehicle: VehicleModel, cfg: FilterConfig, R: np.ndarray,  # noqa: N802
                 x: np.ndarray | None = None) -> np.ndarray:
    """Jacobian ``df/dx`` of :func:`continuous_f` at ``x`` (``None``: hover, ``psi = 0``,
    ``a_W = (0, 0, -g)``, the point the process noise is discretised at)."""
    A = np.zeros((Trans.N, Trans.N))
    D = np.diag(drag_rates(vehicle))
    if x is None:
        Rp, a_w = R, _HOVER_A_W
    else:
        Rp = (np.eye(3) + _skew(_tilt(x))) @ R
        a_w = R @ (-D @ (R.T @ x[_V]) - x[Trans.A_T] * np.array([0.0, 0.0, 1.0]) + x[_D])
    A[_P, _V] = np.eye(3)
    A[_V, _V] = -Rp @ D @ R.T
    A[_V, _D] = Rp
    A[_V, Trans.A_T] = -Rp[:, 2]
    A[_V, _TILT] = -_skew(a_w)[:, :2]
    A[_D, _D] = -np.eye(3) / cfg.trans_dist_tau_s
    alt = vehicle.altitude
    A[Trans.A_T, Trans.A_T] = -1.0 / alt.T_prop_s
    A[Trans.A_T, Trans.U_BIAS] = -alt.accel_per_command / alt.T_prop_s
    return A


def continuous_B(vehicle: VehicleModel) -> np.ndarray:  # noqa: N802
    """Input matrix for ``u = [u_T, 1]`` (the constant carries gravity and the hover g)."""
    alt = vehicle.altitude
    B = np.zeros((Trans.N, 2))
    B[Trans.A_T, 0] = alt.accel_per_command / alt.T_prop_s
    B[Trans.A_T, 1] = GRAVITY_M_S2 / alt.T_prop_s
    B[Trans.VEL_D, 1] = GRAVITY_M_S2
    return B


def continuous_f(
    vehicle: VehicleModel, cfg: FilterConfig, x: np.ndarray, u_t: float, R: np.ndarray
) -> np.ndarray:
    """``x'`` written from the physics (reference for tests; not used on the hot path)."""
    D = np.array(drag_rates(vehicle))
    alt = vehicle.altitude
    v = x[_V]
    a_t = x[Trans.A_T]
    a_bs = -D * (R.T @ v) - a_t * np.array([0.0, 0.0, 1.0]) + x[_D]
    out = np.zeros(Trans.N)
    out[_P] = v
    out[_V] = (np.eye(3) + _skew(_tilt(x))) @ R @ a_bs + np.array([0.0, 0.0, GRAVITY_M_S2])
    out[_D] = -x[_D] / cfg.trans_dist_tau_s
    out[Trans.A_T] = (
        GRAVITY_M_S2 + alt.accel_per_command * (u_t - x[Trans.U_BIAS]) - a_t
    ) / alt.T_prop_s
    return out


def accel_h(vehicle: VehicleModel, R: np.ndarray) -> np.ndarray:
    """3x11 accelerometer Jacobian (paper's H_acc for our slot): ``a_bs = H x``, exactly."""
    D = drag_rates(vehicle)
    H = np.zeros((3, Trans.N))
    for j in range(3):
        H[j, _V] = -D[j] * R[:, j]
        H[j, Trans.DIST_X + j] = 1.0
    H[2, Trans.A_T] = -1.0
    return H


@dataclass(frozen=True, slots=True)
class TranslationalModel:
    """Parameter-set constants of the TDEKF discretisation for one step ``dt_s``."""

    dt_s: float
    drag: tuple[float, float, float]
    Phi_thrust: np.ndarray  # 2x2 exact
    Gamma_thrust: np.ndarray  # 2x2 exact, input [u_T, 1]
    dist_decay: float  # exp(-dt / T_d)
    Q: np.ndarray  # 13x13

    @classmethod
    def build(cls, vehicle: VehicleModel, cfg: FilterConfig, dt_s: float) -> TranslationalModel:
        A = continuous_A(vehicle, cfg, np.eye(3))
        B = continuous_B(vehicle)
        th = Trans.THRUST
        Phi, Gam = zoh(A[th, th], B[th, :], dt_s)
        Qc = np.zeros((Trans.N, Trans.N))
        Qc[_V, _V] = cfg.trans_vel_psd * np.eye(3)
        Qc[_D, _D] = cfg.trans_dist_psd * np.eye(3)
        Qc[Trans.A_T, Trans.A_T] = cfg.trans_thrust_psd
        Qc[Trans.U_BIAS, Trans.U_BIAS] = cfg.trans_u_bias_psd
        Qc[_TILT, _TILT] = cfg.trans_tilt_psd * np.eye(2)
        Q = van_loan(A, Qc, dt_s)
        return cls(dt_s, drag_rates(vehicle), Phi, Gam,
                   float(np.exp(-dt_s / cfg.trans_dist_tau_s)), Q)


def thrust_integrals(vehicle: VehicleModel, dt_s: float) -> tuple[float, float, float, float]:
    """Exact ``int_0^dt a_T(s) ds`` coefficients of the thrust chain.

    ``int a_T = I_aa a_T(0) + I_ab u_T_bias(0) + I_au u_T + I_a1`` for the held input (the
    velocity's exact thrust impulse over one step, for a constant R).
    """
    A = continuous_A(vehicle, FilterConfig(), np.eye(3))
    B = continuous_B(vehicle)
    th = Trans.THRUST
    n = 2
    M = np.zeros((n + 2 + 2, n + 2 + 2))
    # d/dt [x; u; int x] with int x' = x: expm gives the integrals in one shot
    M[:n, :n] = A[th, th]
    M[:n, n:n + 2] = B[th, :]
    M[n + 2:, :n] = np.eye(n)
    from scipy.linalg import expm

    E = expm(M * dt_s)
    row = E[n + 2, :]  # integral of a_T
    return float(row[0]), float(row[1]), float(row[2]), float(row[3])
