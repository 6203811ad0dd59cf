"""Nonlinear quad-X rigid-body and rotor dynamics (paper Section II-A).

State: position and velocity (NED), attitude quaternion q_ned_from_body (w, x, y, z), body
rate omega (FRD), four rotor speeds mu_i (rad/s), plus the battery and wind states.

Forces, body FRD (z down), all aerodynamic terms on the air-relative velocity v - wind:

- rotor i thrust ``T_i = k_T,i mu_i^2 + c_r mu_i w_i`` along -b_z (eqs. forces_thrust,
  motion_inflow_change), ``w_i`` the body-z velocity of the hub ``v + omega x r_i``;
- rotor lateral drag ``-k_rd mu_i v_hub_xy,i`` (the lateral part of eq. forces_drag);
- body profile drag ``-Lambda_b (.) v`` (eq. forces_drag); gravity m g along +z NED.

Moments about the centre of mass (eq. moments):

- ``sum r_i x F_i`` and the reaction torques ``s_i k_m,i mu_i^2`` about +z for CCW rotors
  (``s_i = +1``; eq. moments_thrust; hubs lie in the CoG plane, r_z = 0);
- rigid-body and rotor gyroscopic ``-omega x (I omega + h_r)``, ``h_r = -J_r sum s_i mu_i b_z``
  (eq. moments_gyroscopic), and the rotor spin-up reaction ``+J_r sum s_i dmu_i/dt`` about z;
- inflow damping (inside the thrust moments) and profile drag ``-Gamma (.) omega``
  (eq. moments_drag);
- blade flapping ``-sum k_f mu_i (v_hub,i x b_z)`` (eq. moments_flapping, optional).

Rotor speed: ``T_prop dmu/dt = mu_cmd - mu``, ``mu_cmd = k_C u V/V_ref`` (0 for u <= 0, at
least the idle speed for u > 0), integrated exactly over a step: ``mu(t) = mu_cmd +
(mu - mu_cmd) exp(-t / T_prop)``.

Integrator: classical RK4 on the rigid body (p, v, q, omega) with the rotor speeds evaluated
exactly at each RK4 stage time (start, middle, end of the step), so the rotor lag is not
reduced to first order; the quaternion is renormalised after each step. Wind and battery are
held over a step and advanced after it. Because all rotor terms are linear in per-rotor
sums (sum mu_i, sum mu_i r_x,i, sum k_T,i mu_i^2 r_y,i, ...), each stage costs a few dozen
float operations; the derivative at the end of a step is computed once for ``truth()`` and
reused as the first stage of the next step. Deterministic; about 19 us per ``step()`` +
``truth()`` in CPython 3.11 (15 us for ``step()`` alone).

Validity: the linear inflow and drag laws of the paper (good to a few m/s of airspeed and
climb rate); no vortex-ring state, no ground effect, no rotor thrust saturation beyond the
command clip; hubs in the plane of the centre of mass.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from dynest.tools.sim.samples import Vec3, VehicleTruth
from dynest.tools.sim.vehicle.battery import Battery
from dynest.tools.sim.vehicle.config import VehicleConfig
from dynest.tools.sim.vehicle.layout import SPIN_CCW, motor_positions_frd
from dynest.tools.sim.vehicle.params import GRAVITY_M_S2, VehicleParams
from dynest.tools.sim.vehicle.wind import Wind

__all__ = ["Quadrotor"]

# Per-stage rotor aggregate: (S0, Sx, Sy, Sxx, Syy, Sxy, P, Px, Py, Q, h_z, spinup_z)
_Sums = tuple[float, float, float, float, float, float, float, float, float, float, float, float]
# Derivative: (dvn, dve, dvd, dqw, dqx, dqy, dqz, dwx, dwy, dwz, fx, fy, fz)
_Deriv = tuple[
    float, float, float, float, float, float, float, float, float, float, float, float, float
]


class Quadrotor:
    """The simulated airframe: ``reset()``, then ``step(u, dt)`` / ``truth(t_us)`` per tick.

    ``rng`` is the vehicle's own generator; it is split into independent child streams for
    the motor scatter and the wind, so enabling wind does not change the motor draw.
    """

    def __init__(
        self, params: VehicleParams, config: VehicleConfig, rng: np.random.Generator
    ) -> None:
        self.params = params
        self.config = config
        rng_motors, rng_wind = rng.spawn(2)
        scatter = rng_motors.standard_normal(4) * config.motor_mismatch_std
        # Relative k_T scatter; k_m scales with it (same blade), so equal thrusts stay
        # yaw-balanced.
        factors = tuple(max(0.5, 1.0 + float(s)) for s in scatter)
        self.k_thrust_per_rotor: tuple[float, ...] = tuple(
            params.k_thrust_n_per_rad2_s2 * f for f in factors
        )
        self.k_moment_per_rotor: tuple[float, ...] = tuple(
            params.k_moment_nm_per_rad2_s2 * f for f in factors
        )
        self._battery = Battery(params, config.battery)
        self._wind = Wind(config.wind, rng_wind)

        p = params
        self._m = p.mass_kg
        self._inv_m = 1.0 / p.mass_kg
        self._ixx, self._iyy, self._izz = p.inertia_kg_m2
        self._lx, self._ly, self._lz = p.profile_drag_n_per_m_s
        self._gx, self._gy, self._gz = p.rotational_drag_nm_per_rad_s
        self._cr = p.inflow_drag_coeff
        self._krd = p.rotor_drag_coeff
        self._kf = p.flapping_moment_coeff if config.blade_flapping else 0.0
        self._jr = p.rotor_inertia_kg_m2
        self._gyro = 1.0 if config.gyroscopic else 0.0
        self._kc = p.rotor_speed_per_command_rad_s
        self._mu_min = p.rotor_speed_min_rad_s
        self._tp = p.motor_time_constant_s
        self._v_ref = p.reference_voltage_v
        self._r = motor_positions_frd(p.arm_length_m)
        self._spin = tuple(1.0 if ccw else -1.0 for ccw in SPIN_CCW)

        self._decay_dt = -1.0
        self._e_half = 0.0
        self._e_full = 0.0
        self._hold: list[float] | None = None
        self.reset()

    @classmethod
    def from_config(cls, config: VehicleConfig, rng: np.random.Generator) -> Quadrotor:
        """The airframe of ``config`` (its ``airframe``, else the preset it names)."""
        return cls(config.params(), config, rng)

    # ----------------------------------------------------------------- state management

    def reset(
        self,
        pos_ned_m: Sequence[float] = (0.0, 0.0, 0.0),
        yaw_rad: float = 0.0,
        hover: bool = True,
    ) -> None:
        """Level at rest at ``pos_ned_m``; ``hover=True`` spins the rotors at equilibrium.

        At hover each rotor carries m g / 4 (so the scattered rotors are also torque
        balanced), the battery is rested and loaded with the hover power, and the commands
        are those that hold this state: see :meth:`hover_command`.
        """
        self._pos = [float(pos_ned_m[0]), float(pos_ned_m[1]), float(pos_ned_m[2])]
        self._vel = [0.0, 0.0, 0.0]
        h = 0.5 * yaw_rad
        self._q = [math.cos(h), 0.0, 0.0, math.sin(h)]
        self._omega = [0.0, 0.0, 0.0]
        self._hold = None
        w = self._m * GRAVITY_M_S2 / 4.0
        if hover:
            self._mu = [math.sqrt(w / k) for k in self.k_thrust_per_rotor]
        else:
            self._mu = [0.0, 0.0, 0.0, 0.0]
        self._battery.reset(self._shaft_power(self._mu))
        self._wind.reset()
        self._vr = self._battery.voltage_v / self._v_ref
        if hover:
            kc = self._kc * self._vr
            self._u = [m / kc for m in self._mu]
        else:
            self._u = [0.0, 0.0, 0.0, 0.0]
        self._mu_cmd = self._targets(self._u)
        self._deriv_cache: _Deriv | None = None

    def set_state(
        self,
        *,
        pos_ned_m: Sequence[float] | None = None,
        vel_ned_m_s: Sequence[float] | None = None,
        q_ned_from_body: Sequence[float] | None = None,
        omega_frd_rad_s: Sequence[float] | None = None,
        rotor_speed_rad_s: Sequence[float] | None = None,
    ) -> None:
        """Overwrite parts of the rigid-body / rotor state (tests and scenario set-up)."""
        if pos_ned_m is not None:
            self._pos = [float(x) for x in pos_ned_m]
        if vel_ned_m_s is not None:
            self._vel = [float(x) for x in vel_ned_m_s]
        if q_ned_from_body is not None:
            self._q = _normalised(q_ned_from_body)
        if omega_frd_rad_s is not None:
            self._omega = [float(x) for x in omega_frd_rad_s]
        if rotor_speed_rad_s is not None:
            self._mu = [max(0.0, float(x)) for x in rotor_speed_rad_s]
        self._deriv_cache = None

    def hold_attitude(self, q_ned_from_body: Sequence[float] | None) -> None:
        """Clamp the attitude to ``q`` with zero rate (None releases it). For tests."""
        if q_ned_from_body is None:
            self._hold = None
        else:
            self._hold = _normalised(q_ned_from_body)
            self._q = list(self._hold)
            self._omega = [0.0, 0.0, 0.0]
        self._deriv_cache = None

    def hover_command(self) -> tuple[float, float, float, float]:
        """Per-motor commands whose steady rotor speeds carry m g / 4 each, at this voltage."""
        w = self._m * GRAVITY_M_S2 / 4.0
        kc = self._kc * self._vr
        k0, k1, k2, k3 = self.k_thrust_per_rotor
        return (
            math.sqrt(w / k0) / kc,
            math.sqrt(w / k1) / kc,
            math.sqrt(w / k2) / kc,
            math.sqrt(w / k3) / kc,
        )

    @property
    def voltage_ratio(self) -> float:
        """Battery voltage / ESC reference voltage (scales the rotor speed per command)."""
        return self._vr

    @property
    def rotor_speed_rad_s(self) -> tuple[float, float, float, float]:
        m = self._mu
        return (m[0], m[1], m[2], m[3])

    # ----------------------------------------------------------------- physics

    def _targets(self, u: Sequence[float]) -> list[float]:
        kc = self._kc * self._vr
        mn = self._mu_min
        out = []
        for ui in u:
            if ui <= 0.0:
                out.append(0.0)
            else:
                m = kc * ui
                out.append(m if m > mn else mn)
        return out

    def _shaft_power(self, mu: Sequence[float]) -> float:
        km = self.k_moment_per_rotor
        return km[0] * mu[0] ** 3 + km[1] * mu[1] ** 3 + km[2] * mu[2] ** 3 + km[3] * mu[3] ** 3

    def _sums(self, m0: float, m1: float, m2: float, m3: float, tgt: list[float]) -> _Sums:
        """Per-rotor aggregates at rotor speeds (m0..m3) and commanded speeds ``tgt``."""
        (x0, y0, _), (x1, y1, _), (x2, y2, _), (x3, y3, _) = self._r
        s0, s1, s2, s3 = self._spin
        k0, k1, k2, k3 = self.k_thrust_per_rotor
        q0, q1, q2, q3 = self.k_moment_per_rotor
        t0 = k0 * m0 * m0
        t1 = k1 * m1 * m1
        t2 = k2 * m2 * m2
        t3 = k3 * m3 * m3
        ssum = s0 * m0 + s1 * m1 + s2 * m2 + s3 * m3
        spinup = (
            s0 * (tgt[0] - m0) + s1 * (tgt[1] - m1) + s2 * (tgt[2] - m2) + s3 * (tgt[3] - m3)
        ) / self._tp
        return (
            m0 + m1 + m2 + m3,
            m0 * x0 + m1 * x1 + m2 * x2 + m3 * x3,
            m0 * y0 + m1 * y1 + m2 * y2 + m3 * y3,
            m0 * x0 * x0 + m1 * x1 * x1 + m2 * x2 * x2 + m3 * x3 * x3,
            m0 * y0 * y0 + m1 * y1 * y1 + m2 * y2 * y2 + m3 * y3 * y3,
            m0 * x0 * y0 + m1 * x1 * y1 + m2 * x2 * y2 + m3 * x3 * y3,
            t0 + t1 + t2 + t3,
            t0 * x0 + t1 * x1 + t2 * x2 + t3 * x3,
            t0 * y0 + t1 * y1 + t2 * y2 + t3 * y3,
            s0 * q0 * m0 * m0 + s1 * q1 * m1 * m1 + s2 * q2 * m2 * m2 + s3 * q3 * m3 * m3,
            -self._jr * ssum,
            self._jr * spinup,
        )

    def _deriv(
        self,
        vn: float,
        ve: float,
        vd: float,
        qw: float,
        qx: float,
        qy: float,
        qz: float,
        wx: float,
        wy: float,
        wz: float,
        sums: _Sums,
        wind: Vec3,
    ) -> _Deriv:
        """Time derivative of (v, q, omega) and the specific force (body FRD)."""
        s0, sx, sy, sxx, syy, sxy, pt, ptx, pty, qm, hz, spin = sums
        # Rotation body -> NED (quat_to_rot of dynest.tools.sim.quat, inlined on purpose:
        # evaluated at every RK4 stage, the products are shared).
        xx = qx * qx
        yy = qy * qy
        zz = qz * qz
        xy = qx * qy
        xz = qx * qz
        yz = qy * qz
        wxq = qw * qx
        wyq = qw * qy
        wzq = qw * qz
        r00 = 1.0 - 2.0 * (yy + zz)
        r01 = 2.0 * (xy - wzq)
        r02 = 2.0 * (xz + wyq)
        r10 = 2.0 * (xy + wzq)
        r11 = 1.0 - 2.0 * (xx + zz)
        r12 = 2.0 * (yz - wxq)
        r20 = 2.0 * (xz - wyq)
        r21 = 2.0 * (yz + wxq)
        r22 = 1.0 - 2.0 * (xx + yy)
        # Air-relative velocity in the body frame.
        an = vn - wind[0]
        ae = ve - wind[1]
        ad = vd - wind[2]
        ub = r00 * an + r10 * ae + r20 * ad
        vb = r01 * an + r11 * ae + r21 * ad
        wb = r02 * an + r12 * ae + r22 * ad
        cr = self._cr
        krd = self._krd
        kf = self._kf
        # Forces (eqs. forces_thrust, motion_inflow_change, forces_drag).
        thrust = pt + cr * (wb * s0 + wx * sy - wy * sx)
        fx = (-krd * (s0 * ub - wz * sy) - self._lx * ub) * self._inv_m
        fy = (-krd * (s0 * vb + wz * sx) - self._ly * vb) * self._inv_m
        fz = (-thrust - self._lz * wb) * self._inv_m
        # Moments (eqs. moments_thrust, moments_drag, moments_flapping, moments_gyroscopic).
        ixx = self._ixx
        iyy = self._iyy
        izz = self._izz
        g = self._gyro
        hx = ixx * wx
        hy = iyy * wy
        hzt = izz * wz + hz
        mx = (
            -(pty + cr * (wb * sy + wx * syy - wy * sxy))
            - kf * (s0 * vb + wz * sx)
            - self._gx * wx
            - g * (wy * hzt - wz * hy)
        )
        my = (
            ptx
            + cr * (wb * sx + wx * sxy - wy * sxx)
            + kf * (s0 * ub - wz * sy)
            - self._gy * wy
            - g * (wz * hx - wx * hzt)
        )
        mz = (
            qm
            - krd * (sx * vb - sy * ub + wz * (sxx + syy))
            - self._gz * wz
            + spin
            - g * (wx * hy - wy * hx)
        )
        return (
            r00 * fx + r01 * fy + r02 * fz,
            r10 * fx + r11 * fy + r12 * fz,
            r20 * fx + r21 * fy + r22 * fz + GRAVITY_M_S2,
            0.5 * (-qx * wx - qy * wy - qz * wz),
            0.5 * (qw * wx + qy * wz - qz * wy),
            0.5 * (qw * wy - qx * wz + qz * wx),
            0.5 * (qw * wz + qx * wy - qy * wx),
            mx / ixx,
            my / iyy,
            mz / izz,
            fx,
            fy,
            fz,
        )

    def _deriv_now(self) -> _Deriv:
        m = self._mu
        v = self._vel
        q = self._q
        w = self._omega
        d = self._deriv(
            v[0], v[1], v[2], q[0], q[1], q[2], q[3], w[0], w[1], w[2],
            self._sums(m[0], m[1], m[2], m[3], self._mu_cmd),
            self._wind.ned_m_s,
        )  # fmt: skip
        if self._hold is not None:
            d = d[:7] + (0.0, 0.0, 0.0) + d[10:]
        return d

    def step(self, motor_command: Sequence[float], dt_s: float) -> None:
        """Advance by ``dt_s`` with the (already delayed) commands, clipped to [0, 1]."""
        u = [0.0 if c < 0.0 else (1.0 if c > 1.0 else float(c)) for c in motor_command]
        if len(u) != 4:
            raise ValueError(f"expected 4 motor commands, got {len(u)}")
        if dt_s != self._decay_dt:
            if not dt_s > 0.0:
                raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
            self._decay_dt = dt_s
            self._e_half = math.exp(-0.5 * dt_s / self._tp)
            self._e_full = math.exp(-dt_s / self._tp)
        old_tgt = self._mu_cmd
        tgt = self._targets(u)
        self._u = u
        self._mu_cmd = tgt
        m = self._mu
        eh = self._e_half
        ef = self._e_full
        c0, c1, c2, c3 = tgt
        mh0 = c0 + (m[0] - c0) * eh
        mh1 = c1 + (m[1] - c1) * eh
        mh2 = c2 + (m[2] - c2) * eh
        mh3 = c3 + (m[3] - c3) * eh
        me0 = c0 + (m[0] - c0) * ef
        me1 = c1 + (m[1] - c1) * ef
        me2 = c2 + (m[2] - c2) * ef
        me3 = c3 + (m[3] - c3) * ef
        frozen = self._hold is not None
        wind = self._wind.ned_m_s

        k1 = self._deriv_cache
        if k1 is None:
            k1 = self._deriv_now()
        else:
            # Cached at the same state/wind with the previous commanded speeds: only the
            # rotor spin-up reaction (yaw) depends on the new command.
            s = self._spin
            dsp = (
                s[0] * (c0 - old_tgt[0])
                + s[1] * (c1 - old_tgt[1])
                + s[2] * (c2 - old_tgt[2])
                + s[3] * (c3 - old_tgt[3])
            )
            if dsp != 0.0 and not frozen:
                k1 = k1[:9] + (k1[9] + self._jr * dsp / (self._tp * self._izz),) + k1[10:]
        sum_h = self._sums(mh0, mh1, mh2, mh3, tgt)
        sum_e = self._sums(me0, me1, me2, me3, tgt)

        pn, pe, pd = self._pos
        vn, ve, vd = self._vel
        qw, qx, qy, qz = self._q
        wx, wy, wz = self._omega
        h = 0.5 * dt_s
        deriv = self._deriv

        a = k1
        v2n, v2e, v2d = vn + h * a[0], ve + h * a[1], vd + h * a[2]
        k2 = deriv(
            v2n, v2e, v2d,
            qw + h * a[3], qx + h * a[4], qy + h * a[5], qz + h * a[6],
            wx + h * a[7], wy + h * a[8], wz + h * a[9], sum_h, wind,
        )  # fmt: skip
        if frozen:
            k2 = k2[:7] + (0.0, 0.0, 0.0) + k2[10:]
        a = k2
        v3n, v3e, v3d = vn + h * a[0], ve + h * a[1], vd + h * a[2]
        k3 = deriv(
            v3n, v3e, v3d,
            qw + h * a[3], qx + h * a[4], qy + h * a[5], qz + h * a[6],
            wx + h * a[7], wy + h * a[8], wz + h * a[9], sum_h, wind,
        )  # fmt: skip
        if frozen:
            k3 = k3[:7] + (0.0, 0.0, 0.0) + k3[10:]
        a = k3
        v4n, v4e, v4d = vn + dt_s * a[0], ve + dt_s * a[1], vd + dt_s * a[2]
        k4 = deriv(
            v4n, v4e, v4d,
            qw + dt_s * a[3], qx + dt_s * a[4], qy + dt_s * a[5], qz + dt_s * a[6],
            wx + dt_s * a[7], wy + dt_s * a[8], wz + dt_s * a[9], sum_e, wind,
        )  # fmt: skip
        s6 = dt_s / 6.0
        self._pos = [
            pn + s6 * (vn + 2.0 * v2n + 2.0 * v3n + v4n),
            pe + s6 * (ve + 2.0 * v2e + 2.0 * v3e + v4e),
            pd + s6 * (vd + 2.0 * v2d + 2.0 * v3d + v4d),
        ]
        self._vel = [
            vn + s6 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0]),
            ve + s6 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1]),
            vd + s6 * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2]),
        ]
        if self._hold is not None:
            self._q = list(self._hold)
            self._omega = [0.0, 0.0, 0.0]
        else:
            nw = qw + s6 * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3])
            nx = qx + s6 * (k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4])
            ny = qy + s6 * (k1[5] + 2.0 * k2[5] + 2.0 * k3[5] + k4[5])
            nz = qz + s6 * (k1[6] + 2.0 * k2[6] + 2.0 * k3[6] + k4[6])
            inv = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
            self._q = [nw * inv, nx * inv, ny * inv, nz * inv]
            self._omega = [
                wx + s6 * (k1[7] + 2.0 * k2[7] + 2.0 * k3[7] + k4[7]),
                wy + s6 * (k1[8] + 2.0 * k2[8] + 2.0 * k3[8] + k4[8]),
                wz + s6 * (k1[9] + 2.0 * k2[9] + 2.0 * k3[9] + k4[9]),
            ]
        self._mu = [me0, me1, me2, me3]
        self._battery.update(self._shaft_power(self._mu), dt_s)
        self._vr = self._battery.voltage_v / self._v_ref
        self._wind.update(dt_s)
        self._deriv_cache = None

    def truth(self, t_us: int) -> VehicleTruth:
        """The exact state after the last step, with accelerations evaluated at it."""
        d = self._deriv_cache
        if d is None:
            d = self._deriv_cache = self._deriv_now()
        p = self._pos
        v = self._vel
        q = self._q
        w = self._omega
        m = self._mu
        u = self._u
        return VehicleTruth(
            t_us=t_us,
            pos_ned_m=(p[0], p[1], p[2]),
            vel_ned_m_s=(v[0], v[1], v[2]),
            accel_ned_m_s2=(d[0], d[1], d[2]),
            q_ned_from_body=(q[0], q[1], q[2], q[3]),
            omega_frd_rad_s=(w[0], w[1], w[2]),
            alpha_frd_rad_s2=(d[7], d[8], d[9]),
            specific_force_frd_m_s2=(d[10], d[11], d[12]),
            rotor_speed_rad_s=(m[0], m[1], m[2], m[3]),
            motor_command=(u[0], u[1], u[2], u[3]),
            battery_voltage_v=self._battery.voltage_v,
            battery_current_a=self._battery.current_a,
            wind_ned_m_s=self._wind.ned_m_s,
        )


def _normalised(q: Sequence[float]) -> list[float]:
    if len(q) != 4:
        raise ValueError(f"quaternion must have 4 components (w, x, y, z), got {len(q)}")
    n = math.sqrt(sum(float(c) * float(c) for c in q))
    if not n > 0.0 or not math.isfinite(n):
        raise ValueError(f"quaternion must be finite and non-zero, got {tuple(q)!r}")
    return [float(c) / n for c in q]
