"""Property tests (hypothesis) of Rucker's sliding-mode law on edge cases: targets on the
tip axis, at the tip, behind it, beside it, on the reachable-workspace boundary, and poses
rolled by ±π. They check the law's guarantees, not only that it runs: finite commands,
|u_α| = λ2 (or ≤ λ2 in a boundary layer), u_α·σ ≥ 0, σ turning by −φ when the tip rolls by +φ,
the stop and terminal-step rules, and the torus condition at the workspace boundary."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st

from control.sliding_mode import (
    SlidingModeConfig,
    SlidingModeController,
    outside_torus,
    required_curvature_per_m,
    roll_rate_command,
    sliding_variable,
    tip_frame_error,
)
from needle_mj import constants as C
from needle_mj.geometry import from_swing_twist, rot_z, wrap_angle

SETTINGS = settings(max_examples=80, deadline=None)
coord = st.floats(-0.2, 0.2, allow_nan=False) | st.sampled_from([0.0, -0.0, 1e-12, -1e-12, 0.075])
# target offsets from the tip in its own frame: generic, on the axis, at the tip, behind, beside
offsets = st.tuples(coord, coord, coord) | st.sampled_from(
    [(0, 0, 0.05), (0, 0, 0), (0, 0, -0.03), (0.01, 0, 0), (0, -0.01, 0), (0, 0.01, 1e-9), (-1e-12, 0, 0.06)])
headings = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(0.05, 1)).filter(lambda v: np.linalg.norm(v) > 0.05)
rolls = st.floats(-10, 10, allow_nan=False) | st.sampled_from([math.pi, -math.pi, 0.0])


def pose(eta, theta):
    eta = np.asarray(eta, float)
    return from_swing_twist(eta / np.linalg.norm(eta), theta)


@SETTINGS
@given(offsets, headings, rolls, st.floats(0.0, 0.2), st.sampled_from([0.0, 0.05, C.ROLL_SPEED_RAD_PER_S / 40]))
@example((0.0, 0.0, 0.05), (0, 0, 1), 0.0, 0.0, 0.0)  # straight ahead, on the axis
@example((0.0, 0.0, -0.01), (0, 0, 1), 0.0, 0.0, 0.0)  # behind the tip
@example((0.0, 0.0, 0.0), (0, 0, 1), 0.0, 0.0, 0.0)  # at the tip
def test_commands_obey_the_law(offset, eta, theta, ins, eps):
    cfg = SlidingModeConfig(boundary_layer_rad=eps)
    R = pose(eta, theta)
    p = np.array([0.001, -0.002, 0.03])
    target = p + R @ np.asarray(offset, float)
    cmd = SlidingModeController(cfg).command(p, R, target, ins)
    e = cmd.error_tip_m[0]
    np.testing.assert_allclose(R @ e + p, target, atol=1e-12)  # e = Rᵀ(target − p)
    for a in (cmd.u_insert_m_per_s, cmd.u_roll_rad_per_s, cmd.sigma_rad, cmd.error_tip_m):
        assert np.all(np.isfinite(a))
    sigma, u1, ua = float(cmd.sigma_rad[0]), float(cmd.u_insert_m_per_s[0]), float(cmd.u_roll_rad_per_s[0])
    lam1, lam2, T = cfg.insertion_speed_m_per_s, cfg.roll_speed_rad_per_s, cfg.period_s
    assert -math.pi <= sigma <= math.pi
    stop = bool(cmd.stop[0])
    assert stop == (e[2] <= 0 or ins >= cfg.max_insertion_m - 1e-12)
    if stop:  # the target is no longer ahead (or the length limit): nothing moves
        assert u1 == 0.0 and ua == 0.0
        return
    assert ua * sigma >= 0  # dσ/dt = −u2: the roll always turns σ toward 0
    if eps == 0.0:
        assert abs(ua) == (lam2 if sigma != 0 else 0.0)
    else:
        assert abs(ua) <= lam2 + 1e-12
        if abs(sigma) > eps:
            assert abs(ua) == lam2
        else:
            assert math.isclose(ua, lam2 * sigma / eps, rel_tol=1e-12, abs_tol=1e-15)
    assert 0.0 < u1 <= lam1 + 1e-15
    assert ins + u1 * T <= cfg.max_insertion_m + 1e-12  # never past the safety limit
    if e[2] < lam1 * T:  # terminal step: land on the target's plane, then end
        assert bool(cmd.final[0]) and math.isclose(u1 * T, min(e[2], cfg.max_insertion_m - ins), rel_tol=1e-9)


@SETTINGS
@given(offsets, rolls)
def test_rolling_the_tip_by_phi_turns_sigma_by_minus_phi(offset, phi):
    e = np.asarray(offset, float)
    if math.hypot(e[0], e[1]) < 1e-9:
        return  # σ is undefined on the axis
    sigma = float(sliding_variable(e))
    e_rolled = tip_frame_error(e, np.zeros(3), rot_z(phi))  # same target, tip rolled by +φ
    assert abs(wrap_angle(float(sliding_variable(e_rolled)) - (sigma - phi))) < 1e-9


@SETTINGS
@given(st.floats(-math.pi, math.pi), st.floats(0.1, 2 * math.pi))
def test_boundary_layer_of_lambda2_T_is_dead_beat_on_a_rigid_needle(sigma, lam2):
    """σ_{k+1} = σ_k − T·u_α: with ε = λ2·T a target inside the layer is in the bending
    plane after one period of pure roll (the claim in SlidingModeConfig's docstring)."""
    T = C.CONTROL_PERIOD_S
    eps = lam2 * T
    e = np.array([math.sin(sigma), -math.cos(sigma), 1.0]) * 0.02  # a target at angle σ
    u = float(roll_rate_command(sliding_variable(e), lam2, eps))
    after = float(sliding_variable(tip_frame_error(e, np.zeros(3), rot_z(u * T))))
    if abs(sigma) <= eps:
        assert abs(after) < 1e-9
    else:  # outside the layer it rolls at full speed and σ shrinks by λ2·T
        assert abs(abs(after) - (abs(sigma) - eps)) < 1e-9


@SETTINGS
@given(st.floats(1.0, 50.0), st.floats(0.0, 2 * math.pi), st.floats(-math.pi / 2, math.pi / 2))
@example(5.0, 0.0, 0.0)
def test_the_workspace_boundary_is_the_torus(kappa, azimuth, psi):
    """A point on the torus (r − 1/κ)² + e_z² = 1/κ² needs exactly curvature κ; a point
    moved a little off the torus tube is reachable (κ_req < κ), one moved into it is not."""
    rho = 1.0 / kappa
    r = rho - rho * math.cos(psi)  # the circle of radius 1/κ through the tip, tangent to its axis
    z = rho * math.sin(psi)
    if r < 1e-6 * rho:
        return  # the tip itself
    e = np.array([r * math.cos(azimuth), r * math.sin(azimuth), z])
    assert math.isclose(float(required_curvature_per_m(e)), kappa, rel_tol=1e-9)
    def moved(delta):  # along the normal of the tube's circle, centre (r, z) = (1/κ, 0)
        r2, z2 = rho + (1 + delta) * (r - rho), (1 + delta) * z
        return np.array([r2 * math.cos(azimuth), r2 * math.sin(azimuth), z2])

    delta = 0.02 * r / rho  # small beside r, so the point stays in its own half-plane (r > 0)
    off, into = moved(delta), moved(-delta)
    assert bool(outside_torus(off, kappa)) and float(required_curvature_per_m(off)) < kappa
    assert not bool(outside_torus(into, kappa)) and float(required_curvature_per_m(into)) > kappa
