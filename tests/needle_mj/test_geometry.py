"""Frames and angles of docs/conventions.md: swing–twist roll, SE(3) unicycle step, Ω."""

import math

import numpy as np
import pytest

from needle_mj import geometry as g
from needle_mj import kernels as K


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
    np.testing.assert_allclose([g.twist_angle_scalar(r) for r in R], theta, atol=1e-12)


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
        dR, dp, S = np.empty((3, 3)), np.empty(3), np.empty((3, 3))
        K.unicycle_increment(u1, u2, k, 0.025, dR, dp)
        R2, p2 = g.unicycle_step(np.eye(3), np.zeros(3), u1, u2, k, 0.025)
        np.testing.assert_allclose(dR, R2, atol=1e-15)
        np.testing.assert_allclose(dp, p2, atol=1e-17)
        w = rng.normal(size=3)
        K.so3_exp_into(*w.tolist(), S)
        np.testing.assert_allclose(S, g.so3_exp(w), atol=1e-15)


def test_quaternion_round_trip():
    R = random_rotations(100, seed=5, max_tilt=math.pi)
    q = g.mat_to_quat(R)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(g.quat_to_mat(q), R, atol=1e-12)


def test_unwrap_keeps_roll_continuous():
    prev = 0.0
    truth = np.linspace(0, 40, 2000)
    for t in truth[1:]:
        prev = g.unwrap_next_scalar(prev, float(g.wrap_angle(t)))
    assert prev == pytest.approx(truth[-1], abs=1e-9)


def test_scalar_swing_twist_matches_batched():
    rng = np.random.default_rng(6)
    R = random_rotations(100, seed=6)
    theta = rng.normal(size=100) * 3
    for r, th in zip(R, theta):
        np.testing.assert_allclose(g.from_swing_twist_scalar(r[:, 2], th), g.from_swing_twist(r[:, 2], th), atol=1e-12)


def test_unwrap_next_has_the_scalars_bits_and_the_kernel_unwraps_as_they_do():
    """`unwrap_next` gives `unwrap_next_scalar`'s bits on each element, and the compiled
    `kernels.unwrap_roll_rows` (the oracle's and the torsion filter's) gives both, leaving the
    half turns to the reference split."""
    rng = np.random.default_rng(7)
    n = 400
    R = np.concatenate([random_rotations(n - 2, seed=8, max_tilt=math.pi), g.rot_z(np.array([math.pi, -math.pi]))])
    tw = np.array([g.twist_angle_scalar(r) for r in R])
    prev = rng.normal(size=n) * 20
    want = [g.unwrap_next_scalar(float(a), float(b)) for a, b in zip(prev, tw)]
    np.testing.assert_array_equal(g.unwrap_next(prev, tw), want)
    theta, raw = prev.copy(), np.empty(n)
    assert K.unwrap_roll_rows(R, theta, raw)
    half = np.isnan(raw)
    assert half[-2:].all() and not half[:-2].any()
    np.testing.assert_array_equal(theta[~half], np.array(want)[~half])
    np.testing.assert_array_equal(theta[half], prev[half])  # left for the caller


def test_frame_with_z_is_batched_and_keeps_the_half_turn_at_minus_z():
    z = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, 0.0, -1.0], [1e-7, 0.0, -1.0]])
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    F = g.frame_with_z(z)
    for zi, Fi in zip(z, F):
        np.testing.assert_array_equal(g.frame_with_z(zi), Fi)
        np.testing.assert_allclose(Fi[:, 2], zi, atol=1e-6)
        np.testing.assert_allclose(Fi.T @ Fi, np.eye(3), atol=1e-12)
    np.testing.assert_array_equal(F[2], np.diag([1.0, -1.0, -1.0]))


def test_the_kernels_so3_log_has_so3_logs_bits():
    rng = np.random.default_rng(9)
    w = np.concatenate([rng.normal(size=(500, 3)) * rng.uniform(0, 3, (500, 1)), [[0.0, 0.0, 0.0], [1e-9, 0.0, 2e-9]],
                        rng.normal(size=(50, 3)) * 1e-4])
    out = np.empty(3)
    for R in g.so3_exp(w):
        K.so3_log_into(R, out)
        np.testing.assert_array_equal(out, g.so3_log(R))


def _mat_to_quat_by_masked_branches(R):
    """Shepperd's method as first written (each branch on its own rows): the reference whose
    bits `mat_to_quat`'s one-pass form must keep (the link frames' MuJoCo poses depend on them)."""
    m = R.reshape(-1, 3, 3)
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    tr = m00 + m11 + m22
    branch = np.argmax(np.stack([tr, m00, m11, m22], 1), 1)
    q = np.empty((m.shape[0], 4))
    k = branch == 0
    s = 2.0 * np.sqrt(np.maximum(tr[k] + 1.0, 1e-300))
    q[k] = np.stack([0.25 * s, (m[k, 2, 1] - m[k, 1, 2]) / s, (m[k, 0, 2] - m[k, 2, 0]) / s, (m[k, 1, 0] - m[k, 0, 1]) / s], 1)
    k = branch == 1
    s = 2.0 * np.sqrt(np.maximum(1.0 + m00[k] - m11[k] - m22[k], 1e-300))
    q[k] = np.stack([(m[k, 2, 1] - m[k, 1, 2]) / s, 0.25 * s, (m[k, 0, 1] + m[k, 1, 0]) / s, (m[k, 0, 2] + m[k, 2, 0]) / s], 1)
    k = branch == 2
    s = 2.0 * np.sqrt(np.maximum(1.0 + m11[k] - m00[k] - m22[k], 1e-300))
    q[k] = np.stack([(m[k, 0, 2] - m[k, 2, 0]) / s, (m[k, 0, 1] + m[k, 1, 0]) / s, 0.25 * s, (m[k, 1, 2] + m[k, 2, 1]) / s], 1)
    k = branch == 3
    s = 2.0 * np.sqrt(np.maximum(1.0 + m22[k] - m00[k] - m11[k], 1e-300))
    q[k] = np.stack([(m[k, 1, 0] - m[k, 0, 1]) / s, (m[k, 0, 2] + m[k, 2, 0]) / s, (m[k, 1, 2] + m[k, 2, 1]) / s, 0.25 * s], 1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q


def test_mat_to_quat_keeps_the_bits_of_the_branchwise_form():
    R = np.concatenate([random_rotations(4000, seed=10, max_tilt=math.pi),
                        g.rot_z(np.array([0.0, math.pi, -math.pi / 2])), np.diag([1.0, -1, -1])[None],
                        np.diag([-1.0, 1, -1])[None], np.diag([-1.0, -1, 1])[None]])
    branches = np.argmax(np.stack([np.trace(R, axis1=1, axis2=2), R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], 1), 1)
    assert set(branches.tolist()) == {0, 1, 2, 3}
    np.testing.assert_array_equal(g.mat_to_quat(R), _mat_to_quat_by_masked_branches(R))
    np.testing.assert_array_equal(g.mat_to_quat(R[7]), _mat_to_quat_by_masked_branches(R[7])[0])


def _bits(a):
    return np.asarray(a, dtype=float).view(np.int64)


def test_the_kernels_mat_to_quat_has_mat_to_quats_bits():
    """The cached quaternion of every path sample (`kernels.mat_to_quat_row`) gives `mat_to_quat`'s
    bits (all four Shepperd branches, half turns and the identity), compared as raw bits (−0.0 too)."""
    R = g.so3_exp(np.random.default_rng(11).normal(size=(500, 3)) * 2)
    Rq = np.concatenate([random_rotations(3000, seed=12, max_tilt=math.pi), R,
                         g.rot_z(np.array([0.0, math.pi, -math.pi / 2])), np.diag([1.0, -1, -1])[None],
                         np.diag([-1.0, 1, -1])[None], np.diag([-1.0, -1, 1])[None]])
    branches = np.argmax(np.stack([np.trace(Rq, axis1=1, axis2=2), Rq[:, 0, 0], Rq[:, 1, 1], Rq[:, 2, 2]], 1), 1)
    assert set(branches.tolist()) == {0, 1, 2, 3}
    q = np.empty((len(Rq), 4))
    for r, qr in zip(Rq, q):
        K.mat_to_quat_row(r, qr)
    np.testing.assert_array_equal(_bits(q), _bits(g.mat_to_quat(Rq)))


def test_wrap_angle_scalar_has_wrap_angles_bits():
    rng = np.random.default_rng(3)
    a = np.concatenate([rng.uniform(-50, 50, 5000), np.pi * np.arange(-6, 7), [0.0, -0.0, 1e-300, -1e-300]])
    got = np.array([g.wrap_angle_scalar(float(x)) for x in a])
    assert np.array_equal(got.view(np.uint64), g.wrap_angle(a).view(np.uint64))
    assert np.all((got > -np.pi) & (got <= np.pi))



def test_relative_roll_is_the_twist_since_the_first_reading_unwrapped_in_any_tracker_and_coil_frame():
    """Known case: readings G·S(η_k)·Rz(φ_k)·Rz(δ) with η_0 = e_z (the insertion starts along z),
    a fixed tracker frame G, a coil mounting roll δ and a roll φ that runs more than a turn each
    way (past +2π, then past −2π): the relative roll is exactly φ_k − φ_0, continuous, whatever
    the quaternion signs."""
    n = 400
    s = np.linspace(0.0, 1.0, n)
    phi = 0.9 + 3.4 * np.pi * np.sin(np.pi * s) - 2.1 * np.pi * s  # φ_0 = 0.9; steps ≪ π
    tilt = np.radians(55.0) * np.sin(0.5 * np.pi * s) ** 2  # 0 at k = 0
    az = 0.3 + 4.0 * s
    eta = np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], -1)
    G = g.so3_exp(np.array([0.4, -1.1, 2.3]))
    R = G @ g.from_swing_twist(eta, phi) @ g.rot_z(0.7)
    q = g.mat_to_quat(R) * np.where(np.random.default_rng(3).random(n) < 0.5, -1.0, 1.0)[:, None]
    theta = g.relative_roll(q)
    assert abs(theta[0]) < 1e-12
    np.testing.assert_allclose(theta, phi - phi[0], atol=1e-9)
    assert theta.max() > 2 * np.pi and theta.min() < -2 * np.pi  # really unwrapped, past ±2π both ways
    # and it is the importer's roll: twist of R_0ᵀR_k, unwrapped
    np.testing.assert_array_equal(theta, np.unwrap(g.twist_angle(g.quat_to_mat(q)[0].T @ g.quat_to_mat(q))))
