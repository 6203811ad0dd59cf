"""x / y in wind: the gust feedforward's observer (identification/lateral_observer.py), the
excitation budget of the experiment, and the lateral fit (identification/lateral_fit.py,
lateral.identify_lateral_fit) on a seeded simulated lateral loop with gusts."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from dynest.companion.errors import ConfigError
from dynest.companion.samples import AttitudeSample, PositionSample
from dynest.identification.classifier import IdentificationError
from dynest.identification.experiment import (
    AttitudeSetpoint,
    ExperimentConfig,
    MrftExperiment,
    Phase,
    Release,
    euler_from_quat,
    quat_from_euler,
)
from dynest.identification.lateral import identify_lateral_fit, lateral_classifier
from dynest.identification.lateral_fit import LateralFitConfig, fit_inner_loop
from dynest.identification.lateral_observer import LateralObserver, abg_gains, tilt_acceleration
from dynest.identification.plan import (
    LATERAL_EXCITE_BUDGET_S,
    LoopPlan,
    experiment_config,
    identify_record,
)

G = 9.80665


def test_abg_gains_put_all_error_poles_at_theta():
    for dt, bw in ((0.1, 4.0), (1 / 300, 4.0)):
        th = math.exp(-bw * dt)
        a, b, c = abg_gains(th)
        f = np.array([[1, dt, dt * dt / 2], [0, 1, dt], [0, 0, 1]])
        gain = np.array([[a], [b / dt], [2 * c / dt ** 2]])
        eig = np.linalg.eigvals((np.eye(3) - gain @ np.array([[1.0, 0, 0]])) @ f)
        np.testing.assert_allclose(eig.real, th, atol=1e-4)
        assert np.max(np.abs(eig.imag)) < 1e-4


def test_tilt_acceleration_signs():
    # nose up accelerates south (-x), right wing down accelerates east (+y), yaw ignored
    q = quat_from_euler(0.0, 0.1, 0.0)
    assert tilt_acceleration(q, 0) == pytest.approx(-G * math.tan(0.1), rel=1e-9)
    assert tilt_acceleration(q, 1) == pytest.approx(0.0, abs=1e-12)
    q = quat_from_euler(0.1, 0.0, 0.0)
    assert tilt_acceleration(q, 1) == pytest.approx(G * math.tan(0.1), rel=1e-9)


@pytest.mark.parametrize("rate_hz", [300.0, 10.0])
def test_observer_recovers_a_disturbance_at_any_position_rate(rate_hz):
    # p'' = a_tilt + d with a constant tilt and a step of d: the observer follows d
    obs = LateralObserver(0, 4.0)
    q = quat_from_euler(0.0, 0.05, 0.0)
    a_tilt = tilt_acceleration(q, 0)
    p = v = 0.0
    dt = 0.001
    step = int(round(1000 / rate_hz))
    for k in range(6000):
        t_us = k * 1000
        d = 0.0 if k < 1000 else 0.7
        obs.on_attitude(t_us, q)
        if k % step == 0:
            obs.on_position(t_us, p)
        v += (a_tilt + d) * dt
        p += v * dt
    assert obs.disturbance == pytest.approx(0.7, abs=0.02)


# ------------------------------------------------------------- a simulated lateral loop
INNER_LAG_S, INNER_DELAY_S, DRAG_T_S = 0.1, 0.035, 1.16


def _fly_x(exp: MrftExperiment, *, pos_hz: float = 300.0, gust_std: float = 0.5,
           seed: int = 0, t_max_s: float = 20.0):
    """The x loop in closed loop with a lateral plant at 1 kHz: the autopilot's attitude
    loop (first-order lag + delay), ``x'' = -g tan(pitch) - (x' - w) / T`` with a seeded
    Gauss-Markov gust ``w`` (std ``gust_std``, 2 s); before the relay a PD position hold
    flies it. Attitude samples at 250 Hz, position at ``pos_hz``."""
    rng = np.random.default_rng(seed)
    dt = 0.001
    nd = int(round(INNER_DELAY_S / dt))
    phi = math.exp(-dt / 2.0)
    w = gust_std * rng.standard_normal()
    x = v = pitch = 0.0
    cmd_buf = [0.0] * (nd + 1)
    pos_step = int(round(1000 / pos_hz))
    cmd = 0.0
    for k in range(int(t_max_s / dt)):
        t_us = k * 1000
        if k % 4 == 0:
            exp.step(AttitudeSample(t_us, quat_from_euler(0.0, pitch, 0.0)))
        if k % pos_step == 0:
            out = exp.step(PositionSample(t_us, (x, 0.0, -1.0)))
            if isinstance(out, Release):
                break
            if isinstance(out, AttitudeSetpoint):
                cmd = euler_from_quat(out.q_ned_from_body)[1]
            else:  # the autopilot's position hold: a = -1.0 x - 1.5 v
                cmd = math.atan((1.0 * x + 1.5 * v) / G)
        cmd_buf.append(cmd)
        pitch += (cmd_buf.pop(0) - pitch) * dt / INNER_LAG_S
        w = phi * w + gust_std * math.sqrt(1 - phi * phi) * rng.standard_normal()
        v += (-G * math.tan(pitch) - (v - w) / DRAG_T_S) * dt
        x += v * dt
    return exp


def _x_config(**kw):
    return experiment_config(LoopPlan("x", "attitude", 0.1), lateral_classifier(), **kw)


@pytest.fixture(scope="module")
def x_gusty():
    return _fly_x(MrftExperiment(_x_config()))


def test_budget_ends_the_lateral_relay_at_a_cycle_end(x_gusty):
    exp = x_gusty
    assert exp.phase == Phase.DONE, exp.reason
    rec = exp.record()
    first_up = int(np.nonzero((rec.sign[:-1] < 0) & (rec.sign[1:] > 0))[0][0]) + 1
    assert rec.budget_done and rec.window_start == first_up - 1  # every cycle in
    assert LATERAL_EXCITE_BUDGET_S <= rec.excite_s <= 1.5 * LATERAL_EXCITE_BUDGET_S
    assert rec.sign[-2] < 0 < rec.sign[-1]  # the last sample is a -h -> +h switch
    assert rec.cycles >= exp.config.budget_min_cycles
    # the applied tilt series: trim + loop_sign u (+ feedforward), inside the envelope
    app = rec.applied_series
    assert app.shape[0] > 100 and np.all(np.diff(app[:, 0]) > 0)
    lim = exp.config.envelope.max_angle_rad - exp.config.tilt_command_margin_rad
    assert np.max(np.abs(app[:, 1])) <= lim + 1e-12
    assert rec.tilt_series.shape[1] == 3 and rec.tilt_series.shape[0] > 100


def test_lateral_fit_recovers_the_inner_loop_and_says_t_is_not_seen(x_gusty):
    rec = x_gusty.record()
    ident = identify_lateral_fit(rec, beta=lateral_classifier().beta)
    inner = ident.provenance.inner
    assert inner.lag_s == pytest.approx(INNER_LAG_S, rel=0.15)
    # the position latency of the relay's answer (a 300 Hz sample) is in the loop too
    assert inner.delay_s == pytest.approx(INNER_DELAY_S, abs=0.008)
    assert inner.gain == pytest.approx(1.0, abs=0.03)
    # the fitted K / T checks the physics (kappa = -g on x), the model carries -g
    assert ident.provenance.translation.kappa == pytest.approx(-G, rel=0.3)
    assert ident.model.K / ident.model.T_s == pytest.approx(-G, rel=1e-12)
    assert ident.observed == {"K_over_T": True, "T_s": False, "K": False,
                              "inner_lag_s": ident.observed["inner_lag_s"]}
    assert ident.model.T_s == LateralFitConfig().t_unobserved_s
    assert ident.cascade.T_prop_s == pytest.approx(inner.lag_s)
    assert ident.controller.kc > 0 and ident.controller.td_s > 0


def test_identify_record_reports_what_was_not_observed(x_gusty):
    out = identify_record(LoopPlan("x", "attitude", 0.1), x_gusty.record())
    assert out.ok, out.reason
    s = out.summary()
    assert s["observed"]["T_s"] is False and s["observed"]["K_over_T"] is True
    assert s["model"]["K"] < 0 and s["class_index"] == -1


def test_slow_position_source_gives_the_same_inner_loop():
    exp = _fly_x(MrftExperiment(_x_config(envelope=dataclasses.replace(
        _x_config().envelope, max_sample_gap_s=0.35))), pos_hz=10.0, seed=1)
    assert exp.phase == Phase.DONE, exp.reason
    inner = identify_lateral_fit(exp.record()).provenance.inner
    assert inner.lag_s == pytest.approx(INNER_LAG_S, rel=0.2)
    assert inner.delay_s == pytest.approx(INNER_DELAY_S, abs=0.012)


def test_gust_feedforward_leans_into_a_step_of_wind():
    # a steady push north (+x) after the start: the feedforward pitches up (nose up
    # accelerates south) by about d / g, and off by config it stays level; a push east on
    # the x loop: the other axis' hold gets -d / g of (world) acceleration
    def lean(bw, axis=0):
        exp = MrftExperiment(_x_config(disturbance_ff_bw_rad_s=bw, excite_budget_s=0.0))
        t = 0
        while exp.phase == Phase.SETTLE:
            exp.step(AttitudeSample(t, quat_from_euler(0.0, 0.0, 0.0)))
            exp.step(PositionSample(t, (0.0, 0.0, -1.0)))
            t += 4000
        x = v = 0.0
        for _ in range(500):  # 2 s of a 0.5 m/s^2 push, the vehicle level
            t += 4000
            v += 0.5 * 0.004
            x += v * 0.004
            exp.step(AttitudeSample(t, quat_from_euler(0.0, 0.0, 0.0)))
            exp.step(PositionSample(t, (x, 0.0, -1.0) if axis == 0 else (0.0, x, -1.0)))
        return exp._ff if axis == 0 else exp._ff_off
    assert lean(4.0) == pytest.approx(0.5 / G, rel=0.1)
    assert lean(4.0, axis=1) == pytest.approx(-0.5 / G, rel=0.1)
    assert lean(0.0) == 0.0 and lean(0.0, axis=1) == 0.0


def test_lateral_options_are_refused_on_other_loops():
    relay = lateral_classifier().relay
    with pytest.raises(ConfigError, match="lateral"):
        ExperimentConfig.for_loop("roll", relay, excite_budget_s=5.0)
    with pytest.raises(ConfigError, match="lateral"):
        ExperimentConfig.for_loop("altitude", relay, disturbance_ff_bw_rad_s=4.0)


def test_inner_fit_refuses_a_tilt_that_does_not_follow():
    t = np.arange(2000) * 0.001
    cmd = np.where((t % 0.5) < 0.25, 0.1, -0.1)
    with pytest.raises(IdentificationError, match="does not follow"):
        fit_inner_loop(t, cmd, t, -0.5 * cmd)
