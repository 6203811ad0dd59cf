"""The identified-parameters file: round trip, validation, the simulator's truth as a source."""

from __future__ import annotations

import pytest

from dynest.companion.errors import ConfigError
from dynest.identification.parameters import (
    AirframeMode,
    FoiptdModel,
    SoiptdModel,
    VehicleModel,
    load_parameters,
    save_parameters,
)
from dynest.tools.sim.config import SimConfig
from dynest.tools.sim.world import sim_lumped_parameters


def _model() -> VehicleModel:
    att = SoiptdModel(K=146.0, T_prop_s=0.03, T_drag_s=0.25, tau_s=0.0035)
    return VehicleModel(
        roll=att, pitch=att,
        altitude=SoiptdModel(K=22.8, T_prop_s=0.028, T_drag_s=0.58, tau_s=0.0065),
        x=FoiptdModel(K=-11.4, T_s=1.16, tau_s=0.004),
        y=FoiptdModel(K=11.4, T_s=1.16, tau_s=0.004),
        hover_command=0.47, source="identified",
    )


def test_round_trip(tmp_path):
    path = tmp_path / "params.yaml"
    save_parameters(_model(), path)
    assert load_parameters(path) == _model()
    assert path.read_text().startswith("format: dynest-parameters/1")


def test_round_trip_with_airframe_mode_and_its_validation(tmp_path):
    import dataclasses

    path = tmp_path / "params.yaml"
    m = dataclasses.replace(_model(), airframe_mode=AirframeMode(7.1, 0.06, (0.2, 0.2, 0.3),
                                                                 (0.05, 0.04)))
    save_parameters(m, path)
    assert load_parameters(path) == m
    text = path.read_text().replace("damping: 0.06", "damping: 1.5")
    path.write_text(text)
    with pytest.raises(ConfigError, match="damping"):
        load_parameters(path)


def test_from_simulator_truth():
    lumped, _ = sim_lumped_parameters(SimConfig())
    model = VehicleModel.from_simulator_truth(lumped.to_mapping())
    assert model.source == "simulator_truth"
    assert model.roll.T_drag_s == pytest.approx(0.25)
    assert model.altitude.accel_per_command == pytest.approx(
        lumped.altitude.K / lumped.altitude.T_drag_s)


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("roll: [1, 2]\n", "roll: expected a mapping"),
        ("format: other/9\n", "missing required key(s) ['altitude', 'pitch', 'roll'"),
        ("{", "malformed YAML"),
    ],
)
def test_corrupt_files_are_clear_errors(tmp_path, text, fragment):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_parameters(path)
    assert str(path) in str(err.value) and fragment in str(err.value)


def test_bad_values_name_the_key(tmp_path):
    data = _model().to_mapping()
    data["altitude"]["T_prop_s"] = -0.1
    with pytest.raises(ConfigError, match=r"altitude: T_prop_s must be finite and > 0"):
        VehicleModel.from_mapping(data)
    data = _model().to_mapping()
    data["x"]["tau_s"] = float("nan")
    with pytest.raises(ConfigError, match=r"x.tau_s: expected a finite number"):
        VehicleModel.from_mapping(data)
    data = _model().to_mapping()
    data["typo"] = 1
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['typo'\]"):
        VehicleModel.from_mapping(data)
