"""The seeded vehicle family (tools/sim/family.py) and the simulator dimensions it uses:
airframes as configuration, further body modes, motion-capture stamp jitter."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from dynest.companion.config import from_mapping, to_mapping
from dynest.tools.sim.config import SimConfig
from dynest.tools.sim.family import (
    FamilyRanges,
    HoverStability,
    family,
    family_member,
    hover_stability,
    parse_member_ref,
)
from dynest.tools.sim.sensors.mocap import Mocap, MocapConfig
from dynest.tools.sim.sensors.vibration import BodyModeConfig, VibrationConfig, VibrationModel
from dynest.tools.sim.vehicle.airframe import AirframeConfig
from dynest.tools.sim.vehicle.presets import PRESETS

R = FamilyRanges()


@pytest.fixture(scope="module")
def family12():
    return family(1, 12)


def _within(v: float, r, tol: float = 1e-12) -> bool:
    return r[0] - tol <= v <= r[1] + tol


def test_generator_is_deterministic_per_seed():
    a = family_member(5, 3, check=False)
    b = family_member(5, 3, check=False)
    assert to_mapping(a.config) == to_mapping(b.config)
    assert a.lumped == b.lumped and a.draw == b.draw
    other = family_member(6, 3, check=False)
    assert other.draw["mass_kg"] != a.draw["mass_kg"]
    # a member does not depend on the family's size or order
    assert to_mapping(family(5, 4, check=False)[3].config) == to_mapping(a.config)


def test_every_member_of_a_family_of_12_hovers_stably(family12):
    for m in family12:
        assert m.stability is not None and m.stability.ok, (m.name, m.stability)
        # a second, independent flight (other noise and gust draws) also holds
        cfg = dataclasses.replace(m.config, seed=m.config.seed + 1)
        s = hover_stability(cfg, duration_s=4.0)
        assert s.ok, (m.name, s)
        assert s.max_tilt_deg < HoverStability.MAX_TILT_DEG
        assert 0.3 < s.mean_command < 0.75, (m.name, s.mean_command)


def test_lumped_parameters_finite_and_in_the_drawn_ranges(family12):
    for m in family12:
        lump = m.lumped.to_mapping()
        for loop in ("roll", "pitch", "altitude", "x", "y"):
            assert all(math.isfinite(v) for v in lump[loop].values()), (m.name, loop)
        for loop in ("roll", "pitch", "altitude"):
            sub = lump[loop]
            assert sub["K"] > 0.0 and sub["T_drag_s"] > 0.0
            # the rotor lag (altitude: less the battery's voltage feedback, a few percent)
            tau_m = m.draw["motor_time_constant_s"]
            assert sub["T_prop_s"] == pytest.approx(tau_m, rel=0 if loop != "altitude" else 0.2)
            assert _within(sub["T_prop_s"], (0.8 * R.motor_time_constant_s[0],
                                             R.motor_time_constant_s[1])), (m.name, loop, sub)
        a = m.config
        zoh = 0.5e-3  # half a physics tick
        for loop in ("roll", "pitch"):
            assert _within(lump[loop]["tau_s"], (0.0, R.actuator_delay_s[1] + R.imu_latency_s[1]
                                                 + 2 * zoh))
            assert _within(lump[loop]["T_drag_s"], R.t_gamma_s)
        assert _within(lump["altitude"]["tau_s"], (0.0, R.actuator_delay_s[1] + 2 * zoh))
        assert _within(lump["altitude"]["T_drag_s"], R.t_lambda_z_s)
        for loop in ("x", "y"):
            assert _within(lump[loop]["T_s"], R.t_lambda_xy_s)
            assert lump[loop]["tau_s"] == pytest.approx(a.mocap.latency_s)
        # the hover command on the loaded pack is the drawn one
        assert m.lumped.hover_command == pytest.approx(m.draw["hover_command"], rel=1e-6)
        assert _within(m.lumped.hover_command, R.hover_command)


def test_ranges_are_honoured(family12):
    scalar = [f.name for f in dataclasses.fields(FamilyRanges)
              if f.name not in ("imu_rates_hz", "extra_body_modes", "body_mode_freq_hz",
                                "body_mode_damping", "extra_body_mode_freq_hz",
                                "harmonic_weight")]
    seen_rates = set()
    for m in family12:
        d, c = m.draw, m.config
        for name in scalar:
            if name in d and not isinstance(d[name], list):
                assert _within(d[name], getattr(R, name)), (m.name, name, d[name])
        for name, rng in (("imu_accel_scale_error", R.imu_scale_error),
                          ("imu_gyro_scale_error", R.imu_scale_error),
                          ("imu_misalignment_rad", R.imu_misalignment_rad)):
            assert all(_within(v, rng) for v in d[name]), (m.name, name)
        assert c.imu.rate_hz in R.imu_rates_hz
        seen_rates.add(c.imu.rate_hz)
        freqs, damps = d["body_mode_freqs_hz"], d["body_mode_dampings"]
        assert _within(freqs[0], R.body_mode_freq_hz)
        assert _within(len(freqs) - 1, R.extra_body_modes)
        for f in freqs[1:]:
            assert _within(f, (R.extra_body_mode_freq_hz[0], c.imu.rate_hz / 5.0))
        assert all(_within(z, R.body_mode_damping) for z in damps)
        assert all(_within(w, R.harmonic_weight) for w in d["harmonic_weights"][1:])
        # the configuration carries the draws
        p = c.vehicle.params()
        assert p.mass_kg == d["mass_kg"] and p.motor_time_constant_s == d["motor_time_constant_s"]
        assert c.imu.latency_s == d["imu_latency_s"]
        assert c.mocap.stamp_jitter_std_s == d["mocap_stamp_jitter_std_s"]
        assert math.hypot(*c.vehicle.wind.mean_ned_m_s[:2]) == pytest.approx(d["wind_mean_m_s"])
        assert c.mavlink.streams.highres_imu_hz == c.imu.rate_hz
    assert len(seen_rates) >= 2  # the family is varied


def test_narrow_ranges_are_honoured():
    rg = FamilyRanges(mass_kg=(2.0, 2.2), motor_time_constant_s=(0.05, 0.06),
                      imu_rates_hz=(200.0,), wind_mean_m_s=(0.0, 0.0), extra_body_modes=(2, 2))
    for k in range(3):
        m = family_member(9, k, rg, check=False)
        p = m.config.vehicle.params()
        assert 2.0 <= p.mass_kg <= 2.2 and 0.05 <= p.motor_time_constant_s <= 0.06
        assert m.config.imu.rate_hz == 200.0
        assert m.config.vehicle.wind.mean_ned_m_s == (0.0, 0.0, 0.0)
        assert len(m.config.imu.vibration.extra_body_modes) == 2


def test_stability_check_rejects_an_unstable_vehicle():
    """The check can fail: a heavy rotor on a fast motor (its spin-up reaction torque swamps
    the yaw loop the FC tuned for the steady torque) rings and is refused."""
    m = family_member(1, 0, check=False)
    a = m.config.vehicle.airframe
    bad = dataclasses.replace(m.config, vehicle=dataclasses.replace(
        m.config.vehicle, airframe=dataclasses.replace(
            a, motor_time_constant_s=0.006, rotor_inertia_kg_m2=30 * a.rotor_inertia_kg_m2)))
    s = hover_stability(bad, 3.0)
    assert not s.ok and s.late_rate_rms_rad_s > HoverStability.MAX_LATE_RATE_RMS_RAD_S, s


def test_member_config_round_trips_through_yaml_mapping():
    m = family_member(1, 2, check=False)
    cfg = from_mapping(SimConfig, to_mapping(m.config))
    assert cfg == m.config
    assert cfg.vehicle.name == "family1-2"


def test_default_airframe_config_is_the_small_preset():
    p = AirframeConfig().params()
    ref = PRESETS["small_1kg"]
    assert dataclasses.replace(p, name=ref.name) == ref


def test_impossible_airframe_is_refused():
    with pytest.raises(ValueError, match="cannot hover"):
        AirframeConfig(rotor_speed_per_command_rad_s=400.0, rotor_speed_min_rad_s=40.0)


def test_parse_member_ref():
    assert parse_member_ref("3:11") == (3, 11)
    for bad in ("3", "a:b", "-1:2", "1:2:3"):
        with pytest.raises(ValueError, match="SEED:K"):
            parse_member_ref(bad)


def _psd_peak_hz(x: np.ndarray, rate: float, lo: float, hi: float) -> float:
    from scipy.signal import welch

    f, p = welch(x, fs=rate, nperseg=4096)
    m = (f >= lo) & (f <= hi)
    return float(f[m][np.argmax(p[m])])


def test_extra_body_mode_appears_at_its_frequency():
    rate = 1000.0
    cfg = VibrationConfig(rotor_accel_rms_m_s2=(0.0, 0.0, 0.0),
                          rotor_gyro_rms_rad_s=(0.0, 0.0, 0.0),
                          body_mode_gyro_rms_rad_s=(0.02, 0.02, 0.02),
                          extra_body_modes=(BodyModeConfig(freq_hz=43.0, damping=0.03,
                                                           gyro_rms_rad_s=(0.05, 0.05, 0.05)),))
    model = VibrationModel(cfg, rate, np.random.default_rng(3))
    w = (500.0,) * 4
    g = np.array([model.step(w, 1e-3)[3] for _ in range(40_000)])
    assert _psd_peak_hz(g, rate, 20.0, 200.0) == pytest.approx(43.0, abs=1.0)
    assert _psd_peak_hz(g, rate, 2.0, 15.0) == pytest.approx(7.0, abs=1.0)
    # levels: the two modes' RMS add in power
    assert float(np.std(g)) == pytest.approx(math.hypot(0.02, 0.05), rel=0.15)


def test_no_extra_modes_leaves_the_default_stream_unchanged():
    a = VibrationModel(VibrationConfig(), 1000.0, np.random.default_rng(4))
    b = VibrationModel(VibrationConfig(extra_body_modes=()), 1000.0, np.random.default_rng(4))
    w = (480.0, 500.0, 510.0, 495.0)
    assert [a.step(w, 1e-3) for _ in range(2000)] == [b.step(w, 1e-3) for _ in range(2000)]


def test_body_mode_too_fast_for_the_imu_rate_is_refused():
    cfg = VibrationConfig(extra_body_modes=(BodyModeConfig(freq_hz=80.0),))
    with pytest.raises(ValueError, match="too low"):
        VibrationModel(cfg, 200.0, np.random.default_rng(0))


def test_mocap_stamp_jitter():
    from dynest.tools.sim.samples import VehicleTruth

    z3 = (0.0, 0.0, 0.0)

    def run(jitter):
        mc = Mocap(MocapConfig(rate_hz=100.0, latency_s=0.004, stamp_jitter_std_s=jitter),
                   np.random.default_rng(2))
        out = []
        for k in range(20_001):
            t = k * 1000
            tr = VehicleTruth(t, (1e-3 * k, 0.0, 0.0), z3, z3, (1.0, 0.0, 0.0, 0.0), z3, z3,
                              z3, (0.0,) * 4, (0.0,) * 4, 16.0, 0.0, z3)
            s = mc.update(tr)
            if s is not None:
                out.append(s)
        return out

    clean, jit = run(0.0), run(0.0005)
    assert len(clean) == len(jit) > 1000
    d = np.array([j.t_measured_us - c.t_measured_us for c, j in zip(clean, jit, strict=True)])
    assert np.std(d) == pytest.approx(500.0, rel=0.1)
    assert np.max(np.abs(d)) <= 1500  # clipped to 3 std (and the latency)
    stamps = np.array([j.t_measured_us for j in jit])
    assert np.all(np.diff(stamps) > 0)
    # the pose is the one at the true instant, delivered as before
    assert [c.pos_ned_m for c in clean] == [j.pos_ned_m for j in jit]
    assert [c.t_us for c in clean] == [j.t_us for j in jit]
