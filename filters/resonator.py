"""The airframe mode as a measurement disturbance: a resonator per IMU axis.

The IMU sees the vehicle's motion plus a lightly damped airframe mode (paper Sec. V-B,
"oscillations with a frequency close to 7 Hz ... due to amplified low frequency body
vibrations"), identified by :mod:`dynest.identification.airframe_mode`. Each of the five
fused channels (gyro x, y; accelerometer x, y, z) gets a 2-state resonance::

    s'' + 2 zeta w s' + w^2 s = w_s,   the sensor sees  y = s'

(a band-pass of white noise; no DC, so it cannot absorb a bias or a slow motion),
``w_s`` white with the PSD that gives ``y`` the identified RMS, ``q = 4 zeta w rms^2``.

Estimation (a decoupled, Schmidt-style augmentation). Jointly, ``z = H x + y + n`` with the
resonator states appended to the filter's; both updates use the same innovation
``nu = z - H x^- - y^-``. Here the resonator's cross-covariance with the vehicle states is
neglected, so each channel runs its own steady-state Kalman filter (gain from the DARE with
the measurement noise taken as the main filter's ``R``, computed once per step size) and
the main filter fuses the cleaned sample ``z - y^-``; its prior innovation then *is*
``nu``, and the resonator is corrected with it: ``s^+ = s^- + k nu``. The main filter
keeps its structure and cost; per tick this is a few float operations per channel. What the
model does not explain at the mode's frequency is removed with it: true motion there (the
vehicle's own reaction to the mode) is lost, a narrow band only.
"""

from __future__ import annotations

import math

import numpy as np

from dynest.identification.parameters import AirframeMode

__all__ = ["AirframeResonator", "resonator_gains"]


def resonator_gains(freq_hz: float, damping: float, rms: float, r: float,
                    dt_s: float) -> tuple[float, float, float, float, float, float]:
    """``(phi00, phi01, phi10, phi11, k0, k1)``: exact transition of ``[s, s']`` over
    ``dt_s`` and the steady-state Kalman gain for the measurement ``s'`` with noise ``r``."""
    from scipy.linalg import expm, solve_discrete_are

    w = 2.0 * math.pi * freq_hz
    A = np.array([[0.0, 1.0], [-w * w, -2.0 * damping * w]])
    q = 4.0 * damping * w * rms * rms
    M = np.zeros((4, 4))  # Van Loan
    M[:2, :2] = -A
    M[:2, 2:] = np.diag([0.0, q])
    M[2:, 2:] = A.T
    E = expm(M * dt_s)
    phi = E[2:, 2:].T
    Qd = phi @ E[:2, 2:]
    Qd = 0.5 * (Qd + Qd.T)
    if rms <= 0.0:
        return (float(phi[0, 0]), float(phi[0, 1]), float(phi[1, 0]), float(phi[1, 1]),
                0.0, 0.0)
    H = np.array([[0.0, 1.0]])
    P = solve_discrete_are(phi.T, H.T, Qd, np.array([[r]]))
    k = (P @ H.T / (H @ P @ H.T + r)).ravel()
    return (float(phi[0, 0]), float(phi[0, 1]), float(phi[1, 0]), float(phi[1, 1]),
            float(k[0]), float(k[1]))


class AirframeResonator:
    """Five channel resonators: gyro x, y (noise ``r_gyro``), accel x, y, z (``r_accel``).

    Per tick: :meth:`predict` (advance by ``dt_us``; returns the predicted mode on each
    channel, to subtract from the sample) then :meth:`correct` with the main filters' prior
    innovations of the cleaned samples (skipped per channel on a gate rejection).
    """

    def __init__(self, mode: AirframeMode, r_gyro: float, r_accel: float) -> None:
        self.mode = mode
        self._spec = (
            (mode.gyro_rms_rad_s[0], r_gyro), (mode.gyro_rms_rad_s[1], r_gyro),
            (mode.accel_rms_m_s2[0], r_accel), (mode.accel_rms_m_s2[1], r_accel),
            (mode.accel_rms_m_s2[2], r_accel),
        )
        self._cache: dict[int, tuple[tuple[float, ...], ...]] = {}
        self._dt_us = -1
        self._coef: tuple[tuple[float, ...], ...] = ()
        self._phi: tuple[float, ...] = ()
        self._k: tuple[float, ...] = ()
        self.s = [0.0] * 5  # position-like state per channel
        self.y = [0.0] * 5  # the mode as the sensor sees it (rate-like state)

    def _set_step(self, dt_us: int) -> None:
        coef = self._cache.get(dt_us)
        if coef is None:
            if len(self._cache) > 16:
                self._cache.clear()
            m = self.mode
            coef = tuple(resonator_gains(m.freq_hz, m.damping, rms, r, dt_us * 1e-6)
                         for rms, r in self._spec)
            self._cache[dt_us] = coef
        self._coef = coef
        # flat: the transitions (4 per channel) and the gains (2 per channel), hot path
        self._phi = tuple(v for c in coef for v in c[:4])
        self._k = tuple(v for c in coef for v in c[4:])
        self._dt_us = dt_us

    def predict(self, dt_us: int) -> list[float]:
        """Advance every channel by ``dt_us``; the predicted mode per channel
        ``[gx, gy, ax, ay, az]`` (the list is the resonator's own, do not keep it).

        Hot path: unrolled over the five channels on plain floats."""
        if dt_us != self._dt_us:
            self._set_step(dt_us)
        (p0, p1, p2, p3, q0, q1, q2, q3, r0, r1, r2, r3, t0, t1, t2, t3,
         u0, u1, u2, u3) = self._phi
        a0, a1, a2, a3, a4 = self.s
        b0, b1, b2, b3, b4 = self.y
        self.s = [p0 * a0 + p1 * b0, q0 * a1 + q1 * b1, r0 * a2 + r1 * b2, t0 * a3 + t1 * b3,
                  u0 * a4 + u1 * b4]
        self.y = y = [p2 * a0 + p3 * b0, q2 * a1 + q3 * b1, r2 * a2 + r3 * b2,
                      t2 * a3 + t3 * b3, u2 * a4 + u3 * b4]
        return y

    def correct(self, gyro_innov, accel_innov) -> None:
        """Correct with the main filters' prior innovations (``None``: skip that sensor)."""
        s, y = self.s, self.y
        k0, k1, k2, k3, k4, k5, k6, k7, k8, k9 = self._k
        if gyro_innov is not None:
            v0, v1 = gyro_innov
            s[0] += k0 * v0
            y[0] += k1 * v0
            s[1] += k2 * v1
            y[1] += k3 * v1
        if accel_innov is not None:
            v0, v1, v2 = accel_innov
            s[2] += k4 * v0
            y[2] += k5 * v0
            s[3] += k6 * v1
            y[3] += k7 * v1
            s[4] += k8 * v2
            y[4] += k9 * v2

    def reset(self) -> None:
        self.s[:] = (0.0,) * 5
        self.y[:] = (0.0,) * 5
