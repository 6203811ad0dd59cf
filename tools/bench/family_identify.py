"""The in-flight identification flown against one member of the vehicle family, for the
family bench (``dynest bench accuracy --family N``): the service (``FlightRig`` over real
loopback UDP, ``loopback`` personality, the member's own world with every disturbance on, no
parameters file: a first flight) hovers, is asked to identify, and flies the relay tests of
all five loops (:func:`~dynest.tools.bench.identify_flight.fly_identification`, with the
trigger retried while the service refuses it because the gusts move the vehicle faster than
its hover check allows).

The model the filters then run on is what the service writes after a first flight
(:func:`~dynest.companion.results.identified_model` without a previous file: the identified
loops, the relay's stand-ins where it did not observe a parameter); a loop the service did not
identify takes the member's TRUE lumped model (said so per loop in the report: a first flight
would have written no file at all)."""

from __future__ import annotations

import asyncio
import dataclasses
import math
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["compose_identified_model", "identify_member", "TRIGGER_RETRY_S"]

TRIGGER_RETRY_S = 30.0  # simulated seconds of hover in which the trigger is retried
_RETRY_EVERY_S = 0.5


def compose_identified_model(outcomes: Sequence[Any], true_model) -> tuple[Any, dict]:
    """``(VehicleModel, per-loop report)``: the identified loops' models as a first flight
    writes them (no previous file), the true model for the others."""
    from dynest.companion.results import LOOPS, loop_provenance
    from dynest.identification.parameters import LoopsProvenance, Provenance

    got = {o.loop: o for o in outcomes if o.ok and o.model is not None}
    failed = {o.loop: (o.reason or "not identified") for o in outcomes
              if o.loop not in got}
    kw, report, prov = {}, {}, {}
    for lp in LOOPS:
        if lp in got:
            kw[lp] = got[lp].model
            pv = prov[lp] = loop_provenance(got[lp])
            report[lp] = {"source": "identified", "model": dataclasses.asdict(kw[lp]),
                          "true": dataclasses.asdict(getattr(true_model, lp)),
                          "unobserved": list(pv.unobserved)}
        else:
            kw[lp] = getattr(true_model, lp)
            report[lp] = {"source": "true (identification failed)",
                          "reason": failed.get(lp, "not run")}
    # the provenance says what the relay observed (the filters' refinement reads it); dated
    # at the epoch: the bench reads no clock into a model
    model = dataclasses.replace(true_model, **kw, hover_command=None, source="identified",
                                notes="family bench: identified in flight "
                                f"{sorted(got)}; true for {sorted(set(LOOPS) - set(got))}",
                                provenance=Provenance.at(0.0, autopilot_profile="loopback",
                                                         loops=LoopsProvenance(**prov)))
    return model, report


async def _fly(rig, limit_s: float) -> dict[str, Any]:
    from dynest.tools.bench.identify_flight import HOVER_S

    await rig.run(HOVER_S)
    tries, reason, ok = 0, "", False
    t_end = rig.now() + TRIGGER_RETRY_S
    while True:
        tries += 1
        ok, reason = rig.core.request_identification("bench")
        if ok or rig.now() >= t_end:
            break
        await rig.run(_RETRY_EVERY_S)
    if not ok:
        return {"started": False, "reason": reason, "trigger_tries": tries, "outcomes": []}
    t0 = rig.now()
    ident = rig.core.ident
    await rig.run(limit_s, until=lambda: not ident.active)
    if ident.active:
        rig.core.abort_identification(f"bench limit {limit_s:g} s")
        await rig.run(0.5)
    return {"started": True, "reason": ident.reason or None, "trigger_tries": tries,
            "trigger_t_s": round(t0, 2), "flight_s": round(rig.now() - t0, 2),
            "outcomes": list(ident.outcomes)}


def identify_member(cfg, true_model, *, limit_s: float | None = None
                    ) -> tuple[Any, dict[str, Any]]:
    """Fly the identification against ``cfg`` (a member's :class:`SimConfig`); returns the
    model the filters use (:func:`compose_identified_model`) and the report."""
    from dynest.tools.bench.flight_rig import FlightRig
    from dynest.tools.bench.identify_flight import LIMIT_S

    r = dataclasses.replace
    cfg = r(cfg, time_scale=0.0, truth=r(cfg.truth, enabled=False),
            mavlink=r(cfg.mavlink, personality="loopback"))
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        params = Path(tmp) / "parameters.yaml"

        async def main():
            async with FlightRig(cfg, {"parameters_file": str(params)}) as rig:
                return await _fly(rig, LIMIT_S if limit_s is None else limit_s)

        fl = asyncio.run(main())
        written = params.exists()
    model, loops = compose_identified_model(fl["outcomes"], true_model)
    n_ok = sum(1 for v in loops.values() if v["source"] == "identified")
    info = {"used": n_ok > 0, "personality": "loopback", "started": fl["started"],
            "reason": fl["reason"], "trigger_tries": fl["trigger_tries"],
            "flight_s": fl.get("flight_s"), "loops_identified": n_ok,
            "parameters_file_written": written, "loops": loops,
            "wall_s": round(time.perf_counter() - t0, 2)}
    for v in loops.values():
        if v["source"] == "identified":
            errs = {k: (v["model"][k] / v["true"][k] - 1.0)
                    for k in v["model"] if isinstance(v["true"].get(k), float)
                    and v["true"][k] != 0.0 and math.isfinite(v["model"][k])}
            v["rel_errors"] = {k: round(e, 4) for k, e in errs.items()}
    return model, info
