"""Frames and angles of docs/conventions.md: swing–twist roll, SE(3) unicycle step, Ω."""

import math

import numpy as np
import pytest

from needle_mj import geometry as g


def random_rotations(n, seed=0, max_tilt=math.radians(80)):
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        R = g.so3_exp(rng.normal(size=3) * 1.5)
        if np.arccos(np.clip(R[2, 2], -1, 1)) < max_tilt:
            out.append(R)
    return np.array(out)


def test_swing_twist_round_trip():
    R = random_rotations(200)
    eta, theta = g.heading(R), g.twist_angle(R)
    np.testing.assert_allclose(g.from_swing_twist(eta, theta), R, atol=1e-12)
    np.testing.assert_allclose([g.twist_angle_fast(r) for r in R], theta, atol=1e-12)


def test_swing_is_minimal_and_twist_free():
    """S(η) takes e_z to η, rotates about an axis ⊥ e_z, and has zero twist."""
    R = random_rotations(50, seed=1)
    eta = g.heading(R)
    S = g.swing(eta)
    np.testing.assert_allclose(S[:, :, 2], eta, atol=1e-12)
    np.testing.assert_allclose(g.so3_log(S)[:, 2], 0.0, atol=1e-12)
    np.testing.assert_allclose(g.twist_angle(S), 0.0, atol=1e-12)


@pytest.mark.parametrize("theta", [-3.0, -1.0, 0.0, 0.5, 2.9])
def test_pure_roll_is_all_twist(theta):
    assert g.twist_angle(g.rot_z(theta)[None])[0] == pytest.approx(theta, abs=1e-12)


def test_angular_error_of_a_known_rotation():
    R = random_rotations(20, seed=2)
    for angle in (0.0, 0.3, 2.0):
        D = g.so3_exp(np.array([0.0, 0.0, angle]))
        np.testing.assert_allclose(g.angular_error(R @ D, R), angle, atol=1e-7)


@pytest.mark.parametrize("kappa", [2.0, 5.0, 12.0])
def test_unrolled_tip_moves_on_circle_toward_minus_y(kappa):
    R, p = np.eye(3), np.zeros(3)
    centre = np.array([0.0, -1.0 / kappa, 0.0])
    for _ in range(400):
        R, p = g.unicycle_step(R, p, 0.005, 0.0, kappa, 0.025)
        assert np.linalg.norm(p - centre) == pytest.approx(1.0 / kappa, rel=1e-12)
        assert p[0] == pytest.approx(0.0, abs=1e-15)
    assert p[1] < 0  # curved toward the tip's −y
    arc = 400 * 0.005 * 0.025
    np.testing.assert_allclose(p, [0, -(1 - math.cos(kappa * arc)) / kappa, math.sin(kappa * arc) / kappa], atol=1e-12)
    # the heading is the circle's tangent and the frame stays twist-free (parallel transport)
    assert g.twist_angle(R[None])[0] == pytest.approx(0.0, abs=1e-12)


def test_step_composes_exactly():
    """Held inputs: one step of 2·dt equals two steps of dt (exact exponential)."""
    R0, p0 = random_rotations(1, seed=3)[0], np.array([0.01, -0.02, 0.03])
    R1, p1 = g.unicycle_step(R0, p0, 0.004, 3.0, 6.0, 0.05)
    Ra, pa = g.unicycle_step(R0, p0, 0.004, 3.0, 6.0, 0.025)
    Rb, pb = g.unicycle_step(Ra, pa, 0.004, 3.0, 6.0, 0.025)
    np.testing.assert_allclose(R1, Rb, atol=1e-14)
    np.testing.assert_allclose(p1, pb, atol=1e-15)


def test_fast_paths_match_batched():
    rng = np.random.default_rng(4)
    for _ in range(50):
        u1, u2, k = rng.uniform(0, 0.01), rng.normal() * 6, rng.uniform(0, 10)
        dR, dp = g.unicycle_increment(u1, u2, k, 0.025)
        R2, p2 = g.unicycle_step(np.eye(3), np.zeros(3), u1, u2, k, 0.025)
        np.testing.assert_allclose(dR, R2, atol=1e-15)
        np.testing.assert_allclose(dp, p2, atol=1e-17)
        w = rng.normal(size=3)
        np.testing.assert_allclose(g.so3_exp_fast(*w), g.so3_exp(w), atol=1e-15)


def test_quaternion_round_trip():
    R = random_rotations(100, seed=5, max_tilt=math.pi)
    q = g.mat_to_quat(R)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(g.quat_to_mat(q), R, atol=1e-12)


def test_unwrap_keeps_roll_continuous():
    prev = 0.0
    truth = np.linspace(0, 40, 2000)
    for t in truth[1:]:
        prev = g.unwrap_next(prev, float(g.wrap_angle(t)))
    assert prev == pytest.approx(truth[-1], abs=1e-9)


def test_scalar_swing_twist_matches_batched():
    rng = np.random.default_rng(6)
    R = random_rotations(100, seed=6)
    theta = rng.normal(size=100) * 3
    for r, th in zip(R, theta):
        np.testing.assert_allclose(g.from_swing_twist_fast(r[:, 2], th), g.from_swing_twist(r[:, 2], th), atol=1e-12)
