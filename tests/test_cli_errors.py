"""Every flag of every subcommand, given a bad value, is one ``error:`` line naming it, exit 2.

The subcommands and their flags are discovered from :func:`build_parser`, so a new
subcommand or flag is walked too; a flag whose kind this file does not know fails
:func:`test_every_flag_has_bad_values` until bad values are listed for it. Nothing runs: the
functions that do the work are replaced by ones that fail the test if they are reached.
"""

from __future__ import annotations

import argparse
import sys
import types
from pathlib import Path

import pytest

from dynest.tools import cli
from dynest.tools.cli import build_parser, main

WORK = (
    ("dynest.tools.sim.link.run", "run_sim"),
    ("dynest.tools.sim.world", "sim_lumped_parameters"),
    ("dynest.tools.bench.sim", "bench_sim"),
    ("dynest.tools.bench.accuracy", "bench_accuracy"),
    ("dynest.tools.bench.filters", "bench_filters"),
    ("dynest.tools.bench.identification", "bench_identification"),
    ("dynest.tools.bench.identification_lateral", "bench_lateral"),
    ("dynest.tools.bench.identification_vehicle", "bench_vehicle_identification"),
    ("dynest.tools.bench.identify_flight", "bench_identify_flight"),
    ("dynest.tools.demo", "run_demo"),
    ("dynest.tools.train.run", "run_training"),
    ("dynest.tools.bench.service", "bench_service"),
    ("dynest.companion.service", "run_service"),
    ("dynest.companion.control", "send_request"),
    ("dynest.tools.replay.run", "replay_log"),
    ("dynest.tools.replay.run", "replay_many"),
    ("dynest.tools.bench.replay", "run_replay_bench"),
    ("dynest.tools.replay.identify", "identify_log"),
)

# bad values by validator; each must be refused while parsing
BAD_BY_TYPE = {
    cli.positive_float: ["0", "-1", "inf", "nan", "ten"],
    cli.time_scale: ["-5", "1001", "nan", "fast"],
    cli.fraction: ["-0.1", "1", "2", "x"],
    cli.stream_rate: ["0", "-5", "1001", "nan", "fast"],
    cli.nonneg_int: ["-1", "1.5", "x"],
    cli.positive_int: ["0", "-3", "2.5", "x"],
    cli.host_port: ["nonsense", "127.0.0.1:99999", "127.0.0.1:0", ":14550", "host:port"],
    cli.preset_name: ["nosuch"],
    cli.member_ref: ["3", "a:b", "-1:2", "1:2:3", ""],
    cli.scenario_arg: ["nosuch", "/nonexistent/scenario.yaml"],
    cli.endpoint_arg: ["nonsense", "udpin:host", "udpout:127.0.0.1:0", "tcp:127.0.0.1:99999"],
    cli.imu_rate: ["50", "5000", "nan", "fast"],
    cli.readable_file: ["/nonexistent/parameters.yaml", "/proc"],
    cli.writable_file: ["/proc/nonexistent/out.json", "/tmp"],
    cli.socket_path: ["", "s" * 108, "/tmp", "/proc/version", "a\0b"],
    cli.position_source: ["nosuch", "gps"],
    cli.scheduler_address: ["nonsense", "tcp://host", "host:0", "host:99999"],
    cli.loop_list: ["yaw", "", ",", "roll,yaw"],
}


def _commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """(argv prefix, parser) of every command that does something, nested ones included."""
    if parser.get_default("func") is not None:
        yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _commands(sub, (*path, name))


def _value_flags(parser: argparse.ArgumentParser):
    for action in parser._actions:
        if action.option_strings and action.nargs != 0 and not isinstance(
                action, argparse._SubParsersAction):
            yield action


def _bad_values(action: argparse.Action, tmp: Path) -> list[str]:
    if action.choices is not None:
        return ["nosuch"]
    if action.type in BAD_BY_TYPE:
        return BAD_BY_TYPE[action.type]
    if action.metavar == "DIR":
        blocker = tmp / "a_file"
        blocker.write_text("")
        return [str(blocker / "sub")]  # not a directory, even for root
    if action.metavar == "PATH":  # a configuration file
        binary = tmp / "binary.onnx"
        binary.write_bytes(bytes(range(256)) * 8)
        typo = tmp / "typo.yaml"
        typo.write_text("simm:\n  seed: 3\n")
        return [str(tmp / "missing.yaml"), str(binary), str(typo), str(tmp)]
    return []


CASES = [
    (path, action.option_strings[-1], action)
    for path, parser in _commands(build_parser())
    for action in _value_flags(parser)
]


@pytest.fixture
def no_work(monkeypatch, tmp_path):
    """Work functions that fail the test when reached; no ./config.yaml in the way."""
    import importlib

    def reached(*args, **kwargs):
        raise AssertionError("the command started working before validating its flags")

    for module, name in WORK:
        monkeypatch.setattr(importlib.import_module(module), name, reached)
    monkeypatch.chdir(tmp_path)


def test_the_walk_finds_every_subcommand():
    names = {" ".join(p) for p, _ in _commands(build_parser())}
    assert {"sim", "sim lumped", "bench sim", "bench accuracy", "bench filters",
            "bench identification", "bench vehicle-identification", "config",
            "train", "ctl identify", "ctl abort", "ctl status"} <= names


@pytest.mark.parametrize(("path", "flag", "action"), CASES,
                         ids=[f"{' '.join(p)} {f}" for p, f, _ in CASES])
def test_every_flag_has_bad_values(path, flag, action, tmp_path):
    assert _bad_values(action, tmp_path), (
        f"`dynest {' '.join(path)} {flag}`: list the bad values of its kind in this file")


@pytest.mark.parametrize(("path", "flag", "action"), CASES,
                         ids=[f"{' '.join(p)} {f}" for p, f, _ in CASES])
def test_bad_values_are_one_error_line_exit_2(path, flag, action, tmp_path, no_work, capsys):
    for bad in _bad_values(action, tmp_path):
        rc = main([*path, flag, bad])
        out, err = capsys.readouterr()
        lines = err.strip().splitlines()
        shown = f"dynest {' '.join(path)} {flag} {bad}: {err!r}"
        assert rc == 2, shown
        assert "Traceback" not in err and out == "", shown
        assert len(lines) == 1 and "error:" in lines[0], shown
        assert flag in lines[0] or bad in lines[0], shown  # the flag, or the file it named


@pytest.mark.parametrize("argv", [
    ["sim", "--preset", "nosuch"],
    ["sim", "--peer", "nonsense"],
    ["sim", "--peer", "127.0.0.1:99999"],
    ["sim", "--seed", "-1"],
    ["sim", "--time-scale", "-5"],
    ["sim", "--duration", "-1"],
    ["sim", "lumped", "--preset", "nosuch"],
    ["bench", "sim", "--duration", "0"],
    ["bench", "filters", "--ticks", "0"],
])
def test_the_reported_cases_name_the_flag_and_the_accepted_values(argv, no_work, capsys):
    assert main(argv) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    prog = "dynest " + " ".join(a for a in argv if not a.startswith("-") and a != argv[-1])
    assert line.startswith(f"{prog}: error: argument {argv[-2]}: ")
    assert any(w in line for w in ("expected", "choose from")), line


def test_unwritable_out_and_binary_config(tmp_path, no_work, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["sim", "--out", str(blocker / "run"), "--duration", "1"]) == 2
    err = capsys.readouterr().err
    assert err == (f"dynest: error: argument --out: cannot write to directory "
                   f"'{blocker / 'run'}': Not a directory\n")
    # the configuration's truth.out_dir is checked the same way when --out is not given
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"sim:\n  truth: {{out_dir: '{blocker / 'truth'}'}}\n")
    assert main(["sim", "--config", str(cfg), "--duration", "1"]) == 2
    assert "sim.truth.out_dir" in capsys.readouterr().err
    binary = tmp_path / "b.yaml"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    assert main(["config", "--config", str(binary)]) == 2
    assert capsys.readouterr().err == (
        f"dynest: error: {binary}: not a UTF-8 text file (byte 0x89 at offset 0); "
        "a configuration is UTF-8 YAML\n")


def test_missing_subcommand_and_unknown_flag_are_one_line(no_work, capsys):
    assert main(["bench"]) == 2
    assert capsys.readouterr().err.strip().count("\n") == 0
    assert main(["sim", "--bogus"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "unrecognized arguments: --bogus" in line


@pytest.mark.parametrize(("validator", "text", "value"), [
    (cli.positive_float, "0.5", 0.5),
    (cli.time_scale, "0", 0.0),
    (cli.time_scale, "1000", 1000.0),
    (cli.fraction, "0", 0.0),
    (cli.nonneg_int, "0", 0),
    (cli.positive_int, "1", 1),
    (cli.host_port, "127.0.0.1:14550", "127.0.0.1:14550"),
    (cli.host_port, "[::1]:14550", "[::1]:14550"),
    (cli.host_port, "", ""),
    (cli.preset_name, "heavy_4kg", "heavy_4kg"),
])
def test_validators_accept_good_values(validator, text, value):
    assert validator(text) == value


@pytest.fixture
def fake_training(monkeypatch, tmp_path):
    """``dynest train`` up to the training call: torch / onnx stand-ins, the call recorded."""
    import dynest.tools.train.run as run

    calls = []
    for name in ("torch", "onnx"):
        monkeypatch.setitem(sys.modules, name, types.ModuleType(name))
    monkeypatch.setattr(run, "run_training", lambda out, **kw: calls.append((out, kw)))
    monkeypatch.chdir(tmp_path)
    return calls


def test_train_writes_to_the_working_directory_by_default(fake_training, tmp_path):
    from dynest.tools.train.run import DEFAULT_OUT, PACKAGE_MODELS

    assert main(["train", "--quick"]) == 0
    ((out, kw),) = fake_training
    assert out == DEFAULT_OUT == Path("dynest-models") and (tmp_path / out).is_dir()
    assert kw["quick"] is True
    assert main(["train", "--out", "mine", "--cache", "keys"]) == 0
    assert fake_training[-1][0] == Path("mine") and fake_training[-1][1]["cache_dir"] == Path(
        "keys")
    assert main(["train", "--into-package"]) == 0  # only when asked
    assert fake_training[-1][0] == PACKAGE_MODELS
    assert PACKAGE_MODELS.name == "models" and PACKAGE_MODELS.parent.name == "identification"


def test_train_api_default_is_not_the_package(monkeypatch):
    import dynest.tools.train.run as run

    seen = []
    monkeypatch.setattr(run, "train_box", lambda box, plan, out, cache, say: seen.append(out))
    run.run_training(kind="soiptd")
    assert seen == [run.DEFAULT_OUT] and not run.DEFAULT_OUT.is_absolute()
    run.run_training(run.PACKAGE_MODELS, kind="soiptd")  # explicitly
    assert seen[-1] == run.PACKAGE_MODELS


def test_a_file_refused_mid_run_is_one_line(monkeypatch, tmp_path, capsys):
    import dynest.tools.sim.link.run as run

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied", str(tmp_path / "truth.npz"))

    monkeypatch.setattr(run, "run_sim", refuse)
    monkeypatch.chdir(tmp_path)
    assert main(["sim", "--duration", "1", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err == f"dynest: error: {tmp_path / 'truth.npz'}: Permission denied\n"
