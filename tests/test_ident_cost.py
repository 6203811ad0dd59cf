"""The honest J: the identified model's optimal PD in physical units on the true process."""

from __future__ import annotations

import math

import numpy as np

from dynest.identification.cost import honest_cost, joint_cost, physical_to_normalised
from dynest.identification.processes import SoiptdBatch
from dynest.identification.tuning import TuningConfig, normalise, optimal_pd

TUN = TuningConfig()
K, T1, T2, TAU = 146.0, 0.03, 0.25, 0.0035


def _j(ident: SoiptdBatch, true: SoiptdBatch):
    pi, pt = optimal_pd(ident, TUN), optimal_pd(true, TUN)
    return honest_cost(pi, true, pt, TUN), joint_cost(ident, pi, true, pt, TUN)


def test_honest_j_sees_gain_and_time_scale_the_normalised_j_does_not():
    s = 1.5
    ident = SoiptdBatch.of([K, 2 * K, K], [T1, T1, s * T1], [T2, T2, s * T2],
                           [TAU, TAU, s * TAU])
    true = SoiptdBatch.of([K] * 3, [T1] * 3, [T2] * 3, [TAU] * 3)
    honest, norm = _j(ident, true)
    np.testing.assert_allclose(norm, 1.0, atol=1e-9)  # blind: same shapes
    assert honest[0] == 1.0  # J(same, same)
    assert honest[1] > 1.10  # J(2K, K): half the loop gain on the true process
    assert honest[2] > 1.10  # J(K, T x 1.5): the controller's time scale is off


def test_honest_j_is_infinite_when_the_identified_controller_destabilises():
    ident = SoiptdBatch.of(K / 10, T1, T2, TAU)  # 10 x the gain on the true process
    true = SoiptdBatch.of(K, T1, T2, TAU)
    honest, norm = _j(ident, true)
    assert math.isinf(honest[0])
    assert norm[0] == 1.0


def test_physical_to_normalised_keeps_the_loop():
    """``C(jw) G(jw)`` at the true process's MRFT frequency is the same in both units."""
    true = SoiptdBatch.of(K, T1, T2, TAU)
    kc, td = 0.05, 0.02
    kc_n, td_n = physical_to_normalised(np.array([kc]), np.array([td]), true, TUN)
    norm, w_d, _ = normalise(true, TUN.beta_distinguishing)
    phys = kc * (1 + 1j * w_d[0] * td) * true.frequency_response(w_d)[0, 0]
    unit = kc_n[0] * (1 + 1j * td_n[0]) * norm.frequency_response([1.0])[0, 0]
    assert abs(phys / unit - 1) < 1e-9
