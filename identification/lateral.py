"""Identify a lateral (x / y) loop: the FOIPTD behind the autopilot's closed attitude loop.

The relay drives the tilt-angle setpoint, the autopilot's attitude controller closes the
inner loop, the output is the position along the axis. With the closed inner loop modelled
as a first-order lag ``T_i`` plus an equivalent delay, the process the relay sees is::

    G(s) = K e^{-tau s} / ((T_i s + 1)(T s + 1) s)        (eq. siso_outer behind the inner loop)

SOIPTD-shaped, so :func:`~dynest.identification.identify.identify_loop` does the work with
the lateral classifier (``identification/models/lateral.yaml``, classes of
:class:`~dynest.identification.keyset.LateralBox`). Its SOIPTD result maps to the lateral
parameters: ``T_i`` the faster pole (``T_prop_s``), ``T`` the slower (``T_drag_s``), ``tau``
the total delay (the inner loop's equivalent delay plus the position latency), ``K`` with the
loop's sign. As for any SOIPTD class, ``T_i <= T`` is a convention: a process whose drag lag is
faster than its inner loop is reported with the two swapped (the transfer function is the
same).

Sign (the convention of :mod:`~dynest.identification.processes`): the relay runs on a positive-
gain loop. ``x`` (north from pitch) has ``K < 0`` (nose up accelerates south), so its relay
runs on ``-x`` (or flips its output): pass the measured position ``y`` as is with
``gain_sign = -1`` (:data:`GAIN_SIGN`), and the output is negated before identification;
``u`` is the tilt setpoint as the relay produced it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import yaml
from numpy.typing import ArrayLike

from dynest.identification.classifier import Classifier, IdentificationError
from dynest.identification.identify import (
    IdentifiedLoop,
    IdentifyConfig,
    PdController,
    Provenance,
    identify_loop,
)
from dynest.identification.parameters import FoiptdModel, SoiptdModel
from dynest.identification.relay import MrftConfig

__all__ = [
    "BOX_KIND",
    "GAIN_SIGN",
    "IdentifiedLateral",
    "identify_lateral_loop",
    "lateral_classifier",
    "load_lateral_classifier",
]

BOX_KIND = "lateral"
GAIN_SIGN = {"x": -1, "y": 1}  # north from pitch (K < 0), east from roll (K > 0)
_PACKAGE = "dynest.identification"


def load_lateral_classifier(path: str | Path | None = None) -> Classifier:
    """The lateral classifier: the shipped one (package data) or the manifest at ``path``
    (``.yaml``, or the ``.onnx`` next to it). Refuses a manifest of another box."""
    if path is None:
        res = resources.files(_PACKAGE).joinpath("models", f"{BOX_KIND}.yaml")
        try:
            manifest = yaml.safe_load(res.read_text(encoding="utf-8"))
            model = resources.files(_PACKAGE).joinpath("models",
                                                       manifest["model_file"]).read_bytes()
        except (OSError, KeyError, TypeError, yaml.YAMLError) as exc:
            raise IdentificationError(f"cannot load the shipped lateral classifier: {exc}"
                                      ) from exc
        clf = Classifier(manifest, model, f"<package>/models/{BOX_KIND}.yaml")
    else:
        p = Path(path)
        clf = Classifier.load(p.with_suffix(".yaml") if p.suffix == ".onnx" else p)
    box = clf.manifest.get("box_kind", clf.manifest["training_ranges"]["box"].get("kind"))
    if box != BOX_KIND:
        raise IdentificationError(f"{clf.source}: not a lateral classifier (box {box!r})")
    return clf


def _check_sign(y_eff: np.ndarray, u: ArrayLike, gain_sign: int) -> None:
    """Refuse a run whose output moves with the relay as a loop of the other sign would.

    Under the MRFT the positive-gain output lags the relay by ``pi - arcsin(beta)`` (more
    than 90 deg, harmonic balance), so relay and output (detrended) correlate negatively;
    with the wrong ``gain_sign`` the correlation is positive. Checked on the last 80 % of the
    record; skipped when the data are not usable (the identification refuses those)."""
    u = np.asarray(u, dtype=float)
    if y_eff.ndim != 1 or u.shape != y_eff.shape or y_eff.size < 10:
        return
    y1, u1 = y_eff[y_eff.size // 5:], u[u.size // 5:]
    if not (np.all(np.isfinite(y1)) and np.all(np.isfinite(u1))):
        return
    k = np.arange(y1.size, dtype=float)
    y1 = y1 - np.polyval(np.polyfit(k, y1, 1), k)
    u1 = u1 - u1.mean()
    den = float(np.linalg.norm(y1) * np.linalg.norm(u1))
    if den > 0 and float(y1 @ u1) / den > 0.2:
        raise IdentificationError(
            f"the output moves with the relay as in a loop of the opposite sign: gain_sign "
            f"{gain_sign:+d} looks wrong for this run (x: {GAIN_SIGN['x']:+d}, "
            f"y: {GAIN_SIGN['y']:+d}; the relay must have run on gain_sign * y)")


_CACHE: list[Classifier] = []


def lateral_classifier() -> Classifier:
    """The shipped lateral classifier, loaded once."""
    if not _CACHE:
        _CACHE.append(load_lateral_classifier())
    return _CACHE[0]


@dataclass(frozen=True, slots=True)
class IdentifiedLateral:
    """A lateral loop: the FOIPTD of the parameters file (``K`` signed, ``T`` the drag lag,
    ``tau`` the total delay) and, apart, the closed inner loop's lag ``T_i``."""

    model: FoiptdModel
    inner_lag_s: float  # T_i, the closed attitude loop as a first-order lag
    cascade: SoiptdModel  # the identified process |K| e^{-tau s}/((T_i s+1)(T s+1) s)
    gain_sign: int
    controller: PdController  # the class's optimal PD, on the positive-gain loop
    provenance: Provenance

    def to_mapping(self) -> dict:
        """Plain YAML-ready mapping; ``model`` is the parameters-file entry of the axis."""
        loop = IdentifiedLoop(self.cascade, self.controller, self.provenance).to_mapping()
        return {"model": {k: float(v) for k, v in asdict(self.model).items()},
                "inner_lag_s": float(self.inner_lag_s), "gain_sign": int(self.gain_sign),
                "cascade": loop["model"], "controller": loop["controller"],
                "provenance": loop["provenance"]}


def identify_lateral_loop(y: ArrayLike, u: ArrayLike, dt_s: float, relay: MrftConfig, *,
                          gain_sign: int = 1, sign: ArrayLike | None = None,
                          input_bias: float | None = None,
                          classifier: Classifier | None = None,
                          config: IdentifyConfig = IdentifyConfig(),  # noqa: B008
                          force_class: int | None = None,
                          output_rate_hz: float | None = None) -> IdentifiedLateral:
    """Identify a lateral loop from one MRFT run on the tilt setpoint (module docstring).

    ``y``: measured position along the axis (m); ``u``: the relay's tilt setpoint (rad) as
    applied; ``gain_sign``: the loop's sign of ``K`` (:data:`GAIN_SIGN`; ``-1`` for ``x``),
    the relay having run on ``gain_sign * y``; ``sign``, ``input_bias``, ``config``,
    ``force_class``, ``output_rate_hz`` (the position stream's rate when slower than the
    relay's grid): as :func:`~dynest.identification.identify.identify_loop`. Refusals are
    :class:`~dynest.identification.classifier.IdentificationError` with the reason.
    """
    if gain_sign not in (1, -1):
        raise IdentificationError(f"gain_sign must be +1 or -1, got {gain_sign!r}")
    clf = classifier or lateral_classifier()
    box = clf.manifest.get("box_kind", clf.manifest["training_ranges"]["box"].get("kind"))
    if box != BOX_KIND:
        raise IdentificationError(f"{clf.source}: not a lateral classifier (box {box!r})")
    try:
        y_eff = gain_sign * np.asarray(y, dtype=float)
    except (TypeError, ValueError) as exc:
        raise IdentificationError(f"process output y is not numeric: {exc}") from exc
    _check_sign(y_eff, u, gain_sign)
    out = identify_loop(y_eff, u, dt_s, relay, sign=sign, input_bias=input_bias,
                        classifier=clf, config=config, force_class=force_class,
                        output_rate_hz=output_rate_hz)
    m = out.model
    t_i, t = min(m.T_prop_s, m.T_drag_s), max(m.T_prop_s, m.T_drag_s)
    if not (math.isfinite(m.K) and m.K > 0):
        raise IdentificationError(f"gain recovery failed (K = {m.K!r})")
    return IdentifiedLateral(model=FoiptdModel(gain_sign * m.K, t, m.tau_s), inner_lag_s=t_i,
                             cascade=SoiptdModel(m.K, t_i, t, m.tau_s), gain_sign=gain_sign,
                             controller=out.controller, provenance=out.provenance)
