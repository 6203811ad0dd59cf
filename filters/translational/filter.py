"""TDEKF: state, covariance, history ring, and predict -> accel -> (delayed) position.

The state ``x`` and covariance ``P`` follow :class:`~dynest.filters.layout.Trans`. Each tick
is bracketed by :meth:`begin_tick` (done by ``predict``) and :meth:`end_tick`, which store the
step's transition, accelerometer gains/rows and posterior in the history ring used by the
delayed position fusion (:mod:`.position`).
"""

from __future__ import annotations

import math

import numpy as np

from dynest.filters.config import FilterConfig
from dynest.filters.layout import Trans
from dynest.filters.status import AidSourceStatus
from dynest.filters.translational.accel import fuse_accel, set_accel_rows
from dynest.filters.translational.model import (
    GRAVITY_M_S2,
    TranslationalModel,
    thrust_integrals,
)
from dynest.filters.translational.position import fuse_position
from dynest.filters.translational.predict import predict
from dynest.filters.update import ScalarFuser
from dynest.identification.parameters import VehicleModel

__all__ = ["TranslationalFilter"]

_V0 = Trans.VEL.start


class TranslationalFilter:
    """The translational dynamic EKF (see the module docstring)."""

    def __init__(self, vehicle: VehicleModel, cfg: FilterConfig, hover_command: float = 0.5):
        self.vehicle = vehicle
        self.cfg = cfg
        n = Trans.N
        self.x = np.zeros(n)
        self.x[Trans.A_T] = GRAVITY_M_S2
        self.x[Trans.U_BIAS] = hover_command
        self.P = np.diag(self.initial_variances())
        self.F = np.eye(n)
        self.H = np.zeros((3, n))
        for j in range(3):
            self.H[j, Trans.DIST_X + j] = 1.0
        self.H[2, Trans.A_T] = -1.0
        self.n_since_sym = 0
        self.work = np.zeros((n, n))
        self.xtmp = np.zeros(n)
        self.gu = np.zeros(n)
        self.w = np.zeros((3, n - _V0))
        self.w_flat = self.w.reshape(-1)
        self.base_v = np.zeros((3, n - _V0))
        self.base_v[:, :3] = np.eye(3)
        self.fuser = ScalarFuser(n)
        self.r_acc = cfg.accel_std_m_s2**2
        self.gate_acc = cfg.accel_gate
        self.gate_pos = cfg.position_gate
        self.status_accel = AidSourceStatus("accel")
        self.status_position = AidSourceStatus("position")
        self.n_acc_updates = 0
        self._models: dict[int, tuple] = {}
        self.set_step(int(round(cfg.imu_dt_s * 1e6)))
        # history ring
        self.ring_len = nr = max(4, int(math.ceil(cfg.history_s * cfg.imu_rate_hz)) + 1)
        self.ring_t = np.full(nr, -1, dtype=np.int64)
        self.ring_x = np.zeros((nr, n))
        self.ring_P = np.zeros((nr, n, n))
        self.ring_F = np.zeros((nr, n, n))
        self.ring_K = np.zeros((nr, 3, n))
        self.ring_H = np.zeros((nr, 3, n))
        self.ring_nk = np.zeros(nr, dtype=np.int64)
        self.ring_block = np.zeros(nr, dtype=bool)  # accel fused as one block (K: ring_Kb)
        self.ring_Kb = np.zeros((nr, n, 3))
        self.ring_Hb = np.zeros((nr, 3, n))
        self.acc_C = np.zeros((n, 3))
        self.H_T = self.H.T  # a view: follows the rows
        self._sinv = np.zeros((3, 3))
        self.head = 0
        self.count = 0
        self.t_us: int | None = None

    def initial_variances(self) -> np.ndarray:
        c = self.cfg
        v = np.zeros(Trans.N)
        v[Trans.POS] = c.init_pos_std_m**2
        v[Trans.VEL] = c.init_vel_std_m_s**2
        v[Trans.DIST] = c.init_dist_std_m_s2**2
        v[Trans.A_T] = c.init_thrust_std_m_s2**2
        v[Trans.U_BIAS] = c.init_u_t_bias_std**2
        return v

    def set_step(self, dt_us: int) -> None:
        """Select (building and caching if new) the discretisation for ``dt_us``."""
        entry = self._models.get(dt_us)
        if entry is None:
            if len(self._models) > 16:
                self._models.clear()
            dt = dt_us * 1e-6
            entry = (TranslationalModel.build(self.vehicle, self.cfg, dt),
                     thrust_integrals(self.vehicle, dt))
            self._models[dt_us] = entry
        m, ints = entry
        self.model = m
        self.dt_us = dt_us
        dt = m.dt_s
        td = self.cfg.trans_dist_tau_s
        self.dt_dist = td * (1.0 - math.exp(-dt / td))
        self.thrust_int = ints
        self.half_dt = 0.5 * dt
        self.g_dt = GRAVITY_M_S2 * dt
        self.base_p = np.zeros((3, Trans.N - _V0))
        self.base_p[:, :3] = dt * np.eye(3)
        F = self.F
        F[:] = np.eye(Trans.N)
        F[Trans.DIST, Trans.DIST] = m.dist_decay * np.eye(3)
        F[Trans.THRUST, Trans.THRUST] = m.Phi_thrust
        g = m.Gamma_thrust
        self.gamma_u0, self.gamma_10 = float(g[0, 0]), float(g[0, 1])
        self.gamma_u1, self.gamma_11 = float(g[1, 0]), float(g[1, 1])

    # -- the tick --------------------------------------------------------------------------
    def predict(self, dt_us: int, R, u_t: float) -> None:
        if dt_us != self.dt_us:
            self.set_step(dt_us)
        predict(self, R, u_t)
        self.head = h = (self.head + 1) % self.ring_len
        self.ring_F[h] = self.F
        self.ring_nk[h] = 0
        self.ring_block[h] = False
        self.n_acc_updates = 0

    def fuse_accel(self, t_us: int, R, z: tuple[float, float, float]) -> int:
        set_accel_rows(self, R)
        return fuse_accel(self, t_us, z)

    def acc_Sinv_buf(self, rows) -> np.ndarray:  # noqa: N802
        s = self._sinv
        s[:] = rows
        return s

    def end_tick(self, t_us: int) -> None:
        h = self.head
        self.ring_t[h] = t_us
        self.ring_x[h] = self.x
        self.ring_P[h] = self.P
        self.count = min(self.count + 1, self.ring_len)
        self.t_us = t_us

    def history_index(self, t_us: int) -> int | None:
        """Ring slot of the newest stored posterior at or before ``t_us`` (None: too old)."""
        k = self.head
        n = self.ring_len
        for _ in range(self.count):
            if self.ring_t[k] <= t_us:
                return k
            k = (k - 1) % n
        return None

    def fuse_position(self, t_meas_us: int, z, r: float) -> str | None:
        return fuse_position(self, t_meas_us, z, r)

    def reset_position(self, z: tuple[float, float, float], var: float) -> None:
        """Set the position to a fix (first fix): cross-covariances of p zeroed."""
        self.x[Trans.POS] = z
        P = self.P
        P[Trans.POS, :] = 0.0
        P[:, Trans.POS] = 0.0
        P[Trans.POS, Trans.POS] = var * np.eye(3)
        self.ring_x[self.head] = self.x
        self.ring_P[self.head] = P
        self.count = 1

    def symmetrise(self) -> None:
        """``P <- (P + P^T) / 2`` (bit-exact symmetry; the predict calls it periodically)."""
        P, T = self.P, self.work
        np.add(P, P.T, out=T)
        np.multiply(T, 0.5, out=P)
        self.n_since_sym = 0

    def inflate(self) -> None:
        self.P[np.diag_indices(Trans.N)] += self.initial_variances()

    # -- read-outs -------------------------------------------------------------------------
    def specific_force(self) -> np.ndarray:
        """``a_bs_B`` = model + slot, with the rows of the latest ``R`` (``H x``)."""
        return self.H @ self.x
