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

**Two routes.** :func:`identify_lateral_loop` classifies steady relay cycles (the class
route: in calm air). :func:`identify_lateral_fit` fits the recorded streams instead and needs
no steady cycles (:mod:`~dynest.identification.lateral_fit`: the closed attitude loop from
commanded to measured tilt, ``K / T = g`` checked by a tilt-to-position fit, ``T`` only when
the data pin it); it is what the product uses
(:func:`dynest.identification.plan.identify_record`): in the simulator's default gusts the
position cycles of the relay never became steady within 30 s on either preset.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from dynest.identification.classifier import Classifier, IdentificationError
from dynest.identification.identify import (
    IdentifiedLoop,
    IdentifyConfig,
    PdController,
    Provenance,
    identify_loop,
)
from dynest.identification.lateral_fit import (
    InnerLoopFit,
    LateralFitConfig,
    TranslationFit,
    fit_inner_loop,
    fit_translation,
)
from dynest.identification.parameters import FoiptdModel, SoiptdModel
from dynest.identification.relay import MrftConfig

__all__ = [
    "BOX_KIND",
    "GAIN_SIGN",
    "IdentifiedLateral",
    "LateralFitProvenance",
    "identify_lateral_fit",
    "identify_lateral_loop",
    "lateral_classifier",
    "load_lateral_classifier",
]

BOX_KIND = "lateral"
_G = 9.80665
GAIN_SIGN = {"x": -1, "y": 1}  # north from pitch (K < 0), east from roll (K > 0)
_PACKAGE = "dynest.identification"


def load_lateral_classifier(path: str | Path | None = None) -> Classifier:
    """The lateral classifier: the shipped one (package data) or the manifest at ``path``
    (:meth:`Classifier.load_box`). Refuses a manifest of another box."""
    return Classifier.load_box(BOX_KIND, path)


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
    provenance: Provenance | LateralFitProvenance
    # which parameters the data pinned (the fit route; None: the class route, all from
    # the class); a False one is a stand-in for control, not a measurement
    observed: dict | None = None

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


# --------------------------------------------------------------- the fit route (no classes)
@dataclass(frozen=True, slots=True)
class LateralFitProvenance:
    """Where a fitted lateral model came from (:func:`identify_lateral_fit`); the fields the
    status and the benches read of a class provenance, plus both fits."""

    inner: InnerLoopFit
    translation: TranslationFit
    observed: dict
    cycles_used: int  # relay cycles fitted
    period_s: float  # median over them
    amplitude: float  # median half peak-to-peak of the position, m
    budget_done: bool  # the experiment ended on its excitation budget (not steady)
    method: str = "fit"
    classifier: str = ""
    class_index: int = -1  # no class: fitted
    cycle_classes: tuple[int, ...] = ()
    agreement: float = math.nan
    cycles_to_steady: int = 0


def identify_lateral_fit(record, *, beta: float | None = None,
                         config: LateralFitConfig = LateralFitConfig()  # noqa: B008
                         ) -> IdentifiedLateral:
    """Identify a lateral loop from its :class:`~dynest.identification.experiment.
    ExperimentRecord` by the two fits of :mod:`~dynest.identification.lateral_fit` (no
    steady cycles needed): the closed attitude loop from the commanded to the measured tilt,
    ``K / T`` and ``T`` from the measured tilt to the position. ``T`` not observed: the
    model takes ``config.t_unobserved_s`` and ``observed["T_s"]`` (and ``["K"]``, ``K =
    (K / T) T``) is False. The controller is the optimal PD (beta ``beta``, default the
    record's relay's) of the cascade ``|K| k_i e^{-(tau_i + tau_p) s} / ((T_i s + 1)(T s +
    1) s)``. Refusals are :class:`IdentificationError` with the reason."""
    from dynest.identification.keyset import sorted_optimal_pd
    from dynest.identification.processes import SoiptdBatch
    from dynest.identification.tuning import TuningConfig

    if record.loop not in GAIN_SIGN:
        raise IdentificationError(f"not a lateral record (loop {record.loop!r})")
    tilt = np.asarray(record.tilt_series, dtype=float)
    out = np.asarray(record.output_series, dtype=float)
    if tilt.shape[0] < 10 or out.shape[0] < 10:
        raise IdentificationError("the record has no tilt or position series (x / y need both)")
    sign = np.asarray(record.sign)
    ups = np.nonzero((sign[:-1] < 0) & (sign[1:] > 0))[0] + 1
    ups = ups[config.skip_cycles:]
    if ups.size < config.min_cycles + 1:
        raise IdentificationError(f"{max(0, ups.size - 1)} relay cycles after the start-up; "
                                  f"the lateral fit needs {config.min_cycles}")
    t_grid0 = record.t_start_us * 1e-6
    app = np.asarray(record.applied_series, dtype=float).reshape(-1, 2)
    if app.shape[0] < 10:
        raise IdentificationError("the record has no tilt-command series (x / y need it)")
    t_cmd, cmd = app[:, 0] * 1e-6, app[:, 1]
    col = 2 if record.loop == "x" else 1  # pitch drives x, roll drives y
    t_tilt = tilt[:, 0] * 1e-6
    inner = fit_inner_loop(t_cmd, cmd, t_tilt, tilt[:, col], config)
    bounds = t_grid0 + ups * record.dt_s
    tr = fit_translation(t_tilt, tilt[:, col], out[:, 0] * 1e-6, out[:, 1], bounds, config)
    gain_sign = GAIN_SIGN[record.loop]
    # K / T: a tilt theta with the altitude held accelerates g tan(theta) (the thrust
    # balances the weight), so K / T = g about level; the fitted kappa only checks it (in
    # gusts its error is several of its standard errors: the gust is not piecewise linear)
    kappa = gain_sign * _G
    rel_k = tr.kappa_observed_rel_se
    if tr.kappa * gain_sign <= 0 or (rel_k <= 2 * config.max_rel_se and abs(
            tr.kappa / kappa - 1.0) > config.max_kappa_mismatch):
        raise IdentificationError(
            f"the tilt does not drive the position as a held-altitude multirotor's: K / T "
            f"fitted {tr.kappa:.3g} m/s^2 per rad (relative standard error {rel_k:.2g}), "
            f"expected {kappa:+.3g} (gain sign {gain_sign:+d}); check the axis mapping and "
            f"the altitude hold")
    per = np.diff(ups) * record.dt_s
    w0 = 2.0 * math.pi / float(np.median(per))
    # the drag pole counts as seen when its fit is tight and it turns the phase at the
    # oscillation by at least min_drag_phase_deg over T's 2-sigma interval, not at the fitted
    # T alone (else the gust knots absorb it: a fitted T 2.5x too short passed at its own
    # value, 15.5 deg; heavy_4kg y behind ArduPilot, seed 1, J 1.65)
    t_fit = 1.0 / tr.inv_t if tr.inv_t > 0 else math.inf
    t_hi = t_fit * (1.0 + 2.0 * tr.t_rel_se)
    t_seen = bool(tr.t_rel_se <= config.max_rel_se and math.degrees(
        math.atan(1.0 / (w0 * t_hi))) >= config.min_drag_phase_deg)
    t_c = t_fit if t_seen else config.t_unobserved_s
    observed = {"K_over_T": True, "T_s": t_seen, "K": t_seen,
                "inner_lag_s": bool(inner.std_errors.get("lag_s", math.inf)
                                    <= config.max_rel_se * inner.lag_s)}
    tau = inner.delay_s + tr.latency_s
    k_casc = _G * inner.gain * t_c
    t1, t2 = sorted((inner.lag_s, t_c))
    cascade = SoiptdModel(k_casc, t1, t2, max(tau, 1e-4))
    b = float(record.relay.beta if beta is None else beta)
    pd = sorted_optimal_pd(SoiptdBatch.from_models([cascade]), TuningConfig(
        beta_distinguishing=b))
    if not (math.isfinite(float(pd.kc[0])) and float(pd.kc[0]) > 0):
        raise IdentificationError("no stabilising PD for the fitted cascade")
    ctrl = PdController(kc=float(pd.kc[0]), td_s=float(pd.td_s[0]), kc_n=float(pd.kc_n[0]),
                        td_n=float(pd.td_n[0]), beta=float(pd.beta[0]),
                        phase_margin_deg=math.degrees(float(pd.phase_margin_rad[0])))
    y = np.asarray(record.y)
    amps = [0.5 * float(np.ptp(y[a:c])) for a, c in zip(ups[:-1], ups[1:], strict=True)]
    prov = LateralFitProvenance(inner=inner, translation=tr, observed=observed,
                                cycles_used=int(ups.size - 1), period_s=float(np.median(per)),
                                amplitude=float(np.median(amps)),
                                budget_done=bool(getattr(record, "budget_done", False)))
    return IdentifiedLateral(model=FoiptdModel(kappa * t_c, t_c, max(tau, 1e-4)),
                             inner_lag_s=inner.lag_s, cascade=cascade, gain_sign=gain_sign,
                             controller=ctrl, provenance=prov, observed=observed)
