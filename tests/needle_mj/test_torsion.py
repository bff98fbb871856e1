"""The torsion chain against the closed forms of a rod with Coulomb friction (docs/literature.md,
"Standard mechanics"): steady lag m_f·L²/(2GJ), dead band m_f·L²/GJ, twist T·L/GJ."""

import math

import numpy as np
import pytest

from needle_mj.config import NeedleParams

from needle_mj.validation import dead_band, measured_dead_band, rotate, steady_lag, straight_chain, tip_twist

TOL = 0.02  # the 2 %


@pytest.mark.parametrize("n_links", [8, 16, 32])
@pytest.mark.parametrize("m_f", [1.5e-3, 4e-3])
@pytest.mark.parametrize("speed", [1.0, 2 * math.pi])
def test_steady_lag_matches_rod(n_links, m_f, speed):
    needle = NeedleParams(n_links=n_links)
    chain = straight_chain(needle, m_f)
    expected = steady_lag(m_f, needle)
    rows = rotate(chain, speed, 2 * expected / speed + 0.6)
    lag = rows[-40:, 0] - rows[-40:, 1]
    assert np.ptp(lag) < 1e-3 * expected, "lag has not settled"
    assert lag.mean() == pytest.approx(expected, rel=TOL)


@pytest.mark.parametrize("n_links", [8, 16, 32])
@pytest.mark.parametrize("shear_modulus_pa", [11e9, 20e9, 28e9])
def test_dead_band_on_reversal(n_links, shear_modulus_pa):
    needle = NeedleParams(n_links=n_links, shear_modulus_pa=shear_modulus_pa)
    m_f = 3e-3
    chain = straight_chain(needle, m_f)
    expected = dead_band(m_f, needle)
    speed = 1.0
    before = rotate(chain, speed, 0.5 * expected / speed + 0.5)
    after = rotate(chain, -speed, 1.5 * expected / speed)
    db = measured_dead_band(before, after, eps=1e-3 * expected)
    assert db == pytest.approx(expected, rel=TOL)
    # and the tip then settles at the mirrored lag: total hysteresis = dead band
    rows = rotate(chain, -speed, 0.5)
    assert (rows[-1, 1] - rows[-1, 0]) == pytest.approx(steady_lag(m_f, needle), rel=TOL)


@pytest.mark.parametrize("n_links", [4, 16, 32])
@pytest.mark.parametrize("torque_nm", [2e-4, -8e-4])
def test_frictionless_twist_under_tip_torque(n_links, torque_nm):
    needle = NeedleParams(n_links=n_links)
    chain = straight_chain(needle, 0.0)
    chain.apply_tip_torque(torque_nm)
    rows = rotate(chain, 0.0, 0.5)
    twist = rows[-1, 1] - rows[-1, 0]
    assert twist == pytest.approx(tip_twist(torque_nm, needle), rel=TOL)
    # the twist is linear along the shaft: each node carries the same torque
    q = chain.rolls
    s = needle.link_length_m * np.arange(1, n_links + 1)
    np.testing.assert_allclose(q, torque_nm * s / needle.torsional_rigidity_nm2, rtol=TOL, atol=1e-9)


def test_tip_torque_adds_to_friction_lag():
    """With friction and a resisting tip torque τ: lag = (τL + m_f L²/2)/GJ."""
    needle = NeedleParams()
    m_f, tau = 2e-3, 5e-4
    chain = straight_chain(needle, m_f)
    chain.apply_tip_torque(-tau)  # resists positive rotation
    expected = (tau * needle.length_m + m_f * needle.length_m**2 / 2) / needle.torsional_rigidity_nm2
    rows = rotate(chain, 2.0, 2 * expected / 2.0 + 0.6)
    assert (rows[-1, 0] - rows[-1, 1]) == pytest.approx(expected, rel=TOL)


def test_below_breakaway_the_tip_does_not_move():
    """Dry friction holds: a base rotation smaller than the dead band never reaches the tip."""
    needle = NeedleParams()
    m_f = 3e-3
    chain = straight_chain(needle, m_f)
    small = 0.3 * dead_band(m_f, needle)
    rotate(chain, 1.0, small)
    rows = rotate(chain, 0.0, 1.0)  # hold: no creep under the sustained twist
    assert abs(rows[-1, 1]) < 1e-3 * small
    assert rows[-1, 0] == pytest.approx(small, rel=0.01)


def test_stick_slip_rule_and_friction_state_hand_over():
    """A link below the stick velocity gets kinetic + static extra, one above the kinetic
    level; a chain given another's friction state (and grip state, where the tissue grips) and
    MuJoCo state steps on identically."""
    import mujoco

    from needle_mj.simulator import Simulator
    from needle_mj.torsion import stick_slip_frictionloss

    got = stick_slip_frictionloss(np.array([1.0, 1.0, 2.0]), np.array([0.5, 0.5, 0.5]), np.array([0.0, -0.2, 0.05]), 0.1)
    np.testing.assert_array_equal(got, [1.5, 1.0, 2.5])
    a, b = Simulator("gelatin"), Simulator("gelatin")
    a.reset(1)
    b.reset(2)
    for _ in range(30):
        a.step(0.005, 3.0)
    fs = a.chain.friction_state
    assert fs.static_extra_nm.any() and fs.stick_velocity_rad_per_s < np.inf  # gelatin sticks and slips
    b.chain.friction_state = fs
    if a.chain.grip_state is not None:  # gelatin's elastic grip: its collars' friction and springs too
        b.chain.grip_state = a.chain.grip_state
    state = np.empty(mujoco.mj_stateSize(a.model, mujoco.mjtState.mjSTATE_INTEGRATION))
    mujoco.mj_getState(a.model, a.chain.data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
    mujoco.mj_setState(b.model, b.chain.data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
    for ch in (a.chain, b.chain):
        ch.advance(-2.0, 3)
    np.testing.assert_array_equal(a.chain.rolls, b.chain.rolls)
    np.testing.assert_array_equal(a.model.dof_frictionloss, b.model.dof_frictionloss)
