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


# -- provenance and the durable writer --------------------------------------------------------

def _provenance():
    from dynest.identification.parameters import (
        FoiptdLoopProvenance,
        FoiptdObserved,
        LoopsProvenance,
        Provenance,
        SoiptdLoopProvenance,
    )

    att = SoiptdLoopProvenance(model="refined", cycles=6, j_confidence=1.03, agreement=0.83)
    lat = FoiptdLoopProvenance(model="class", cycles=5, j_confidence=1.05, agreement=1.0,
                               observed=FoiptdObserved(T_s=False))
    return Provenance.at(1_750_000_000.0, vehicle_system_id=1, autopilot_profile="ardupilot",
                         loops=LoopsProvenance(roll=att, pitch=att, altitude=att, x=lat, y=lat))


def test_provenance_round_trip_and_what_the_relay_did_not_see(tmp_path):
    import dataclasses

    import yaml

    from dynest.identification.parameters import write_parameters

    path = tmp_path / "parameters.yaml"
    assert write_parameters(_model(), path, _provenance()) == path
    back = load_parameters(path)
    assert back == dataclasses.replace(_model(), provenance=_provenance())
    prov = back.provenance
    assert prov.date == "2025-06-15T15:06:40+00:00"
    assert prov.loops.x.unobserved == ("T_s",) and prov.loops.roll.unobserved == ()
    raw = yaml.safe_load(path.read_text())
    assert raw["provenance"]["loops"]["x"]["observed"]["T_s"] is False
    assert raw["provenance"]["loops"]["roll"]["model"] == "refined"
    # a file written without provenance has no provenance key (older readers, older files)
    save_parameters(_model(), tmp_path / "plain.yaml")
    assert "provenance" not in (tmp_path / "plain.yaml").read_text()
    assert load_parameters(tmp_path / "plain.yaml").provenance is None
    # a hand-edited unquoted date (YAML makes it a datetime) still loads
    text = path.read_text().replace("'2025-06-15T15:06:40+00:00'", "2025-06-15T15:06:40+00:00")
    assert "'2025" not in text
    path.write_text(text)
    assert load_parameters(path).provenance.date == "2025-06-15T15:06:40+00:00"


@pytest.mark.parametrize(("edit", "fragment"), [
    (lambda p: p.update(date="yesterday"), "provenance: date must be ISO-8601"),
    (lambda p: p.update(date="2025-06-01T12:00:00"), "must carry a UTC offset"),
    (lambda p: p.update(vehicle_system_id=0), "vehicle_system_id must be in 1..255"),
    (lambda p: p.update(autopilot_profile="inav"), "provenance.autopilot_profile: 'inav'"),
    (lambda p: p["loops"]["roll"].update(model="guess"), "provenance.loops.roll.model"),
    (lambda p: p["loops"]["roll"].update(cycles=0), "provenance.loops.roll: cycles"),
    (lambda p: p["loops"]["pitch"].update(j_confidence=0.5),
     "provenance.loops.pitch: j_confidence must be finite and >= 1"),
    (lambda p: p["loops"]["altitude"].update(agreement=1.5),
     "provenance.loops.altitude: agreement must be in [0, 1]"),
    (lambda p: p["loops"]["x"]["observed"].update(T_drag_s=False),
     "provenance.loops.x.observed: unknown key(s) ['T_drag_s']"),
    (lambda p: p["loops"].update(yaw={"model": "class", "cycles": 3}),
     "provenance.loops: unknown key(s) ['yaw']"),
])
def test_bad_provenance_names_the_key(edit, fragment):
    import dataclasses

    data = dataclasses.replace(_model(), provenance=_provenance()).to_mapping()
    edit(data["provenance"])
    with pytest.raises(ConfigError) as err:
        VehicleModel.from_mapping(data)
    assert fragment in str(err.value)


def test_write_keeps_the_previous_file_and_syncs_before_renaming(tmp_path, monkeypatch):
    import dataclasses
    import os

    from dynest.identification.parameters import write_parameters

    path = tmp_path / "parameters.yaml"
    save_parameters(_model(), path)
    old = path.read_bytes()
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        return real_fsync(fd)

    def replace(src, dst):
        events.append(("replace", str(src), str(dst)))
        return real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    newer = dataclasses.replace(_model(), hover_command=0.5)
    write_parameters(newer, path, _provenance())
    assert load_parameters(path) == dataclasses.replace(newer, provenance=_provenance())
    assert (tmp_path / "parameters.yaml.prev").read_bytes() == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["parameters.yaml",
                                                          "parameters.yaml.prev"]
    final = next(i for i, e in enumerate(events) if e[0] == "replace" and e[2] == str(path))
    tmp_new = events[final][1]
    prev_done = next(i for i, e in enumerate(events)
                     if e[0] == "replace" and e[2].endswith(".prev"))
    synced_new = next(i for i, e in enumerate(events) if e == ("fsync", tmp_new))
    assert synced_new < prev_done < final  # the new file complete before any rename
    assert ("fsync", str(tmp_path)) in events[final + 1:]  # the directory entry made durable
    # a third write rotates again: .prev is always the file just replaced
    third = dataclasses.replace(_model(), hover_command=0.52)
    before = path.read_bytes()
    write_parameters(third, path)
    assert (tmp_path / "parameters.yaml.prev").read_bytes() == before
    # the same content again rotates nothing
    write_parameters(third, path)
    assert (tmp_path / "parameters.yaml.prev").read_bytes() == before


@pytest.mark.parametrize("fail_at", ["prev", "final"])
def test_a_crash_mid_write_leaves_a_whole_file(tmp_path, monkeypatch, fail_at):
    import dataclasses
    import os

    from dynest.identification.parameters import write_parameters

    path = tmp_path / "parameters.yaml"
    save_parameters(_model(), path)
    old = path.read_bytes()
    real_replace = os.replace

    def replace(src, dst):
        if (fail_at == "prev" and str(dst).endswith(".prev")) or (
                fail_at == "final" and str(dst) == str(path)):
            raise OSError(28, "No space left on device")
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(OSError, match="No space"):
        write_parameters(dataclasses.replace(_model(), hover_command=0.5), path)
    assert path.read_bytes() == old  # the old model, whole
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == (["parameters.yaml"] if fail_at == "prev"
                     else ["parameters.yaml", "parameters.yaml.prev"])  # no temporaries


def test_stale_temporaries_of_a_crashed_writer_are_removed(tmp_path):
    from dynest.identification.parameters import write_parameters

    path = tmp_path / "parameters.yaml"
    (tmp_path / ".parameters.yaml.999.deadbeef.tmp").write_text("half a fi")
    (tmp_path / "other.tmp").write_text("not ours")
    write_parameters(_model(), path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["other.tmp", "parameters.yaml"]


@pytest.mark.parametrize("corrupt", [
    "roll: {K: 1\n",                                      # truncated YAML
    "format: dynest-parameters/1\nroll: {K: 0}\n",        # does not validate
    "\x00\x01binary",
])
def test_a_corrupt_file_is_kept_and_the_results_go_beside_it(tmp_path, corrupt):
    from dynest.identification.parameters import ParametersFileRefused, write_parameters

    path = tmp_path / "parameters.yaml"
    path.write_text(corrupt)
    with pytest.raises(ParametersFileRefused) as err:
        write_parameters(_model(), path, _provenance())
    new = tmp_path / "parameters.yaml.new"
    assert path.read_text() == corrupt
    assert err.value.path == path and err.value.written == new
    assert str(path) in str(err.value) and str(new) in str(err.value)
    assert load_parameters(new).provenance == _provenance()
    assert not (tmp_path / "parameters.yaml.prev").exists()
    with pytest.raises(ParametersFileRefused):  # again: .new replaced, path still untouched
        write_parameters(_model(), path)
    assert path.read_text() == corrupt and load_parameters(new).provenance is None
