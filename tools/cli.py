"""The ``dynest`` console command.

Subcommands (only ones that work exist):

``dynest sim``           run the simulated quadrotor as a MAVLink2 endpoint on UDP
``dynest sim lumped``    print the true lumped parameters of the vehicle presets
``dynest sim family``    the seeded vehicle family: members, their draws, config files
``dynest bench sim``     simulated seconds per wall second with all streams on
``dynest bench accuracy`` dynest vs raw / low-pass / kinematic-EKF baselines on the simulator
``dynest bench filters`` microseconds per filter tick, against filterpy's EKF on the same model
``dynest bench identification`` DNN-MRFT identification of random box processes: J, errors, cycles
``dynest bench vehicle-identification`` closed-loop MRFT on the simulated vehicles, loop by loop
``dynest run``           the companion service: estimate and publish odometry to the autopilot
``dynest config``        validate a configuration file and print it with defaults filled in
``dynest train``         key-process sets, simulated cycles, classifier networks -> ONNX
``dynest ctl``           the running service: ``identify``, ``abort``, ``status`` (its Unix socket)
``dynest replay``        a flight log (tlog, DataFlash .bin, PX4 .ulg) or a folder of them through
                         the service's decoding edge and filters: estimates, summary, plots
``dynest bench replay``  replay speed against real time and against pymavlink's decoding
``dynest identify``      the relay segments of a flight log identified offline (the product's
                         classifier and refinement) -> a parameters file and a per-loop table

Every subcommand that reads the configuration takes ``--config PATH`` (default:
``./config.yaml`` if present, else the built-in defaults). Input errors never print a
traceback: a bad flag value is refused while parsing (argparse ``type=`` validators below,
one line ``dynest COMMAND: error: argument --flag: ...``, exit 2), output directories are
checked before any work starts, and errors in the configuration or in files are one line
``dynest: error: ...`` naming the key or the path, exit 2.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import stat
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

# One thread per numeric library unless the user says otherwise, set before numpy / scipy /
# onnxruntime load their pools: the daemon's work is small matrices (filters, the
# identification's fits), where a BLAS pool only spins; on a loaded 2-core machine OpenBLAS'
# threads made one refinement fit 12x slower (22 s vs 1.9 s) and would starve the event loop
for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
              "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS"):
    os.environ.setdefault(_name, "1")

from dynest.companion.errors import DynestError  # noqa: E402

DEFAULT_CONFIG = Path("config.yaml")
DEFAULT_TRAIN_OUT = Path("dynest-models")  # = dynest.tools.train.run.DEFAULT_OUT
MAX_TIME_SCALE = 1000.0  # SimConfig's bound

# -- flag validators (argparse ``type=``): one line naming the accepted values ----------------


def _number(text: str, kind: type, accepted: str, ok: Callable[[Any], bool]):
    try:
        value = kind(text)
    except ValueError:
        value = None
    if value is None or (kind is float and not math.isfinite(value)) or not ok(value):
        raise argparse.ArgumentTypeError(f"expected {accepted}, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0."""
    return _number(text, float, "a number > 0", lambda v: v > 0.0)


def stream_rate(text: str) -> float:
    """A stream rate in Hz: a number in (0, 1000] (the relay's grid is 1 kHz)."""
    return _number(text, float, "a rate in Hz in (0, 1000]", lambda v: 0.0 < v <= 1000.0)


def fraction(text: str) -> float:
    """A number in [0, 1)."""
    return _number(text, float, "a number in [0, 1)", lambda v: 0.0 <= v < 1.0)


def time_scale(text: str) -> float:
    """0 (as fast as possible) or a speed-up factor up to ``MAX_TIME_SCALE``."""
    return _number(text, float, f"a number in [0, {MAX_TIME_SCALE:g}] (0 = as fast as "
                   "possible, 1 = real time)", lambda v: 0.0 <= v <= MAX_TIME_SCALE)


def nonneg_int(text: str) -> int:
    """An integer >= 0 (seeds)."""
    return _number(text, int, "an integer >= 0", lambda v: v >= 0)


def positive_int(text: str) -> int:
    """An integer >= 1 (counts)."""
    return _number(text, int, "an integer >= 1", lambda v: v >= 1)


def host_port(text: str) -> str:
    """``host:port`` with port 1..65535, or ``""`` (no peer: reply to the last sender)."""
    if text == "":
        return text
    from dynest.tools.sim.link.config import parse_host_port

    try:
        _, port = parse_host_port(text, "peer")
    except ValueError:
        port = 0
    if port < 1:
        raise argparse.ArgumentTypeError(
            f"expected host:port with port 1..65535 (e.g. 127.0.0.1:14550), or '' for none; "
            f"got {text!r}")
    return text


def member_ref(text: str) -> tuple[int, int]:
    """``SEED:K``: member K of the seeded vehicle family SEED."""
    from dynest.tools.sim.family import parse_member_ref

    try:
        return parse_member_ref(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def preset_name(text: str) -> str:
    """One of the simulator's vehicle presets."""
    from dynest.tools.sim.vehicle.presets import PRESETS

    if text not in PRESETS:
        raise argparse.ArgumentTypeError(
            f"unknown preset {text!r}; choose from {', '.join(sorted(PRESETS))}")
    return text


def scenario_arg(text: str):
    """A scenario script (YAML path) or a shipped example's name, loaded and validated."""
    from dynest.tools.sim.scenario import load_scenario

    try:
        return load_scenario(text)
    except (DynestError, OSError, ValueError) as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def endpoint_arg(text: str) -> str:
    """A MAVLink endpoint string (udpin:, udpout:, tcp:, serial device, tlog:)."""
    from dynest.companion.link import parse_endpoint

    try:
        parse_endpoint(text)
    except DynestError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def imu_rate(text: str) -> float:
    """An IMU stream rate the service can run at (100..2000 Hz)."""
    return _number(text, float, "a rate in [100, 2000] Hz", lambda v: 100.0 <= v <= 2000.0)


def socket_path(text: str) -> str:
    """A Unix socket path: non-empty, at most 107 bytes, not a file that is not a socket."""
    from dynest.companion.control import SUN_PATH_MAX

    if not text or "\0" in text or len(os.fsencode(text)) > SUN_PATH_MAX:
        raise argparse.ArgumentTypeError(
            f"expected a socket path of 1..{SUN_PATH_MAX} bytes, got {text!r}")
    try:
        mode = os.stat(text).st_mode
    except OSError:
        return text  # absent (the client says nobody listens) or not ours to look at
    if not stat.S_ISSOCK(mode):
        raise argparse.ArgumentTypeError(f"{text!r} exists and is not a socket")
    return text


def position_source(text: str) -> str:
    """``auto`` or a position source replay knows (tlog, DataFlash, ULog)."""
    from dynest.tools.replay.dataflash import DATAFLASH_POSITIONS
    from dynest.tools.replay.tlog import POSITION_PREFERENCE
    from dynest.tools.replay.ulog import ULOG_POSITIONS

    known = ("auto", *dict(POSITION_PREFERENCE), *DATAFLASH_POSITIONS, *ULOG_POSITIONS)
    if text not in known:
        raise argparse.ArgumentTypeError(f"unknown position source {text!r}; choose from "
                                         f"{', '.join(known)}")
    return text


def scheduler_address(text: str) -> str:
    """A Dask scheduler address: ``[tcp://]host:port``."""
    rest = text.split("://", 1)[1] if "://" in text else text
    host, _, port = rest.rpartition(":")
    if not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(
            f"expected a scheduler address [tcp://]host:port, got {text!r}")
    return text


def readable_file(text: str) -> str:
    """An existing, readable regular file."""
    p = Path(text)
    if not p.is_file():
        raise argparse.ArgumentTypeError(f"{text!r} is not a file")
    try:
        with open(p, "rb"):
            pass
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"cannot read {text!r}: {exc.strerror}") from None
    return text


def writable_file(text: str) -> str:
    """A file path whose directory exists or can be made, and is writable."""
    p = Path(text)
    if not text or p.is_dir():
        raise argparse.ArgumentTypeError(f"expected a file path, got {text!r}")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=p.parent):
            pass
    except OSError as exc:
        raise argparse.ArgumentTypeError(
            f"cannot write to {text!r}: {exc.strerror or exc}") from None
    return text


def writable_dir(path: str | Path, flag: str) -> Path:
    """Create ``path`` (and parents) and check a file can be written there, before any work:
    a DynestError naming the flag and the path otherwise."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=p):
            pass
    except OSError as exc:
        raise DynestError(
            f"argument {flag}: cannot write to directory {str(p)!r}: {exc.strerror or exc}"
        ) from exc
    return p


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage block): ``dynest sim: error: argument ...``."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _config_path(arg: str | None) -> Path | None:
    if arg is not None:
        return Path(arg)
    return DEFAULT_CONFIG if DEFAULT_CONFIG.exists() else None


def _load_sim_config(args: argparse.Namespace):
    from dynest.tools.sim.config import SimConfig, load_sim_config

    path = _config_path(args.config)
    cfg = load_sim_config(path) if path is not None else SimConfig()
    overrides: dict[str, Any] = {}
    if getattr(args, "seed", None) is not None:
        overrides["seed"] = args.seed
    if getattr(args, "time_scale", None) is not None:
        overrides["time_scale"] = args.time_scale
    if overrides:
        import dataclasses

        cfg = dataclasses.replace(cfg, **overrides)
    if getattr(args, "family_member", None) is not None:
        from dynest.tools.sim.family import family_member

        seed, k = args.family_member
        cfg = family_member(seed, k, base=cfg).config
    if getattr(args, "preset", None) is not None or getattr(args, "trajectory", None) is not None:
        cfg = _with_choices(cfg, args)
    if getattr(args, "peer", None) is not None:
        import dataclasses

        cfg = dataclasses.replace(cfg, mavlink=dataclasses.replace(cfg.mavlink, peer=args.peer))
    if getattr(args, "personality", None) is not None:
        import dataclasses

        cfg = dataclasses.replace(
            cfg, mavlink=dataclasses.replace(cfg.mavlink, personality=args.personality)
        )
    return cfg


def _with_choices(cfg, args):
    import dataclasses

    if args.preset is not None:
        cfg = dataclasses.replace(cfg, vehicle=dataclasses.replace(cfg.vehicle, preset=args.preset))
    if args.trajectory is not None:
        cfg = dataclasses.replace(
            cfg, trajectory=dataclasses.replace(cfg.trajectory, name=args.trajectory)
        )
    return cfg


def _cmd_sim(args: argparse.Namespace) -> int:
    from dynest.tools.sim.link.run import run_sim

    cfg = _load_sim_config(args)
    if args.out:
        out_dir: Path | None = writable_dir(args.out, "--out")
    else:
        out_dir = None
        if cfg.truth.enabled:
            writable_dir(cfg.truth.out_dir, "--out (default sim.truth.out_dir)")
    scenario = getattr(args, "scenario", None)  # loaded and validated while parsing
    return run_sim(cfg, duration_s=args.duration, out_dir=out_dir, scenario=scenario)


def _cmd_sim_lumped(args: argparse.Namespace) -> int:
    import dataclasses

    import yaml

    from dynest.tools.sim.vehicle.check import step_response_check
    from dynest.tools.sim.vehicle.presets import PRESETS, get_preset
    from dynest.tools.sim.world import sim_lumped_parameters

    base = _load_sim_config(argparse.Namespace(config=args.config))
    if args.write:
        return _write_sim_parameters(args, base)
    names = [args.preset] if args.preset else sorted(PRESETS)
    report: dict[str, Any] = {}
    for name in names:
        cfg = dataclasses.replace(base, vehicle=dataclasses.replace(base.vehicle, preset=name))
        lumped, note = sim_lumped_parameters(cfg)
        entry: dict[str, Any] = {"lumped": lumped.to_mapping(), "tau_note": note}
        if args.check:
            params = get_preset(name)
            entry["step_response_check"] = {
                "what": "normalised RMS error (%) of the nonlinear model's step response vs the "
                        "lumped SOIPTD/FOIPTD model; wind, motor scatter and battery sag off",
                "nrmse_percent": _percent(step_response_check(params)),
                "nrmse_percent_blade_flapping_on": _percent(
                    step_response_check(params, blade_flapping=True)),
            }
        report[name] = entry
    if args.json:
        print(json.dumps(report, sort_keys=True))
    else:
        print(yaml.safe_dump(report, sort_keys=False, width=100), end="")
    return 0


def _cmd_sim_family(args: argparse.Namespace) -> int:
    """``dynest sim family``: draw (and check) the members, print them, optionally write
    each as a configuration file (``sim:`` section) that ``dynest sim --config`` flies."""
    import yaml

    from dynest.companion.config import to_mapping
    from dynest.tools.sim.family import family_member

    base = _load_sim_config(argparse.Namespace(config=args.config))
    out_dir = writable_dir(args.write, "--write") if args.write else None
    rows = []
    for k in range(args.n):
        m = family_member(args.seed, k, base=base)
        row = {**m.summary(), "stability": m.stability.reason if m.stability else None,
               "rejected": list(m.rejected),
               "lumped": m.lumped.to_mapping()}
        if out_dir is not None:
            path = Path(out_dir) / f"family{args.seed}-{k}.yaml"
            path.write_text(
                f"# dynest sim family: member {args.seed}:{k} (dynest sim --config {path.name})\n"
                + yaml.safe_dump({"sim": to_mapping(m.config)}, sort_keys=False),
                encoding="utf-8")
            row["config_file"] = str(path)
        rows.append(row)
    if args.json:
        print(json.dumps({"seed": args.seed, "n": args.n, "members": rows}, sort_keys=True))
    else:
        for r in rows:
            lump = r["lumped"]
            print(f"{r['member']:>6}  {r['mass_kg']:5.2f} kg  hover {r['hover_command']:.2f}  "
                  f"T_prop {r['motor_time_constant_s'] * 1e3:4.1f} ms  "
                  f"delay {r['actuator_delay_s'] * 1e3:3.1f} ms  IMU {r['imu_rate_hz']:g} Hz  "
                  f"modes {r['body_modes_hz']} Hz  wind {r['wind_mean_m_s']:.1f} "
                  f"+- {r['wind_gust_std_m_s']:.2f} m/s  roll K {lump['roll']['K']:.3g}  "
                  f"draws {r['attempt']}" + (f"  -> {r['config_file']}" if "config_file" in r
                                              else ""))
    return 0


def _write_sim_parameters(args: argparse.Namespace, base) -> int:
    """``dynest sim lumped --write PATH``: the simulated vehicle's true lumped parameters
    as a ``dynest-parameters/1`` file (what identification will write in flight)."""
    import dataclasses

    from dynest.identification.parameters import VehicleModel, save_parameters
    from dynest.tools.sim.world import sim_lumped_parameters

    cfg = base
    if args.preset:
        cfg = dataclasses.replace(base, vehicle=dataclasses.replace(base.vehicle,
                                                                     preset=args.preset))
    out = Path(args.write)
    if out.exists() and not args.force:
        raise DynestError(f"--write: {out} exists (pass --force to replace it; the old file "
                          "is kept as .bak)")
    lumped, _ = sim_lumped_parameters(cfg)
    model = VehicleModel.from_simulator_truth(lumped.to_mapping())
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        if out.exists():
            out.replace(out.with_name(out.name + ".bak"))
        save_parameters(model, out)
    except OSError as exc:
        raise DynestError(f"--write: cannot write {out}: {exc.strerror or exc}") from exc
    print(f"dynest sim lumped: {cfg.vehicle.preset} true lumped parameters written to {out}",
          file=sys.stderr)
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from dynest.companion.service import run_service
    from dynest.companion.settings import load_service_config

    load_service_config(_config_path(args.config))  # a bad file: one line, before any work
    return run_service(_config_path(args.config), parameters=args.params,
                       endpoint=args.endpoint, log_level=args.log_level,
                       stats_out=args.stats_out)


def _cmd_ctl(args: argparse.Namespace) -> int:
    """``dynest ctl ACTION``: exit 0 when the service accepted, 1 when it refused, 2 when
    no service listens (or the configuration is bad)."""
    from dynest.companion import control

    if args.socket is not None:
        paths = [args.socket]
    else:
        from dynest.companion.settings import load_service_config

        settings, _ = load_service_config(_config_path(args.config))
        paths = control.client_socket_paths(settings.control.socket, os.environ)
    errors: list[control.ControlUnavailable] = []
    for path in paths:
        try:
            reply = control.send_request(path, args.action)
            break
        except control.ControlUnavailable as exc:
            errors.append(exc)
    else:
        denied = [e for e in errors if isinstance(e.__cause__, PermissionError)]
        if denied:
            raise DynestError(f"ctl {args.action}: {denied[0]}")
        where = paths[0] if len(paths) == 1 else ", ".join(paths[:-1]) + " or " + paths[-1]
        raise DynestError(f"ctl {args.action}: no dynest service listens on {where} (is it "
                          "running? `systemctl status dynest`; --socket PATH names another)")
    if args.json:
        print(json.dumps(reply, sort_keys=True))
    else:
        print(_format_ctl_reply(args.action, reply), end="")
    return 0 if reply["ok"] else 1


def _format_ctl_reply(action: str, reply: dict[str, Any]) -> str:
    import yaml

    if action == "status" and reply["ok"]:
        head = "status:"
    else:
        word = "accepted" if reply["ok"] else "refused"
        reason = str(reply.get("reason", ""))
        if reason.startswith(word + ": "):  # the service's reasons may already say it
            reason = reason[len(word) + 2:]
        head = f"{action}: {word}: {reason}"
    lines = [head]
    status = reply.get("status")
    if isinstance(status, dict) and status:
        body = yaml.safe_dump(status, sort_keys=True, default_flow_style=False, width=100)
        lines += ["  " + ln for ln in body.splitlines()]
    return "\n".join(lines) + "\n"


def _percent(errors: dict[str, float]) -> dict[str, float]:
    return {k: round(100.0 * v, 4) for k, v in errors.items()}


def _cmd_bench_sim(args: argparse.Namespace) -> int:
    from dynest.tools.bench.sim import bench_sim, format_report

    cfg = _load_sim_config(args)
    result = bench_sim(cfg, duration_s=args.duration)
    if args.json:
        print(json.dumps(result, sort_keys=True, allow_nan=False))
    else:
        print(format_report(result))
    return 0


def _cmd_bench_accuracy(args: argparse.Namespace) -> int:
    from dynest.tools.bench.accuracy import bench_accuracy, format_report

    cfg = _load_sim_config(argparse.Namespace(config=args.config))
    if args.family is not None:
        from dynest.tools.bench.family import bench_family, format_family_report

        result = bench_family(args.family, seed=args.seed if args.seed is not None else cfg.seed,
                              oracle=not args.no_oracle, base_config=cfg,
                              identify=not args.true_params)
        if args.json:
            print(json.dumps(result, sort_keys=True, default=float))
        else:
            print(format_family_report(result))
        return 0
    result = bench_accuracy(
        seed=args.seed if args.seed is not None else cfg.seed,
        scenarios=("figure_eight",) if args.quick else ("figure_eight", "ramp_z"),
        include_dynest=not args.baselines_only,
        sensitivity=not (args.quick or args.baselines_only or args.no_sensitivity),
        base_config=cfg,
    )
    if args.json:
        print(json.dumps(result, sort_keys=True, default=float))
    else:
        print(format_report(result))
    return 0


def _cmd_bench_service(args: argparse.Namespace) -> int:
    from dynest.tools.bench.service import bench_service, format_report

    rates = tuple(args.imu_rate) if args.imu_rate else (1000.0, 400.0)
    result = bench_service(duration_s=args.duration, imu_rates=rates, seed=args.seed)
    if args.json:
        print(json.dumps(result, sort_keys=True))
    else:
        print(format_report(result))
    return 0


def _cmd_bench_filters(args: argparse.Namespace) -> int:
    from dynest.tools.bench.filters import bench_filters, format_report

    result = bench_filters(ticks=args.ticks)
    if args.json:
        print(json.dumps(result, sort_keys=True))
    else:
        print(format_report(result))
    return 0


def _cmd_bench_identification(args: argparse.Namespace) -> int:
    """SOIPTD box, then the lateral (cascade) box, then the simulated vehicles: one object."""
    from dynest.tools.bench.identification import bench_identification, format_report

    result = bench_identification(n=args.n, seed=args.seed, noise=args.noise,
                                  workers=args.workers, output_rate_hz=args.output_rate)
    parts = [format_report(result)]
    if not args.no_lateral:
        from dynest.tools.bench.identification_lateral import bench_lateral, format_lateral

        n_lat = args.lateral_n if args.lateral_n is not None else args.n
        result["lateral"] = lat = bench_lateral(n=n_lat, seed=args.seed, noise=args.noise)
        parts.append(format_lateral(lat))
    if not args.no_vehicles:
        from dynest.tools.bench.identification_vehicle import (
            bench_vehicle_identification,
            identify_lateral_record,
        )
        from dynest.tools.bench.identification_vehicle import format_report as format_vehicles

        result["vehicles"] = veh = bench_vehicle_identification(
            seed=args.seed, lateral_identify=identify_lateral_record)
        parts.append(format_vehicles(veh))
    if args.json:
        print(json.dumps(result, sort_keys=True))
    else:
        print("\n\n".join(parts))
    return 0


def _cmd_bench_vehicle_identification(args: argparse.Namespace) -> int:
    from dynest.tools.bench.identification_vehicle import (
        LOOPS,
        PRESETS,
        bench_vehicle_identification,
        format_report,
        identify_lateral_record,
    )

    result = bench_vehicle_identification(
        presets=tuple(args.preset or PRESETS), seed=args.seed, calm=args.calm,
        loops=tuple(args.loop or LOOPS),
        lateral_identify=None if args.soiptd_lateral else identify_lateral_record)
    if args.json:
        print(json.dumps(result, sort_keys=True))
    else:
        print(format_report(result))
    return 0


def _cmd_bench_identify_flight(args: argparse.Namespace) -> int:
    from dynest.tools.bench.identify_flight import (
        PERSONALITIES,
        bench_identify_flight,
        format_report,
    )

    result = bench_identify_flight(presets=tuple(args.preset or ("small_1kg", "heavy_4kg")),
                                   personalities=tuple(args.personality or PERSONALITIES),
                                   seed=args.seed, calm=args.calm)
    if args.json:
        print(json.dumps(result, sort_keys=True))
    else:
        print(format_report(result))
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from dynest.tools.demo import format_summary, run_demo

    out = writable_dir(args.out, "--out")
    summary = run_demo(preset=args.preset, personality=args.personality, seed=args.seed,
                       calm=args.calm, out_dir=out, plot=not args.no_plot)
    if args.json:
        print(json.dumps(summary, sort_keys=True, default=str))
    else:
        print(format_summary(summary))
    return 0


def _cmd_config(args: argparse.Namespace) -> int:
    import yaml

    from dynest.companion.config import to_mapping

    from dynest.companion.settings import load_service_config

    cfg = _load_sim_config(args)
    path = _config_path(args.config)
    service, filters = load_service_config(path)
    print(f"# {path if path else 'built-in defaults'}: valid", file=sys.stderr)
    full = {"service": to_mapping(service), "filters": to_mapping(filters), "sim": to_mapping(cfg)}
    print(yaml.safe_dump(full, sort_keys=False), end="")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    if args.into_package:
        from dynest.tools.train.run import PACKAGE_MODELS

        out = writable_dir(PACKAGE_MODELS, "--into-package")
    else:
        out = writable_dir(args.out if args.out is not None else DEFAULT_TRAIN_OUT, "--out")
    cache = writable_dir(args.cache, "--cache") if args.cache is not None else None
    try:
        import onnx  # noqa: F401
        import torch  # noqa: F401
    except ImportError as exc:
        raise DynestError(
            f"training needs the optional 'train' extra ({exc.name} is missing): "
            "pip install -e '.[train]'"
        ) from exc
    from dynest.tools.train.run import run_training

    run_training(out, quick=args.quick, cache_dir=cache, kind=args.kind)
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    """``dynest replay LOG|DIR``: exit 0 when every log gave estimates, 1 when one did not."""
    from dynest.tools.replay.executors import make_executor
    from dynest.tools.replay.output import format_summary
    from dynest.tools.replay.run import (
        ReplayJob,
        find_logs,
        format_table,
        load_inputs,
        replay_log,
        replay_many,
    )

    from dynest.companion.settings import load_service_config

    cfg_path = _config_path(args.config)
    config = None if cfg_path is None else str(cfg_path)
    load_service_config(cfg_path)  # a bad file: one line, before any work
    if not args.out:
        raise DynestError("argument --out: an output folder is required")
    out = writable_dir(args.out, "--out")
    if not args.log:
        raise DynestError("argument LOG: give a log file or a folder of logs")
    src = Path(args.log)
    if not src.exists():
        raise DynestError(f"argument LOG: {src} does not exist")
    inputs = load_inputs(args.params, config)  # the vehicle model: one line, before work
    job = dict(params=args.params, config=config, position=args.position,
               table_format=args.format, plot=not args.no_plot, truth=args.truth,
               reference=args.reference)
    if src.is_dir():
        logs = find_logs(src)
        if not logs:
            raise DynestError(f"{src}: no .tlog, .bin or .ulg files in it")
        names = [p.relative_to(src).with_suffix("") for p in logs]
        jobs = [ReplayJob(str(p), str(out / n), **job) for p, n in zip(logs, names, strict=True)]
        ex = make_executor(args.executor, args.jobs, args.scheduler)
        try:
            rows = replay_many(jobs, ex)
        finally:
            ex.close()
        table = format_table(rows)
        (out / "summary.txt").write_text(table, encoding="utf-8")
        (out / "summary.json").write_text(json.dumps(rows, indent=2, default=str) + "\n",
                                          encoding="utf-8")
        print(json.dumps(rows, default=str) if args.json else table, end="" if not args.json
              else "\n")
        return 0 if all(r.get("ok") for r in rows) else 1
    res = replay_log(ReplayJob(str(src), str(out), progress=not args.json, **job), inputs)
    print(json.dumps(res.summary(), default=str) if args.json else format_summary(res),
          end="" if not args.json else "\n")
    return 0 if res.ok else 1


def loop_list(text: str) -> tuple[str, ...]:
    """``--loops roll,pitch``: a comma-separated subset of the paper's loops."""
    from dynest.identification.plan import SEQUENCE

    loops = tuple(p.strip() for p in text.split(",") if p.strip())
    bad = [lp for lp in loops if lp not in SEQUENCE]
    if not loops or bad:
        raise argparse.ArgumentTypeError(
            f"{text!r}: give a comma-separated subset of {','.join(SEQUENCE)}")
    return loops


def _cmd_identify(args: argparse.Namespace) -> int:
    """``dynest identify LOG``: exit 0 when a parameters file was written, 1 when the log gave
    no identified loop (no relay segments, every segment refused) or the file could not be
    written, 2 on usage / configuration errors."""
    from dynest.companion.errors import ConfigError
    from dynest.companion.settings import load_service_config
    from dynest.identification.parameters import ParametersFileRefused, load_parameters
    from dynest.tools.replay.identify import (
        SUFFIXES,
        chosen_segments,
        format_report,
        identify_log,
        write_parameters_file,
    )
    from dynest.tools.replay.output import _clean, _json_default
    from dynest.tools.replay.run import _progress_bar

    cfg_path = _config_path(args.config)
    settings, _ = load_service_config(cfg_path)
    out = writable_dir(args.out, "--out") if args.out else None
    if not args.log:
        raise DynestError("argument LOG: give a flight log (.tlog, .bin, .ulg)")
    src = Path(args.log)
    if not src.is_file():
        raise DynestError(f"argument LOG: {src} is not a file")
    if src.suffix.lower() not in SUFFIXES:
        raise DynestError(f"argument LOG: {src.name}: not a log identify reads (the suffix "
                          f"must be one of {', '.join(SUFFIXES)})")
    params_out = Path(args.params_out) if args.params_out else (
        (out / "parameters.yaml") if out is not None else Path("identified-parameters.yaml"))
    prev = None
    prev_path = Path(args.params) if args.params else Path(settings.parameters_file)
    if args.params or prev_path.is_file():
        try:
            prev = load_parameters(prev_path)
        except (ConfigError, OSError, ValueError) as exc:
            raise DynestError(f"parameters file {prev_path}: {exc}") from exc
    progress = None if args.json else _progress_bar(f"identify {src.name}")
    res = identify_log(src, settings, refine=False if args.no_refine else None,
                       segments=args.segments, progress=progress)
    loops = args.loops
    if loops:
        res.segments = [s for s in res.segments if s.loop in loops]
    chosen = chosen_segments(res, loops)
    written, error = "", ""
    if not res.segments:
        error = ("no relay segments found in the log"
                 + (f" for loops {', '.join(loops)}" if loops else "")
                 + (": " + "; ".join(res.problems) if res.problems else
                    " (no dynest identification markers and no relay-like segment in the "
                    "data)"))
    elif not chosen:
        error = "no loop identified (each segment's reason is in the table)"
    else:
        try:
            written = str(write_parameters_file(res, chosen, prev, params_out))
        except ParametersFileRefused as exc:
            error = str(exc)
        except ConfigError as exc:
            error = f"{exc} (give the previous parameters with --params FILE)"
    report = format_report(res, chosen, written, error if res.segments else "")
    summary = {**res.summary(), "parameters_file": written or None,
               "chosen": {lp: seg.t_start_s for lp, seg in chosen.items()},
               "error": error or None}
    text = json.dumps(_clean(summary), indent=2, default=_json_default) + "\n"
    if out is not None:
        (out / "identify.txt").write_text(report, encoding="utf-8")
        (out / "identify.json").write_text(text, encoding="utf-8")
    print(json.dumps(_clean(summary), default=_json_default) if args.json else report,
          end="\n" if args.json else "")
    if error:
        print(f"dynest identify: {error}", file=sys.stderr)
    return 0 if written else 1


def _cmd_bench_replay(args: argparse.Namespace) -> int:
    from dynest.tools.bench.replay import print_report, run_replay_bench

    if args.cache:
        writable_dir(args.cache, "--cache")
    report = run_replay_bench(duration_s=args.duration, logs=args.logs, cache=args.cache)
    print(json.dumps(report) if args.json else print_report(report))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="dynest",
        description="Model-based state estimation with in-flight identification for multirotors.",
    )
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument(
            "--config", metavar="PATH", help="configuration file (default ./config.yaml)"
        )

    def sim_choices(p: argparse.ArgumentParser) -> None:
        p.add_argument("--preset", type=preset_name,
                       help="vehicle preset: small_1kg or heavy_4kg (see `dynest sim lumped`)")
        p.add_argument("--trajectory", choices=["hover", "figure_eight", "ramp_z"])
        p.add_argument("--seed", type=nonneg_int, help="random seed >= 0 (overrides sim.seed)")
        p.add_argument(
            "--time-scale", type=time_scale, dest="time_scale",
            help="1 = real time, N = N times faster (up to 1000), 0 = as fast as possible",
        )

    p_sim = sub.add_parser("sim", help="run the simulated vehicle as a MAVLink2 endpoint on UDP")
    common(p_sim)
    sim_choices(p_sim)
    p_sim.add_argument(
        "--duration", type=positive_float,
        help="simulated seconds to run, > 0 (default: until Ctrl-C)",
    )
    p_sim.add_argument("--peer", type=host_port,
                       help="host:port the vehicle streams to (default sim.mavlink.peer; "
                            "'' = none: reply to the last sender)")
    p_sim.add_argument("--out", metavar="DIR",
                       help="directory for the ground-truth files (default sim.truth.out_dir)")
    p_sim.add_argument(
        "--personality", choices=["loopback", "ardupilot", "px4"],
        help="autopilot behaviour on MAVLink (default sim.mavlink.personality: loopback)",
    )
    p_sim.add_argument(
        "--scenario", metavar="FILE", type=scenario_arg,
        help="scenario script (YAML) of faults and events, or a shipped example's name "
        "(mocap_loss, fc_reboot, heartbeat_loss, link_faults, imu_rate, gust_motor_loss)",
    )
    p_sim.add_argument(
        "--family-member", metavar="SEED:K", type=member_ref, dest="family_member",
        help="fly member K of the seeded vehicle family SEED (`dynest sim family`) instead of "
             "the configured vehicle and sensors",
    )
    p_sim.set_defaults(func=_cmd_sim)
    sim_sub = p_sim.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")
    p_family = sim_sub.add_parser(
        "family", help="the seeded vehicle family: each member's draw, stability check and "
                       "true lumped parameters; --write DIR saves them as config files")
    p_family.add_argument("--seed", type=nonneg_int, default=1, help="family seed (default 1)")
    p_family.add_argument("--n", type=positive_int, default=12, help="members (default 12)")
    p_family.add_argument("--json", action="store_true", help="print one JSON object")
    p_family.add_argument("--write", metavar="DIR",
                          help="write each member as DIR/familySEED-K.yaml (a `sim:` section)")
    p_family.set_defaults(func=_cmd_sim_family)
    p_lumped = sim_sub.add_parser("lumped", help="print the true lumped parameters of the presets")
    p_lumped.add_argument("--preset", type=preset_name, help="one preset (default: all)")
    p_lumped.add_argument("--check", action="store_true",
                          help="also check them against step responses of the nonlinear model")
    p_lumped.add_argument("--json", action="store_true", help="print one JSON object")
    p_lumped.add_argument("--write", metavar="FILE", type=writable_file,
                          help="write the (configured or --preset) vehicle's true lumped "
                               "parameters as a dynest parameters file for `dynest run`")
    p_lumped.add_argument("--force", action="store_true",
                          help="with --write: replace an existing file (kept as .bak)")
    p_lumped.set_defaults(func=_cmd_sim_lumped)

    p_bench = sub.add_parser("bench", help="benchmarks (print figures; --json for machines)")
    bench_sub = p_bench.add_subparsers(dest="bench_command", metavar="BENCH", required=True)
    p_bsim = bench_sub.add_parser(
        "sim", help="simulated seconds per wall second, unpaced, all streams on")
    common(p_bsim)
    sim_choices(p_bsim)
    p_bsim.add_argument(
        "--duration", type=positive_float, default=10.0, help="simulated seconds (default 10)"
    )
    p_bsim.add_argument("--json", action="store_true", help="print one JSON object")
    p_bsim.set_defaults(func=_cmd_bench_sim)
    p_bacc = bench_sub.add_parser(
        "accuracy", help="RMSE and lag tables: dynest vs raw, low-pass and kinematic EKF")
    common(p_bacc)
    p_bacc.add_argument("--seed", type=nonneg_int, help="random seed >= 0 (overrides sim.seed)")
    p_bacc.add_argument("--quick", action="store_true",
                        help="figure-eight only, no sensitivity sweep")
    p_bacc.add_argument("--baselines-only", action="store_true", dest="baselines_only",
                        help="run without dynest's estimator (its figures are null)")
    p_bacc.add_argument("--no-sensitivity", action="store_true", dest="no_sensitivity",
                        help="skip the parameter / Q sensitivity sweep")
    p_bacc.add_argument(
        "--family", type=positive_int, nargs="?", const=12, metavar="N",
        help="instead: the seeded vehicle family (--seed is the family's), N members (default "
             "12): dynest with the parameters identified in flight on each member and with its "
             "true ones vs the kinematic EKF and an oracle (Q / R grid-tuned on the member's "
             "truth), 300 and 10 Hz position")
    p_bacc.add_argument("--no-oracle", action="store_true", dest="no_oracle",
                        help="with --family: skip the oracle grid")
    p_bacc.add_argument("--true-params", "--no-identify", action="store_true",
                        dest="true_params",
                        help="with --family: do not fly the in-flight identification on each "
                             "member (dynest with the true parameters only; faster)")
    p_bacc.add_argument("--json", action="store_true", help="print one JSON object")
    p_bacc.set_defaults(func=_cmd_bench_accuracy)
    p_bflt = bench_sub.add_parser(
        "filters", help="microseconds per filter tick, against filterpy's EKF on the same model")
    p_bflt.add_argument("--ticks", type=positive_int, default=20000,
                        help="timed ticks (default 20000)")
    p_bflt.add_argument("--json", action="store_true", help="print one JSON object")
    p_bflt.set_defaults(func=_cmd_bench_filters)
    p_bsvc = bench_sub.add_parser(
        "service", help="dynest run against the simulated vehicle over UDP: latency, CPU")
    p_bsvc.add_argument("--duration", type=positive_float, default=60.0,
                        help="simulated (= wall) seconds per IMU rate (default 60)")
    p_bsvc.add_argument("--imu-rate", dest="imu_rate", type=imu_rate, action="append",
                        help="IMU rate in Hz (repeatable; default 1000 and 400)")
    p_bsvc.add_argument("--seed", type=nonneg_int, default=1, help="world seed (default 1)")
    p_bsvc.add_argument("--json", action="store_true", help="print one JSON object")
    p_bsvc.set_defaults(func=_cmd_bench_service)
    p_bid = bench_sub.add_parser(
        "identification", help="DNN-MRFT identification of random box processes (J, errors)")
    p_bid.add_argument("--n", type=positive_int, default=500,
                       help="random processes (default 500)")
    p_bid.add_argument("--seed", type=nonneg_int, default=0, help="random seed (default 0)")
    p_bid.add_argument("--noise", type=fraction, default=0.02,
                       help="output noise, 2 sigma as a fraction of the amplitude, in [0, 1) "
                            "(default 0.02)")
    p_bid.add_argument("--workers", type=positive_int, default=1,
                       help="parallel processes (default 1; >1 contends the inference timing)")
    p_bid.add_argument("--output-rate", dest="output_rate", type=stream_rate, default=None,
                       help="SOIPTD box: the output streamed at this rate (Hz, <= 1000) and "
                            "held onto the relay's 1 kHz grid (default: every grid tick)")
    p_bid.add_argument("--lateral-n", type=positive_int, default=None,
                       help="random lateral (cascade) processes (default: --n)")
    p_bid.add_argument("--no-lateral", action="store_true", help="skip the lateral box")
    p_bid.add_argument("--no-vehicles", action="store_true",
                       help="skip the closed-loop runs on the simulated vehicles")
    p_bid.add_argument("--json", action="store_true", help="print one JSON object")
    p_bid.set_defaults(func=_cmd_bench_identification)
    p_bvid = bench_sub.add_parser(
        "vehicle-identification",
        help="closed-loop MRFT on the simulated vehicles (roll, pitch, altitude, x, y), "
             "disturbances on: identified vs true lumped parameters, J")
    p_bvid.add_argument("--preset", action="append", choices=("small_1kg", "heavy_4kg"),
                        help="vehicle preset (repeatable; default: small_1kg and heavy_4kg)")
    p_bvid.add_argument("--loop", action="append",
                        choices=("roll", "pitch", "altitude", "x", "y"),
                        help="loop (repeatable; default: all five)")
    p_bvid.add_argument("--seed", type=nonneg_int, default=0, help="world seed (default 0)")
    p_bvid.add_argument("--soiptd-lateral", action="store_true",
                        help="x / y through the SOIPTD classifier (diagnosis; default: the "
                             "lateral classifier built on the cascade)")
    p_bvid.add_argument("--calm", action="store_true",
                        help="wind off (diagnosis; every other disturbance stays on)")
    p_bvid.add_argument("--json", action="store_true", help="print one JSON object")
    p_bvid.set_defaults(func=_cmd_bench_vehicle_identification)
    p_bif = bench_sub.add_parser(
        "identify-flight",
        help="the in-service identification (trigger to last release) over UDP against the "
             "simulated vehicle, every preset and personality, disturbances on")
    p_bif.add_argument("--preset", action="append", choices=("small_1kg", "heavy_4kg"),
                       help="vehicle preset (repeatable; default: small_1kg and heavy_4kg)")
    p_bif.add_argument("--personality", action="append",
                       choices=("loopback", "ardupilot", "px4"),
                       help="autopilot personality (repeatable; default: all three)")
    p_bif.add_argument("--seed", type=nonneg_int, default=0, help="world seed (default 0)")
    p_bif.add_argument("--calm", action="store_true",
                       help="wind off (diagnosis; every other disturbance stays on)")
    p_bif.add_argument("--json", action="store_true", help="print one JSON object")
    p_bif.set_defaults(func=_cmd_bench_identify_flight)

    p_brep = bench_sub.add_parser(
        "replay", help="replay speed on a 10-minute simulated flight (1 kHz IMU, 300 Hz "
                       "mocap, disturbances on) against real time and pymavlink's decoding")
    p_brep.add_argument("--duration", type=positive_float, default=600.0,
                        help="simulated seconds of the flight (default 600)")
    p_brep.add_argument("--logs", type=positive_int, default=4,
                        help="logs for the --jobs 2 speed-up (default 4)")
    p_brep.add_argument("--cache", metavar="DIR",
                        help="where the generated tlog is kept (default ~/.cache/dynest/replay)")
    p_brep.add_argument("--json", action="store_true", help="print one JSON object")
    p_brep.set_defaults(func=_cmd_bench_replay)

    p_demo = sub.add_parser(
        "demo", help="the whole job on the built-in simulated vehicle (disturbances on): the "
                     "service identifies all five loops in flight over UDP, then the "
                     "figure-eight on 10 Hz mocap, raw vs dynest odometry")
    p_demo.add_argument("--preset", type=preset_name, default="small_1kg",
                        help="vehicle preset (default small_1kg)")
    p_demo.add_argument("--personality", choices=("loopback", "ardupilot", "px4"),
                        default="loopback", help="autopilot personality (default loopback)")
    p_demo.add_argument("--seed", type=nonneg_int, default=0, help="world seed (default 0)")
    p_demo.add_argument("--calm", action="store_true",
                        help="wind off (diagnosis; every other disturbance stays on)")
    p_demo.add_argument("--out", metavar="DIR", default="runs/demo",
                        help="parameters, summary.json and plots (default runs/demo)")
    p_demo.add_argument("--no-plot", action="store_true", help="no PNG plots")
    p_demo.add_argument("--json", action="store_true", help="print the summary as JSON")
    p_demo.set_defaults(func=_cmd_demo)

    p_run = sub.add_parser("run", help="the companion service: connect to the flight "
                                       "controller, estimate, publish odometry")
    common(p_run)
    p_run.add_argument("--params", metavar="FILE", type=readable_file,
                       help="vehicle parameters file (default service.parameters_file, which "
                            "may not exist yet: the service then waits for it)")
    p_run.add_argument("--endpoint", metavar="LINK", type=endpoint_arg,
                       help="flight-controller link, e.g. udpin:0.0.0.0:14550, "
                            "tcp:127.0.0.1:5760, /dev/ttyACM0:921600 (default service.link)")
    p_run.add_argument("--log-level", dest="log_level", default="INFO",
                       choices=("DEBUG", "INFO", "WARNING", "ERROR"), help="default INFO")
    p_run.add_argument("--stats-out", dest="stats_out", metavar="FILE", type=writable_file,
                       help="write the service's counters as JSON here on exit")
    p_run.set_defaults(func=_cmd_run)

    p_ctl = sub.add_parser(
        "ctl", help="ask the running service to identify the vehicle, abort, or report status")
    ctl_sub = p_ctl.add_subparsers(dest="action", metavar="ACTION", required=True)
    for action, what in (
        ("identify", "start the in-flight identification (the service checks its "
                     "preconditions and says why it refuses)"),
        ("abort", "stop the identification, hand back to the holding mode"),
        ("status", "the identification's state"),
    ):
        p_act = ctl_sub.add_parser(action, help=what)
        common(p_act)
        p_act.add_argument("--socket", metavar="PATH", type=socket_path,
                           help="the service's control socket (default service.control."
                                "socket, looked for in /run/dynest, /var/lib/dynest and here)")
        p_act.add_argument("--json", action="store_true",
                           help="print the reply as one JSON object")
        p_act.set_defaults(func=_cmd_ctl)

    p_rep = sub.add_parser(
        "replay", help="replay a flight log (tlog, DataFlash .bin, PX4 .ulg) or a folder of "
                       "them through the service's decoding edge and filters")
    common(p_rep)
    p_rep.add_argument("log", metavar="LOG", nargs="?",
                       help="a log file, or a folder of logs (recursive)")
    p_rep.add_argument("--params", metavar="FILE", type=readable_file,
                       help="vehicle parameters file (default service.parameters_file)")
    p_rep.add_argument("--out", metavar="DIR",
                       help="output folder (required): estimates.csv, summary.txt / .json, "
                            "plots (one sub-folder per log for a folder)")
    p_rep.add_argument("--position", default="auto", type=position_source,
                       help="position source: auto (the configured one if the log has it, "
                            "else the best present), or a tlog source (att_pos_mocap, "
                            "vision_position_estimate, odometry, local_position_ned), a "
                            "DataFlash message (VISP, GPS, XKF1) or a ULog topic")
    p_rep.add_argument("--format", choices=("csv", "parquet"), default="csv",
                       help="estimate table format (parquet needs pyarrow)")
    p_rep.add_argument("--reference", metavar="CSV", type=readable_file,
                       help="compare against this reference (t_s and pos_*/vel_*/roll_rad/"
                            "pitch_rad columns; default: the log's own autopilot estimate)")
    p_rep.add_argument("--truth", metavar="NPZ", type=readable_file,
                       help="the simulator's truth.npz: RMSE and lag against truth")
    p_rep.add_argument("--no-plot", action="store_true", help="no PNG plots")
    p_rep.add_argument("--jobs", type=positive_int, default=1,
                       help="parallel replays for a folder (default 1)")
    p_rep.add_argument("--executor", choices=("process", "dask"), default="process",
                       help="where a folder's replays run (dask: the 'dask' extra)")
    p_rep.add_argument("--scheduler", metavar="ADDRESS", type=scheduler_address,
                       help="with --executor dask: an existing cluster's scheduler "
                            "(default: a local cluster of --jobs workers)")
    p_rep.add_argument("--json", action="store_true", help="print the summary as JSON")
    p_rep.set_defaults(func=_cmd_replay)

    p_ident = sub.add_parser(
        "identify", help="identify offline the relay segments of a flight log (recorded by "
                         "`dynest run`, or by another relay test) -> a parameters file")
    common(p_ident)
    p_ident.add_argument("log", metavar="LOG", nargs="?", help="a log file (.tlog, .bin, .ulg)")
    p_ident.add_argument("--params-out", metavar="FILE", type=writable_file,
                         help="the parameters file to write (default DIR/parameters.yaml with "
                              "--out, else ./identified-parameters.yaml); an existing one is "
                              "kept as FILE.prev")
    p_ident.add_argument("--params", metavar="FILE", type=readable_file,
                         help="where the loops the log does not identify come from (default "
                              "service.parameters_file where it exists)")
    p_ident.add_argument("--out", metavar="DIR",
                         help="also write identify.txt (the table) and identify.json here")
    p_ident.add_argument("--loops", type=loop_list, metavar="LOOPS",
                         help="only these loops (comma-separated: altitude,roll,pitch,x,y)")
    p_ident.add_argument("--segments", choices=("auto", "markers", "data"), default="auto",
                         help="where segments come from: auto (the service's markers where "
                              "the log has them, else relay detection in the data), markers, "
                              "or data (relay detection only: roll, pitch, altitude relays on "
                              "the motor outputs)")
    p_ident.add_argument("--no-refine", action="store_true",
                         help="class models only (skip the refinement's fit)")
    p_ident.add_argument("--json", action="store_true", help="print the summary as JSON")
    p_ident.set_defaults(func=_cmd_identify)

    p_cfg = sub.add_parser("config", help="validate a configuration and print it with defaults")
    common(p_cfg)
    p_cfg.set_defaults(func=_cmd_config)

    p_train = sub.add_parser("train", help="train the identification classifiers (extra: train)")
    p_train.add_argument("--quick", action="store_true", help="small smoke run (minutes)")
    where = p_train.add_mutually_exclusive_group()
    where.add_argument("--out", metavar="DIR",
                       help=f"output directory (default ./{DEFAULT_TRAIN_OUT}; never the "
                            "installed package unless --into-package)")
    where.add_argument("--into-package", action="store_true", dest="into_package",
                       help="write into the installed package's identification/models, "
                            "replacing the shipped classifiers")
    p_train.add_argument("--cache", metavar="DIR",
                         help="key-set cache (default ~/.cache/dynest/keysets)")
    p_train.add_argument("--kind", choices=("soiptd", "foiptd", "lateral", "altitude", "rate",
                                            "all"),
                         help="train one box only (default: soiptd, plus the degenerate "
                              "foiptd note; lateral: the cascade with the closed inner loop; "
                              "altitude: the altitude loop at its own beta; rate: roll / pitch "
                              "through body-rate setpoints, the closed rate loop)")
    p_train.set_defaults(func=_cmd_train)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0) or a flag error (2), already printed
        return exc.code if isinstance(exc.code, int) else 2
    if args.version:
        from importlib.metadata import version

        print(f"dynest {version('dynest')}")
        return 0
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except DynestError as exc:
        print(f"dynest: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file or socket the environment refused, mid-run
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"dynest: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
