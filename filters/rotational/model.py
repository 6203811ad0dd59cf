"""RDEKF process model: closed forms from the lumped attitude models, discretised exactly.

Per body axis i in {x, y} the lumped model (eq. siso_attitude, input the differential
command u_i of the quad-X mixer, output the Euler angle) is
``K e^{-tau s} / ((T_prop s + 1)(T_gamma s + 1) s)``. With ``K_acc = K / T_gamma`` (angular
acceleration per command; the identified K is rate per command) its state-space form is::

    alpha_t' = (K_acc (u(t - tau) - u_bias) - alpha_t) / T_prop     propulsion lag
    omega'   = alpha                                                kinematic identity
    alpha    = alpha_t - omega / T_gamma + d                        T_Gamma damping (eq.
                                                                    moments_drag, lumped)

``d`` is an unmodelled angular acceleration (gyroscopic and flapping moments, eqs.
moments_gyroscopic / moments_flapping, that the lumped model drops), first-order
Gauss-Markov with correlation time ``T_d``. The paper keeps ``alpha`` as a state; we do the
same and write its derivative exactly (no lag between alpha and the model)::

    alpha' = alpha_t' - alpha / T_gamma - (alpha - alpha_t + omega / T_gamma) / T_d + w_d

so the kinetic block per axis, state ``[omega, alpha, alpha_t, u_bias]``, is linear and
time invariant: ``x' = A x + B u + G w``. Its transition ``Phi`` and input ``Gamma`` are
exact (``expm`` of the augmented matrix) and computed once per parameter set and step.

Kinematics (paper's quaternion equations): ``q' = 1/2 q (x) [0, omega_x, omega_y, omega_z]``
with ``omega_z`` from the gyro. Error state ``q_true = q (x) exp(dtheta/2)``:
``dtheta' = -[omega]x dtheta + domega`` (``domega = (domega_x, domega_y, n_gz)``). The
constant part of the 11x11 error-state transition (``dtheta`` driven by the kinetic chain)
comes from the same exponential with ``omega = 0``; only the rotation block
``F_theta_theta = exp(-[omega]x dt) ~= I - [omega]x dt + 1/2 ([omega]x dt)^2`` is
re-linearised each step (:mod:`.predict`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dynest.filters.config import FilterConfig
from dynest.filters.discretise import van_loan, zoh
from dynest.filters.layout import Rot
from dynest.identification.parameters import SoiptdModel, VehicleModel

__all__ = ["RotationalModel", "axis_matrices", "continuous_model"]


def axis_matrices(m: SoiptdModel, t_dist_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Continuous ``(A, B)`` of one axis, state ``[omega, alpha, alpha_t, u_bias]``."""
    ka = m.accel_per_command
    ip, ig, idd = 1.0 / m.T_prop_s, 1.0 / m.T_drag_s, 1.0 / t_dist_s
    A = np.array([
        [0.0, 1.0, 0.0, 0.0],
        [-ig * idd, -ig - idd, -ip + idd, -ka * ip],
        [0.0, 0.0, -ip, -ka * ip],
        [0.0, 0.0, 0.0, 0.0],
    ])
    B = np.array([[0.0], [ka * ip], [ka * ip], [0.0]])
    return A, B


def continuous_model(
    vehicle: VehicleModel, cfg: FilterConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Full error-state ``(A, B, Qc)`` at ``omega = 0`` (``B`` columns: u_roll, u_pitch)."""
    n = Rot.N
    A = np.zeros((n, n))
    B = np.zeros((n, 2))
    Qc = np.zeros((n, n))
    for axis, m in enumerate((vehicle.roll, vehicle.pitch)):
        a, b = axis_matrices(m, cfg.rot_alpha_dist_tau_s)
        idx = Rot.AXIS[axis]
        for r in range(4):
            B[idx[r], axis] = b[r, 0]
            for c in range(4):
                A[idx[r], idx[c]] = a[r, c]
        i_om, i_al, i_at, i_b = idx
        A[Rot.THETA_X + axis, i_om] = 1.0  # dtheta' = domega
        # noise inputs: w_t drives alpha_t and (through alpha_t') alpha; w_d drives alpha
        g_t = np.zeros(n)
        g_t[i_al] = 1.0
        g_t[i_at] = 1.0
        Qc += cfg.rot_alpha_t_psd * np.outer(g_t, g_t)
        Qc[i_al, i_al] += cfg.rot_alpha_dist_psd
        Qc[i_b, i_b] += cfg.rot_u_bias_psd
    for i in range(3):
        Qc[Rot.THETA_X + i, Rot.THETA_X + i] = cfg.rot_angle_psd
    return A, B, Qc


@dataclass(frozen=True, slots=True)
class RotationalModel:
    """Discrete RDEKF model for one step ``dt_s`` (see the module docstring)."""

    dt_s: float
    F0: np.ndarray  # 11x11 error-state transition at omega = 0
    Phi_kin: np.ndarray  # 8x8 kinetic transition (the F0 kinetic block)
    Gamma_kin: np.ndarray  # 8x2 kinetic input matrix (u_roll, u_pitch)
    Q: np.ndarray  # 11x11 discrete process noise (Van Loan)

    @classmethod
    def build(cls, vehicle: VehicleModel, cfg: FilterConfig, dt_s: float) -> RotationalModel:
        A, B, Qc = continuous_model(vehicle, cfg)
        F, G = zoh(A, B, dt_s)
        Q = van_loan(A, Qc, dt_s)
        k = Rot.KIN
        return cls(dt_s, F, F[k, k].copy(), G[k, :].copy(), Q)
