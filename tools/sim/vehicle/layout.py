"""Quad-X motor layout shared by the vehicle physics and the emulated flight controller.

Motor numbering and spin directions follow ArduPilot's and PX4's quad-X (identical):

=====  ===========  ===========  ========================
motor  position     spin (top)   yaw reaction on the body
=====  ===========  ===========  ========================
1      front-right  CCW          +z (nose right)
2      rear-left    CCW          +z
3      front-left   CW           -z
4      rear-right   CW           -z
=====  ===========  ===========  ========================

Body FRD: a motor at (x, y) with thrust T along -z produces moment (-y T, x T, 0).
The normalised mixer uses unit factors, so for per-motor commands ``u_i``::

    u_i = u_T + ROLL[i] u_roll + PITCH[i] u_pitch + YAW[i] u_yaw
    u_T = mean(u_i), u_roll = mean(ROLL * u), u_pitch = mean(PITCH * u), u_yaw = mean(YAW * u)

(the factor vectors are mutually orthogonal with entries +-1). Positive u_roll rolls
right, positive u_pitch pitches nose up, positive u_yaw yaws nose right.
"""

from __future__ import annotations

import math

# Unit position directions (x forward, y right) of motors 1..4 at 45 degrees.
_S = math.sqrt(0.5)
MOTOR_DIR_XY: tuple[tuple[float, float], ...] = ((_S, _S), (-_S, -_S), (_S, -_S), (-_S, _S))
SPIN_CCW: tuple[bool, ...] = (True, True, False, False)

ROLL_FACTOR: tuple[float, ...] = (-1.0, 1.0, 1.0, -1.0)  # -sign(y)
PITCH_FACTOR: tuple[float, ...] = (1.0, -1.0, 1.0, -1.0)  # sign(x)
YAW_FACTOR: tuple[float, ...] = (1.0, 1.0, -1.0, -1.0)  # +1 for CCW rotors


def motor_positions_frd(arm_length_m: float) -> tuple[tuple[float, float, float], ...]:
    """Rotor hub positions relative to the centre of mass, body FRD, metres."""
    return tuple((arm_length_m * dx, arm_length_m * dy, 0.0) for dx, dy in MOTOR_DIR_XY)


def mix(u_thrust: float, u_roll: float, u_pitch: float, u_yaw: float) -> list[float]:
    """Normalised X mixer (no saturation handling; see the FC for desaturation)."""
    return [
        u_thrust + ROLL_FACTOR[i] * u_roll + PITCH_FACTOR[i] * u_pitch + YAW_FACTOR[i] * u_yaw
        for i in range(4)
    ]


def unmix(u: tuple[float, float, float, float] | list[float]) -> tuple[float, float, float, float]:
    """Inverse mixer: per-motor commands -> (u_T, u_roll, u_pitch, u_yaw)."""
    u0, u1, u2, u3 = u
    return (
        0.25 * (u0 + u1 + u2 + u3),
        0.25 * (-u0 + u1 + u2 - u3),
        0.25 * (u0 - u1 + u2 - u3),
        0.25 * (u0 + u1 - u2 - u3),
    )
