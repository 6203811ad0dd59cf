"""Built-in AUTO trajectories: shape, smoothness, peaks, factory and config."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dynest.companion.config import from_mapping
from dynest.tools.sim.fc.trajectories import (
    FigureEight,
    Hover,
    RampZ,
    Trajectory,
    TrajectoryConfig,
    make_trajectory,
)

START = (1.0, -2.0, -1.5)


def _samples(traj, dt=0.001):
    t = np.arange(0.0, traj.duration_s + dt / 2, dt)
    s = [traj.sample(x) for x in t]
    pos = np.array([a[0] for a in s])
    vel = np.array([a[1] for a in s])
    acc = np.array([a[2] for a in s])
    return t, pos, vel, acc


def test_figure_eight_starts_and_ends_at_rest_and_is_smooth():
    traj = FigureEight(START)
    assert isinstance(traj, Trajectory) and traj.duration_s == 10.0
    t, pos, vel, acc = _samples(traj)
    for i in (0, -1):
        assert pos[i] == pytest.approx(START, abs=1e-9)
        assert vel[i] == pytest.approx((0, 0, 0), abs=1e-9)
        assert acc[i] == pytest.approx((0, 0, 0), abs=1e-9)
    # derivatives are consistent (pos -> vel -> acc) and continuous
    inner = slice(1, -1)  # central differences
    assert np.abs(np.gradient(pos, t, axis=0) - vel)[inner].max() < 1e-4
    assert np.abs(np.gradient(vel, t, axis=0) - acc)[inner].max() < 5e-3  # jerk kinks only
    assert np.abs(np.diff(acc, axis=0)).max() < 0.02  # no acceleration steps (jerk < 20)
    speed = np.linalg.norm(vel[:, :2], axis=1)
    print(
        f"figure-eight peaks: |v_x| {np.abs(vel[:, 0]).max():.2f} m/s, |v_y| "
        f"{np.abs(vel[:, 1]).max():.2f} m/s, speed {speed.max():.2f} m/s, |a_x| "
        f"{np.abs(acc[:, 0]).max():.2f}, |a_y| {np.abs(acc[:, 1]).max():.2f} m/s^2"
    )
    assert 1.5 < np.abs(vel[:, 0]).max() < 2.0
    assert 1.5 < np.abs(vel[:, 1]).max() < 2.0
    assert 1.8 < np.abs(acc[:, 1]).max() < 2.8
    # the shape: 2.5 m north, 1.25 m east amplitude at constant altitude
    assert np.ptp(pos[:, 0]) == pytest.approx(5.0, rel=1e-3)
    assert np.ptp(pos[:, 1]) == pytest.approx(2.5, rel=1e-3)
    assert np.ptp(pos[:, 2]) == 0.0
    # outside [0, T]: the start / end states
    assert traj.sample(-1.0) == traj.sample(0.0)
    assert traj.sample(99.0) == traj.sample(10.0)


def test_figure_eight_altitude_override_and_validation():
    assert FigureEight((0, 0, 0), altitude_m=2.0).sample(3.0)[0][2] == -2.0
    with pytest.raises(ValueError):
        FigureEight((0, 0, math.nan))
    with pytest.raises(ValueError):
        FigureEight((0, 0, 0), period_s=0.0)
    with pytest.raises(ValueError):
        FigureEight((0, 0, 0), blend_s=6.0)


def test_ramp_z():
    traj = RampZ(START)
    assert traj.duration_s == pytest.approx(5.0)
    assert traj.sample(0.5) == (START, (0, 0, 0), (0, 0, 0), 0.0)
    pos, vel, _, _ = traj.sample(2.0)  # 1 s into the ramp
    assert pos == pytest.approx((1.0, -2.0, -2.0)) and vel == (0.0, 0.0, -0.5)
    pos, vel, _, _ = traj.sample(4.0)
    assert pos == pytest.approx((1.0, -2.0, -2.5)) and vel == (0.0, 0.0, 0.0)  # 1 m up


def test_hover_and_factory():
    h = make_trajectory("hover", START, yaw_rad=0.3)
    assert isinstance(h, Hover) and h.sample(4.0) == (START, (0, 0, 0), (0, 0, 0), 0.3)
    f = make_trajectory("figure_eight", START)
    assert isinstance(f, FigureEight) and f.center_ned_m == START
    r = make_trajectory(TrajectoryConfig(name="ramp_z", ramp_rate_m_s=1.0), START)
    assert isinstance(r, RampZ) and r.rate_m_s == 1.0
    with pytest.raises(ValueError, match="unknown trajectory"):
        make_trajectory("spiral", START)


def test_trajectory_config_yaml():
    cfg = from_mapping(TrajectoryConfig, {"name": "figure_eight", "amplitude_x_m": 2})
    assert cfg.amplitude_x_m == 2.0
    with pytest.raises(ValueError):
        TrajectoryConfig(period_s=-1.0)
    with pytest.raises(ValueError):
        TrajectoryConfig(blend_s=8.0)
