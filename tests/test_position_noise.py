"""Position-source noise and stamp jitter measured from hover fixes
(identification.position_noise), and the filters' use of them (filters.noise)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dynest.companion.samples import PositionSample
from dynest.filters import DynamicEstimator, FilterConfig
from dynest.filters.layout import Trans
from dynest.identification.classifier import IdentificationError
from dynest.identification.parameters import PositionNoise, VehicleModel
from dynest.identification.position_noise import measure_position_noise
from test_filters_jacobians import MODEL


def _fixes(rate_hz=300.0, n=3000, noise=0.0005, jitter_s=0.0003, drop=0.04, seed=1,
           phase_us=1234.0):
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    inst = phase_us + k * 1e6 / rate_hz
    lim = 0.5e6 / rate_hz - 1.0
    t = np.round(inst + np.clip(rng.normal(0, jitter_s * 1e6, n), -lim, lim))
    ts = inst * 1e-6
    hover = np.column_stack([0.01 * np.sin(0.7 * ts), 0.01 * np.cos(0.5 * ts),
                             -1.5 + 0.005 * np.sin(1.3 * ts)])  # the hover's own motion
    p = hover + rng.normal(0, noise, (n, 3))
    keep = rng.random(n) >= drop
    return t[keep], p[keep]


@pytest.mark.parametrize(("noise", "jitter"), [(0.0005, 0.0003), (0.0001, 0.0), (0.001, 0.0006)])
def test_noise_and_jitter_are_recovered(noise, jitter):
    t, p = _fixes(noise=noise, jitter_s=jitter)
    m = measure_position_noise(t, p)
    assert m.std_m == pytest.approx(noise, rel=0.1)
    assert m.stamp_jitter_std_s == pytest.approx(jitter, rel=0.1, abs=2e-6)


def test_slow_source_short_record_and_bad_input_are_refused():
    t, p = _fixes(rate_hz=10.0, n=100)
    with pytest.raises(IdentificationError, match="10.0 Hz"):
        measure_position_noise(t, p)
    t, p = _fixes(n=100)
    with pytest.raises(IdentificationError, match="s of fixes"):
        measure_position_noise(t, p)
    t, p = _fixes()
    with pytest.raises(IdentificationError, match="shape"):
        measure_position_noise(t, p[:, :2])
    with pytest.raises(IdentificationError, match="increasing"):
        measure_position_noise(t[::-1], p)
    with pytest.raises(IdentificationError, match="no noise"):
        measure_position_noise(t, np.zeros_like(p))


def test_parameters_file_round_trip_and_validation():
    m = dataclasses.replace(MODEL, position_noise=PositionNoise(0.0004, 0.0002))
    back = VehicleModel.from_mapping(m.to_mapping())
    assert back.position_noise == m.position_noise
    with pytest.raises(ValueError, match="std_m"):
        PositionNoise(0.0)
    with pytest.raises(ValueError, match="stamp_jitter"):
        PositionNoise(0.001, -1.0)


def test_fix_variance_is_the_measured_noise_plus_jitter_times_speed():
    est = DynamicEstimator(dataclasses.replace(MODEL, position_noise=PositionNoise(0.0005,
                                                                                     0.001)))
    assert est._pos_var(None) == pytest.approx(0.0005**2)
    est.trans.x[Trans.VEL_N + 1] = -2.0
    assert est._pos_var(None) == pytest.approx(0.0005**2 + (0.001 * 2.0) ** 2)
    assert est._pos_var(0.01) == pytest.approx(1e-4)  # a fix's own std wins
    off = DynamicEstimator(dataclasses.replace(MODEL, position_noise=PositionNoise(0.0005,
                                                                                     0.001)),
                           FilterConfig(use_measured_position_noise=False))
    off.trans.x[Trans.VEL_N] = 2.0
    assert off._pos_var(None) == pytest.approx(FilterConfig().position_std_m ** 2)
    est.push_position(PositionSample(1000, (0.0, 0.0, -1.5)))  # no crash before any IMU


def test_an_identification_keeps_the_stored_noise_models():
    """The relay identifies loops, not the sensors: the parameters written after an
    identification keep the stored file's measured position and IMU noise."""
    from types import SimpleNamespace

    from dynest.companion.results import identified_model

    prev = dataclasses.replace(MODEL, position_noise=PositionNoise(0.0004, 0.0002))
    roll = SimpleNamespace(loop="roll", ok=True, model=MODEL.roll, identified=None,
                           refined=None, injection="actuator", cycles=8)
    model, loops = identified_model([roll], prev)
    assert model.position_noise == prev.position_noise
    assert model.imu_noise == prev.imu_noise
    assert model.roll == MODEL.roll and loops.roll is not None
