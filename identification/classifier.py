"""The shipped DNN-MRFT classifier at run time: ONNX model + manifest, onnxruntime only.

:meth:`Classifier.load` reads a manifest (``format: dynest-classifier/1``, written by
``dynest train``) and opens its ONNX model in an :class:`onnxruntime.InferenceSession`
(no torch at run time). Without a path it loads the package's shipped SOIPTD model through
:mod:`importlib.resources`.

Features are made by :func:`~dynest.identification.cycles.network_input` with the manifest's
feature settings, the very function the training data went through
(:mod:`dynest.tools.train.data`); :meth:`Classifier.features` is only that call with the
manifest's configuration. :meth:`Classifier.classify` validates what it is given against the
manifest before inference: shape ``(N, 2, L)``, finite, row 0 centred and scaled by its half
peak-to-peak (within ``[-1, 1]``, reaching both ends up to resampling), row 1 the relay
output over ``h`` (two levels 2 apart, the cycle starting on the high one). A malformed input
raises :class:`IdentificationError` (an :class:`~dynest.companion.errors.InputError`) naming
what is wrong; it is never silently classified.

The identification built on it (time scale, exact gain, confidence, refusal) is in
:mod:`~dynest.identification.identify`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import ArrayLike, NDArray

from dynest.companion.errors import InputError
from dynest.identification.cycles import CycleConfig, SteadyCycle, network_input
from dynest.identification.keyset import RateBox, SoiptdBox
from dynest.identification.parameters import SoiptdModel
from dynest.identification.processes import RateLoopBatch, RateLoopModel, SoiptdBatch
from dynest.identification.relay import MrftConfig

__all__ = ["MANIFEST_FORMAT", "IdentificationError", "ClassController", "Classifier"]

MANIFEST_FORMAT = "dynest-classifier/1"
#: transfer-function forms of the classes the run time simulates (manifest ``kind``)
FORMS = ("soiptd", "rate_loop")
_PACKAGE = "dynest.identification"
_DEFAULT_KIND = "soiptd"

# tolerances of the input check: the resampled cycle may miss the true extremes by a little
_ROW0_BOUND = 1.0 + 1e-3
_ROW0_MIN_SPAN = 1.8  # max - min of the normalised output (2 without resampling)
_ROW1_SPAN = (1.9, 2.1)  # the relay's two levels, over h


class IdentificationError(InputError):
    """A relay run cannot be classified or identified with confidence (the message says why)."""


@dataclass(frozen=True, slots=True)
class ClassController:
    """A class's optimal PD (derivative on the measurement), normalised at the class model's
    distinguishing MRFT (harmonic balance): ``Kc = kc_n / |G(jW_d)|``, ``Td = td_n / W_d``."""

    kc_n: float
    td_n: float
    beta: float  # of the tuning rule that gives this PD
    phase_margin_deg: float


def _resource(name: str):
    return resources.files(_PACKAGE).joinpath("models", name)


class Classifier:
    """One classifier: manifest, onnxruntime session, class table."""

    def __init__(self, manifest: dict[str, Any], model_bytes: bytes, source: str = "") -> None:
        import onnxruntime as ort

        if manifest.get("format") != MANIFEST_FORMAT:
            raise IdentificationError(f"{source}: manifest format must be {MANIFEST_FORMAT!r}, "
                                      f"got {manifest.get('format')!r}")
        if manifest.get("kind") not in FORMS:
            raise IdentificationError(f"{source}: only {' / '.join(FORMS)} classifiers are "
                                      f"supported at run time, got kind {manifest.get('kind')!r}")
        self.form: str = manifest["kind"]
        self.manifest = manifest
        self.source = source
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1  # one small MLP per cycle: threads only add overhead
        opts.inter_op_num_threads = 1
        self.session = ort.InferenceSession(model_bytes, sess_options=opts,
                                            providers=["CPUExecutionProvider"])
        inp, out = self.session.get_inputs()[0], self.session.get_outputs()[0]
        spec = manifest["input"]
        self.input_name: str = spec["name"]
        self.input_shape: tuple[int, int] = tuple(int(v) for v in spec["shape"])  # type: ignore[assignment]
        self.n_classes = int(manifest["output"]["classes"])
        if inp.name != self.input_name or list(inp.shape[1:]) != list(self.input_shape):
            raise IdentificationError(f"{source}: ONNX input {inp.name} {inp.shape} does not match "
                                      f"the manifest's {self.input_name} {list(self.input_shape)}")
        if out.shape[1] != self.n_classes or len(manifest["classes"]) != self.n_classes:
            raise IdentificationError(f"{source}: ONNX output has {out.shape[1]} classes, the "
                                      f"manifest {self.n_classes} ({len(manifest['classes'])} "
                                      "in its class table)")
        feats = dict(manifest["features"])
        self.feature_config = CycleConfig(**{f.name: feats[f.name] for f in fields(CycleConfig)
                                       if f.name in feats})
        if not self.feature_config.per_cycle or self.feature_config.length != self.input_shape[1]:
            raise IdentificationError(f"{source}: features must be per-cycle with "
                                      f"{self.input_shape[1]} samples")
        relay = dict(manifest["relay"])
        self.peak_band_fraction = float(relay.pop("peak_noise_band_fraction_of_amplitude", 0.0)
                                        or 0.0)
        relay["peak_noise_band"] = relay.get("peak_noise_band") or 0.0
        self.relay = MrftConfig(**{f.name: relay[f.name] for f in fields(MrftConfig)
                                   if f.name in relay})
        self.beta = float(manifest["beta"])
        self.j_max = float(manifest["j_max"])
        self.sample_rate_hz = float(manifest["sample_rate_hz"])
        j = np.asarray(manifest["keyset"]["j_keys"], dtype=float)
        self.j_keys: NDArray[np.float64] = np.where(j >= 1e8, np.inf, j)  # stored inf as 1e9
        # 2 sigma of the training data's output noise, fraction of the amplitude (0: unknown)
        self.noise_max = float(manifest["training_ranges"].get("noise_max") or 0.0)
        # output stream rates the training cycles were recorded at (held onto the grid);
        # a manifest without them was trained on a fresh sample every grid tick
        rates = manifest["training_ranges"].get("output_rate_hz") or [self.sample_rate_hz] * 2
        self.output_rate_range_hz: tuple[float, float] = (float(rates[0]), float(rates[1]))
        box = manifest["training_ranges"]["box"]
        self.box: SoiptdBox | RateBox
        if self.form == "rate_loop":
            self.box = RateBox(wn_rad_s=tuple(box["wn_rad_s"]), zeta=tuple(box["zeta"]),
                               tau_s=tuple(box["tau_s"]))
        else:
            self.box = SoiptdBox(T1_s=tuple(box["T1_s"]), T2_s=tuple(box["T2_s"]),
                                 tau_s=tuple(box["tau_s"]))
        self._classes = manifest["classes"]

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(cls, path: str | Path | None = None) -> Classifier:
        """Load a manifest (``*.yaml``), or the ``.onnx`` next to its manifest, or a directory
        holding ``soiptd.yaml``; ``None``: the shipped SOIPTD classifier (package data)."""
        if path is None:
            text = _resource(f"{_DEFAULT_KIND}.yaml").read_text(encoding="utf-8")
            manifest = yaml.safe_load(text)
            model = _resource(manifest["model_file"]).read_bytes()
            return cls(manifest, model, f"<package>/models/{_DEFAULT_KIND}.yaml")
        p = Path(path)
        if p.is_dir():
            p = p / f"{_DEFAULT_KIND}.yaml"
        elif p.suffix == ".onnx":
            p = p.with_suffix(".yaml")
        try:
            manifest = yaml.safe_load(p.read_text(encoding="utf-8"))
            model = (p.parent / manifest["model_file"]).read_bytes()
        except (OSError, KeyError, TypeError, yaml.YAMLError) as exc:
            raise IdentificationError(f"{p}: cannot load the classifier: {exc}") from exc
        return cls(manifest, model, str(p))

    @classmethod
    def load_box(cls, box_kind: str, path: str | Path | None = None,
                 form: str | None = None) -> Classifier:
        """The classifier of one key-process box: the shipped ``models/<box_kind>.yaml``
        (package data) or the manifest at ``path`` (``.yaml``, or the ``.onnx`` next to it).
        Refuses a manifest of another box (and, with ``form``, of another transfer-function
        form), naming both."""
        if path is None:
            try:
                manifest = yaml.safe_load(_resource(f"{box_kind}.yaml").read_text(
                    encoding="utf-8"))
                model = _resource(manifest["model_file"]).read_bytes()
            except (OSError, KeyError, TypeError, yaml.YAMLError) as exc:
                raise IdentificationError(f"cannot load the shipped {box_kind} classifier: "
                                          f"{exc}") from exc
            clf = cls(manifest, model, f"<package>/models/{box_kind}.yaml")
        else:
            p = Path(path)
            clf = cls.load(p.with_suffix(".yaml") if p.suffix == ".onnx" else p)
        box = clf.manifest.get("box_kind", clf.manifest["training_ranges"]["box"].get("kind"))
        if box != box_kind or (form is not None and clf.form != form):
            raise IdentificationError(f"{clf.source}: not a {box_kind} classifier (box "
                                      f"{box!r}, kind {clf.form!r})")
        return clf

    # ------------------------------------------------------------------ classes
    def class_model(self, c: int, time_scale: float = 1.0, gain: float = 1.0
                    ) -> SoiptdModel | RateLoopModel:
        """Class ``c``'s representative (unit gain in the manifest), time constants times
        ``time_scale`` (a rate loop's ``wn`` divided by it), gain ``gain``."""
        m = self._classes[c]["model_unit_gain"]
        if self.form == "rate_loop":
            return RateLoopModel(float(gain), m["wn_rad_s"] / time_scale, m["zeta"],
                                 m["tau_s"] * time_scale)
        return SoiptdModel(float(gain), m["T_prop_s"] * time_scale, m["T_drag_s"] * time_scale,
                           m["tau_s"] * time_scale)

    def class_batch(self, c: int, time_scales: ArrayLike, gain: float = 1.0):
        """Class ``c``'s representative at each of ``time_scales``, one batch (the form's
        :mod:`~dynest.identification.processes` class)."""
        s = np.atleast_1d(np.asarray(time_scales, dtype=float))
        m = self._classes[c]["model_unit_gain"]
        if self.form == "rate_loop":
            return RateLoopBatch.of(gain, m["wn_rad_s"] / s, m["zeta"], m["tau_s"] * s)
        return SoiptdBatch.of(gain, m["T_prop_s"] * s, m["T_drag_s"] * s, m["tau_s"] * s)

    def model_batch(self, models: list):
        """A batch of identified models of this classifier's form."""
        if self.form == "rate_loop":
            return RateLoopBatch.from_models(models)
        return SoiptdBatch.from_models(models)

    def class_period_s(self, c: int) -> float:
        """Harmonic-balance MRFT period of class ``c``'s unit-gain representative (``beta``)."""
        return 2 * math.pi / float(self._classes[c]["w_d_rad_s"])

    def class_controller(self, c: int) -> ClassController:
        k = self._classes[c]["controller"]
        return ClassController(float(k["kc_n"]), float(k["td_n"]), float(k["beta"]),
                               float(k["phase_margin_deg"]))

    # ------------------------------------------------------------------ inference
    def features(self, y: ArrayLike, u: ArrayLike, dt_s: float, cycle: SteadyCycle,
                 h: float) -> NDArray[np.float32]:
        """The network input of one cycle, ``(2, L)`` float32 (the training feature path)."""
        return network_input(y, u, dt_s, cycle, h, self.feature_config).astype(np.float32)

    def validate(self, x: ArrayLike) -> NDArray[np.float32]:
        """``x`` as a float32 batch ``(N, 2, L)``, checked against the manifest."""
        arr = np.asarray(x)
        if arr.ndim == 2:
            arr = arr[None]
        want = (2, self.input_shape[1]) if len(self.input_shape) == 2 else self.input_shape
        if arr.ndim != 3 or arr.shape[1:] != tuple(want) or arr.shape[0] == 0:
            raise IdentificationError(f"network input must have shape (N, {want[0]}, {want[1]}) "
                                      f"with N >= 1, got {arr.shape}")
        if not np.issubdtype(arr.dtype, np.number):
            raise IdentificationError(f"network input must be numeric, got {arr.dtype}")
        arr = arr.astype(np.float32)
        bad = ~np.isfinite(arr)
        if bad.any():
            raise IdentificationError(f"network input has {int(bad.sum())} non-finite values "
                                      f"(cycles {sorted(set(np.nonzero(bad)[0].tolist()))})")
        out, rel = arr[:, 0], arr[:, 1]
        for i in range(arr.shape[0]):
            lo, hi = float(out[i].min()), float(out[i].max())
            if max(-lo, hi) > _ROW0_BOUND or hi - lo < _ROW0_MIN_SPAN:
                raise IdentificationError(
                    f"cycle {i}: process output row is not normalised (centred, / half "
                    f"peak-to-peak: range [-1, 1]), got [{lo:.3f}, {hi:.3f}]")
            span = float(rel[i].max() - rel[i].min())
            if not _ROW1_SPAN[0] <= span <= _ROW1_SPAN[1]:
                raise IdentificationError(
                    f"cycle {i}: relay row must be the relay output / h (two levels 2 apart), "
                    f"got a span of {span:.3f}")
            if rel[i, 0] < rel[i].max() - 1e-3:
                raise IdentificationError(f"cycle {i}: a cycle must start on the -h -> +h "
                                          "switch (relay row starting on its high level)")
        return np.ascontiguousarray(arr)

    def classify(self, x: ArrayLike) -> NDArray[np.float64]:
        """Class probabilities ``(N, classes)`` of ``N`` cycles' features (validated)."""
        xb = self.validate(x)
        prob = self.session.run(None, {self.input_name: xb})[0]
        return np.asarray(prob, dtype=float)

    def agree(self, a: int, b: int) -> bool:
        """Two classes agree when equal or near-equivalent: ``J(a, b) <= j_max``."""
        return a == b or bool(self.j_keys[a, b] <= self.j_max)
