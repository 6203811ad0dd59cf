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

from dynest.filters.discretise import StepCache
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
    """Five channel resonators: gyro x, y (noise variance ``r_gyro``), accel x, y, z
    (``r_accel``); a variance per channel or one for the sensor.

    Per tick: :meth:`predict` (advance by ``dt_us``; returns the predicted mode on each
    channel, to subtract from the sample) then :meth:`correct` with the main filters' prior
    innovations of the cleaned samples (skipped per sensor on a gate rejection).

    Hot path in modal form: each channel's 2x2 transition ``Phi`` has a complex pair of
    eigenvalues ``lambda, conj(lambda)`` (an underdamped mode), so with ``Phi = V diag V^-1``
    and the real state ``x = 2 Re(v1 w)`` one complex number carries the channel; scaled so
    that the sensor's value is its real part (``u = 2 (h v1) w``, ``h = [0, 1]``)::

        u <- lambda u,   y = Re(u),   u <- u + g nu,   g = 2 (h v1) (V^-1 k)_1

    one complex multiply per channel and step instead of the 2x2 product (exactly the same
    recursion; ``tests/test_filters_airframe_mode.py`` checks it against the real form).
    """

    def __init__(self, mode: AirframeMode, r_gyro: float | tuple[float, float],
                 r_accel: float | tuple[float, float, float]) -> None:
        self.mode = mode
        rg = (r_gyro, r_gyro) if isinstance(r_gyro, int | float) else tuple(r_gyro)
        ra = (r_accel,) * 3 if isinstance(r_accel, int | float) else tuple(r_accel)
        self._spec = (
            (mode.gyro_rms_rad_s[0], rg[0]), (mode.gyro_rms_rad_s[1], rg[1]),
            (mode.accel_rms_m_s2[0], ra[0]), (mode.accel_rms_m_s2[1], ra[1]),
            (mode.accel_rms_m_s2[2], ra[2]),
        )
        self._cache: StepCache[tuple] = StepCache()
        self._dt_us = -1
        self.coef: tuple[tuple[float, ...], ...] = ()  # real (phi00, phi01, phi10, phi11, k0, k1)
        self._lam: tuple[complex, ...] = ()
        self._g: tuple[complex, ...] = ()
        self.u = [0j] * 5  # modal state per channel: the sensor sees Re(u)

    def _build(self, dt_s: float) -> tuple:
        """Real gains per channel, then the modal form's ``lambda`` and ``g``."""
        m = self.mode
        coef = tuple(resonator_gains(m.freq_hz, m.damping, rms, r, dt_s)
                     for rms, r in self._spec)
        lam, gain = [], []
        for p00, p01, p10, p11, k0, k1 in coef:
            w, V = np.linalg.eig(np.array([[p00, p01], [p10, p11]]))
            i = int(np.argmax(w.imag))  # the eigenvalue with positive imaginary part
            c = 2.0 * V[1, i]
            lam.append(complex(w[i]))
            gain.append(complex(c * np.linalg.solve(V, np.array([k0, k1]))[i]))
        return coef, tuple(lam), tuple(gain)

    def _set_step(self, dt_us: int) -> None:
        self.coef, self._lam, self._g = self._cache.get_or_build(dt_us, self._build)
        self._dt_us = dt_us

    def predict(self, dt_us: int) -> tuple[float, float, float, float, float]:
        """Advance every channel by ``dt_us``; the predicted mode per channel
        ``(gx, gy, ax, ay, az)``."""
        if dt_us != self._dt_us:
            self._set_step(dt_us)
        l0, l1, l2, l3, l4 = self._lam
        a, b, c, d, e = self.u
        a *= l0
        b *= l1
        c *= l2
        d *= l3
        e *= l4
        self.u = [a, b, c, d, e]
        return (a.real, b.real, c.real, d.real, e.real)

    def correct(self, gyro_innov, accel_innov) -> None:
        """Correct with the main filters' prior innovations (``None``: skip that sensor)."""
        u = self.u
        g0, g1, g2, g3, g4 = self._g
        if gyro_innov is not None:
            v0, v1 = gyro_innov
            u[0] += g0 * v0
            u[1] += g1 * v1
        if accel_innov is not None:
            v0, v1, v2 = accel_innov
            u[2] += g2 * v0
            u[3] += g3 * v1
            u[4] += g4 * v2

    def reset(self) -> None:
        self.u = [0j] * 5
