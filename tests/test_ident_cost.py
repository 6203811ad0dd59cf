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


def test_shared_discretisation_gives_the_per_pair_numbers():
    """cross_cost and the optimal-PD grid discretise each process once and gather the rows
    (``DiscreteBatch.take``, ``Normalised.take``): the same J, bit for bit, as normalising
    and discretising every pair on its own (the unshared path)."""
    from dynest.identification.cost import Normalised, directed_cost, take
    from dynest.identification.keyset import AltitudeBox, cross_cost
    from dynest.identification.processes import DiscreteBatch

    tun = TuningConfig(beta_distinguishing=-0.3)
    procs = AltitudeBox().sample(6, np.random.default_rng(3), log=True)
    pd = optimal_pd(procs, tun)
    idx = np.array([4, 0, 0, 5, 2])
    norm, _, _ = normalise(procs, tun.beta_distinguishing)
    whole, part = DiscreteBatch(norm, tun.dt).take(idx), DiscreteBatch(norm.take(idx), tun.dt)
    for name in ("phi", "b_now", "b_prev", "c", "rate", "n_delay"):
        np.testing.assert_array_equal(getattr(whole, name), getattr(part, name))
    j = cross_cost(procs, pd, procs, pd, tun)
    i, k = (a.ravel() for a in np.meshgrid(np.arange(6), np.arange(6), indexing="ij"))
    alone = np.maximum(directed_cost(procs.take(i), take(pd, i), pd.kc_n[k], pd.td_n[k], tun),
                       directed_cost(procs.take(k), take(pd, k), pd.kc_n[i], pd.td_n[i], tun))
    np.testing.assert_array_equal(j.ravel(), alone)
    prep = Normalised.of(procs, tun).take(i)
    np.testing.assert_array_equal(
        directed_cost(procs.take(i), take(pd, i), pd.kc_n[k], pd.td_n[k], tun, prep),
        directed_cost(procs.take(i), take(pd, i), pd.kc_n[k], pd.td_n[k], tun))
    assert np.all(np.diag(j) == 1.0) and np.all(j >= 1.0)
