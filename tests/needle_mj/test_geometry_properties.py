"""Property tests (hypothesis) of the geometry helpers on edge cases: headings on and near
±e_z, rolls at ±π and beyond, near-identity and half-turn rotations. They check the
guarantees the estimators and the controller rely on: R = S(η)·Rz(θ) round-trips, S(η) is
the minimal rotation taking e_z to η, rotations stay orthonormal, quaternions stay unit."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st

from needle_mj.kernels import unicycle_increment
from needle_mj.geometry import (
    angular_error,
    from_swing_twist,
    from_swing_twist_scalar,
    heading,
    mat_to_quat,
    quat_to_mat,
    rot_z,
    swing,
    twist_angle,
    twist_angle_scalar,
    unicycle_step,
    unwrap_next_scalar,
    wrap_angle,
)

SETTINGS = settings(max_examples=80, deadline=None)
finite = st.floats(-1.0, 1.0, allow_nan=False)
angles = st.floats(-20.0, 20.0, allow_nan=False) | st.sampled_from([0.0, math.pi, -math.pi, 2 * math.pi, 1e-12])
# headings: generic, on the axis, a hair off it, in the equatorial plane, and straight back
special_axes = st.sampled_from([(0, 0, 1), (0, 0, -1), (1e-9, 0, 1), (1e-9, 0, -1), (1, 0, 0), (0, -1, 0),
                                (1e-7, -1e-7, -1), (0.6, 0.8, 0)])
axes = (st.tuples(finite, finite, finite) | special_axes).map(np.array).filter(lambda v: np.linalg.norm(v) > 1e-3)


def unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def is_rotation(R, tol=1e-9):
    return np.allclose(R.T @ R, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1.0) < tol


@SETTINGS
@given(axes)
def test_swing_is_the_minimal_rotation_taking_ez_to_eta(v):
    eta = unit(v)
    S = swing(eta)
    assert is_rotation(S)
    np.testing.assert_allclose(S[:, 2], eta, atol=1e-9)  # S·e_z = η, also for η = −e_z
    # minimal: it turns by the angle between e_z and η, no more
    angle = math.acos(np.clip((np.trace(S) - 1) / 2, -1, 1))
    assert abs(angle - math.acos(np.clip(eta[2], -1, 1))) < 1e-6


@SETTINGS
@given(axes, angles)
@example(np.array([0.0, 0.0, -1.0]), 0.3)
@example(np.array([0.0, 0.0, 1.0]), math.pi)
@example(np.array([0.5, 1.0, 0.25]), math.pi)  # found by hypothesis: twist_angle_scalar was 0.64 rad off
def test_swing_twist_round_trip(v, theta):
    eta = unit(v)
    R = from_swing_twist(eta, theta)
    assert is_rotation(R)
    np.testing.assert_allclose(heading(R), eta, atol=1e-9)
    back = float(twist_angle(R))
    assert -math.pi < back <= math.pi
    assert abs(wrap_angle(back - theta)) < 1e-6
    np.testing.assert_allclose(from_swing_twist(heading(R), back), R, atol=1e-8)
    if eta[2] > -1 + 1e-6:  # the fast forms' stated domain
        np.testing.assert_allclose(from_swing_twist_scalar(eta, theta), R, atol=1e-9)
        # the fast form at a roll of exactly π used to return noise (up to 2 rad off)
        assert abs(wrap_angle(twist_angle_scalar(R) - theta)) < 1e-8


@SETTINGS
@given(st.tuples(finite, finite, finite, finite).filter(lambda q: np.linalg.norm(q) > 1e-3))
@example((1.0, 0.0, 0.0, 0.0))
@example((0.0, 1.0, 0.0, 0.0))  # a half turn: trace −1
@example((1e-9, 0.0, 0.0, 1.0))
def test_any_rotation_decomposes_and_round_trips_through_quaternions(q):
    q = unit(q)
    R = quat_to_mat(q)
    assert is_rotation(R)
    back = mat_to_quat(R)
    assert back[0] >= 0 and abs(np.linalg.norm(back) - 1) < 1e-12
    np.testing.assert_allclose(quat_to_mat(back), R, atol=1e-9)
    if heading(R)[2] > -1 + 1e-6:  # away from the one singular heading, R = S(η)·Rz(θ) exactly
        np.testing.assert_allclose(from_swing_twist(heading(R), twist_angle(R)), R, atol=1e-7)


@SETTINGS
@given(axes, angles, angles)
def test_angular_error_is_a_metric_on_rolls(v, a, b):
    eta = unit(v)
    Ra, Rb = from_swing_twist(eta, a), from_swing_twist(eta, b)
    err = float(angular_error(Ra, Rb))
    assert abs(err - float(angular_error(Rb, Ra))) < 1e-12
    # same heading: the error is the roll difference, wrapped, up to arccos' precision near 0
    assert abs(err - abs(wrap_angle(a - b))) < 2e-6


@SETTINGS
@given(angles, angles)
def test_wrap_and_unwrap(prev, raw):
    w = float(wrap_angle(raw))
    assert -math.pi < w <= math.pi and abs(math.sin(w - raw)) < 1e-9 and abs(math.cos(w - raw) - 1) < 1e-9
    u = unwrap_next_scalar(prev, raw)
    assert abs(u - prev) <= math.pi + 1e-9
    assert abs(math.remainder(u - raw, 2 * math.pi)) < 1e-9


@SETTINGS
@given(st.floats(0.0, 0.01), st.floats(-10.0, 10.0), st.floats(0.0, 200.0), st.floats(1e-4, 0.1))
@example(0.0, 0.0, 0.0, 0.025)
@example(0.005, 0.0, 0.0, 0.025)
def test_unicycle_increment_matches_the_exact_step_and_the_arc(u1, u2, kappa, dt):
    dR, dp = np.empty((3, 3)), np.empty(3)
    unicycle_increment(u1, u2, kappa, dt, dR, dp)  # the period's kernel
    assert is_rotation(dR)
    R, p = unicycle_step(np.eye(3), np.zeros(3), u1, u2, kappa, dt)
    np.testing.assert_allclose(dR, R, atol=1e-12)
    np.testing.assert_allclose(dp, p, atol=1e-12)
    if u2 == 0.0:  # no roll: a planar arc of radius 1/κ in the y–z plane, curving toward −y
        s = u1 * dt
        want = [0.0, -(1 - math.cos(kappa * s)) / kappa, math.sin(kappa * s) / kappa] if kappa > 0 else [0, 0, s]
        np.testing.assert_allclose(dp, want, atol=1e-12)
    else:  # the heading turns about the tip's x axis only by κ·s; rolling does not move the tip sideways
        assert abs(np.linalg.norm(dp) - u1 * dt) <= u1 * dt * (kappa * u1 * dt) ** 2 + 1e-15


@SETTINGS
@given(angles)
def test_rz_is_the_roll(theta):
    R = rot_z(theta)
    assert is_rotation(R)
    assert abs(wrap_angle(float(twist_angle(R)) - theta)) < 1e-9 and -math.pi < float(twist_angle(R)) <= math.pi
