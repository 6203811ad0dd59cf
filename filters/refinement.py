"""In-flight refinement of the model parameters the relay test does not pin (issue 13,
item 2): bounded, excitation-gated, reported (``DynamicEstimator.refinement``).

The relay test sees each loop near its oscillation frequency. There the drag pole is
invisible: the attitude loops give ``K / T_drag`` (the angular acceleration per command)
but not ``T_drag`` apart, the lateral loops ``K / T`` (= g) but not the drag time constant
``T``, and the altitude loop's drag pole is at the edge of what its cycles see (the
``observed`` flags of the parameters file's provenance). Its delay is the loop's (the
override's path included), not the motor-output-to-gyro delay the RDEKF reads its commands
at. Beside the filters, on signals they already hold, least-squares fits (with an
intercept, which takes a constant: the mean wind's drag, an accelerometer bias, a command
bias) of the model's equation error, per interval of IMU samples (``refine_rate_hz``):

- **lateral drag** (x, y): the TDEKF's body specific-force slot ``d_B`` (``a_bs = model +
  d``, :mod:`.translational.model`; with the velocity pinned by the fixes it is the only
  state that explains the accelerometer there) on the body velocity: ``d = -(c_true - c)
  v_B`` for a drag rate ``c = 1 / T`` in error;
- **vertical drag**: the measured z specific force minus the model's (drag and the
  open-loop thrust deviation ``psi_z``, the collective through the propulsion lag) on
  ``v_Bz`` (the slot is not used on z: the filter splits an error between it and the
  thrust state);
- **attitude drag and input delay** (roll, pitch): the change of the measured rate over
  the interval minus the open-loop model's (``psi_i``: the delayed differential command
  through the propulsion lag, minus ``omega / T_drag``; trapezoid) on ``h omega``, ``h psi``
  and the change of ``psi`` (``-(tau_true - tau)`` per unit of it); the delay is the
  inverse-variance mean of both axes' fits;
- the gains the relay observes (``K / T_drag``: battery sag, payload) only with
  ``refine_gains`` (off: biased, see ``FilterConfig``).

The sums are collected per window of ``refine_window_s`` and merged into a memory that
forgets with ``refine_memory_s``. A window holding an accelerometer or gyro gate rejection,
a position reset or a flagged sensor fault (:mod:`.adaptation`) is discarded (``frozen``).
At each window's close the memory's fit is tested: its standard errors use an effective
sample count of (interval / 2 ``T_d``) per collected sample (``T_d`` the slot's
correlation time, the filters' own Gauss-Markov model of it), and a parameter moves only
where its fit is significant (``|b| > refine_significance`` standard errors) and pinned
(the standard error within ``refine_rel_se`` of the parameter): a flight without
excitation leaves it where identification put it. The step is the fit itself, limited to
x 1/2 .. x 2 per window (the delay to ``refine_delay_step_s``) and to
``refine_bounds_unobserved`` (``refine_bounds_observed`` for a parameter the relay
observed, or a model without provenance) of the identified value (the delay within
``refine_delay_bound_s``); the channel's memory then restarts (its sums were taken on the
old model). The filters are re-discretised on the new parameters (``set_vehicle``, a few
tenths of a millisecond, at most once per window); the TDEKF's slot moves by the drag
change so that the published specific force stays continuous.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from dynest.filters.config import FilterConfig
from dynest.filters.layout import Trans
from dynest.identification.parameters import VehicleModel

if TYPE_CHECKING:
    from dynest.filters.estimator import DynamicEstimator

__all__ = ["RefinementStatus", "ModelRefiner"]

_G = 9.80665
_STEP = 2.0  # per-window change of a parameter, either way


@dataclass(slots=True)
class RefinementStatus:
    """What the in-flight refinement changed (current value, the identified one)."""

    lateral_T_s: tuple[float, float]  # x, y drag time constants (s)
    lateral_T_s_identified: tuple[float, float]
    vertical_T_drag_s: float
    vertical_T_drag_s_identified: float
    thrust_scale: float = 1.0  # x the identified K_z / T_drag_z (thrust per collective)
    attitude_T_drag_s: tuple[float, float] = (0.0, 0.0)  # roll, pitch
    attitude_T_drag_s_identified: tuple[float, float] = (0.0, 0.0)
    attitude_gain_scale: tuple[float, float] = (1.0, 1.0)  # x the identified K / T_drag
    attitude_tau_s: float | None = None  # the attitude input delay, once refined
    attitude_tau_s_identified: float | None = None
    windows: int = 0
    updates: int = 0  # parameter changes applied
    frozen: str | None = None  # why the last window was discarded
    n_frozen: int = 0
    excited: dict[str, bool] = field(default_factory=dict)  # last close, per parameter
    std_error: dict[str, float] = field(default_factory=dict)  # last close, relative


class _Ols:
    """Sums of ``[phi, 1]`` and ``y`` for a least-squares fit with an intercept."""

    __slots__ = ("k", "S", "b", "yy", "n")

    def __init__(self, k: int) -> None:
        self.k = k
        self.S = np.zeros((k + 1, k + 1))
        self.b = np.zeros(k + 1)
        self.yy = 0.0
        self.n = 0.0

    def clear(self) -> None:
        self.S[:] = 0.0
        self.b[:] = 0.0
        self.yy = 0.0
        self.n = 0.0

    def merge(self, other: _Ols, decay: float) -> None:
        self.S *= decay
        self.b *= decay
        self.yy = self.yy * decay + other.yy
        self.n = self.n * decay + other.n
        self.S += other.S
        self.b += other.b

    def fit(self, per_sample: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Slopes and their standard errors (``per_sample`` independent samples per
        collected one), or None."""
        n, k = self.n, self.k
        n_eff = n * per_sample
        if n < 10 * (k + 1) or n_eff <= k + 1:
            return None
        S, b = np.triu(self.S), self.b
        S = S + np.triu(S, 1).T
        try:
            theta = np.linalg.solve(S, b)
            Sinv = np.linalg.inv(S)
        except np.linalg.LinAlgError:
            return None
        sse = max(self.yy - float(theta @ b), 0.0)
        s2 = sse / (n - k - 1) * (n / n_eff)  # per-sample variance, inflated for correlation
        var = np.diag(Sinv) * s2
        if not np.all(np.isfinite(theta)) or np.any(var[:k] < 0.0):
            return None
        return theta[:k], np.sqrt(np.maximum(var[:k], 0.0))


class ModelRefiner:
    """See the module docstring; ``sample`` on the hot path (every ``decimation``-th IMU
    sample), ``close`` once a window."""

    __slots__ = ("status", "_cfg", "_dec", "_count", "_win_us", "_t0", "_decay", "_neff",
                 "_win", "_mem", "_base", "_obs", "_rej0", "_reset0", "_on_trans",
                 "_on_rot", "_ka", "_ip", "_lp", "_psi", "_delay_s", "_sum", "_prev",
                 "_max_step_us")

    def __init__(self, vehicle: VehicleModel, cfg: FilterConfig) -> None:
        self._cfg = cfg
        self._dec = max(1, int(round(cfg.imu_rate_hz / cfg.refine_rate_hz)))
        self._count = 0
        self._win_us = int(round(cfg.refine_window_s * 1e6))
        self._t0: int | None = None
        self._decay = math.exp(-cfg.refine_window_s / cfg.refine_memory_s)
        # effective independent samples per collected one: the sample interval over twice
        # the slot's correlation time (the filters' own Gauss-Markov model of it)
        dt_s = self._dec / cfg.imu_rate_hz
        self._neff = {"trans": min(1.0, dt_s / (2.0 * cfg.trans_dist_tau_s)),
                      "rot": min(1.0, dt_s / (2.0 * cfg.rot_alpha_dist_tau_s))}
        self._on_trans = cfg.refine_translational
        self._on_rot = cfg.refine_attitude
        ks = {"x": 1, "y": 1, "z": 2, "roll": 3, "pitch": 3}
        self._win = {c: _Ols(k) for c, k in ks.items()}
        self._mem = {c: _Ols(k) for c, k in ks.items()}
        self._base = vehicle
        self._obs = _observed(vehicle)
        self._rej0 = (0, 0)
        self._reset0 = 0
        self._set_rot_terms(vehicle)
        self._psi = (0.0, 0.0, 0.0)  # open-loop thrust moments (x, y), thrust - g
        self._sum = (0.0,) * 8  # the interval's sums: gyro x y, psi x y z, accel x y z
        self._prev: tuple | None = None  # the last interval's means (rate), its end
        self._max_step_us = int(round(1.5 * self._dec * 1e6 / cfg.imu_rate_hz))
        self._delay_s: float | None = None  # the attitude input delay (the estimator's)
        self.status = RefinementStatus(
            lateral_T_s=(vehicle.x.T_s, vehicle.y.T_s),
            lateral_T_s_identified=(vehicle.x.T_s, vehicle.y.T_s),
            vertical_T_drag_s=vehicle.altitude.T_drag_s,
            vertical_T_drag_s_identified=vehicle.altitude.T_drag_s,
            attitude_T_drag_s=(vehicle.roll.T_drag_s, vehicle.pitch.T_drag_s),
            attitude_T_drag_s_identified=(vehicle.roll.T_drag_s, vehicle.pitch.T_drag_s))

    def _set_rot_terms(self, v: VehicleModel) -> None:
        """The open-loop models' constants: ``psi_i' = (K_acc (u - b) - psi_i) / T_prop``."""
        dt = 1.0 / self._cfg.imu_rate_hz
        alt = v.altitude
        self._ka = (v.roll.accel_per_command, v.pitch.accel_per_command,
                    alt.accel_per_command)
        self._ip = (1.0 / v.roll.T_prop_s, 1.0 / v.pitch.T_prop_s)
        self._lp = tuple(1.0 - math.exp(-dt / t)
                         for t in (v.roll.T_prop_s, v.pitch.T_prop_s, alt.T_prop_s))

    # -- hot path -------------------------------------------------------------------------
    def sample(self, est: DynamicEstimator, t_us: int, R, gyro: tuple[float, float],
               accel: tuple[float, float, float]) -> None:
        """Called every IMU sample (``gyro`` x, y and ``accel`` as fused): the open-loop
        model inputs advance and the measurements are summed every sample; every
        ``decimation``-th, the interval's means enter the fits."""
        rot, trans = est.rot, est.trans
        u0, u1 = est.u_attitude
        xk = rot.xk
        b0, b1 = xk.item(6), xk.item(7)  # the differential command biases (Rot.U_BIAS)
        (k0, k1, kz), (g0, g1, gz) = self._ka, self._lp
        p0, p1, pz = self._psi
        p0 += g0 * (k0 * (u0 - b0) - p0)
        p1 += g1 * (k1 * (u1 - b1) - p1)
        pz += gz * (kz * (est.u_thrust - trans.x.item(Trans.U_BIAS)) - pz)
        self._psi = (p0, p1, pz)
        sw0, sw1, sp0, sp1, spz, sa0, sa1, sa2 = self._sum
        self._sum = (sw0 + gyro[0], sw1 + gyro[1], sp0 + p0, sp1 + p1, spz + pz,
                     sa0 + accel[0], sa1 + accel[1], sa2 + accel[2])
        c = self._count + 1
        if c < self._dec:
            self._count = c
            return
        self._count = 0
        inv = 1.0 / c
        w0, w1, q0, q1, qz, _, _, a2 = (v * inv for v in self._sum)
        self._sum = (0.0,) * 8
        prev, self._prev = self._prev, (w0, w1, q0, q1, t_us)
        if self._t0 is None:
            self._start(est, t_us)
        w = self._win
        if self._on_trans:
            # the measured specific force's error against the model (drag on the body
            # velocity, the open-loop thrust deviation), per body axis
            _, _, _, v0, v1, v2, d0, d1, _, _, _, _, _ = trans.x.tolist()
            (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
            bx = r00 * v0 + r10 * v1 + r20 * v2
            by = r01 * v0 + r11 * v1 + r21 * v2
            bz = r02 * v0 + r12 * v1 + r22 * v2
            dz = trans.drag[2]
            # x, y: the slot (the only state besides the fix-pinned velocity that explains
            # the accelerometer there); z: the measurement, as the thrust state shares the
            # slot's axis and the filter splits an error between them
            _add1(w["x"], bx, d0)
            _add1(w["y"], by, d1)
            _add2(w["z"], bz, qz, a2 + dz * bz + _G + qz)
        if self._on_rot and prev is not None and t_us - prev[4] <= self._max_step_us:
            # the measured rate's change over the interval against the open-loop model's
            # (trapezoid), the regressors: the drag term, the thrust moment, its change
            h = (t_us - prev[4]) * 1e-6
            ig0, ig1 = rot.inv_t_drag
            m0, m1 = 0.5 * (w0 + prev[0]), 0.5 * (w1 + prev[1])
            n0, n1 = 0.5 * (q0 + prev[2]), 0.5 * (q1 + prev[3])
            _add3(w["roll"], h * m0, h * n0, q0 - prev[2], w0 - prev[0] - h * (n0 - ig0 * m0))
            _add3(w["pitch"], h * m1, h * n1, q1 - prev[3], w1 - prev[1] - h * (n1 - ig1 * m1))
        if t_us - self._t0 >= self._win_us:
            self.close(est, t_us)

    # -- per window -----------------------------------------------------------------------
    def _start(self, est: DynamicEstimator, t_us: int) -> None:
        self._t0 = t_us
        self._rej0 = (est.trans.status_accel.n_rejected, est.rot.status_gyro.n_rejected)
        self._reset0 = est.trans.status_position.reset_counter
        for o in self._win.values():
            o.clear()

    def _taint(self, est: DynamicEstimator) -> str | None:
        tr = est.trans
        if tr.adaptation.fault is not None:
            return tr.adaptation.fault
        if tr.adaptation.accel_not_fused and tr.status_accel.rejected:
            return "accel_not_fused"
        if tr.status_accel.n_rejected != self._rej0[0]:
            return "accel_rejected"
        if est.rot.status_gyro.n_rejected != self._rej0[1]:
            return "gyro_rejected"
        if tr.status_position.reset_counter != self._reset0:
            return "position_reset"
        return None

    def close(self, est: DynamicEstimator, t_us: int) -> None:
        """Merge the window (unless tainted), test the fits, apply what is pinned."""
        st = self.status
        st.windows += 1
        taint = self._taint(est)
        if taint is not None:
            st.frozen = taint
            st.n_frozen += 1
            self._start(est, t_us)
            return
        st.frozen = None
        for c, o in self._win.items():
            self._mem[c].merge(o, self._decay)
        veh = est.model
        new = {}
        if self._on_trans:
            new.update(self._trans(veh))
        if self._on_rot:
            new.update(self._rot(est, veh))
        if new:
            self._apply(est, veh, new)
        self._start(est, t_us)

    def _test(self, name: str, b: float, se: float, scale: float) -> bool:
        """Significant and pinned; ``scale``: the parameter (a drag rate: the larger of the
        current and the fitted one, so that a rate far too small in the model is not held
        there by its own smallness)."""
        cfg = self._cfg
        rel = se / scale if scale > 0.0 else math.inf
        ok = abs(b) > cfg.refine_significance * se and rel <= cfg.refine_rel_se
        self.status.excited[name] = ok
        self.status.std_error[name] = round(rel, 4)
        return ok

    def _bound(self, name: str, value: float, current: float, identified: float) -> float:
        cfg = self._cfg
        lo, hi = (cfg.refine_bounds_observed if self._obs.get(name, True)
                  else cfg.refine_bounds_unobserved)
        value = min(max(value, current / _STEP), current * _STEP)
        return min(max(value, identified * lo), identified * hi)

    def _trans(self, veh: VehicleModel) -> dict[str, float]:
        out: dict[str, float] = {}
        n_eff = self._neff["trans"]
        base = self._base
        for ax, m in (("x", veh.x), ("y", veh.y)):
            r = self._mem[ax].fit(n_eff)
            if r is None:
                continue
            c = 1.0 / m.T_s
            b, se = float(r[0][0]), float(r[1][0])
            if self._test(f"{ax}.T_s", b, se, max(c, c - b)):
                c_new = self._bound_rate(f"{ax}.T_s", c - b, c, 1.0 / getattr(base, ax).T_s)
                out[f"{ax}.T_s"] = 1.0 / c_new
        r = self._mem["z"].fit(n_eff)
        if r is not None:
            (b1, b2), (se1, se2) = r
            alt = veh.altitude
            c = 1.0 / alt.T_drag_s
            if self._test("altitude.T_drag_s", float(b1), float(se1), max(c, c - float(b1))):
                out["altitude.T_drag_s"] = 1.0 / self._bound_rate(
                    "altitude.T_drag_s", c - float(b1), c, 1.0 / base.altitude.T_drag_s)
            # d_z = -(s_true / s - 1)(a_T - g): the scale of K_acc_z
            if self._cfg.refine_gains and self._test(
                    "altitude.accel_per_command", float(b2), float(se2), 1.0):
                ka = alt.accel_per_command
                out["altitude.accel_per_command"] = self._bound(
                    "altitude.accel_per_command", ka * (1.0 - float(b2)), ka,
                    base.altitude.accel_per_command)
        return out

    def _bound_rate(self, name: str, c_new: float, c: float, c_id: float) -> float:
        """Bounds on a rate ``1 / T``: those of ``T`` inverted."""
        return 1.0 / self._bound(name, 1.0 / max(c_new, 1e-6), 1.0 / c, 1.0 / c_id)

    def _rot(self, est: DynamicEstimator, veh: VehicleModel) -> dict[str, float]:
        out: dict[str, float] = {}
        n_eff = self._neff["rot"]
        base = self._base
        dl, wsum = 0.0, 0.0  # the delay: inverse-variance mean of both axes' fits
        for ax in ("roll", "pitch"):
            r = self._mem[ax].fit(n_eff)
            if r is None:
                continue
            (b1, b2, b3), (se1, se2, se3) = r
            if se3 > 0.0:
                dl += float(b3) / float(se3) ** 2
                wsum += 1.0 / float(se3) ** 2
            m = getattr(veh, ax)
            ig = 1.0 / m.T_drag_s
            if self._test(f"{ax}.T_drag_s", float(b1), float(se1), max(ig, ig - float(b1))):
                out[f"{ax}.T_drag_s"] = 1.0 / self._bound_rate(
                    f"{ax}.T_drag_s", ig - float(b1), ig, 1.0 / getattr(base, ax).T_drag_s)
            # d = (s_true / s - 1) alpha_t: the scale of K / T_drag
            if self._cfg.refine_gains and self._test(
                    f"{ax}.accel_per_command", float(b2), float(se2), 1.0):
                ka = m.accel_per_command
                out[f"{ax}.accel_per_command"] = self._bound(
                    f"{ax}.accel_per_command", ka * (1.0 + float(b2)), ka,
                    getattr(base, ax).accel_per_command)
        if wsum > 0.0:
            # d = -(tau_true - tau) alpha_t': the fit's slope is minus the delay's error
            b, se = dl / wsum, 1.0 / math.sqrt(wsum)
            tau = est.attitude_delay_s
            if self._delay_s is None:
                self._delay_s = tau
            if self._test("attitude.tau_s", b, se, max(tau, 1.0 / self._cfg.imu_rate_hz)):
                cfg = self._cfg
                step = min(max(-b, -cfg.refine_delay_step_s), cfg.refine_delay_step_s)
                lo = max(0.0, self._delay_s - cfg.refine_delay_bound_s)
                out["attitude.tau_s"] = min(max(tau + step, lo),
                                            self._delay_s + cfg.refine_delay_bound_s)
        return out

    def _apply(self, est: DynamicEstimator, veh: VehicleModel, new: dict[str, float]) -> None:
        r = dataclasses.replace
        kw = {}
        tau = new.get("attitude.tau_s")
        if tau is not None:
            est.attitude_delay_s = tau
            self.status.attitude_tau_s = tau
            self.status.attitude_tau_s_identified = self._delay_s
            self.status.updates += 1
            for c in ("roll", "pitch"):
                self._mem[c].clear()
        for lp in ("x", "y"):
            t = new.get(f"{lp}.T_s")
            if t is not None:
                m = getattr(veh, lp)
                kw[lp] = r(m, K=m.K / m.T_s * t, T_s=t)  # K / T (= g) kept
        for lp in ("altitude", "roll", "pitch"):
            m = getattr(veh, lp)
            t = new.get(f"{lp}.T_drag_s", m.T_drag_s)
            ka = new.get(f"{lp}.accel_per_command", m.accel_per_command)
            if t != m.T_drag_s or ka != m.accel_per_command:
                kw[lp] = r(m, K=ka * t, T_drag_s=t)
        if not kw:
            return
        new_veh = r(veh, **kw)
        self._set_rot_terms(new_veh)
        est.set_vehicle(new_veh, trans="x" in kw or "y" in kw or "altitude" in kw,
                        rot="roll" in kw or "pitch" in kw)
        st = self.status
        st.updates += 1
        base = self._base
        st.lateral_T_s = (new_veh.x.T_s, new_veh.y.T_s)
        st.vertical_T_drag_s = new_veh.altitude.T_drag_s
        st.thrust_scale = new_veh.altitude.accel_per_command / base.altitude.accel_per_command
        st.attitude_T_drag_s = (new_veh.roll.T_drag_s, new_veh.pitch.T_drag_s)
        st.attitude_gain_scale = (
            new_veh.roll.accel_per_command / base.roll.accel_per_command,
            new_veh.pitch.accel_per_command / base.pitch.accel_per_command)
        chans = {"x": ("x",), "y": ("y",), "altitude": ("z",), "roll": ("roll",),
                 "pitch": ("pitch",)}
        for lp in kw:
            for c in chans[lp]:
                self._mem[c].clear()


def _add1(o: _Ols, x: float, y: float) -> None:
    S, b = o.S, o.b
    S[0, 0] += x * x
    S[0, 1] += x
    S[1, 1] += 1.0
    b[0] += x * y
    b[1] += y
    o.yy += y * y
    o.n += 1.0


def _add2(o: _Ols, x1: float, x2: float, y: float) -> None:
    S, b = o.S, o.b
    S[0, 0] += x1 * x1
    S[0, 1] += x1 * x2
    S[1, 1] += x2 * x2
    S[0, 2] += x1
    S[1, 2] += x2
    S[2, 2] += 1.0
    b[0] += x1 * y
    b[1] += x2 * y
    b[2] += y
    o.yy += y * y
    o.n += 1.0


def _add3(o: _Ols, x1: float, x2: float, x3: float, y: float) -> None:
    S, b = o.S, o.b
    S[0, 0] += x1 * x1
    S[0, 1] += x1 * x2
    S[0, 2] += x1 * x3
    S[1, 1] += x2 * x2
    S[1, 2] += x2 * x3
    S[2, 2] += x3 * x3
    S[0, 3] += x1
    S[1, 3] += x2
    S[2, 3] += x3
    S[3, 3] += 1.0
    b[0] += x1 * y
    b[1] += x2 * y
    b[2] += x3 * y
    b[3] += y
    o.yy += y * y
    o.n += 1.0


def _observed(vehicle: VehicleModel) -> dict[str, bool]:
    """Which refined parameters the relay observed (the provenance's flags; a model
    without provenance, e.g. the simulator's truth, counts as observed throughout)."""
    out = {"x.T_s": True, "y.T_s": True, "altitude.T_drag_s": True,
           "altitude.accel_per_command": True, "roll.T_drag_s": True,
           "pitch.T_drag_s": True, "roll.accel_per_command": True,
           "pitch.accel_per_command": True}
    pv = vehicle.provenance
    loops = getattr(pv, "loops", None)
    if loops is None:
        return out
    for lp in ("x", "y"):
        p = getattr(loops, lp)
        if p is not None:
            out[f"{lp}.T_s"] = bool(p.observed.T_s)
    for lp in ("altitude", "roll", "pitch"):
        p = getattr(loops, lp)
        if p is not None:
            out[f"{lp}.T_drag_s"] = bool(p.observed.T_drag_s)
            # K / T_drag is what the relay pins when it sees either; K alone unobserved
            out[f"{lp}.accel_per_command"] = True
    return out
