"""The decoder's and publisher's hot-path forms against the formulations they replaced.

Given seeded random SERVO_OUTPUT_RAW values (disarmed, out of range, NaN, -0.0 included),
covariances with NaN / negative / zero variances, and samples, when the unrolled
normalisation, the strided-diagonal covariance floor and the slot-descriptor sample
constructors run, then they return exactly what the previous code did.
"""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from dynest.companion.clock import FcClock, TimeSync
from dynest.companion.decode import EdgeDecoder
from dynest.companion.profiles import PROFILES, OutputMap
from dynest.companion.settings import PositionSettings


def _dec(outputs):
    return EdgeDecoder(PROFILES["ardupilot"], outputs, PositionSettings(), FcClock(),
                       TimeSync())


def _normalised_reference(dec, t, pwm):
    """The formulation before the unrolled one (generator expressions over the 4 motors)."""
    lo, sc = dec._out_lo, dec._out_scale
    u = tuple((pwm[k] - lo[k]) * sc[k] for k in range(4))
    for v in u:
        if not -0.05 <= v <= 1.05:
            if v < -0.05:
                return (t, (0.0, 0.0, 0.0, 0.0))
            return None
    return (t, tuple(0.0 if v < 0.0 else (1.0 if v > 1.0 else v) for v in u))


def test_servo_outputs_match_the_reference_normalisation():
    import random

    rng = random.Random(4)
    dec = _dec(OutputMap((3, 1, 8, 12), (1100.0, 1000.0, 990.0, 1005.0),
                         (1900.0, 2000.0, 2010.0, 1950.0), "configured"))
    specials = (0, 900, 950, 1000, 1100, 1900, 2000, 2040, 2100, 65535)
    for k in range(3000):
        raw = [rng.choice(specials) if rng.random() < 0.3 else rng.randrange(900, 2100)
               for _ in range(16)]
        m = M.MAVLink_servo_output_raw_message(1000 + k, 0, *raw)
        s = dec.servo_output_raw(m)
        ref = _normalised_reference(dec, 1000 + k, (raw[2], raw[0], raw[7], raw[11]))
        got = None if s is None else (s.t_us, s.outputs)
        assert repr(got) == repr(ref)  # -0.0 and 0.0 told apart
    for v in (math.nan, -0.0, math.inf, -math.inf, 1e30):
        pwm = (1500.0, v, 1500.0, 1500.0)
        got = dec._normalised(7, pwm)
        assert repr(None if got is None else (got.t_us, got.outputs)) == repr(
            _normalised_reference(dec, 7, pwm))
    assert dec.rejected["actuator_out_of_range"] > 0


def test_covariance_floor_matches_the_previous_form():
    import numpy as np

    from dynest.companion.publish import _VAR_FLOOR, _floor

    rng = np.random.default_rng(2)
    for n in (3, 6, 9):
        for _ in range(20):
            c = rng.normal(size=(n, n)) * 1e-6
            c[rng.integers(0, n), rng.integers(0, n)] = rng.choice([np.nan, -1.0, 0.0])
            ref = 0.5 * (c + c.T)
            np.fill_diagonal(ref, np.maximum(np.diag(ref).copy(), _VAR_FLOOR))
            c0 = c.copy()
            np.testing.assert_array_equal(_floor(c), ref)
            np.testing.assert_array_equal(c, c0)  # the input is left alone


def test_hot_path_sample_constructors_build_the_same_frozen_objects():
    import dataclasses

    from dynest.companion import samples as S

    cases = [
        (S.make_imu_sample(5, (0.1, 0.2, -9.8), (0.01, 0.02, 0.03)),
         S.ImuSample(5, (0.1, 0.2, -9.8), (0.01, 0.02, 0.03))),
        (S.make_motor_output_sample(6, (0.5, 0.4, 0.6, 0.5)),
         S.MotorOutputSample(6, (0.5, 0.4, 0.6, 0.5))),
        (S.make_command_sample(7, 0.5, -0.1, 0.2, 0.0), S.CommandSample(7, 0.5, -0.1, 0.2, 0.0)),
    ]
    for fast, ref in cases:
        assert type(fast) is type(ref) and fast == ref and hash(fast) == hash(ref)
        assert repr(fast) == repr(ref)
        with pytest.raises(dataclasses.FrozenInstanceError):
            fast.t_us = 0
