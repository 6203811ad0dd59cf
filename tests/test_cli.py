"""The `dynest` command: every subcommand runs, bad configuration is a clear exit 2."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from dynest.tools.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_shipped_config_is_valid(capsys):
    assert main(["config", "--config", str(ROOT / "config.yaml")]) == 0
    out = capsys.readouterr().out
    assert "preset: small_1kg" in out


@pytest.mark.parametrize(
    ("yaml_text", "fragment"),
    [
        ("sim:\n  mocap:\n    rate_hz: fast\n", "sim.mocap.rate_hz: expected a number"),
        ("sim:\n  vehicle:\n    presett: x\n", "sim.vehicle: unknown key(s) ['presett']"),
        ("sim:\n  vehicle:\n    preset: nope\n", "unknown preset 'nope'"),
        ("sim: [\n", "malformed YAML"),
    ],
)
def test_bad_config_exits_2_naming_the_key(tmp_path, capsys, yaml_text, fragment):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml_text)
    assert main(["config", "--config", str(path)]) == 2
    assert fragment in capsys.readouterr().err


def test_sim_runs_and_writes_truth(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["sim", "--config", str(ROOT / "config.yaml"), "--duration", "0.3",
               "--time-scale", "0", "--peer", "127.0.0.1:9", "--out", str(out)])
    assert rc == 0
    assert (out / "truth.npz").is_file() and (out / "truth.yaml").is_file()


def test_sim_lumped_json(capsys):
    assert main(["sim", "lumped", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report) == {"small_1kg", "heavy_4kg"}
    roll = report["small_1kg"]["lumped"]["roll"]
    assert roll["T_drag_s"] == pytest.approx(0.25) and roll["tau_s"] > 0.0


def test_bench_sim_json(capsys):
    assert main(["bench", "sim", "--duration", "0.5", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["realtime_factor_unpaced"] > 0.0
    assert result["disturbances"]["wind"]["enabled"] is True


def test_bench_vehicle_identification_json(capsys):
    rc = main(["bench", "vehicle-identification", "--preset", "small_1kg", "--loop",
               "altitude", "--seed", "0", "--json"])
    assert rc == 0
    result = json.loads(capsys.readouterr().out)  # exactly one JSON object
    assert result["disturbances_on"] is True
    assert result["disturbances"]["small_1kg"]["wind"]["enabled"] is True
    (row,) = result["rows"]
    assert (row["preset"], row["loop"]) == ("small_1kg", "altitude")
    assert row["phase"] in ("done", "aborted")
    assert (row["abort_reason"] is not None) == (row["phase"] == "aborted")
    assert row["true"]["K"] > 0 and row["relay_cycles"] > 0


def test_console_script_installed():
    exe = shutil.which("dynest", path=str(Path(sys.executable).parent))
    assert exe is not None
    proc = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stdout.startswith("dynest ")


def test_sim_family_writes_configs_that_sim_flies(tmp_path, capsys):
    """`dynest sim family --write DIR` writes member files; `dynest sim --config` flies one
    and names the member's airframe; `--family-member SEED:K` flies the same vehicle."""
    assert main(["sim", "family", "--seed", "2", "--n", "2", "--json",
                 "--write", str(tmp_path)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert [m["member"] for m in report["members"]] == ["2:0", "2:1"]
    path = tmp_path / "family2-1.yaml"
    assert report["members"][1]["config_file"] == str(path)
    for args in (["--config", str(path)], ["--family-member", "2:1"]):
        out = tmp_path / ("run" + args[0])
        rc = main(["sim", *args, "--duration", "0.3", "--time-scale", "0", "--peer",
                   "127.0.0.1:9", "--out", str(out)])
        assert rc == 0
        assert "preset: family2-1" in (out / "truth.yaml").read_text()


def test_family_member_flag_is_checked_while_parsing(capsys):
    assert main(["sim", "--family-member", "two:1"]) == 2
    assert "SEED:K" in capsys.readouterr().err
