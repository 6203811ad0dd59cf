"""RDEKF: state, covariance and the sequence predict -> gyro -> attitude (paper Sec. III).

The mean is ``q`` (plain floats) plus the kinetic 8-vector ``xk`` (layout
:class:`~dynest.filters.layout.Rot`, kinetic index = error index - ``Rot.KIN0``); ``P`` is
the 11x11 error-state covariance. Step sizes other than the nominal one (IMU gaps) get
their own exact discretisation, cached.
"""

from __future__ import annotations

import numpy as np

from dynest.filters.config import FilterConfig
from dynest.filters.discretise import StepCache
from dynest.filters.layout import Rot
from dynest.filters.noise import gyro_variances
from dynest.filters.quat import Quat, qexp_mul, rotmat
from dynest.filters.rotational.attitude import fuse_attitude
from dynest.filters.rotational.gyro import fuse_gyro
from dynest.filters.rotational.model import RotationalModel
from dynest.filters.rotational.predict import predict
from dynest.filters.status import AidSourceStatus
from dynest.filters.update import ScalarFuser
from dynest.identification.parameters import VehicleModel

__all__ = ["RotationalFilter"]


class RotationalFilter:
    """The rotational dynamic EKF (see the module docstring)."""

    def __init__(self, vehicle: VehicleModel, cfg: FilterConfig, q0: Quat = (1.0, 0.0, 0.0, 0.0)):
        self.vehicle = vehicle
        self.cfg = cfg
        self._models: StepCache[RotationalModel] = StepCache()
        self.q: Quat = q0
        self.omega_z = 0.0
        self.xk = np.zeros(Rot.N_KIN)
        self.xu = np.zeros(Rot.N_KIN + 2)
        self.dx = np.zeros(Rot.N)
        self.n_since_sym = 0
        self.work = np.zeros((Rot.N, Rot.N))
        self.fuser = ScalarFuser(Rot.N)
        self.r2_gyro = gyro_variances(vehicle, cfg)  # x, y (filters.noise)
        self.r_att = cfg.attitude_std_rad**2
        self.gate_gyro = cfg.gyro_gate
        self.gate_att = cfg.attitude_gate
        self.status_gyro = AidSourceStatus("gyro")
        self.status_attitude = AidSourceStatus("attitude")
        self.P = np.diag(self.initial_variances())
        self.gyro_G = np.zeros((3, 2))
        self.F_att_buf = np.zeros(9)  # the predict's attitude block, flat, then copied in
        self.gyro_Y3 = np.zeros((3, Rot.N))
        self.att_G = np.zeros((4, 3))  # attitude block update: [L^-1; e^T L^-1] -> [Y; dx^T]
        self.att_Y4 = np.zeros((4, Rot.N))
        self.R_pred = rotmat(q0)
        self.inv_t_drag = (1.0 / vehicle.roll.T_drag_s, 1.0 / vehicle.pitch.T_drag_s)
        self.set_step(int(round(cfg.imu_dt_s * 1e6)))
        self._bind()

    def set_vehicle(self, vehicle: VehicleModel) -> None:
        """Re-discretise on a refined model (:mod:`dynest.filters.refinement`); the state
        (``alpha`` included) is kept, only its dynamics change."""
        self.vehicle = vehicle
        self.inv_t_drag = (1.0 / vehicle.roll.T_drag_s, 1.0 / vehicle.pitch.T_drag_s)
        self._models.clear()
        self.set_step(self.dt_us)
        self._bind()

    def _bind(self) -> None:
        """(Re)build the views into the buffers (also after ``copy.deepcopy``)."""
        self.P_omega = self.P[Rot.OMEGA]  # rows = columns (P symmetric)
        Y3 = self.gyro_Y3
        self.gyro_G_flat = self.gyro_G.reshape(-1)
        self.gyro_Y = Y3[:2]
        self.gyro_Y_T = self.gyro_Y.T
        self.gyro_dtheta = Y3[2, Rot.THETA]
        self.gyro_dkin = Y3[2, Rot.KIN]
        self.P_theta = self.P[Rot.THETA]  # rows = columns (P symmetric)
        self.att_G_flat = self.att_G.reshape(-1)
        self.att_Y = self.att_Y4[:3]
        self.att_Y_T = self.att_Y.T
        self.att_dtheta = self.att_Y4[3, Rot.THETA]
        self.att_dkin = self.att_Y4[3, Rot.KIN]
        self.F_T = self.F.T
        self.F_att = self.F[Rot.THETA, Rot.THETA]
        self.F_att_src = self.F_att_buf.reshape(3, 3)

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._bind()

    def initial_variances(self) -> np.ndarray:
        c = self.cfg
        v = np.zeros(Rot.N)
        v[Rot.THETA] = c.init_angle_std_rad**2
        v[Rot.OMEGA] = c.init_omega_std_rad_s**2
        v[Rot.ALPHA] = c.init_alpha_std_rad_s2**2
        v[Rot.ALPHA_T] = c.init_alpha_t_std_rad_s2**2
        v[Rot.U_BIAS] = c.init_u_m_bias_std**2
        return v

    def set_step(self, dt_us: int) -> None:
        """Select (building and caching if new) the discretisation for ``dt_us``."""
        m = self._models.get_or_build(
            dt_us, lambda dt: RotationalModel.build(self.vehicle, self.cfg, dt))
        self.model = m
        self.dt_us = dt_us
        self.F = m.F0.copy()
        self.F_T = self.F.T
        self.F_att = self.F[Rot.THETA, Rot.THETA]
        self.phi_gamma = np.hstack([m.Phi_kin, m.Gamma_kin])

    def predict(self, dt_us: int, u_roll: float, u_pitch: float, gyro_z: float) -> None:
        if dt_us != self.dt_us:
            self.set_step(dt_us)
        predict(self, u_roll, u_pitch, gyro_z)

    def fuse_gyro(self, t_us: int, gx: float, gy: float) -> bool:
        return fuse_gyro(self, t_us, gx, gy)

    def fuse_attitude(self, t_us: int, q: Quat) -> bool:
        return fuse_attitude(self, t_us, q)

    def inject(self) -> None:
        """Move the accumulated error-state correction ``dx`` into the mean and zero it."""
        dx = self.dx
        rx, ry, rz = dx[Rot.THETA].tolist()
        self.q = qexp_mul(self.q, rx, ry, rz)
        self.xk += dx[Rot.KIN]
        dx.fill(0.0)

    def symmetrise(self) -> None:
        """``P <- (P + P^T) / 2`` (bit-exact symmetry; the predict calls it periodically)."""
        P, T = self.P, self.work
        np.add(P, P.T, out=T)
        np.multiply(T, 0.5, out=P)
        self.n_since_sym = 0

    def inflate(self) -> None:
        """Add the initial covariance (after a long gap): the old state is no longer trusted."""
        self.P[np.diag_indices(Rot.N)] += self.initial_variances()

    # -- read-outs -------------------------------------------------------------------------
    @property
    def omega(self) -> tuple[float, float, float]:
        return (float(self.xk[Rot.OMEGA_X - Rot.KIN0]), float(self.xk[Rot.OMEGA_Y - Rot.KIN0]),
                self.omega_z)

    @property
    def alpha(self) -> tuple[float, float, float]:
        return (float(self.xk[Rot.ALPHA_X - Rot.KIN0]), float(self.xk[Rot.ALPHA_Y - Rot.KIN0]),
                0.0)

    @property
    def R(self) -> tuple[tuple[float, float, float], ...]:  # noqa: N802 - the paper's symbol
        return rotmat(self.q)
