"""Vehicle parameters, presets, configuration, battery and wind models."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from dynest.companion.config import ConfigError, from_mapping, to_mapping
from dynest.tools.sim.vehicle.battery import Battery, cell_open_circuit_voltage_v
from dynest.tools.sim.vehicle.config import BatteryConfig, VehicleConfig, WindConfig
from dynest.tools.sim.vehicle.presets import PRESETS, get_preset
from dynest.tools.sim.vehicle.wind import Wind

SMALL = get_preset("small_1kg")


def test_presets_are_named_and_listed_in_errors():
    assert {"small_1kg", "heavy_4kg"} <= set(PRESETS)
    assert all(name == p.name for name, p in PRESETS.items())
    with pytest.raises(ValueError, match=r"available: \['heavy_4kg', 'small_1kg'\]"):
        get_preset("tiny")
    with pytest.raises(TypeError):
        PRESETS["x"] = SMALL  # type: ignore[index]


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("mass_kg", 0.0, "mass_kg must be"),
        ("inertia_kg_m2", (0.01, -0.01, 0.02), r"inertia_kg_m2\[y\]"),
        ("inertia_kg_m2", (0.01, 0.02), "tuple of 3"),
        ("motor_efficiency", 1.2, "motor_efficiency"),
        ("battery_cells", 0, "battery_cells"),
        ("rotor_speed_per_command_rad_s", 300.0, "cannot hover"),
        ("inflow_drag_coeff", -1.0, "inflow_drag_coeff"),
        ("rotor_speed_min_rad_s", 600.0, "rotor_speed_min_rad_s"),
    ],
)
def test_params_are_validated(field, value, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(SMALL, **{field: value})


def test_default_config_is_the_unkind_world():
    c = VehicleConfig()
    assert c.preset == "small_1kg" and c.blade_flapping and c.gyroscopic
    assert c.motor_mismatch_std > 0.0
    assert c.wind.enabled and 0.5 <= max(c.wind.gust_std_m_s) <= 1.0
    assert c.battery.enabled


def test_config_builds_from_yaml_mapping():
    data = {
        "preset": "heavy_4kg",
        "motor_mismatch_std": 0,
        "wind": {"mean_ned_m_s": [2, 0, 0], "gust_time_constant_s": 3},
        "battery": {"initial_soc": 0.5},
    }
    c = from_mapping(VehicleConfig, data, "sim.vehicle")
    assert c.wind.mean_ned_m_s == (2.0, 0.0, 0.0) and c.battery.initial_soc == 0.5
    assert from_mapping(VehicleConfig, to_mapping(c)) == c
    with pytest.raises(ConfigError, match="unknown preset"):
        from_mapping(VehicleConfig, {"preset": "tiny"}, "sim.vehicle")
    with pytest.raises(ConfigError, match="initial_soc"):
        from_mapping(VehicleConfig, {"battery": {"initial_soc": 1.5}}, "sim.vehicle")
    with pytest.raises(ConfigError, match="gust_std_m_s"):
        from_mapping(WindConfig, {"gust_std_m_s": [0.5, -1, 0]})


def test_open_circuit_voltage_is_monotone_and_clamped():
    socs = np.linspace(0.0, 1.0, 101)
    v = [cell_open_circuit_voltage_v(s) for s in socs]
    assert all(b > a for a, b in zip(v, v[1:], strict=False))
    assert cell_open_circuit_voltage_v(-1.0) == v[0] and cell_open_circuit_voltage_v(2.0) == 4.2


def test_battery_sags_under_load_recovers_slowly_and_drains():
    pack = Battery(SMALL, BatteryConfig(enabled=True, initial_soc=1.0))
    rested = pack.voltage_v
    power = 80.0  # W shaft, about hover
    v, i = pack.terminal(power)
    assert v < rested
    assert i == pytest.approx(power / (SMALL.motor_efficiency * v) + SMALL.avionics_current_a)
    sag = pack.open_circuit_voltage_v() - v
    assert sag == pytest.approx(SMALL.battery_internal_resistance_ohm * i, rel=1e-9)
    for _ in range(60_000):  # 60 s at 1 kHz
        pack.update(power, 0.001)
    tau = SMALL.battery_polarization_resistance_ohm * SMALL.battery_polarization_capacitance_f
    expected_vp = pack.current_a * SMALL.battery_polarization_resistance_ohm
    assert pack.polarization_v == pytest.approx(expected_vp * (1 - math.exp(-60 / tau)), rel=0.02)
    assert pack.soc == pytest.approx(1.0 - i * 60 / (3600 * SMALL.battery_capacity_ah), rel=0.01)
    assert pack.voltage_v < v


def test_ideal_battery_holds_its_voltage():
    pack = Battery(SMALL, BatteryConfig(enabled=False, initial_soc=0.5))
    for _ in range(1000):
        pack.update(200.0, 0.001)
    assert pack.voltage_v == pytest.approx(4 * cell_open_circuit_voltage_v(0.5))
    assert pack.soc == 0.5 and pack.voltage_sensitivity_v_per_w(200.0) == 0.0


def test_wind_gusts_are_seeded_and_have_the_configured_statistics():
    config = WindConfig(mean_ned_m_s=(1.0, -0.5, 0.0), gust_std_m_s=(0.8, 0.4, 0.2))

    def series(seed, n=200_000, dt=0.01):
        wind = Wind(config, np.random.default_rng(seed))
        out = np.empty((n, 3))
        for k in range(n):
            wind.update(dt)
            out[k] = wind.ned_m_s
        return out

    a = series(3)
    assert np.array_equal(a[:1000], series(3, n=1000))
    assert not np.array_equal(a[:1000], series(4, n=1000))
    assert np.allclose(a.mean(axis=0), config.mean_ned_m_s, atol=0.1)
    assert np.allclose(a.std(axis=0), config.gust_std_m_s, rtol=0.1)
    g = a[:, 0] - a[:, 0].mean()
    lag = round(config.gust_time_constant_s / 0.01)
    corr = np.dot(g[:-lag], g[lag:]) / np.dot(g, g)
    assert corr == pytest.approx(math.exp(-1.0), abs=0.08)


def test_disabled_wind_is_calm():
    wind = Wind(WindConfig(enabled=False), np.random.default_rng(0))
    wind.update(0.001)
    assert wind.ned_m_s == (0.0, 0.0, 0.0)
