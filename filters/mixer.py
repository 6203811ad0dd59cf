"""Inverse quad-X mixer: per-motor normalised outputs -> collective and differential commands.

The product's own copy of the convention (it must not import the simulator), identical to
ArduPilot's and PX4's quad-X with unit mixer factors. Motors 1..4 = front-right (CCW),
rear-left (CCW), front-left (CW), rear-right (CW); for motor commands ``u_i``::

    u_i = u_T + ROLL[i] u_roll + PITCH[i] u_pitch + YAW[i] u_yaw
    ROLL = (-1, 1, 1, -1), PITCH = (1, -1, 1, -1), YAW = (1, 1, -1, -1)

The factor vectors are orthogonal with entries +-1, so the inverse is ``mean(F_i u_i)``.
Positive u_roll rolls right, u_pitch pitches nose up, u_yaw yaws nose right.
"""

from __future__ import annotations

import math

from dynest.companion.samples import CommandSample, MotorOutputSample

__all__ = ["ROLL_FACTOR", "PITCH_FACTOR", "YAW_FACTOR", "unmix", "commands_from_motor_outputs"]

ROLL_FACTOR = (-1.0, 1.0, 1.0, -1.0)
PITCH_FACTOR = (1.0, -1.0, 1.0, -1.0)
YAW_FACTOR = (1.0, 1.0, -1.0, -1.0)


def unmix(u: tuple[float, ...] | list[float]) -> tuple[float, float, float, float]:
    """``(u_T, u_roll, u_pitch, u_yaw)`` from four motor commands (quad-X order above)."""
    if len(u) != 4:
        raise ValueError(f"quad-X needs 4 motor outputs, got {len(u)}")
    u0, u1, u2, u3 = u
    return (
        0.25 * (u0 + u1 + u2 + u3),
        0.25 * (-u0 + u1 + u2 - u3),
        0.25 * (u0 - u1 + u2 - u3),
        0.25 * (u0 + u1 - u2 - u3),
    )


def commands_from_motor_outputs(s: MotorOutputSample) -> CommandSample:
    """The :class:`CommandSample` of one motor-output sample (ValueError if not finite)."""
    if not all(math.isfinite(v) for v in s.outputs):
        raise ValueError(f"non-finite motor output in {s.outputs!r}")
    t, r, p, y = unmix(s.outputs)
    return CommandSample(t_us=s.t_us, thrust=t, roll=r, pitch=p, yaw=y)
