"""dynest.tools.sim.quat against scipy's Rotation (which stores quaternions scalar-last)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dynest.tools.sim.quat import (
    TWO_PI,
    quat_angle_between,
    quat_conj,
    quat_from_body_z_yaw,
    quat_from_euler,
    quat_from_rotvec,
    quat_mul,
    quat_normalize,
    quat_to_euler,
    quat_to_rot,
    quat_yaw,
    rot_to_quat,
    rotate_body_to_ned,
    rotate_ned_to_body,
    wrap_pi,
)

SEEDS = [0, 1, 2, 3, 4]


def _scipy(q) -> Rotation:
    """Our (w, x, y, z) -> scipy (scalar-last)."""
    w, x, y, z = q
    return Rotation.from_quat([x, y, z, w])


def _ours(r: Rotation) -> tuple[float, float, float, float]:
    x, y, z, w = r.as_quat()
    return (float(w), float(x), float(y), float(z))


def _same_rotation(a, b, tol=1e-12) -> bool:
    return abs(abs(float(np.dot(a, b))) - 1.0) < tol


@pytest.mark.parametrize("seed", SEEDS)
def test_euler_round_trip_matches_scipy(seed):
    rng = np.random.default_rng(seed)
    roll, yaw = rng.uniform(-math.pi, math.pi, 2)
    pitch = rng.uniform(-0.49 * math.pi, 0.49 * math.pi)
    q = quat_from_euler(roll, pitch, yaw)
    # intrinsic ZYX (yaw, then pitch, then roll) = scipy "ZYX" with angles (yaw, pitch, roll)
    ref = Rotation.from_euler("ZYX", [yaw, pitch, roll])
    assert _same_rotation(q, _ours(ref))
    assert quat_to_euler(q) == pytest.approx((roll, pitch, yaw), abs=1e-12)
    assert quat_yaw(q) == pytest.approx(yaw, abs=1e-12)
    # and from scipy's side
    r_ref, p_ref, y_ref = ref.as_euler("ZYX")[::-1]
    assert quat_to_euler(_ours(ref)) == pytest.approx((r_ref, p_ref, y_ref), abs=1e-12)


@pytest.mark.parametrize("seed", SEEDS)
def test_rotations_of_vectors_and_matrix_match_scipy(seed):
    rng = np.random.default_rng(seed)
    ref = Rotation.random(random_state=seed)
    q = _ours(ref)
    v = tuple(float(c) for c in rng.normal(size=3))
    assert rotate_body_to_ned(q, v) == pytest.approx(tuple(ref.apply(v)), abs=1e-12)
    assert rotate_ned_to_body(q, v) == pytest.approx(tuple(ref.apply(v, inverse=True)), abs=1e-12)
    assert rotate_ned_to_body(q, rotate_body_to_ned(q, v)) == pytest.approx(v, abs=1e-12)
    m = quat_to_rot(q)
    np.testing.assert_allclose(np.reshape(m, (3, 3)), ref.as_matrix(), atol=1e-12)
    back = rot_to_quat(*m)
    assert back[0] >= 0.0
    assert _same_rotation(back, q)


@pytest.mark.parametrize("seed", SEEDS)
def test_product_conjugate_rotvec_and_angle_match_scipy(seed):
    ra = Rotation.random(random_state=seed)
    rb = Rotation.random(random_state=seed + 100)
    a, b = _ours(ra), _ours(rb)
    assert _same_rotation(quat_mul(a, b), _ours(ra * rb))
    assert _same_rotation(quat_conj(a), _ours(ra.inv()))
    rv = ra.as_rotvec()
    assert _same_rotation(quat_from_rotvec(*(float(c) for c in rv)), a)
    assert quat_angle_between(a, b) == pytest.approx((ra.inv() * rb).magnitude(), abs=1e-9)
    n = quat_normalize(tuple(-2.5 * c for c in a))
    assert n[0] >= 0.0
    assert _same_rotation(n, a)


def test_quat_from_rotvec_small_angle():
    q = quat_from_rotvec(1e-14, -2e-14, 3e-14)
    assert _same_rotation(q, _ours(Rotation.from_rotvec([1e-14, -2e-14, 3e-14])))


@pytest.mark.parametrize("seed", SEEDS)
def test_body_z_yaw_gives_that_body_z_and_heading(seed):
    rng = np.random.default_rng(seed)
    z = rng.normal(size=3)
    z[2] = abs(z[2]) + 0.5  # upright-ish
    z /= np.linalg.norm(z)
    yaw = float(rng.uniform(-math.pi, math.pi))
    q = quat_from_body_z_yaw(*(float(c) for c in z), yaw)
    r = _scipy(q)
    np.testing.assert_allclose(r.apply([0.0, 0.0, 1.0]), z, atol=1e-12)
    # body x lies in the vertical plane of the heading
    bx = r.apply([1.0, 0.0, 0.0])
    assert -math.sin(yaw) * bx[0] + math.cos(yaw) * bx[1] == pytest.approx(0.0, abs=1e-12)
    assert math.cos(yaw) * bx[0] + math.sin(yaw) * bx[1] > 0.0


def test_wrap_pi():
    for a in (-7.0, -math.pi, -1.0, 0.0, 1.0, math.pi, 7.0, 100.0):
        w = wrap_pi(a)
        assert -math.pi <= w < math.pi
        assert math.remainder(w - a, TWO_PI) == pytest.approx(0.0, abs=1e-12)
