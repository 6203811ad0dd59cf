"""State layouts of the two filters, declared once (paper Section III-A).

Every index into a state vector or covariance elsewhere in ``filters/`` comes from here;
no module slices a state with bare numbers.

RDEKF (rotational). The paper's ``x_R = [q, omega, alpha, alpha_t, u_M_bias]`` holds
q (4) and four 2-vectors (x, y body axes): 4 + 2 * 4 = 12 nominal entries (the paper says
13, counting a 3-D rate; yaw rate is not estimated here, it is taken from the gyro). The
quaternion has 4 numbers but 3 degrees of freedom, so the covariance is kept on the
multiplicative *error state* ``q_true = q (x) exp(dtheta / 2)`` with ``dtheta`` a body-frame
rotation vector (3): the RDEKF covariance is 3 + 8 = 11 square and the quaternion is never
"updated additively" (it stays unit norm by construction). Kinetic states (``ROT_KIN_*``)
are stored in their own 8-vector with the same order as the error state after ``dtheta``.

TDEKF (translational). ``x_T = [p_W (3), v_W (3), a_bs_B (3), a_T, u_T_bias]`` = 11
as the paper, plus ``psi_W (N, E)``, 2: the tilt error of the attitude the TDEKF is given
(``R_true = exp([psi x]) R``). The ``a_bs_B`` slot holds the body specific acceleration's
*deviation from the drag/thrust model* (see :mod:`dynest.filters.translational.model`); the
specific force itself is ``a_bs_B = model(v, R, a_T) + slot``.
"""

from __future__ import annotations

__all__ = ["Rot", "Trans"]


class Rot:
    """RDEKF error-state indices (covariance rows/columns, size ``N``)."""

    THETA = slice(0, 3)  # attitude error, body frame, rad
    THETA_X, THETA_Y, THETA_Z = 0, 1, 2
    OMEGA = slice(3, 5)  # body rate x, y, rad/s
    OMEGA_X, OMEGA_Y = 3, 4
    ALPHA = slice(5, 7)  # angular acceleration x, y, rad/s^2
    ALPHA_X, ALPHA_Y = 5, 6
    ALPHA_T = slice(7, 9)  # inertia-normalised thrust moment, rad/s^2
    ALPHA_T_X, ALPHA_T_Y = 7, 8
    U_BIAS = slice(9, 11)  # differential command bias (u_M_bias), normalised command
    U_BIAS_X, U_BIAS_Y = 9, 10
    N = 11
    KIN = slice(3, 11)  # the kinetic (linear) block
    KIN0 = 3  # offset of the kinetic block: kinetic-vector index = error index - KIN0
    N_KIN = 8
    # per-axis chains [omega, alpha, alpha_t, bias] (x axis, y axis), error-state indices
    AXIS = ((OMEGA_X, ALPHA_X, ALPHA_T_X, U_BIAS_X), (OMEGA_Y, ALPHA_Y, ALPHA_T_Y, U_BIAS_Y))
    NAMES = (
        "theta_x", "theta_y", "theta_z", "omega_x", "omega_y", "alpha_x", "alpha_y",
        "alpha_t_x", "alpha_t_y", "u_bias_x", "u_bias_y",
    )


class Trans:
    """TDEKF state indices (state and covariance, size ``N``)."""

    POS = slice(0, 3)  # p_W, NED, m
    POS_N, POS_E, POS_D = 0, 1, 2
    VEL = slice(3, 6)  # v_W, NED, m/s
    VEL_N, VEL_E, VEL_D = 3, 4, 5
    DIST = slice(6, 9)  # a_bs_B deviation from the model, body FRD, m/s^2
    DIST_X, DIST_Y, DIST_Z = 6, 7, 8
    A_T = 9  # mass-normalised thrust magnitude (thrust along -b_z), m/s^2
    U_BIAS = 10  # collective command bias u_T_bias (absorbs the hover command)
    THRUST = slice(9, 11)  # the linear thrust chain [a_T, u_T_bias]
    TILT = slice(11, 13)  # psi_W north, east: tilt error of the given attitude, rad
    TILT_N, TILT_E = 11, 12
    N = 13
    NAMES = (
        "pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d", "dist_x", "dist_y", "dist_z",
        "a_t", "u_t_bias", "tilt_n", "tilt_e",
    )
