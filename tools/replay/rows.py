"""The replay's output rows: one per estimate (every IMU sample the filters ticked on).

Columns (``COLUMNS``; SI, world NED, body FRD; ``t_s`` is the flight controller's boot time
of the IMU sample, seconds):

* the estimate: ``q_w .. q_z`` (NED <- FRD), ``omega_{x,y,z}_rad_s``, ``alpha_{x,y}_rad_s2``,
  ``pos_{n,e,d}_m``, ``vel_{n,e,d}_m_s``, ``acc_{n,e,d}_m_s2`` (inertial, NED),
  ``sf_{x,y,z}_m_s2`` (body specific force);
* covariance diagonals: ``var_pos_*_m2``, ``var_vel_*_m2_s2`` (TDEKF), ``var_att_{x,y,z}_rad2``
  (RDEKF attitude error), ``var_omega_{x,y}_rad2_s2``;
* per aiding source (``gyro``, ``accel``, ``attitude``, ``position``): the innovation per
  axis, the largest test ratio (``innov^2 / (gate^2 S)``, above 1 = outside the gate) and
  ``*_status``: 0 no fusion attempt since the previous row, 1 fused, 2 rejected. The
  innovation and ratio of a row without an attempt are NaN;
* ``reset_counter``: the estimates' discontinuities (filters rebuilt, position resets);
* the raw IMU sample the row was made on: ``imu_acc_{x,y,z}_m_s2``, ``imu_gyro_{x,y,z}_rad_s``.

:class:`EstimateRows` collects them in chunks of float64 arrays (a row costs one tuple and
one ``array.extend``: no numpy per sample).
"""

from __future__ import annotations

from array import array

import numpy as np

__all__ = ["COLUMNS", "SOURCES", "EstimateRows", "FUSED", "REJECTED", "NO_ATTEMPT"]

NO_ATTEMPT, FUSED, REJECTED = 0, 1, 2
_NAN = float("nan")

SOURCES = {
    "gyro": ("x_rad_s", "y_rad_s"),
    "accel": ("x_m_s2", "y_m_s2", "z_m_s2"),
    "attitude": ("x_rad", "y_rad", "z_rad"),
    "position": ("n_m", "e_m", "d_m"),
}

COLUMNS: tuple[str, ...] = (
    "t_s", "q_w", "q_x", "q_y", "q_z",
    "omega_x_rad_s", "omega_y_rad_s", "omega_z_rad_s", "alpha_x_rad_s2", "alpha_y_rad_s2",
    "pos_n_m", "pos_e_m", "pos_d_m", "vel_n_m_s", "vel_e_m_s", "vel_d_m_s",
    "acc_n_m_s2", "acc_e_m_s2", "acc_d_m_s2", "sf_x_m_s2", "sf_y_m_s2", "sf_z_m_s2",
    "var_pos_n_m2", "var_pos_e_m2", "var_pos_d_m2",
    "var_vel_n_m2_s2", "var_vel_e_m2_s2", "var_vel_d_m2_s2",
    "var_att_x_rad2", "var_att_y_rad2", "var_att_z_rad2",
    "var_omega_x_rad2_s2", "var_omega_y_rad2_s2",
) + tuple(
    c for src, axes in SOURCES.items()
    for c in (*(f"{src}_innov_{a}" for a in axes), f"{src}_ratio", f"{src}_status")
) + ("reset_counter", "imu_acc_x_m_s2", "imu_acc_y_m_s2", "imu_acc_z_m_s2",
      "imu_gyro_x_rad_s", "imu_gyro_y_rad_s", "imu_gyro_z_rad_s")
N_COLUMNS = len(COLUMNS)
_CHUNK_ROWS = 65536


class _Source:
    """Change detection of one status record between rows."""

    __slots__ = ("st", "ts", "nf", "nr", "n", "none")

    def __init__(self, st, n: int) -> None:
        self.st = st
        self.ts, self.nf, self.nr = st.timestamp_us, st.n_fused, st.n_rejected
        self.n = n
        self.none = (_NAN,) * n + (_NAN, float(NO_ATTEMPT))

    def row(self) -> tuple[float, ...]:
        st = self.st
        ts, nf, nr = st.timestamp_us, st.n_fused, st.n_rejected
        if ts == self.ts and nf == self.nf and nr == self.nr:
            return self.none
        self.ts, self.nf, self.nr = ts, nf, nr
        inn = st.innovation
        if len(inn) != self.n:
            return self.none
        r = st.test_ratio
        return (*inn, max(r) if r else _NAN, float(REJECTED if st.rejected else FUSED))


class EstimateRows:
    """Rows of ``COLUMNS``; ``add(estimate, estimator, reset_counter, imu)`` per estimate."""

    def __init__(self) -> None:
        self._chunks: list[np.ndarray] = []
        self._buf = array("d")
        self._est = None
        self._srcs: tuple[_Source, ...] = ()
        self._pvar = None
        self.n = 0

    def _bind(self, est) -> None:
        self._est = est
        st = est.status
        self._srcs = tuple(_Source(st[k], len(axes)) for k, axes in SOURCES.items())
        P = est.rot.P
        # a strided view of the RDEKF's diagonal (attitude error 0..2, rate 3..4): P is
        # updated in place for the estimator's life
        self._pvar = P.reshape(-1)[: 5 * (P.shape[0] + 1): P.shape[0] + 1]

    def add(self, e, est, reset_counter: int, imu) -> None:
        if est is not self._est:
            self._bind(est)
        g, a, at, p = self._srcs
        buf = self._buf
        al = e.alpha_frd_rad_s2
        buf.extend((e.t_us * 1e-6, *e.q_ned_from_body, *e.omega_frd_rad_s, al[0], al[1],
                    *e.pos_ned_m, *e.vel_ned_m_s, *e.accel_ned_m_s2,
                    *e.specific_force_frd_m_s2, *e.pos_var_ned_m2, *e.vel_var_ned_m2_s2,
                    *self._pvar.tolist(), *g.row(), *a.row(), *at.row(), *p.row(),
                    reset_counter, *imu.accel_frd_m_s2, *imu.gyro_frd_rad_s))
        self.n += 1
        if self.n % _CHUNK_ROWS == 0:
            self._flush()

    def _flush(self) -> None:
        if self._buf:
            self._chunks.append(np.frombuffer(self._buf, dtype=np.float64)
                                .reshape(-1, N_COLUMNS).copy())
            self._buf = array("d")

    def table(self) -> np.ndarray:
        """All rows, (n, len(COLUMNS))."""
        self._flush()
        if not self._chunks:
            return np.zeros((0, N_COLUMNS))
        if len(self._chunks) > 1:
            self._chunks = [np.concatenate(self._chunks)]
        return self._chunks[0]
