"""In-flight noise adaptation of the TDEKF (issue 13, item 1): bounded, gated, reported.

The filters start from the noise measured on the vehicle (the hover's IMU noise,
:mod:`dynest.identification.imu_noise`; the configured PSDs as priors) and adapt the two
quantities that no hover record pins down, by innovation-based covariance matching over
windows (Mehra, "Approaches to adaptive filtering", IEEE TAC 1972; Mohamed & Schwarz,
"Adaptive Kalman filtering for INS/GPS", J. Geodesy 1999), each window tested for
consistency first (the normalised innovation squared, NIS, Bar-Shalom et al., *Estimation
with Applications to Tracking and Navigation*, 2001, Sec. 5.4):

- **Tilt error of the attitude source** (``trans_tilt_psd``, :class:`TiltNoiseAdapter`).
  How fast the autopilot's attitude leans toward the apparent vertical depends on the
  autopilot and the flight (the family bench: 0.1 rad within 0.3 s on a 0.57 kg vehicle in
  a 4.5 m/s^2 turn, against the prior's 3 mrad per sqrt(s)); it is seen only through the
  position fixes, as a horizontal acceleration error ``g psi``. Per window of
  ``adapt_window_s`` (fix measurement time, at least ``adapt_min_fixes`` fused fixes) the
  horizontal NIS ``mean(nu_i^2 / S_i)`` is compared with its chi-square band
  ``1 +- adapt_nis_sigmas sqrt(2 / dof)``; outside it, the PSD's scale is multiplied by
  the covariance-matching ratio ``sum(nu^2 - r) / sum(S - r)`` (the observed over the
  predicted prior position variance; limited to 1/4 .. 4 per window) within
  ``adapt_q_scale_min`` .. ``adapt_q_scale_max``, but only where the fixes can tell: when
  the predicted prior variance is at least the fixes' own (``sum(S - r) >= sum(r)``, e.g.
  10 Hz fixes), the scale may grow; with 300 Hz fixes the innovations are mostly the
  fixes' noise (and stamp jitter times speed) and a larger Q fitted to them would be a
  misfitted R (the window is then ``frozen = "position_noise_dominates"``); an NIS below
  its band (S overstated) still lowers it.
- **Accelerometer noise** (the measured per-axis variances, :class:`AccelNoiseAdapter`).
  Per window of ``adapt_window_s`` of IMU samples and per axis, ``r = var(nu) - mean(S - r)``
  (innovation variance about the window's mean, so a bias does not read as noise) within
  ``adapt_r_scale_min`` .. ``adapt_r_scale_max`` of the measured variance, applied when the
  window's NIS is outside its band.

Honesty rules: a window holding a gate rejection, a position reset or a flagged fault is
not used (``frozen`` says why); a stuck accelerometer (``accel_stuck_samples`` identical
consecutive samples) is flagged and not fused until it moves again, and a streak of
``accel_fault_samples`` gate rejections (a bias the gate refuses) is flagged as
``accel_rejected``: a fault is reported (:class:`AdaptationStatus`), never learned as
noise; a position source that repeats its last fused fix while the gate rejects it
(``position_stuck_fixes``, :class:`PositionStuckCheck`) is refused as ``position_stuck``
and cannot drive the gate lock-out reset onto a frozen position. Every scale is bounded,
so the covariance stays positive definite whatever the data (the Q and R stay within
fixed positive factors of their priors).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from dynest.filters.config import FilterConfig
from dynest.filters.discretise import StepCache, van_loan
from dynest.filters.layout import Trans
from dynest.identification.parameters import VehicleModel

if TYPE_CHECKING:
    from dynest.filters.translational.filter import TranslationalFilter

__all__ = ["AdaptationStatus", "TiltNoiseAdapter", "AccelNoiseAdapter", "PositionStuckCheck"]

_MAX_STEP = 4.0  # per-window change of a scale, either way


@dataclass(slots=True)
class AdaptationStatus:
    """What the adaptation learned and why it did not (published with the filter status)."""

    tilt_psd_scale: float = 1.0  # x FilterConfig.trans_tilt_psd
    tilt_windows: int = 0  # windows closed
    tilt_updates: int = 0  # windows that changed the scale
    position_nis: float | None = None  # last window's horizontal NIS (1 when consistent)
    accel_r_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)  # x the measured variance
    accel_windows: int = 0
    accel_updates: int = 0
    accel_nis: tuple[float, float, float] | None = None  # last window's, per axis
    frozen: str | None = None  # why the last window closed was not used
    n_frozen: int = 0
    fault: str | None = None  # the latest active fault ("accel_stuck", "accel_rejected",
    # "position_stuck"); None once it cleared
    n_faults: int = 0  # fault onsets
    accel_not_fused: int = 0  # samples not fused because of a fault


def _band(nis: float, dof: int, sigmas: float) -> bool:
    """NIS inside its chi-square band (mean of ``dof`` unit variates: 1 +- k sqrt(2/dof))."""
    return abs(nis - 1.0) <= sigmas * math.sqrt(2.0 / dof)


class TiltNoiseAdapter:
    """Windowed covariance matching of the tilt-error PSD from the position fixes."""

    __slots__ = ("status", "accel_q_dt", "_cfg", "_A", "_cache", "_s", "_lo", "_hi",
                 "_win_us", "_min_n", "_k", "_t0", "_n", "_nis", "_e", "_d", "_r", "_taint")

    def __init__(self, vehicle: VehicleModel, cfg: FilterConfig,
                 status: AdaptationStatus) -> None:
        from dynest.filters.translational.model import continuous_A

        self.status = status
        self._cfg = cfg
        self._A = continuous_A(vehicle, cfg, np.eye(3))
        self._cache: StepCache[list] = StepCache()
        self._s = 1.0
        self.accel_q_dt = 0.0  # x |a_h|^2: the acceleration-driven tilt noise of one step
        self._set_accel_q(cfg.imu_dt_s)
        self._lo, self._hi = cfg.adapt_q_scale_min, cfg.adapt_q_scale_max
        self._win_us = int(round(cfg.adapt_window_s * 1e6))
        self._min_n = cfg.adapt_min_fixes
        self._k = cfg.adapt_nis_sigmas
        self._reset_window(None)

    def set_vehicle(self, vehicle: VehicleModel) -> None:
        """A refined model (:mod:`.refinement`): the tilt Q is Van Loan's on its ``A``."""
        from dynest.filters.translational.model import continuous_A

        self._A = continuous_A(vehicle, self._cfg, np.eye(3))
        self._cache.clear()

    def _reset_window(self, t0: int | None) -> None:
        self._t0 = t0
        self._n = 0
        self._nis = self._e = self._d = self._r = 0.0
        self._taint: str | None = None

    def _set_accel_q(self, dt_s: float) -> None:
        self.accel_q_dt = self._s * self._cfg.trans_tilt_accel_psd * dt_s / 9.80665**2

    def q_matrix(self, dt_us: int, Q_model: np.ndarray) -> np.ndarray:
        """The step's Q with the tilt PSD at the current scale (a buffer, rewritten in place
        when the scale changes): ``Q_model + (s - 1) Q_tilt`` (Van Loan is linear in the
        PSD)."""
        def build(dt_s: float) -> list:
            Qc = np.zeros((Trans.N, Trans.N))
            Qc[Trans.TILT, Trans.TILT] = self._cfg.trans_tilt_psd * np.eye(2)
            return [Q_model, van_loan(self._A, Qc, dt_s), Q_model.copy(), 1.0]

        e = self._cache.get_or_build(dt_us, build)
        self._set_accel_q(dt_us * 1e-6)
        if e[3] != self._s:
            np.multiply(e[1], self._s - 1.0, out=e[2])
            e[2] += e[0]
            e[3] = self._s
        return e[2]

    def after_fix(self, f: TranslationalFilter, t_us: int, r: float, reason: str | None
                  ) -> None:
        """One position fix attempt (``reason`` as :func:`.position.fuse_position`)."""
        if reason in ("backwards", "too_old"):
            return
        if self._t0 is None:
            self._t0 = t_us
        if reason is None:
            st = f.status_position
            (v0, v1, _), (s0, s1, _) = st.innovation, st.innovation_variance
            self._n += 1
            self._nis += v0 * v0 / s0 + v1 * v1 / s1
            self._e += v0 * v0 + v1 * v1 - 2.0 * r
            self._d += s0 + s1 - 2.0 * r
            self._r += 2.0 * r
        else:
            self._taint = "position_" + reason
        if t_us - self._t0 >= self._win_us and (self._n >= self._min_n or self._taint):
            self._close(f)
            self._reset_window(t_us)

    def _close(self, f: TranslationalFilter) -> None:
        st = self.status
        st.tilt_windows += 1
        if self._taint is not None or st.fault is not None:
            st.frozen = self._taint or st.fault
            st.n_frozen += 1
            return
        dof = 2 * self._n
        nis = self._nis / dof
        st.position_nis = nis
        st.frozen = None
        if _band(nis, dof, self._k):
            return
        ratio = min(_MAX_STEP, max(1.0 / _MAX_STEP, max(self._e, 0.0) / self._d))
        if ratio > 1.0 and self._d < self._r:  # the fixes' own noise dominates S
            st.frozen = "position_noise_dominates"
            return
        s = min(self._hi, max(self._lo, self._s * ratio))
        if s != self._s:
            self._s = s
            st.tilt_psd_scale = s
            st.tilt_updates += 1
            f.Q = self.q_matrix(f.dt_us, f.model.Q)


class AccelNoiseAdapter:
    """Windowed covariance matching of the accelerometer variances; fault flags."""

    __slots__ = ("status", "_r0", "_lo", "_hi", "_win", "_k", "_stuck_n", "_fault_n", "_n",
                 "_sv", "_sv2", "_sd", "_snis", "_taint", "_last", "_same", "_scale",
                 "_stuck_on", "_rej_on")

    def __init__(self, r0: tuple[float, float, float], cfg: FilterConfig,
                 status: AdaptationStatus) -> None:
        self.status = status
        self._r0 = r0
        self._scale = [1.0, 1.0, 1.0]
        self._lo, self._hi = cfg.adapt_r_scale_min, cfg.adapt_r_scale_max
        self._win = max(10, int(round(cfg.adapt_window_s * cfg.imu_rate_hz)))
        self._k = cfg.adapt_nis_sigmas
        self._stuck_n = cfg.accel_stuck_samples
        self._fault_n = cfg.accel_fault_samples
        self._last: tuple[float, float, float] | None = None
        self._same = 0
        self._stuck_on = self._rej_on = False
        self._reset()

    def _reset(self) -> None:
        self._n = 0
        self._sv = [0.0, 0.0, 0.0]
        self._sv2 = [0.0, 0.0, 0.0]
        self._sd = [0.0, 0.0, 0.0]
        self._snis = [0.0, 0.0, 0.0]
        self._taint: str | None = None

    def before(self, z: tuple[float, float, float]) -> bool:
        """False when the sample must not be fused (a stuck sensor)."""
        if z == self._last:
            self._same += 1
            if self._same >= self._stuck_n:
                st = self.status
                if not self._stuck_on:
                    self._stuck_on = True
                    st.fault = "accel_stuck"
                    st.n_faults += 1
                st.accel_not_fused += 1
                self._taint = "accel_stuck"
                return False
            return True
        self._last = z
        if self._stuck_on:
            self._stuck_on = False
            if self.status.fault == "accel_stuck":
                self.status.fault = None
        self._same = 0
        return True

    def after(self, f: TranslationalFilter) -> None:
        """One fused (or gated) accelerometer sample: accumulate; close the window."""
        st = f.status_accel
        if st.rejected:
            self._taint = "accel_gate"
            if st.consecutive_rejected >= self._fault_n and not self._rej_on:
                self._rej_on = True
                self.status.fault = "accel_rejected"
                self.status.n_faults += 1
        elif self._rej_on:
            self._rej_on = False
            if self.status.fault == "accel_rejected":
                self.status.fault = None
        (v0, v1, v2), (s0, s1, s2) = st.innovation, st.innovation_variance
        r0, r1, r2 = f.r3_acc
        sv, sv2, sd, snis = self._sv, self._sv2, self._sd, self._snis
        sv[0] += v0
        sv[1] += v1
        sv[2] += v2
        sv2[0] += v0 * v0
        sv2[1] += v1 * v1
        sv2[2] += v2 * v2
        sd[0] += s0 - r0
        sd[1] += s1 - r1
        sd[2] += s2 - r2
        snis[0] += v0 * v0 / s0
        snis[1] += v1 * v1 / s1
        snis[2] += v2 * v2 / s2
        self._n += 1
        if self._n >= self._win:
            self._close(f)
            self._reset()

    def _close(self, f: TranslationalFilter) -> None:
        st = self.status
        st.accel_windows += 1
        if self._taint is not None or st.fault is not None:
            st.frozen = self._taint or st.fault
            st.n_frozen += 1
            return
        n = self._n
        nis = tuple(v / n for v in self._snis)
        st.accel_nis = nis  # type: ignore[assignment]
        st.frozen = None
        changed = False
        for j in range(3):
            if _band(nis[j], n, self._k):
                continue
            mean = self._sv[j] / n
            var = self._sv2[j] / n - mean * mean
            r_hat = var - self._sd[j] / n
            r_old = self._r0[j] * self._scale[j]
            ratio = min(_MAX_STEP, max(1.0 / _MAX_STEP, r_hat / r_old)) if r_hat > 0 else (
                1.0 / _MAX_STEP)
            s = min(self._hi, max(self._lo, self._scale[j] * ratio))
            if s != self._scale[j]:
                self._scale[j] = s
                changed = True
        if changed:
            st.accel_updates += 1
            st.accel_r_scale = (self._scale[0], self._scale[1], self._scale[2])
            f.r3_acc = tuple(r * s for r, s in zip(self._r0, self._scale, strict=True))


class PositionStuckCheck:
    """A position source that freezes (a tracker that lost the body and resends its last
    pose) must not drive the gate lock-out reset onto the frozen position. Once a fix
    repeats the last fused one exactly for ``position_stuck_fixes`` fixes and the gate has
    rejected it, each further repeat is refused (``"stuck"``, ``fault =
    "position_stuck"``) until a different fix arrives. Repeats the gate accepts (a
    noise-free or quantised source at rest) and a new constant position (a re-origined
    frame, which the lock-out reset is for) are not affected."""

    __slots__ = ("status", "_n", "_last", "_same", "_active")

    def __init__(self, cfg: FilterConfig, status: AdaptationStatus) -> None:
        self.status = status
        self._n = cfg.position_stuck_fixes
        self._last: tuple[float, float, float] | None = None  # the last fused fix
        self._same = 0
        self._active = False

    def refuse(self, z: tuple[float, float, float], rejected: bool) -> bool:
        """Before fusing ``z``; ``rejected``: the gate rejected the previous attempt."""
        if z == self._last:
            self._same += 1
            if self._active or (self._same >= self._n - 1 and rejected):
                if not self._active:
                    self._active = True
                    self.status.fault = "position_stuck"
                    self.status.n_faults += 1
                return True
            return False
        self._same = 0
        if self._active:
            self._active = False
            if self.status.fault == "position_stuck":
                self.status.fault = None
        return False

    def fused(self, z: tuple[float, float, float]) -> None:
        if z != self._last:
            self._last = tuple(z)  # type: ignore[assignment]
            self._same = 0
