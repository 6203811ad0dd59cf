"""Identify roll / pitch through body-rate setpoints: the autopilot's closed rate loop.

On stock ArduPilot (GUIDED, SET_ATTITUDE_TARGET with the attitude ignored) and PX4
(OFFBOARD) the roll / pitch relay drives the *body-rate setpoint*; the autopilot's rate
controller closes the loop, and the output is the Euler angle. The relay therefore sees the
closed rate loop times the integrator from rate to angle::

    G(s) = K wn^2 e^{-tau s} / ((s^2 + 2 zeta wn s + wn^2) s)

``K`` the closed loop's DC gain (1 for a rate loop that tracks its setpoint), ``wn`` and
``zeta`` its natural frequency and damping (underdamped loops with an overshoot are common
on real autopilots; ``zeta >= 1`` is the real-pole SOIPTD), ``tau`` the link, stream and loop
delays. Classes: :class:`~dynest.identification.keyset.RateBox`, shipped as
``identification/models/rate.yaml`` (manifest ``kind: rate_loop``, ``box_kind: rate``).
:func:`~dynest.identification.identify.identify_loop` does the work (classification, time
scale, exact gain by simulation under the same relay and output stream hold).

The identified model is for control (``J``): the optimal PD on the rate setpoint. The
open-loop model the filters use (mixer command -> attitude) is a different transfer function
and is recovered elsewhere, from the motor outputs recorded over the same cycles.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

from numpy.typing import ArrayLike

from dynest.identification.classifier import Classifier, IdentificationError
from dynest.identification.identify import (
    IdentifiedLoop,
    IdentifyConfig,
    PdController,
    Provenance,
    identify_loop,
)
from dynest.identification.processes import RateLoopModel
from dynest.identification.relay import MrftConfig

__all__ = [
    "BOX_KIND",
    "IdentifiedRateLoop",
    "identify_rate_loop",
    "load_rate_classifier",
    "rate_classifier",
]

BOX_KIND = "rate"
_PACKAGE = "dynest.identification"


def load_rate_classifier(path: str | Path | None = None) -> Classifier:
    """The rate-loop classifier: the shipped one (package data) or the manifest at ``path``
    (:meth:`Classifier.load_box`). Refuses a manifest of another box or form."""
    return Classifier.load_box(BOX_KIND, path, form="rate_loop")


def _check_box(clf: Classifier) -> None:
    box = clf.manifest.get("box_kind", clf.manifest["training_ranges"]["box"].get("kind"))
    if box != BOX_KIND or clf.form != "rate_loop":
        raise IdentificationError(f"{clf.source}: not a rate-loop classifier (box {box!r}, "
                                  f"kind {clf.form!r})")


_CACHE: list[Classifier] = []


def rate_classifier() -> Classifier:
    """The shipped rate-loop classifier, loaded once."""
    if not _CACHE:
        _CACHE.append(load_rate_classifier())
    return _CACHE[0]


@dataclass(frozen=True, slots=True)
class IdentifiedRateLoop:
    """A closed rate loop seen from its setpoint to the angle, its optimal PD (angle error ->
    rate setpoint, derivative on the measured angle) and the provenance."""

    model: RateLoopModel
    controller: PdController
    provenance: Provenance

    @property
    def bandwidth_rad_s(self) -> float:
        """-3 dB bandwidth of the closed rate loop (without the delay)."""
        z, wn = self.model.zeta, self.model.wn_rad_s
        a = 1 - 2 * z * z
        return float(wn * math.sqrt(a + math.sqrt(a * a + 1)))

    def to_mapping(self) -> dict:
        """Plain YAML-ready mapping (``model``: ``K``, ``wn_rad_s``, ``zeta``, ``tau_s``)."""
        loop = IdentifiedLoop(self.model, self.controller, self.provenance).to_mapping()
        return {"model": {k: float(v) for k, v in asdict(self.model).items()},
                "overshoot": float(self.model.overshoot),
                "bandwidth_rad_s": self.bandwidth_rad_s,
                "controller": loop["controller"], "provenance": loop["provenance"]}


def identify_rate_loop(y: ArrayLike, u: ArrayLike, dt_s: float, relay: MrftConfig, *,
                       sign: ArrayLike | None = None, input_bias: float | None = None,
                       classifier: Classifier | None = None,
                       config: IdentifyConfig = IdentifyConfig(),  # noqa: B008
                       force_class: int | None = None,
                       output_rate_hz: float | None = None,
                       stream_rate_hz: float | None = None) -> IdentifiedRateLoop:
    """Identify a closed rate loop from one MRFT run on the body-rate setpoint.

    ``y``: the measured Euler angle of the axis (rad, on the relay's grid); ``u``: the relay's
    body-rate setpoint (rad/s) as applied; ``output_rate_hz``: the attitude stream's rate
    when slower than the grid (e.g. 250 Hz). The rest as
    :func:`~dynest.identification.identify.identify_loop`; refusals are
    :class:`~dynest.identification.classifier.IdentificationError` with the reason.
    """
    clf = classifier or rate_classifier()
    _check_box(clf)
    out = identify_loop(y, u, dt_s, relay, sign=sign, input_bias=input_bias, classifier=clf,
                        config=config, force_class=force_class, output_rate_hz=output_rate_hz,
                        stream_rate_hz=stream_rate_hz)
    m = out.model
    if not isinstance(m, RateLoopModel) or not (math.isfinite(m.K) and m.K > 0):
        raise IdentificationError(f"gain recovery failed (model {m!r})")
    return IdentifiedRateLoop(model=m, controller=out.controller, provenance=out.provenance)
