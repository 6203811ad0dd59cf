"""Identified loops -> the parameters file (:func:`write_identified`): what the service writes
after an in-flight identification (``ServiceCore._write_results``) and ``dynest identify``
after an offline one, through the same atomic writer
(:func:`~dynest.identification.parameters.write_parameters`), with per-loop provenance
(``model: refined | class``, cycles, agreement, what the relay did not observe)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from dynest.companion.errors import ConfigError
from dynest.identification.parameters import (
    FoiptdLoopProvenance,
    FoiptdObserved,
    LoopsProvenance,
    Provenance,
    SoiptdLoopProvenance,
    SoiptdObserved,
    VehicleModel,
    write_parameters,
)

__all__ = ["LOOPS", "loop_provenance", "identified_model", "write_identified"]

LOOPS = ("roll", "pitch", "altitude", "x", "y")


def loop_provenance(o: Any, note: str = "") -> SoiptdLoopProvenance | FoiptdLoopProvenance:
    """One identified loop's provenance (``o``: a ``LoopOutcome`` with a model); ``note`` is
    appended to the classifier's ('; ' between)."""
    pv = getattr(o.identified, "provenance", None)
    agree = float(getattr(pv, "agreement", math.nan))
    how = (f"class {pv.class_index}" if getattr(pv, "class_index", -1) >= 0
           else f"{getattr(pv, 'method', 'fit')} (no class)")
    ref = getattr(o, "refined", None)
    text = (f"{how}, period {pv.period_s:.3f} s, amplitude {pv.amplitude:.3g}, {o.injection} "
            "injection" if pv is not None else o.injection)
    common = {"model": "class" if ref is None else "refined",
              "cycles": max(1, int((ref.cycles if ref is not None else 0)
                                   or getattr(pv, "cycles_used", 0) or o.cycles or 1)),
              "agreement": agree if math.isfinite(agree) else None,
              "note": f"{text}; {note}" if note else text}
    if o.loop in ("x", "y"):  # the drag pole lies far below the oscillation frequency
        obs = getattr(o.identified, "observed", None) or {}
        seen = {k: bool(obs.get(k, k != "T_s")) for k in ("K", "T_s", "tau_s")}
        return FoiptdLoopProvenance(observed=FoiptdObserved(**seen), **common)
    if ref is not None:  # what the fit's standard errors say it pinned
        follows = getattr(ref, "follows", None) or {}
        if follows:  # a parameter carried by a held one is a stand-in too: say which
            common["note"] += "; " + ", ".join(f"{k} follows the held {j}"
                                               for k, j in follows.items())
        return SoiptdLoopProvenance(
            observed=SoiptdObserved(**{k: bool(v) for k, v in ref.observed.items()}), **common)
    # a class pins K / T_drag and the response at the oscillation, not T_drag (nor K apart)
    return SoiptdLoopProvenance(observed=SoiptdObserved(K=False, T_drag_s=False), **common)


def identified_model(outcomes: Sequence[Any], prev: VehicleModel | None, *,
                     origin: str = "identified in flight",
                     loop_notes: Mapping[str, str] | None = None,
                     ) -> tuple[VehicleModel, LoopsProvenance]:
    """The model of the identified loops (``ok`` outcomes with a model; the last one per
    loop), the others from ``prev``; raises ConfigError when a loop is neither."""
    got = {o.loop: o for o in outcomes if o.ok and o.model is not None}
    missing = [lp for lp in LOOPS if lp not in got]
    if missing and prev is None:
        raise ConfigError(f"loops {missing} not identified and no stored parameters to "
                          "take them from: parameters file not written")
    notes = loop_notes or {}
    prov = {lp: loop_provenance(o, notes.get(lp, "")) for lp, o in got.items()}
    kw = {lp: got[lp].model if lp in got else getattr(prev, lp) for lp in LOOPS}
    for lp in ("x", "y"):  # an unseen lateral drag: keep the stored one, not a stand-in
        obs = getattr(getattr(got.get(lp), "identified", None), "observed", None) or {}
        if lp in got and prev is not None and obs.get("T_s") is False:
            m, t_prev = kw[lp], getattr(prev, lp).T_s
            kw[lp] = dataclasses.replace(m, K=m.K / m.T_s * t_prev, T_s=t_prev)
    unseen = [f"{lp}: {', '.join(p.unobserved)}" for lp, p in prov.items() if p.unobserved]
    model = VehicleModel(**kw, hover_command=getattr(prev, "hover_command", None),
                         airframe_mode=getattr(prev, "airframe_mode", None),
                         imu_noise=getattr(prev, "imu_noise", None),
                         position_noise=getattr(prev, "position_noise", None),
                         source="identified",
                         notes=f"{origin}: {sorted(got)}"
                         + (f"; from the previous file: {missing}" if missing else "")
                         + (f"; not observed by the relay (stand-ins for control, left to "
                            f"the filters' in-flight refinement): {'; '.join(unseen)}"
                            if unseen else ""))
    return model, LoopsProvenance(**prov)


def write_identified(outcomes: Sequence[Any], prev: VehicleModel | None, path: str | Path, *,
                     unix_time_s: float, vehicle_system_id: int | None = None,
                     autopilot_profile: str | None = None,
                     origin: str = "identified in flight",
                     loop_notes: Mapping[str, str] | None = None) -> tuple[Path, VehicleModel]:
    """:func:`identified_model` written atomically to ``path`` (``write_parameters``: the
    previous file kept as ``.prev``, a corrupt one never overwritten), dated
    ``unix_time_s``; returns the file and the model."""
    model, loops = identified_model(outcomes, prev, origin=origin, loop_notes=loop_notes)
    provenance = Provenance.at(unix_time_s, vehicle_system_id=vehicle_system_id,
                               autopilot_profile=autopilot_profile, loops=loops)
    return write_parameters(model, path, provenance), model
