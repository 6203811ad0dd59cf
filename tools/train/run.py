"""``dynest train``: key sets -> simulated cycles -> network -> ONNX + manifest, per box.

Boxes by kind (``run_training(kind=...)``, CLI ``--kind``): ``soiptd`` (attitude),
``altitude`` (the altitude loop's SOIPTD box at its own beta,
:class:`~dynest.identification.keyset.AltitudeBox`),
``foiptd`` (bare lateral FOIPTD: a degenerate one-class set, nothing shipped), ``lateral``
(the FOIPTD behind the closed inner loop, :class:`~dynest.identification.keyset.LateralBox`),
``rate`` (roll / pitch through body-rate setpoints: the autopilot's closed rate loop times
the integrator, :class:`~dynest.identification.keyset.RateBox`), ``all``. No kind: the
plan's default boxes (``soiptd`` and ``foiptd``, as before).

Manifest ``kind`` is the transfer-function form of the classes, what the run-time
classifier simulates (``soiptd`` for the SOIPTD and the SOIPTD-shaped lateral box,
``rate_loop`` for :class:`~dynest.identification.processes.RateLoopBatch`);
``box_kind`` names the box (``soiptd`` | ``lateral`` | ``rate``), as do the file names
(``<box_kind>.onnx``, ``.yaml``, ``_heldout_sample.npz``, ``_keyset.npz``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import platform
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import yaml

from dynest.identification.keyset import (
    AltitudeBox,
    FoiptdBox,
    KeySet,
    KeySetConfig,
    LateralBox,
    RateBox,
    SoiptdBox,
    build_keyset,
    save_keyset,
)
from dynest.identification.cycles import CycleConfig
from dynest.identification.processes import RateLoopBatch, SoiptdBatch
from dynest.tools.train.data import CycleSet, DataConfig, generate
from dynest.tools.train.model import NetConfig, evaluate, export_onnx, predict, soft_targets, train

__all__ = ["MANIFEST_FORMAT", "KINDS", "DEFAULT_OUT", "PACKAGE_MODELS", "TrainPlan",
           "run_training", "class_table"]

MANIFEST_FORMAT = "dynest-classifier/1"
PACKAGE_MODELS = Path(__file__).resolve().parents[2] / "identification" / "models"
DEFAULT_OUT = Path("dynest-models")  # relative to the working directory
BOXES = {"soiptd": SoiptdBox, "foiptd": FoiptdBox, "lateral": LateralBox,
         "altitude": AltitudeBox, "rate": RateBox}
KINDS = (*BOXES, "all")  # the CLI's --kind choices
# lateral: K = g T (m/s per rad, T 0.2-6 s); the relay commands a tilt angle of 0.05-0.2 rad
# (position relays in flight configs: 0.1-0.2). Both only set units (the features are
# amplitude-normalised), recorded in the manifest's training ranges
# position sources stream at 10-120 Hz (motion capture up to a few hundred), held onto the
# relay's 1 kHz grid
_LATERAL_DATA = {"gain_range": (2.0, 60.0), "h_range": (0.05, 0.2),
                 "output_rate_hz": (10.0, 1000.0), "rate_groups": 8}
# rate: the closed rate loop's DC gain is 1 (the angle integrates the tracked rate; 0.5-2
# allows a scale error of the autopilot's rate loop); the relay commands a body rate of
# 0.2-1.0 rad/s (ArduCopter SITL: 0.5 rad/s settles, 1.0 did not under its input shaping);
# the attitude streams at 100-1000 Hz
_RATE_DATA = {"gain_range": (0.5, 2.0), "h_range": (0.2, 1.0)}
# altitude: K = thrust per collective / mass, 5-100 (m/s^2 per unit collective: hover at
# 0.2-0.8 of full thrust); collective relays 0.04-0.15. Units only, as for lateral
# Steadiness looser than soiptd's (vertical gusts move a cycle's period and amplitude by
# 5-10 % on the simulated vehicles): the identification averages the steady cycles instead
# Gusts: an input disturbance of 0.1 h (time constant 2-4 periods) gives the cycles' period
# and amplitude CVs measured in the default world (4-5 %, 6-9 %; harmonic balance on the two
# presets' true loops, 0.5 % noise): trained over 0-0.15 h, 1-8 periods
_ALTITUDE_DATA = {"gain_range": (5.0, 100.0), "h_range": (0.04, 0.15), "noise_max": 0.03,
                  "gust_max": 0.15, "gust_periods": (1.0, 8.0),
                  "features": CycleConfig(steady_cycles=2, period_tolerance=0.12,
                                          amplitude_tolerance=0.25, skip_cycles=3,
                                          length=200, per_cycle=True)}
# the altitude key set's beta: ALTITUDE_BETA fixed (not the min-max over the candidates, which
# wants beta <= -0.8): the phase -197 deg puts the oscillation of these low-lag loops at
# 10x the amplitude of the attitude's beta (see identification/models/README.md)
ALTITUDE_BETA = -0.3


@dataclasses.dataclass(frozen=True)
class TrainPlan:
    keyset: KeySetConfig = dataclasses.field(default_factory=KeySetConfig)
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    net: NetConfig = dataclasses.field(default_factory=NetConfig)
    boxes: tuple = (SoiptdBox(), FoiptdBox())

    @classmethod
    def quick(cls) -> TrainPlan:
        """Minutes-scale smoke run: small dense sample, few processes and epochs."""
        return cls(keyset=KeySetConfig(dense_draws=3000, grid_cells=10, verify_samples=100,
                                       verify_rounds=1, beta_probe_samples=16),
                   data=DataConfig(processes=300), net=NetConfig(epochs=10))

    def data_for(self, box) -> DataConfig:
        """The data configuration of one box (lateral, altitude: their gain and relay
        ranges)."""
        if isinstance(box, LateralBox):
            return dataclasses.replace(self.data, **_LATERAL_DATA)
        if isinstance(box, AltitudeBox):
            return dataclasses.replace(self.data, **_ALTITUDE_DATA)
        if isinstance(box, RateBox):
            return dataclasses.replace(self.data, **_RATE_DATA)
        return self.data

    def keyset_for(self, box) -> KeySetConfig:
        """The key-set configuration of one box (altitude: its fixed beta)."""
        if isinstance(box, AltitudeBox):
            return dataclasses.replace(self.keyset, beta_candidates=(ALTITUDE_BETA,))
        return self.keyset

    def with_kind(self, kind: str | None) -> TrainPlan:
        """The plan restricted to one kind (``all``: every box; ``None``: unchanged)."""
        if kind is None:
            return self
        if kind == "all":
            return dataclasses.replace(self, boxes=tuple(b() for b in BOXES.values()))
        if kind not in BOXES:
            raise ValueError(f"unknown kind {kind!r}; choose one of {', '.join(KINDS)}")
        return dataclasses.replace(self, boxes=(BOXES[kind](),))


def class_table(keys: KeySet) -> list[dict]:
    """One entry per class: unit-gain representative, normalised model, optimal PD."""
    pd, p = keys.pd, keys.processes
    w = pd.w_d_rad_s
    rows = []
    for i in range(len(keys)):
        extra = {}
        if isinstance(p, SoiptdBatch):
            model = {"T_prop_s": float(p.T1[i]), "T_drag_s": float(p.T2[i]),
                     "tau_s": float(p.tau[i])}
            if isinstance(keys.box, LateralBox):  # the same model in the lateral loop's terms
                extra = {"model_lateral": {"T_i_s": float(p.T1[i]), "T_s": float(p.T2[i]),
                                           "tau_s": float(p.tau[i])}}
            norm = {"T_prop": float(p.T1[i] * w[i]), "T_drag": float(p.T2[i] * w[i]),
                    "tau": float(p.tau[i] * w[i])}
        elif isinstance(p, RateLoopBatch):
            model = {"wn_rad_s": float(p.wn[i]), "zeta": float(p.zeta[i]),
                     "tau_s": float(p.tau[i])}
            norm = {"wn": float(p.wn[i] / w[i]), "zeta": float(p.zeta[i]),
                    "tau": float(p.tau[i] * w[i])}
        else:
            model = {"T_s": float(p.T[i]), "tau_s": float(p.tau[i])}
            norm = {"T": float(p.T[i] * w[i]), "tau": float(p.tau[i] * w[i])}
        rows.append({
            "class": i, "model_unit_gain": model, **extra, "model_normalised": norm,
            "w_d_rad_s": float(w[i]), "mag_d": float(pd.mag_d[i]),
            "controller": {"kc_n": float(pd.kc_n[i]), "td_n": float(pd.td_n[i]),
                           "kc": float(pd.kc[i]), "td_s": float(pd.td_s[i]),
                           "beta": float(pd.beta[i]),
                           "phase_margin_deg": float(math.degrees(pd.phase_margin_rad[i]))},
        })
    return rows


def _versions() -> dict[str, str]:
    import onnx
    import torch

    from importlib.metadata import version

    return {"python": platform.python_version(), "numpy": np.__version__,
            "torch": torch.__version__, "onnx": onnx.__version__,
            "onnxruntime": version("onnxruntime"), "dynest": version("dynest")}


def _onnx_check(path: Path, x: np.ndarray, prob_torch: np.ndarray) -> dict[str, float]:
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    prob = sess.run(None, {"cycle": x})[0]
    one = x[:1]
    for _ in range(20):
        sess.run(None, {"cycle": one})
    t0 = time.perf_counter()
    reps = 200
    for _ in range(reps):
        sess.run(None, {"cycle": one})
    return {"max_abs_diff_vs_torch": float(np.max(np.abs(prob - prob_torch))),
            "inference_ms_per_cycle": 1e3 * (time.perf_counter() - t0) / reps}


def _per_run(prob: np.ndarray, process: np.ndarray, j: np.ndarray, j_max: float) -> dict:
    """Metrics when the probabilities of a run's successive steady cycles are multiplied
    (mean log-probability): how a run-time classifier combines the cycles it has."""
    runs, inv = np.unique(process, return_inverse=True)
    logp = np.zeros((runs.size, prob.shape[1]))
    np.add.at(logp, inv, np.log(np.maximum(prob, 1e-12)))
    return evaluate(logp, j[runs], j_max)


def train_box(box, plan: TrainPlan, out_dir: Path, cache_dir: Path | None,
              say: Callable[[str], None]) -> dict:
    t0 = time.perf_counter()
    kcfg = plan.keyset_for(box)
    keys = build_keyset(box, kcfg, cache_dir=cache_dir, progress=say)
    say(f"[{box.kind}] {len(keys)} classes, coverage {keys.coverage['within_fraction']:.3f}")
    t_keys = time.perf_counter() - t0
    if len(keys) < 2:
        note = (f"[{box.kind}] key set has {len(keys)} class(es): the box is degenerate for "
                "this relay (bare FOIPTD normalised at its MRFT); no network trained or "
                "shipped. The lateral loop is classified on the cascade with the closed "
                "inner loop instead: kind 'lateral'.")
        say(note)
        return {"kind": box.kind, "classes": len(keys), "shipped": False, "reason": note,
                "keyset": keys.summary()}
    dcfg = plan.data_for(box)
    data: CycleSet = generate(keys, dcfg, progress=say)
    tr, ho = data.split(False), data.split(True)
    targets = soft_targets(data.j[data.process], plan.net.temperature)
    jrows = data.j[data.process]

    def validate(net) -> str:
        m = evaluate(predict(net, data.x[ho]), jrows[ho], plan.keyset.j_max)
        return f"held-out accuracy {m['accuracy']:.3f}, J-accuracy {m['j_accuracy']:.3f}"

    t1 = time.perf_counter()
    net = train(data.x[tr], targets[tr], plan.net, progress=lambda m: say(f"[{box.kind}] {m}"),
                validate=validate)
    t_train = time.perf_counter() - t1
    prob_ho = predict(net, data.x[ho])
    metrics = {"train": evaluate(predict(net, data.x[tr]), jrows[tr], plan.keyset.j_max),
               "held_out": evaluate(prob_ho, jrows[ho], plan.keyset.j_max),
               "held_out_per_run": _per_run(prob_ho, data.process[ho], data.j, plan.keyset.j_max),
               "held_out_by_output_rate_hz": {
                   f"{r:.0f}": evaluate(prob_ho[data.output_rate_hz[ho] == r],
                                        jrows[ho][data.output_rate_hz[ho] == r],
                                        plan.keyset.j_max)
                   for r in np.unique(data.output_rate_hz[ho])}}
    out_dir.mkdir(parents=True, exist_ok=True)
    onnx_path = out_dir / f"{box.kind}.onnx"
    export_onnx(net, data.x.shape[1:], onnx_path)
    check = _onnx_check(onnx_path, data.x[ho], prob_ho)
    # spread over the held-out cycles (they come ordered by output rate and period: the
    # first 64 would be the slowest stream's fastest processes only)
    sample = ho[np.unique(np.linspace(0, ho.size - 1, min(64, ho.size)).round().astype(int))]
    held = {"x": data.x[sample], "label": data.label[sample], "j": jrows[sample]}
    np.savez_compressed(out_dir / f"{box.kind}_heldout_sample.npz", **held)
    save_keyset(keys, out_dir / f"{box.kind}_keyset.npz", kcfg)
    feats = data.features if hasattr(data, "features") else dcfg.features
    form = ("soiptd" if isinstance(keys.processes, SoiptdBatch)
            else "rate_loop" if isinstance(keys.processes, RateLoopBatch) else "foiptd")
    manifest = {
        "format": MANIFEST_FORMAT, "kind": form, "box_kind": box.kind,
        "model_file": onnx_path.name,
        "beta": keys.beta, "j_max": plan.keyset.j_max,
        "input": {"name": "cycle", "shape": [2, int(data.x.shape[2])], "dtype": "float32",
                  "rows": ["process output (centred, / half peak-to-peak)",
                           "relay output / h"]},
        "output": {"name": "probabilities", "classes": len(keys)},
        "features": dataclasses.asdict(feats),
        "relay": {**dataclasses.asdict(dcfg.relay), "beta": keys.beta,
                  "peak_noise_band": None,
                  "peak_noise_band_fraction_of_amplitude": dcfg.peak_band},
        "sample_rate_hz": 1.0 / dcfg.dt_s,
        "training_ranges": {"box": keys.summary()["box"],
                            "gain": list(dcfg.gain_range), "h": list(dcfg.h_range),
                            "bias_max_h": dcfg.bias_max, "noise_max": dcfg.noise_max,
                            "gust_max_h": dcfg.gust_max,
                            "gust_time_constant_periods": list(dcfg.gust_periods),
                            "sample_time_jitter": dcfg.jitter,
                            # output stream rates the cycles were recorded at (held onto
                            # the grid at sample_rate_hz), the rates of the runs
                            "output_rate_hz": list(dcfg.output_rate_hz),
                            "output_rates_hz": [float(r) for r in dcfg.output_rates()]},
        "classes": class_table(keys),
        "keyset": {"classes": len(keys), "coverage": keys.coverage, "build_s": keys.build_s,
                   "j_keys": np.where(np.isfinite(keys.j_keys), keys.j_keys, 1e9).tolist()},
        "seed": {"data": dcfg.seed, "net": plan.net.seed, "keyset": plan.keyset.seed},
        "data": {"processes": dcfg.processes, "holdout_fraction": dcfg.holdout_fraction,
                 "cycles_per_run": dcfg.cycles_per_run, "peak_band": dcfg.peak_band},
        "network": dataclasses.asdict(plan.net),
        "versions": _versions(),
        "metrics": {**metrics, **check,
                    "cycles": {"train": int(tr.size), "held_out": int(ho.size),
                               "failed_runs": data.failed},
                    "seconds": {"keyset": round(t_keys, 1), "data": round(data.seconds, 1),
                                "train": round(t_train, 1),
                                "total": round(time.perf_counter() - t0, 1)}},
    }
    manifest = json.loads(json.dumps(manifest, default=str))
    (out_dir / f"{box.kind}.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False),
                                              encoding="utf-8")
    say(f"[{box.kind}] held out: accuracy {metrics['held_out']['accuracy']:.3f}, J-accuracy "
        f"{metrics['held_out']['j_accuracy']:.3f}; {check['inference_ms_per_cycle']:.3f} ms "
        f"per cycle; wrote {onnx_path}")
    return manifest


def run_training(out_dir: str | Path | None = None, *, quick: bool = False,
                 cache_dir: str | Path | None = None,
                 progress: Callable[[str], None] = print,
                 kind: str | None = None, plan: TrainPlan | None = None) -> list[dict]:
    """Train every box of the plan (``kind``: only that box, see the module docstring);
    ONNX models and manifests into ``out_dir`` (default ``./dynest-models``; the shipped
    models are replaced only when ``out_dir`` is :data:`PACKAGE_MODELS` explicitly). Load a
    result with ``Classifier.load(out_dir / "soiptd.yaml")``. ``plan`` replaces the default
    (or quick) plan."""
    plan = (plan or (TrainPlan.quick() if quick else TrainPlan())).with_kind(kind)
    out = Path(out_dir) if out_dir is not None else DEFAULT_OUT
    cache = (Path(cache_dir) if cache_dir is not None
             else Path.home() / ".cache" / "dynest" / "keysets")
    return [train_box(box, plan, out, cache, progress) for box in plan.boxes]
