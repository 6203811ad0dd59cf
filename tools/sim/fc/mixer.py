"""Desaturating quad-X mixer on top of :func:`dynest.tools.sim.vehicle.layout.mix`.

Priorities (like ArduPilot's ``AP_MotorsMatrix::output_armed_stabilizing``):

1. roll and pitch: scaled down together only if they alone do not fit in the output span;
2. yaw: limited to the headroom left by roll/pitch;
3. collective: moved (down *or* up, "air mode") to where all motors fit, i.e. thrust is
   sacrificed first, then yaw, then roll/pitch.

With the layout's unit factors the four motors are ``T + {p-r, r-p} + y`` (CCW, motors 1, 2)
and ``T + {r+p, -r-p} - y`` (CW, motors 3, 4), so with ``A = |p - r|``, ``B = |p + r|`` the
spread of the four outputs is ``max(2A, 2B, A + B + 2|y|)``: the limits are closed-form.
"""

from __future__ import annotations

from dynest.tools.sim.vehicle import layout

__all__ = ["MixerLimits", "mix_desaturate", "LIMIT_RP", "LIMIT_YAW", "LIMIT_UP", "LIMIT_DOWN"]

# Bit flags reported by mix_desaturate (for integrator anti-windup).
LIMIT_RP = 1  # roll/pitch were scaled down
LIMIT_YAW = 2  # yaw was reduced
LIMIT_UP = 4  # collective was lowered (motors at the top)
LIMIT_DOWN = 8  # collective was raised (motors at the bottom)

MixerLimits = int

_R = layout.ROLL_FACTOR
_P = layout.PITCH_FACTOR
_Y = layout.YAW_FACTOR
# The closed form below relies on the layout's unit factors; check them once.
assert tuple(_R) == (-1.0, 1.0, 1.0, -1.0)
assert tuple(_P) == (1.0, -1.0, 1.0, -1.0)
assert tuple(_Y) == (1.0, 1.0, -1.0, -1.0)


def mix_desaturate(
    thrust: float, roll: float, pitch: float, yaw: float, lo: float, hi: float
) -> tuple[float, float, float, float, int]:
    """Mix and fit into ``[lo, hi]``; returns ``(m1, m2, m3, m4, limit_flags)``.

    ``thrust`` is the collective (mean command) wanted, ``roll``/``pitch``/``yaw`` the
    normalised torque commands. The result satisfies ``lo <= m_i <= hi`` and, when no flag
    is set, ``unmix(m) == (thrust, roll, pitch, yaw)`` exactly.
    """
    flags = 0
    span = hi - lo
    half = 0.5 * span
    ar = roll if roll >= 0.0 else -roll
    ap = pitch if pitch >= 0.0 else -pitch
    rp = ar + ap  # max |roll +- pitch|
    if rp > half:
        s = half / rp
        roll *= s
        pitch *= s
        rp = half
        flags |= LIMIT_RP
    a = pitch - roll
    b = pitch + roll
    if a < 0.0:
        a = -a
    if b < 0.0:
        b = -b
    ymax = 0.5 * (span - a - b)
    if ymax < 0.0:
        ymax = 0.0
    if yaw > ymax:
        yaw = ymax
        flags |= LIMIT_YAW
    elif yaw < -ymax:
        yaw = -ymax
        flags |= LIMIT_YAW
    # Offsets of the highest and lowest motor relative to the collective.
    d1 = pitch - roll + yaw
    d2 = roll - pitch + yaw
    d3 = roll + pitch - yaw
    d4 = -roll - pitch - yaw
    top = max(d1, d2, d3, d4)
    bot = min(d1, d2, d3, d4)
    if thrust + top > hi:
        thrust = hi - top
        flags |= LIMIT_UP
    if thrust + bot < lo:
        thrust = lo - bot
        flags |= LIMIT_DOWN
    m1 = thrust + d1
    m2 = thrust + d2
    m3 = thrust + d3
    m4 = thrust + d4
    # Round-off guard: the algebra above keeps every motor inside [lo, hi].
    m1 = lo if m1 < lo else (hi if m1 > hi else m1)
    m2 = lo if m2 < lo else (hi if m2 > hi else m2)
    m3 = lo if m3 < lo else (hi if m3 > hi else m3)
    m4 = lo if m4 < lo else (hi if m4 > hi else m4)
    return m1, m2, m3, m4, flags
