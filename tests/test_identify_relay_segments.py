"""Relay-like segments found in data without markers (identification/relay_segments.py), and
the data route of ``dynest identify`` (companion/identify_log.py ``data_segments``).

Synthetic runs: a roll-like SOIPTD under the product's own fixed-rate MRFT
(``simulate_mrft``, 250 Hz output on the 1 kHz grid) at the attitude classifier's beta (-0.8)
and at the altitude classifier's (-0.3), embedded in a quiet hover of the same input; the
detector finds the one run, its cycles, ``h`` and trim, and estimates beta from the switching
points (within 0.1 of the relay's); a run at a beta the classifier was not trained at is
refused naming both.
"""

from __future__ import annotations

import numpy as np
import pytest

from dynest.identification.plan import LoopPlan, classifier_for, identify_record
from dynest.identification.processes import SoiptdBatch
from dynest.identification.relay import MrftConfig, simulate_mrft
from dynest.identification.relay_segments import (
    align_switches,
    check_output,
    find_relay_runs,
    on_grid,
    record_from_run,
)

DT = 1e-3
TRIM = 0.02


def _flight(beta: float, seed: int = 4):
    """1 s quiet, 6 s of relay, 1 s quiet: the product's fixed-rate relay on a 1 kHz grid
    with the output measured at 250 Hz (ticks 0, 4, 8, ...); the input as the motor outputs
    show it (what the plant received: the relay's output from each measurement on, trim
    added, PWM-quantised to 1e-3), the output with 1e-4 rad noise."""
    clf = classifier_for("soiptd")
    cfg = MrftConfig(**{**{f: getattr(clf.relay, f) for f in clf.relay.__slots__},
                        "beta": beta, "h": 0.1})
    tr = simulate_mrft(SoiptdBatch.of(300.0, 0.03, 0.6, 0.005), cfg, DT, 6000,
                       output_rate_hz=250.0)
    rng = np.random.default_rng(seed)
    quiet = np.zeros(1000)
    held = tr.u[0][(np.arange(6000) // 4) * 4]
    u = np.concatenate([quiet, held, quiet]) + TRIM
    u = np.round(u * 1000) / 1000 + rng.normal(0, 2e-4, u.size)
    y = np.concatenate([quiet + tr.y[0, 0], tr.y[0], quiet + tr.y[0, -1]])
    y = y + rng.normal(0, 1e-4, y.size)
    return u, y, tr


def test_on_grid_holds_back_or_ahead():
    t = np.array([0, 4000, 8000])
    v = np.array([1.0, 2.0, 3.0])
    ticks = np.arange(0, 9000, 1000)
    assert on_grid(t, v, ticks).tolist() == [1, 1, 1, 1, 2, 2, 2, 2, 3]
    ahead = on_grid(t, v, np.arange(0, 10_000, 1000), ahead=True)
    assert ahead[:9].tolist() == [1, 2, 2, 2, 2, 3, 3, 3, 3] and np.isnan(ahead[9])


def test_align_switches_moves_a_switch_to_its_output_samples_first_tick():
    ticks = np.arange(0, 20_000, 1000)
    t_out = np.arange(0, 20_000, 4000)  # a 250 Hz output on a 1 kHz grid
    sign = np.array([-1] * 10 + [1] * 10)  # seen in the input at 10 ms (sample at 8 ms)
    got = align_switches(sign, ticks, t_out)
    assert np.flatnonzero(np.diff(got))[0] + 1 == 5  # the ticks after the 4 ms sample


@pytest.mark.parametrize("beta", [-0.8, -0.3])
def test_the_run_is_found_and_its_beta_estimated(beta):
    u, y, tr = _flight(beta)
    runs = find_relay_runs(u, DT)
    assert len(runs) == 1
    run = runs[0]
    assert 1000 <= run.i0 < 1400 and 6500 < run.i1 <= 7000
    assert run.h == pytest.approx(0.1, abs=0.003) and run.trim == pytest.approx(TRIM, abs=0.01)
    assert run.cycles >= 10
    seg_u = u[run.i0:run.i1]
    sign = np.where(seg_u >= run.trim, 1, -1)
    yd, b, why = check_output(y[run.i0:run.i1], sign, run, DT)
    assert why == "" and b == pytest.approx(beta, abs=0.1)


def test_a_quiet_input_or_a_quiet_output_has_no_run():
    rng = np.random.default_rng(1)
    assert find_relay_runs(TRIM + rng.normal(0, 2e-4, 8000), DT) == []
    u, y, _ = _flight(-0.8)
    run = find_relay_runs(u, DT)[0]
    flat = np.full(run.i1 - run.i0, 0.1) + rng.normal(0, 1e-4, run.i1 - run.i0)
    sign = np.where(u[run.i0:run.i1] >= run.trim, 1, -1)
    yd, _, why = check_output(flat, sign, run, DT)
    assert yd is None and "does not oscillate" in why


def test_a_detected_run_is_identified_with_the_products_classifier():
    u, y, tr = _flight(-0.8)
    run = find_relay_runs(u, DT)[0]
    clf = classifier_for("soiptd")
    seg_u = u[run.i0:run.i1]
    ticks = np.arange(run.i0, run.i1) * 1000.0
    # the switches where the relay made them: on the first tick after the measurement
    # before the one the input's step follows (250 Hz measurements at ticks 0, 4, ...)
    t_out = np.arange(0, u.size, 4) * 1000.0
    sign = align_switches(np.where(seg_u >= run.trim, 1, -1), ticks, t_out)
    yd, beta, _ = check_output(y[run.i0:run.i1], sign, run, DT)
    rec = record_from_run("roll", run, ticks, yd, seg_u, clf.relay, DT, beta=clf.beta,
                          sign=sign, peak_band_fraction=clf.peak_band_fraction)
    assert np.all(np.abs(np.abs(rec.u) - 0.1) < 0.02)  # two levels (bias compensation)
    out = identify_record(LoopPlan("roll", "actuator", run.h), rec, refine=False)
    assert out.ok, out.reason
    # the process was 300 / ((0.03 s + 1)(0.6 s + 1) s) e^{-0.005 s}: the class model's
    # acceleration per command K / T_drag within 25 % (a class of the box, not a fit)
    m = out.class_model
    assert m.K / m.T_drag_s == pytest.approx(300.0 / 0.6, rel=0.25)


def _series(beta: float):
    """The synthetic flight as the decoded streams of a log: motor-output commands at 1 kHz,
    attitude at 250 Hz (no markers: a relay test dynest did not run)."""
    from dynest.companion.identify_log import SampleSeries
    from dynest.companion.samples import AttitudeSample, make_command_sample
    from dynest.filters.quat import quat_from_euler

    u, y, _ = _flight(beta)
    s = SampleSeries()
    t0 = 5_000_000
    for k in range(u.size):
        t = t0 + k * 1000
        s.on_sample(t * 1e-6, make_command_sample(t, 0.5, float(u[k]), 0.0, 0.0))
        if k % 4 == 0:
            s.on_sample(t * 1e-6, AttitudeSample(t, quat_from_euler(float(y[k]), 0.0, 0.0)))
    return s


def test_the_data_route_identifies_a_foreign_relay_and_refuses_another_beta():
    from dynest.companion.identify_log import data_segments

    [seg] = data_segments(_series(-0.8), refine=False)
    assert seg.found_by == "relay detection" and seg.loop == "roll", seg.summary()
    assert seg.ok, seg.reason
    m = seg.outcome.class_model
    assert m.K / m.T_drag_s == pytest.approx(300.0 / 0.6, rel=0.25)
    assert 5.9 < seg.t_start_s < 6.5 and seg.t_end_s < 12.0
    [seg] = data_segments(_series(-0.3), refine=False)
    assert not seg.ok
    import re

    got = float(re.search(r"beta is (-?[0-9.]+)", seg.reason).group(1))
    assert got == pytest.approx(-0.3, abs=0.1) and "trained at -0.8" in seg.reason


def _dataflash_with_relay(beta: float) -> bytes:
    """An ArduCopter-style DataFlash log of the synthetic flight: IMU 1 kHz, ATT and RCOU
    at 250 Hz (fast attitude logging), the PWM range and motor functions in PARM; no
    markers (a relay test dynest did not run)."""
    from _replay_logs import DataFlashWriter

    from dynest.tools.sim.vehicle.layout import mix

    u, y, _ = _flight(beta)
    w = DataFlashWriter()
    t0 = 20_000_000
    for n, v in (("MOT_PWM_MIN", 1000), ("MOT_PWM_MAX", 2000), ("SERVO1_FUNCTION", 33),
                 ("SERVO2_FUNCTION", 34), ("SERVO3_FUNCTION", 35), ("SERVO4_FUNCTION", 36)):
        w.add("PARM", t0, n, v, v)
    for k in range(u.size):
        t = t0 + k * 1000
        w.add("IMU", t, 0, 0.0, 0.0, 0.0, 0.0, 0.0, -9.81)
        if k % 4 == 0:
            r = float(np.degrees(y[k]))
            w.add("ATT", t, r, r, 0.0, 0.0, 0.0, 0.0)
            pwm = [1000.0 + 1000.0 * m for m in mix(0.5, float(u[k]), 0.0, 0.0)]
            w.add("RCOU", t, *pwm, *([0] * 10))
    return w.bytes()


def test_a_dataflash_log_of_a_foreign_relay_is_identified_by_detection(tmp_path):
    from dynest.companion.settings import service_from_mapping
    from dynest.tools.replay.identify import identify_log

    p = tmp_path / "relay.bin"
    p.write_bytes(_dataflash_with_relay(-0.8))
    res = identify_log(p, service_from_mapping({}), refine=False)
    assert res.format == "dataflash" and res.profile == "ardupilot"
    [seg] = res.segments
    assert seg.found_by == "relay detection" and seg.loop == "roll" and seg.ok, seg.reason
    m = seg.outcome.class_model
    assert m.K / m.T_drag_s == pytest.approx(300.0 / 0.6, rel=0.25)
    assert seg.h == pytest.approx(0.1, abs=0.003)


@pytest.mark.parametrize("fmt", ["bin", "ulg"])
def test_autopilot_logs_without_a_relay_are_a_clear_message(tmp_path, capsys, fmt):
    from _replay_logs import dataflash_log, simulate, ulog_log

    from dynest.tools.cli import main

    if fmt == "ulg":
        pytest.importorskip("pyulog")
    f = simulate()
    p = tmp_path / f"hover.{fmt}"
    p.write_bytes(dataflash_log(f).bytes() if fmt == "bin" else ulog_log(f))
    rc = main(["identify", str(p), "--out", str(tmp_path / "o")])
    cap = capsys.readouterr()
    assert rc == 1 and "no relay segments found" in cap.err
    assert "Traceback" not in cap.out + cap.err
    assert main(["identify", str(p), "--segments", "markers"]) == 1
    assert "holds no dynest markers" in capsys.readouterr().err
