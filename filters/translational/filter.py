"""TDEKF: state, covariance, history ring, and predict -> accel -> (delayed) position.

The state ``x`` and covariance ``P`` follow :class:`~dynest.filters.layout.Trans`. Each tick
is bracketed by :meth:`predict` (which opens the next history slot) and :meth:`end_tick`,
which store the step's transition, accelerometer gains/rows and posterior in the history
ring used by the delayed position fusion (:mod:`.position`).
"""

from __future__ import annotations

import math

import numpy as np

from dynest.filters.adaptation import (
    AccelNoiseAdapter,
    AdaptationStatus,
    PositionStuckCheck,
    TiltNoiseAdapter,
)
from dynest.filters.config import FilterConfig
from dynest.filters.discretise import StepCache
from dynest.filters.layout import Trans
from dynest.filters.noise import accel_variances
from dynest.filters.status import AidSourceStatus
from dynest.filters.translational.accel import fuse_accel, set_accel_rows
from dynest.filters.translational.model import (
    GRAVITY_M_S2,
    TranslationalModel,
    drag_rates,
    thrust_integrals,
)
from dynest.filters.translational.position import fuse_position
from dynest.filters.translational.predict import predict
from dynest.filters.update import ScalarFuser
from dynest.identification.parameters import VehicleModel

__all__ = ["TranslationalFilter"]

_V0, _V1 = Trans.VEL.start, Trans.VEL.stop
_POS_BUFFERS = 4  # pending delayed-fix corrections (a 300 Hz source with 4 ms latency: 1-2)


class TranslationalFilter:
    """The translational dynamic EKF (see the module docstring).

    Buffers (hot path, :mod:`.predict` and :mod:`.accel`): ``Px = [P; x^T]`` (14x13; ``P``
    and ``x`` are views of it), ``Fa = [F | u]`` (13x14; ``F`` and ``gu`` views), ``Ha``
    (4x12) holding ``H`` (3x11 view) in ``[[H, 0], [0, 1]]``. The views are rebuilt by
    :meth:`_bind` (also after ``copy.deepcopy`` / unpickling, :meth:`__setstate__`).
    """

    def __init__(self, vehicle: VehicleModel, cfg: FilterConfig, hover_command: float = 0.5):
        self.vehicle = vehicle
        self.cfg = cfg
        n = Trans.N
        self.Px = np.zeros((n + 1, n))
        self.Fa = np.zeros((n, n + 1))
        self.Ha = np.zeros((4, n + 1))
        self.Ha[3, n] = 1.0
        self.work12 = np.zeros((n + 1, n))
        self.Cx = np.zeros((n + 1, 3))  # [P H^T; (H x)^T], then its last row -nu^T
        self.O12 = np.zeros((n + 1, n))
        self.S4 = np.zeros((4, 3))
        self.sinv = np.zeros((3, 3))
        self.work = np.zeros((n, n))
        # history ring (posterior [P; x^T], transition, accelerometer gains/rows per tick)
        self.ring_len = nr = max(4, int(math.ceil(cfg.history_s * cfg.imu_rate_hz)) + 1)
        self.ring_t = [-1] * nr
        self.ring_Px = np.zeros((nr, n + 1, n))
        self.ring_F = np.zeros((nr, n, n))
        self.ring_K = np.zeros((nr, 3, n))  # sequential accel updates: gains, rows
        self.ring_H = np.zeros((nr, 3, n))
        self.ring_nk = [0] * nr
        self.ring_block = [False] * nr  # accel fused as one block (K^T: ring_Kt, H: ring_Hb)
        self.ring_Kt = np.zeros((nr, 3, n))
        self.ring_Hb = np.zeros((nr, 3, n))
        # delayed position fusion (.position): H^T = [I; tau I; 0] (tau on the view
        # pos_Ht_tau), the chain [C_k; -nu^T] per slot, [W_k; -w^T] = that L^-T, the past
        # slots' column updates, scratch
        self.pos_Ht = np.zeros((n, 3))
        self.pos_Ht[:3] = np.eye(3)
        self.pos_D = np.zeros((nr, n + 1, 3))
        # the corrections [W_k; -w^T] of the last fixes, applied to a past slot when a later
        # fix reads it (.position: [buffer, first slot, its time, last slot's time, time of
        # the newest slot corrected]); a few buffers, the oldest applied whole if all in use
        self.pos_E = np.zeros((_POS_BUFFERS, nr, n + 1, 3))
        self.pos_pending: list[list[int]] = []
        self.pos_free = list(range(_POS_BUFFERS))
        self.pos_t_last_us = -(1 << 62)  # the last fix's measurement time (stamp order)
        self.pos_u = np.zeros((n + 1, n))
        self.pos_t3 = np.zeros((3, 3))
        self.pos_t13 = np.zeros((n, 3))
        self.pos_negnu = np.zeros(3)
        self.pos_linv_t = np.zeros((3, 3))
        # step_model's source rows: [[I 0] (constant); F_v (3x11)] then the 9 H entries
        nc = n + 1 - _V0
        self.rows_buf = np.zeros(6 * nc + 9)
        self.rows_buf[: 3 * nc].reshape(3, nc)[:, :3] = np.eye(3)
        self.rows_pv = np.zeros((6, nc))
        self._bind()
        x = self.x
        x[Trans.A_T] = GRAVITY_M_S2
        x[Trans.U_BIAS] = hover_command
        self.P[:] = np.diag(self.initial_variances())
        H = self.H
        for j in range(3):
            H[j, Trans.DIST_X + j] = 1.0
        H[2, Trans.A_T] = -1.0
        self.hv = (0.0,) * 9  # the velocity entries of H (row-major), as floats
        self.rows_R = None  # the R the rows of H were written for
        self.n_since_sym = 0
        self.fuser = ScalarFuser(n)
        self.xtmp = np.zeros(n)
        self.r3_acc = accel_variances(vehicle, cfg)  # x, y, z (filters.noise)
        self.gate_acc = cfg.accel_gate
        self.gate_pos = cfg.position_gate
        self.reset_timeout_us = int(round(cfg.position_reset_timeout_s * 1e6))
        self.reset_min_rejections = cfg.position_reset_min_rejections
        self.streak_innov0 = (0.0, 0.0, 0.0)
        self.status_accel = AidSourceStatus("accel")
        self.status_position = AidSourceStatus("position")
        self.n_acc_updates = 0
        self._models: StepCache[tuple] = StepCache()
        # in-flight noise adaptation (filters.adaptation): hooks in set_step, fuse_accel,
        # fuse_position; None when off
        self.adaptation = AdaptationStatus()
        self.tilt_adapter = (TiltNoiseAdapter(vehicle, cfg, self.adaptation)
                             if cfg.adapt_tilt_noise else None)
        self.accel_adapter = (AccelNoiseAdapter(self.r3_acc, cfg, self.adaptation)
                              if cfg.adapt_accel_noise else None)
        self.position_stuck = PositionStuckCheck(cfg, self.adaptation)
        self.dt_us = 0
        self.set_step(int(round(cfg.imu_dt_s * 1e6)))
        self.head = 0
        self.count = 0
        self.t_us: int | None = None

    def _bind(self) -> None:
        """(Re)build the views into the buffers."""
        n = Trans.N
        Px, Fa, Ha = self.Px, self.Fa, self.Ha
        self.P = Px[:n]
        self.x = Px[n]
        self.pdiag = Px.reshape(-1)[: n * n : n + 1]  # diag(P), a strided view
        self.F = Fa[:, :n]
        self.F_T = self.F.T
        self.gu = Fa[:, n]
        self.Fpv = Fa[:_V1, _V0:]  # position and velocity rows over [v, d, a_T, b | u]
        nc = n + 1 - _V0
        rb = self.rows_buf
        self.rows_src = rb[: 6 * nc].reshape(6, nc)
        self.rows_in = rb[3 * nc:]
        self.rows_h = rb[6 * nc:].reshape(3, 3)
        self.H = Ha[:3, :n]
        self.H_T = self.H.T
        self.Hv = Ha[:3, _V0:_V1]
        self.work12_P = self.work12[:n]
        self.work12_x = self.work12[n]
        self.sinv_flat = self.sinv.reshape(-1)
        self.C = self.Cx[:n]  # P H^T
        self.C_T = self.C.T
        self.ring_x = self.ring_Px[:, n]
        self.ring_P = self.ring_Px[:, :n]
        self.pos_Ht_tau = self.pos_Ht.reshape(-1)[9:18:4]  # entries (3, 0), (4, 1), (5, 2)
        self.pos_D2 = self.pos_D.reshape(-1, 3)  # the slots' rows stacked (one product)
        self.pos_E_k = list(self.pos_E)
        self.pos_E2 = [e.reshape(-1, 3) for e in self.pos_E]
        self.ring_Px_k = list(self.ring_Px)
        self.pos_linv_t_flat = self.pos_linv_t.reshape(-1)
        # per-slot views, made once (indexing a list is cheaper than slicing an array; the
        # delayed fusion's chain visits a few slots per fix)
        self.ring_F_k = list(self.ring_F)
        self.ring_Hb_k = list(self.ring_Hb)
        self.ring_K_k = [kt.T for kt in self.ring_Kt]  # K = (K^T)^T, 13 x 3
        self.pos_C_k = [d[:n] for d in self.pos_D]  # C_k in the chain buffer

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._bind()

    def initial_variances(self) -> np.ndarray:
        c = self.cfg
        v = np.zeros(Trans.N)
        v[Trans.POS] = c.init_pos_std_m**2
        v[Trans.VEL] = c.init_vel_std_m_s**2
        v[Trans.DIST] = c.init_dist_std_m_s2**2
        v[Trans.A_T] = c.init_thrust_std_m_s2**2
        v[Trans.U_BIAS] = c.init_u_t_bias_std**2
        v[Trans.TILT] = c.init_tilt_std_rad**2
        return v

    def set_vehicle(self, vehicle: VehicleModel) -> None:
        """Re-discretise on a refined model (:mod:`dynest.filters.refinement`); the slot
        ``d`` moves by the drag change so that ``a_bs = model + d`` stays continuous (the
        next step's ``R``, close to the last one, is taken as that of ``x``'s velocity)."""
        old = drag_rates(self.vehicle)
        new = drag_rates(vehicle)
        R = self.rows_R
        if R is not None:
            v = self.x[Trans.VEL]
            for j in range(3):
                vb = R[0][j] * v[0] + R[1][j] * v[1] + R[2][j] * v[2]
                self.x[Trans.DIST_X + j] += (new[j] - old[j]) * vb
        self.vehicle = vehicle
        self._models.clear()
        ta = self.tilt_adapter
        if ta is not None:
            ta.set_vehicle(vehicle)
        dt_us, self.dt_us = self.dt_us, 0
        self.set_step(dt_us)
        self.rows_R = None

    def set_step(self, dt_us: int) -> None:
        """Select (building and caching if new) the discretisation for ``dt_us``."""
        entry = self._models.get_or_build(
            dt_us, lambda dt: (TranslationalModel.build(self.vehicle, self.cfg, dt),
                               thrust_integrals(self.vehicle, dt)))
        m, ints = entry
        self.model = m
        self.dt_us = dt_us
        self.dt_s = dt = m.dt_s
        self.drag = m.drag
        self.Q = m.Q
        if self.tilt_adapter is not None:
            self.Q = self.tilt_adapter.q_matrix(dt_us, m.Q)
        td = self.cfg.trans_dist_tau_s
        self.dt_dist = td * (1.0 - math.exp(-dt / td))
        self.thrust_int = ints
        iaa, iab, iau, ia1 = ints
        self.thrust_coef = (-iaa, -iab, iau, ia1)
        self.half_dt = hd = 0.5 * dt
        self.rows_map = np.block([[hd * np.eye(3), hd * np.eye(3)],
                                  [np.zeros((3, 3)), np.eye(3)]])
        self.g_dt = GRAVITY_M_S2 * dt
        Fa = self.Fa
        Fa[:] = 0.0
        F = self.F
        F[:] = np.eye(Trans.N)
        F[Trans.DIST, Trans.DIST] = m.dist_decay * np.eye(3)
        F[Trans.THRUST, Trans.THRUST] = m.Phi_thrust
        g = m.Gamma_thrust
        self.gamma_u0, self.gamma_10 = float(g[0, 0]), float(g[0, 1])
        self.gamma_u1, self.gamma_11 = float(g[1, 0]), float(g[1, 1])

    # -- the tick --------------------------------------------------------------------------
    def predict(self, dt_us: int, R, u_t: float, a_w=None) -> None:
        """One step; ``a_w``: the world specific force at the step's start for the tilt
        columns (``None``: from the state)."""
        if dt_us != self.dt_us:
            self.set_step(dt_us)
        predict(self, R, u_t, a_w)
        ta = self.tilt_adapter
        if ta is not None and a_w is not None:  # acceleration-driven tilt noise
            q = ta.accel_q_dt * (a_w[0] * a_w[0] + a_w[1] * a_w[1])
            pd = self.pdiag
            pd[Trans.TILT_N] += q
            pd[Trans.TILT_E] += q
        h = self.head + 1
        if h == self.ring_len:
            h = 0
        self.head = h
        self.ring_F[h] = self.F
        self.ring_nk[h] = 0
        self.ring_block[h] = False
        self.n_acc_updates = 0

    def fuse_accel(self, t_us: int, R, z: tuple[float, float, float]) -> int:
        ad = self.accel_adapter
        if ad is not None and not ad.before(z):  # a stuck sensor (filters.adaptation)
            st = self.status_accel
            st.timestamp_us = t_us
            st.rejected = True
            st.fused = False
            return 0
        if R is not self.rows_R:  # predict wrote the rows for its R
            set_accel_rows(self, R)
        n = fuse_accel(self, t_us, z)
        if ad is not None:
            ad.after(self)
        return n

    def end_tick(self, t_us: int) -> None:
        h = self.head
        self.ring_t[h] = t_us
        self.ring_Px[h] = self.Px
        c = self.count
        if c < self.ring_len:
            self.count = c + 1
        self.t_us = t_us

    def history_index(self, t_us: int) -> int | None:
        """Ring slot of the newest stored posterior at or before ``t_us`` (None: too old)."""
        k = self.head
        n = self.ring_len
        rt = self.ring_t
        dt = self.dt_us
        back = (rt[k] - t_us + dt - 1) // dt  # ticks back on a regular grid (a guess)
        if 0 < back < self.count:
            j = k - back
            if j < 0:
                j += n
            if rt[j] <= t_us < rt[j + 1 if j + 1 < n else 0]:
                return j
        for _ in range(self.count):
            if self.ring_t[k] <= t_us:
                return k
            k = (k - 1) % n
        return None

    def fuse_position(self, t_meas_us: int, z, r: float) -> str | None:
        ps = self.position_stuck
        if ps.refuse(z, self.status_position.rejected):
            return "stuck"  # a frozen source (filters.adaptation): not fused, no reset
        reason = fuse_position(self, t_meas_us, z, r)
        if reason is None:
            ps.fused(z)
        if self.tilt_adapter is not None:
            self.tilt_adapter.after_fix(self, t_meas_us, r, reason)
        return reason

    def reset_position(self, z: tuple[float, float, float], var: float) -> None:
        """Set the position to a fix (first fix): cross-covariances of p zeroed."""
        self.x[Trans.POS] = z
        P = self.P
        P[Trans.POS, :] = 0.0
        P[:, Trans.POS] = 0.0
        P[Trans.POS, Trans.POS] = var * np.eye(3)
        self.ring_Px[self.head] = self.Px
        self.count = 1
        self.pos_free.extend(e[0] for e in self.pos_pending)
        self.pos_pending.clear()

    def reset_position_by(
        self, delta: tuple[float, float, float], var: float,
        dv: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        """Gate lock-out reset (:mod:`.position`): the position moves by ``delta`` (the
        rejected fix's innovation) with variance ``var``, the velocity by ``dv`` (the
        innovations' drift over the rejected streak: the mean velocity error) with variance
        ``init_vel_std_m_s**2 + dv_i**2``; both blocks' cross-covariances are zeroed (EKF2's
        ``uncorrelateCovarianceSetVariance``) and the history restarts here."""
        x = self.x
        P = self.P
        P[Trans.POS, :] = 0.0
        P[:, Trans.POS] = 0.0
        P[Trans.VEL, :] = 0.0
        P[:, Trans.VEL] = 0.0
        iv = self.cfg.init_vel_std_m_s**2
        for j in range(3):
            x[Trans.POS_N + j] += delta[j]
            x[Trans.VEL_N + j] += dv[j]
            P[Trans.POS_N + j, Trans.POS_N + j] = var
            P[Trans.VEL_N + j, Trans.VEL_N + j] = iv + dv[j] * dv[j]
        idv = self.cfg.init_dist_std_m_s2**2
        for i in range(Trans.DIST_X, Trans.DIST_Z + 1):
            P[i, i] += idv
        self.ring_Px[self.head] = self.Px
        self.count = 1
        self.pos_free.extend(e[0] for e in self.pos_pending)
        self.pos_pending.clear()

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
