"""Training pipeline pieces and the shipped classifiers (ONNX + manifest)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

import dynest.identification as ident
from dynest.identification.keyset import KeySetConfig, SoiptdBox, build_keyset
from dynest.tools.train.data import DataConfig, generate
from dynest.identification.tuning import TuningConfig
from dynest.tools.train.model import evaluate, soft_targets

MODELS = Path(ident.__file__).parent / "models"
BOX = SoiptdBox(T1_s=(0.02, 0.05), T2_s=(0.3, 0.6), tau_s=(0.001, 0.004))
FAST = TuningConfig(samples_per_period=25, grid=5, refine_grid=3, refine_rounds=2,
                    horizon_factor=8.0, horizon_min_periods=8.0)
KEYS_CFG = KeySetConfig(dense_draws=200, grid_cells=4, verify_samples=12, verify_rounds=1,
                        beta_probe_samples=4, beta_candidates=(-0.73,), tuning=FAST)
DATA_CFG = DataConfig(processes=24, cycles_per_run=2, seed=5)


def _generate(keys, cfg=DATA_CFG):
    return generate(keys, cfg, tuning=replace(FAST, beta_distinguishing=keys.beta))


@pytest.fixture(scope="module")
def toy():
    keys = build_keyset(BOX, KEYS_CFG)
    return keys, _generate(keys)


def test_generator_labels_and_features(toy):
    keys, data = toy
    assert data.x.dtype == np.float32 and data.x.shape[1:] == (2, 200)
    assert data.j.shape == (24, len(keys)) and np.all(data.j >= 1.0)
    assert len(data.x) >= 24  # two cycles per run, few runs dropped
    assert np.all(np.isfinite(data.x))
    assert np.all(np.abs(data.x[:, 0]) <= 1.0 + 1e-5)  # centred, scaled by a
    # relay row: compensation +/- 1 (h = 1), two levels 2 apart
    np.testing.assert_allclose(np.ptp(data.x[:, 1], axis=1), 2.0, rtol=1e-6)
    assert data.period_s.shape == (len(data.x),) and np.all(data.period_s > 0)
    assert data.split(True).size + data.split(False).size == len(data.x)
    assert not set(data.process[data.split(True)]) & set(data.process[data.split(False)])


def test_generator_is_deterministic(toy):
    keys, data = toy
    again = _generate(keys)
    np.testing.assert_array_equal(again.x, data.x)


def test_soft_targets_favour_low_cost():
    j = np.array([[1.0, 1.02, np.inf], [1.3, 1.0, 1.1]])
    t = soft_targets(j, 0.03)
    np.testing.assert_allclose(t.sum(axis=1), 1.0, rtol=1e-6)
    assert t[0, 2] == 0.0 and t[0, 0] > t[0, 1] > 0.1
    assert np.argmax(t[1]) == 1
    m = evaluate(np.array([[0.1, 0.9, 0.0], [0.0, 0.0, 1.0]]), j)
    assert m["accuracy"] == 0.0 and m["j_accuracy"] == 1.0


def test_one_epoch_training_is_deterministic(toy):
    pytest.importorskip("torch")
    from dynest.tools.train.model import NetConfig, predict, train

    _, data = toy
    t = soft_targets(data.j[data.process], 0.03)
    cfg = NetConfig(hidden=(16,), epochs=1, batch=8)
    a = predict(train(data.x, t, cfg), data.x)
    b = predict(train(data.x, t, cfg), data.x)
    np.testing.assert_array_equal(a, b)
    assert a.shape == t.shape


def test_network_standardises_its_input(toy):
    """The class information is a ~1 % deviation from a common cycle shape: the network
    must standardise its input (the cause of the first model's failure to learn)."""
    pytest.importorskip("torch")
    import torch

    from dynest.tools.train.model import NetConfig, train

    _, data = toy
    t = soft_targets(data.j[data.process], 0.03)
    net = train(data.x, t, NetConfig(hidden=(8,), epochs=1, batch=8))
    std = net[1](torch.from_numpy(data.x.reshape(len(data.x), -1))).detach().numpy()
    spread = std.std(axis=0)  # unit, except inputs below the floor (a tenth of the median)
    np.testing.assert_allclose(std.mean(axis=0), 0.0, atol=1e-3)
    assert np.all(spread <= 1.0 + 1e-3) and abs(np.median(spread) - 1.0) < 1e-3


def test_shipped_soiptd_model_matches_its_manifest_and_classifies():
    """Given the shipped ONNX model, when held-out simulated cycles are classified, then
    the predicted classes are near-optimal (J <= 1.10) for nearly all of them."""
    import onnxruntime as ort

    kind = "soiptd"
    manifest = yaml.safe_load((MODELS / f"{kind}.yaml").read_text())
    assert manifest["format"] == "dynest-classifier/1" and manifest["kind"] == kind
    sess = ort.InferenceSession(str(MODELS / manifest["model_file"]),
                                providers=["CPUExecutionProvider"])
    inp, out = sess.get_inputs()[0], sess.get_outputs()[0]
    assert inp.name == manifest["input"]["name"]
    assert list(inp.shape[1:]) == manifest["input"]["shape"]
    assert out.shape[1] == manifest["output"]["classes"] == len(manifest["classes"])
    held = np.load(MODELS / f"{kind}_heldout_sample.npz")
    prob = sess.run(None, {inp.name: held["x"]})[0]
    pred = np.argmax(prob, axis=1)
    j = held["j"][np.arange(len(pred)), pred]
    assert np.mean(j <= manifest["j_max"]) >= 0.85  # 64 cycles: standard error ~0.03
    metrics = manifest["metrics"]
    assert metrics["held_out"]["j_accuracy"] >= 0.9  # one cycle
    assert metrics["held_out_per_run"]["j_accuracy"] >= 0.95  # a run's cycles combined


def test_plan_by_kind_keeps_the_default_and_selects_the_lateral_box():
    from dynest.identification.keyset import FoiptdBox, LateralBox
    from dynest.tools.train.run import KINDS, TrainPlan

    plan = TrainPlan()
    assert plan.with_kind(None) == plan  # default unchanged: soiptd (+ the foiptd note)
    assert [b.kind for b in plan.boxes] == ["soiptd", "foiptd"]
    assert plan.with_kind("lateral").boxes == (LateralBox(),)
    assert [b.kind for b in plan.with_kind("all").boxes] == ["soiptd", "foiptd", "lateral",
                                                             "altitude", "rate"]
    assert set(KINDS) == {"soiptd", "foiptd", "lateral", "altitude", "rate", "all"}
    from dynest.identification.keyset import AltitudeBox
    from dynest.tools.train.run import ALTITUDE_BETA

    alt = plan.with_kind("altitude")
    assert alt.boxes == (AltitudeBox(),)
    assert alt.keyset_for(AltitudeBox()).beta_candidates == (ALTITUDE_BETA,)
    assert plan.keyset_for(LateralBox()) == plan.keyset  # other boxes: the plan's min-max
    assert plan.data_for(AltitudeBox()).features.amplitude_tolerance > \
        plan.data.features.amplitude_tolerance
    lat = plan.data_for(LateralBox())
    assert lat.gain_range != plan.data.gain_range and lat.processes == plan.data.processes
    assert plan.data_for(SoiptdBox()) == plan.data == plan.data_for(FoiptdBox())
    with pytest.raises(ValueError, match="unknown kind"):
        plan.with_kind("roll")


def test_lateral_training_data_come_from_the_cascade_box():
    from dynest.identification.keyset import LateralBox
    from dynest.identification.processes import SoiptdBatch

    box = LateralBox(T1_s=(0.03, 0.05), T2_s=(0.3, 0.6), tau_s=(0.001, 0.004))
    keys = build_keyset(box, KEYS_CFG)
    data = _generate(keys, DataConfig(processes=8, cycles_per_run=1, seed=3))
    p = data.processes
    assert keys.kind == "lateral" and isinstance(p, SoiptdBatch) and np.all(p.T1 <= p.T2)
    assert p.T1.min() >= 0.03 and p.T2.max() <= 0.6 and p.tau.max() <= 0.004
    assert data.x.shape[1:] == (2, 200) and len(data.x) >= 6


def test_cli_kind_choices_are_the_training_kinds():
    import argparse

    from dynest.tools.cli import build_parser
    from dynest.tools.train.run import KINDS

    sub = next(a for a in build_parser()._actions
               if isinstance(a, argparse._SubParsersAction)).choices["train"]
    kind = next(a for a in sub._actions if "--kind" in a.option_strings)
    assert tuple(kind.choices) == KINDS


def test_training_runs_cover_held_output_streams():
    """Given the default data settings, the runs are recorded at 100-1000 Hz output streams
    held onto the 1 kHz grid; the rate box's data come from rate-loop processes."""
    from dynest.identification.keyset import RateBox
    from dynest.identification.processes import RateLoopBatch
    from dynest.tools.train.run import TrainPlan

    rates = DataConfig().output_rates()
    assert rates[0] == pytest.approx(100.0) and rates[-1] == pytest.approx(1000.0)
    plan = TrainPlan()
    assert plan.data_for(RateBox()).output_rate_hz == (100.0, 1000.0)
    from dynest.identification.keyset import LateralBox

    assert plan.data_for(LateralBox()).output_rate_hz[0] <= 10.0  # position sources
    box = RateBox(wn_rad_s=(20.0, 30.0), zeta=(0.4, 0.8), tau_s=(0.004, 0.008))
    keys = build_keyset(box, KEYS_CFG)
    cfg = DataConfig(processes=12, cycles_per_run=1, seed=3, rate_groups=3,
                     output_rate_hz=(200.0, 1000.0))
    data = _generate(keys, cfg)
    assert isinstance(data.processes, RateLoopBatch)
    got = np.unique(data.output_rate_hz)
    assert np.all(np.min(np.abs(got[:, None] - cfg.output_rates()[None]), axis=1) < 1e-9)
    assert got.size >= 2 and len(data.x) >= 8


def test_gusty_training_runs_vary_their_cycles_and_stay_deterministic(toy):
    """``gust_max`` adds a first-order random input disturbance (the altitude box's data):
    successive cycles of a run differ more than without it, the same seed gives the same
    data, and the other boxes' data (``gust_max`` 0) are those of the seed as before."""
    from dynest.identification.keyset import AltitudeBox
    from dynest.tools.train.data import _gusts
    from dynest.tools.train.run import TrainPlan

    assert TrainPlan().data_for(AltitudeBox()).gust_max > 0 == DataConfig().gust_max
    keys, calm = toy
    cfg = replace(DATA_CFG, gust_max=0.3, gust_periods=(1.0, 2.0))
    gusty = _generate(keys, cfg)
    np.testing.assert_array_equal(_generate(keys, cfg).x, gusty.x)

    def spread(d):  # per run, the RMS difference between its successive cycles' outputs
        return np.median([np.sqrt(np.mean(np.diff(d.x[d.process == p, 0], axis=0) ** 2))
                          for p in np.unique(d.process) if np.sum(d.process == p) > 1])

    assert spread(gusty) > 2 * spread(calm)
    g = _gusts(np.array([0.1, 0.2]), np.array([0.05, 0.5]), 0.001, 200000,
               np.random.default_rng(0))
    np.testing.assert_allclose(g.std(axis=1), [0.1, 0.2], rtol=0.15)
    lag = 50  # one time constant of the first row: correlation e^-1
    r = np.corrcoef(g[0, :-lag], g[0, lag:])[0, 1]
    assert r == pytest.approx(np.exp(-1.0), abs=0.05)
    with pytest.raises(ValueError, match="gust_max"):
        DataConfig(gust_max=1.5)
