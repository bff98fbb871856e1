"""The sliding-mode law of Rucker et al. (2013) as docs/design.md states it: frames, signs, the
boundary layer, the stop rule, reachability and the error bound."""

import math

import numpy as np
import pytest

from control.sliding_mode import (
    SlidingModeConfig,
    SlidingModeController,
    outside_torus,
    required_curvature_per_m,
    roll_rate_command,
    rucker_error_bound_m,
    sliding_variable,
    tip_frame_error,
)
from needle_mj import constants as C
from needle_mj.config import ConfigError, validated
from needle_mj.geometry import rot_z, so3_exp

LAMBDA2 = C.ROLL_SPEED_RAD_PER_S
T = C.CONTROL_PERIOD_S


def random_rotation(rng):
    return so3_exp(rng.normal(size=3))


# ------------------------------------------------------------------------------ frames and σ
def test_tip_frame_error_is_the_target_in_tip_coordinates():
    rng = np.random.default_rng(0)
    R, p = random_rotation(rng), rng.normal(size=3)
    e_tip = np.array([0.001, -0.002, 0.03])
    target = p + R @ e_tip  # place the target at a known tip-frame offset
    np.testing.assert_allclose(tip_frame_error(target, p, R), e_tip, atol=1e-15)


def test_tip_frame_error_broadcasts_over_a_batch():
    rng = np.random.default_rng(1)
    Rs = np.array([random_rotation(rng) for _ in range(5)])
    ps, ts = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    batch = tip_frame_error(ts, ps, Rs)
    for k in range(5):
        np.testing.assert_allclose(batch[k], Rs[k].T @ (ts[k] - ps[k]), atol=1e-14)


def test_target_on_minus_y_gives_sigma_zero_and_no_roll():
    e = np.array([0.0, -0.004, 0.05])  # on the bending side
    assert sliding_variable(e) == 0.0
    assert roll_rate_command(sliding_variable(e)) == 0.0


@pytest.mark.parametrize(
    "e,sigma",
    [
        ((0.003, 0.0, 0.05), math.pi / 2),   # +x
        ((-0.003, 0.0, 0.05), -math.pi / 2),  # −x
        ((0.0, 0.003, 0.05), math.pi),        # +y: opposite the bending direction
        ((0.002, -0.002, 0.05), math.pi / 4),
    ],
)
def test_sigma_is_the_angle_from_the_bending_direction(e, sigma):
    assert sliding_variable(np.array(e)) == pytest.approx(sigma, abs=1e-15)


@pytest.mark.parametrize("side", [+1.0, -1.0])
def test_controller_rolls_toward_a_lateral_target_and_sigma_decreases_as_minus_u2(side):
    """A target on ±x: u_α = ±λ2, and rolling the tip frame by u2·dt (R → R·Rz(u2·dt))
    changes σ by exactly −u2·dt, so σ goes to 0 and the target ends on −y."""
    R, p = np.eye(3), np.zeros(3)
    target = np.array([side * 0.003, 0.0, 0.05])
    ctl = SlidingModeController()
    sigma0 = sliding_variable(tip_frame_error(target, p, R))
    cmd = ctl.command(p, R, target)
    u2 = cmd.u_roll_rad_per_s[0]
    assert u2 == pytest.approx(side * LAMBDA2)
    assert cmd.u_insert_m_per_s[0] == pytest.approx(C.INSERTION_SPEED_M_PER_S)
    dt = 1e-3
    sigma1 = sliding_variable(tip_frame_error(target, p, R @ rot_z(u2 * dt)))
    assert (sigma1 - sigma0) / dt == pytest.approx(-u2, rel=1e-9)
    # keep rolling under the law: |σ| falls to within one step of 0 and stays there
    sig = sigma0
    for _ in range(20):
        R = R @ rot_z(ctl.command(p, R, target).u_roll_rad_per_s[0] * T)
        sig = sliding_variable(tip_frame_error(target, p, R))
    assert abs(sig) <= LAMBDA2 * T + 1e-12
    e = tip_frame_error(target, p, R)
    assert e[1] < 0 and abs(e[0]) < 0.003 * math.sin(LAMBDA2 * T) + 1e-12


# ------------------------------------------------------------------------------ the inputs
def test_boundary_layer_is_linear_inside_and_saturates_outside():
    eps = 0.2
    sig = np.linspace(-math.pi, math.pi, 2001)
    u = roll_rate_command(sig, LAMBDA2, eps)
    inside = np.abs(sig) <= eps
    np.testing.assert_allclose(u[inside], LAMBDA2 * sig[inside] / eps)
    np.testing.assert_allclose(u[~inside], LAMBDA2 * np.sign(sig[~inside]))
    assert np.all(np.abs(u) <= LAMBDA2 + 1e-12)
    assert np.max(np.abs(np.diff(u))) < 2 * LAMBDA2 * (sig[1] - sig[0]) / eps  # continuous
    np.testing.assert_array_equal(roll_rate_command(sig, LAMBDA2, 0.0), LAMBDA2 * np.sign(sig))


def test_boundary_layer_of_lambda2_T_is_deadbeat_in_discrete_time():
    """σ_{k+1} = σ_k − T·u_α: with ε = λ2·T a rigid tip lands on σ = 0 in one period from inside
    the layer, and never crosses it from outside."""
    ctl = SlidingModeController(SlidingModeConfig(boundary_layer_rad=LAMBDA2 * T))
    target = np.array([0.003 * math.sin(1.0), -0.003 * math.cos(1.0), 0.05])  # σ0 = 1 rad, not a multiple of λ2·T
    R = np.eye(3)
    sigmas = []
    for _ in range(12):
        R = R @ rot_z(ctl.command(np.zeros(3), R, target).u_roll_rad_per_s[0] * T)
        sigmas.append(sliding_variable(tip_frame_error(target, np.zeros(3), R)))
    assert np.all(np.diff(sigmas[:10]) <= 1e-12) and min(sigmas) >= -1e-12
    assert abs(sigmas[-1]) < 1e-12


def test_stop_when_the_target_is_no_longer_ahead():
    ctl = SlidingModeController()
    for ez in (0.0, -1e-6, -0.01):
        cmd = ctl.command(np.zeros(3), np.eye(3), np.array([0.001, 0.0, ez]))
        assert cmd.stop[0] and cmd.u_insert_m_per_s[0] == 0.0 and cmd.u_roll_rad_per_s[0] == 0.0


def test_terminal_step_inserts_only_the_remaining_distance():
    lam1 = C.INSERTION_SPEED_M_PER_S
    on = SlidingModeController(SlidingModeConfig(terminal_step=True))
    off = SlidingModeController(SlidingModeConfig(terminal_step=False))
    ez = 0.4 * lam1 * T
    target = np.array([0.0, -1e-5, ez])
    c_on, c_off = on.command(np.zeros(3), np.eye(3), target), off.command(np.zeros(3), np.eye(3), target)
    assert c_on.final[0] and not c_on.stop[0]
    assert c_on.u_insert_m_per_s[0] * T == pytest.approx(ez)
    assert not c_off.final[0] and c_off.u_insert_m_per_s[0] == lam1
    far = on.command(np.zeros(3), np.eye(3), np.array([0.0, 0.0, 2 * lam1 * T]))
    assert not far.final[0] and far.u_insert_m_per_s[0] == lam1


def test_insertion_limit_caps_the_last_step_and_then_stops():
    cfg = SlidingModeConfig(max_insertion_m=0.05)
    ctl = SlidingModeController(cfg)
    target = np.array([0.0, 0.0, 0.07])
    near = ctl.command(np.zeros(3), np.eye(3), target, insert_len_m=0.05 - 0.3 * cfg.insertion_speed_m_per_s * T)
    assert near.final[0] and near.u_insert_m_per_s[0] * T == pytest.approx(0.3 * cfg.insertion_speed_m_per_s * T)
    at = ctl.command(np.zeros(3), np.eye(3), target, insert_len_m=0.05)
    assert at.stop[0] and at.u_insert_m_per_s[0] == 0.0


def test_batched_command_equals_one_by_one():
    rng = np.random.default_rng(3)
    n = 16
    Rs = np.array([random_rotation(rng) for _ in range(n)])
    ps = rng.normal(scale=0.01, size=(n, 3))
    ts = rng.normal(scale=0.03, size=(n, 3))
    ins = rng.uniform(0, 0.2, n)
    ctl = SlidingModeController(SlidingModeConfig(boundary_layer_rad=0.3))
    batch = ctl.command(ps, Rs, ts, ins)
    for k in range(n):
        one = ctl.command(ps[k], Rs[k], ts[k], ins[k])
        for name in ("u_insert_m_per_s", "u_roll_rad_per_s", "stop", "final", "sigma_rad"):
            assert getattr(batch, name)[k] == getattr(one, name)[0], name
    assert batch.stop.any() and (~batch.stop).any()  # both branches exercised


# ------------------------------------------------------------------------------ reachability
def test_outside_torus_equals_the_torus_formula_and_the_required_curvature():
    rng = np.random.default_rng(4)
    e = rng.uniform([-0.05, -0.05, -0.02], [0.05, 0.05, 0.1], size=(20000, 3))
    kappa = 5.0
    r = np.hypot(e[:, 0], e[:, 1])
    torus = (r - 1 / kappa) ** 2 + e[:, 2] ** 2 >= 1 / kappa**2
    np.testing.assert_array_equal(outside_torus(e, kappa), torus)
    np.testing.assert_array_equal(required_curvature_per_m(e) <= kappa, torus)


def test_required_curvature_is_that_of_the_arc_through_the_target():
    for kappa in (2.0, 5.0, 11.0):
        for s in np.linspace(0.01, 0.2, 7):  # points on the tip's own circle (curving toward −y)
            e = np.array([0.0, -(1 - math.cos(kappa * s)) / kappa, math.sin(kappa * s) / kappa])
            if e[2] > 0:
                assert required_curvature_per_m(e) == pytest.approx(kappa, rel=1e-10)
    assert required_curvature_per_m(np.array([0.0, 0.0, 0.05])) == 0.0


# ------------------------------------------------------------------------------ the bound
def test_rucker_bound_at_the_paper_gains():
    lam = LAMBDA2 / (5.0 * C.INSERTION_SPEED_M_PER_S)  # λ̄ ≈ 251
    bound = rucker_error_bound_m(5.0)
    assert bound == pytest.approx((1 + 4 * math.pi) / lam**2 / 5.0, rel=1e-3)  # large-λ̄ limit
    assert 40e-6 < bound < 45e-6
    assert SlidingModeConfig().error_bound_m(5.0) == bound


def test_rucker_bound_shrinks_with_roll_speed_and_needs_lambda_bar_above_one():
    b = [rucker_error_bound_m(5.0, 5e-3, w) for w in (1.0, 2.0, 2 * math.pi, 20.0)]
    assert all(x > y for x, y in zip(b, b[1:]))
    with pytest.raises(ValueError, match="λ2 > κ·λ1"):
        rucker_error_bound_m(5.0, 5e-3, 0.02)
    np.testing.assert_allclose(rucker_error_bound_m(np.array([3.0, 5.0])), [rucker_error_bound_m(3.0), rucker_error_bound_m(5.0)])


# ------------------------------------------------------------------------------ config
def test_config_defaults_are_the_papers():
    cfg = SlidingModeConfig()
    assert cfg.insertion_speed_m_per_s == 5e-3
    assert cfg.roll_speed_rad_per_s == 2 * math.pi
    assert cfg.boundary_layer_rad == 0.0
    assert cfg.alignment_lead_m == pytest.approx(2.5e-3)


def test_the_rate_is_the_control_rate_not_a_setting():
    cfg = SlidingModeConfig()
    assert "rate_hz" not in SlidingModeConfig.model_fields
    assert cfg.period_s == C.CONTROL_PERIOD_S == 1 / 40
    # dumps still record it where it was a field (manifests keep their bytes), and read back
    dump = cfg.model_dump(mode="json")
    assert list(dump)[:3] == ["insertion_speed_m_per_s", "roll_speed_rad_per_s", "rate_hz"] and dump["rate_hz"] == 40.0
    assert SlidingModeConfig(**dump) == cfg
    assert validated(SlidingModeConfig, "controller", rate_hz=40) == cfg
    with pytest.raises(ConfigError, match=r"rate_hz cannot be set: it is the control rate, 40 Hz.*got 50\.0"):
        validated(SlidingModeConfig, "controller", rate_hz=50.0)


@pytest.mark.parametrize(
    "kw,fragment",
    [
        ({"rate_hz": 50.0}, "rate_hz"),
        ({"rate_hz": "40"}, "rate_hz"),
        ({"insertion_speed_m_per_s": 0.0}, "insertion_speed_m_per_s"),
        ({"roll_speed_rad_per_s": float("nan")}, "roll_speed_rad_per_s"),
        ({"boundary_layer_rad": -0.1}, "boundary_layer_rad"),
        ({"gain": 1.0}, "gain"),
    ],
)
def test_bad_config_is_refused_with_one_line(kw, fragment):
    with pytest.raises(ConfigError) as err:
        validated(SlidingModeConfig, "controller", **kw)
    assert fragment in str(err.value) and "\n" not in str(err.value)


def test_config_is_frozen():
    cfg = SlidingModeConfig()
    with pytest.raises(Exception):
        cfg.roll_speed_rad_per_s = 1.0
