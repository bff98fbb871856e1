"""A needle that starts an insertion already wound (`SetupParams.prewind_rad`): the carried
twist is the Coulomb statics of the chain wound at its base, the first sample reads α = θ = 0,
and the wound shaft answers a roll in the winding direction at once."""

import math

import numpy as np
import pytest

from needle_mj import constants as C
from needle_mj.config import ConfigError, PlausibilityWarning, SetupParams, load_tissue, validated
from needle_mj.simulator import PREWIND_RATE_RAD_PER_S, Simulator

T = C.CONTROL_PERIOD_S


def gelatin_setup(prewind_rad: float) -> SetupParams:
    base = load_tissue("gelatin").setup_params().model_dump()
    return SetupParams.model_validate({**base, "prewind_rad": prewind_rad})


def wound_statics_rad(sim: Simulator) -> float:
    """The drive's activation less the tip roll of the lumped chain at rest after winding past
    its steady lag, with the tip at the entry point: every link slides the same way, so it
    holds its full channel friction F_j, tendon i carries T_i = Σ_{j ≥ i} F_j, and the drive
    (a servo of the tendons' stiffness k = GJ/h) and each tendon twist by T_i/k. The lumped
    form of m_f·L²/(2GJ) (`validation.steady_lag`) for a friction that varies along the shaft."""
    F, _, _ = sim.tissue.link_friction(sim.link_bounds_m - sim.needle.length_m, 0.0)
    k = sim.needle.torsional_rigidity_nm2 / sim.needle.link_length_m
    return float(np.cumsum(F[::-1]).sum() / k)


def test_the_carried_twist_is_the_statics_of_the_wound_chain_and_the_first_sample_reads_zero():
    sim = Simulator("gelatin", setup=gelatin_setup(2.0))
    obs = sim.reset(0)
    a0 = sim.state.alpha_ref_rad
    assert a0 == pytest.approx(wound_statics_rad(sim), rel=1e-3)  # (the friction constraint is soft)
    assert 0.3 < a0 < 2.0  # wound past its steady lag: the rest of the 2 rad is rigid rotation
    assert sim.chain.tip_roll == 0.0 and sim.chain.alpha_rad == a0
    assert obs.alpha_rad == 0.0 and obs.roll_rad == 0.0 and obs.tip_link_roll_rad == 0.0
    rolls = sim.chain.rolls
    assert (np.diff(rolls) <= 0.0).all() and rolls[0] > 0.0  # wound: the base ahead of the tip
    assert not sim.chain.data.qvel.any() and sim.chain.data.time == 0.0
    # at rest: another period with the drive still hardly moves it (the soft Coulomb hold creeps)
    sim.chain.advance(0.0, sim.numerics.substeps)
    assert np.abs(sim.chain.rolls - rolls).max() < 1e-5


def test_a_short_wind_is_carried_whole():
    # below the steady lag the tip never breaks away: all of the wind stays as twist
    p = 0.1
    sim = Simulator("gelatin", setup=gelatin_setup(p))
    sim.reset(0)
    assert sim.state.alpha_ref_rad == pytest.approx(p, abs=2e-3)


def test_rolling_on_in_the_winding_direction_turns_the_tip_at_once():
    """From an untwisted start the tip waits for the wind-up (about the carried twist of α);
    from a wound one it follows the drive from the first period."""
    u = 0.5  # rad/s: 12.5 mrad of α a period resolves the break-away
    def alpha_until_tip_moves(prewind_rad: float) -> tuple[float, float]:
        sim = Simulator("gelatin", setup=gelatin_setup(prewind_rad))
        sim.reset(1)
        for _ in range(400):
            o = sim.step(0.0, u)
            if o.tip_link_roll_rad > 0.01:
                return o.alpha_rad, sim.state.alpha_ref_rad
        raise AssertionError("the tip never moved")

    (cold, _), (wound, a0) = alpha_until_tip_moves(0.0), alpha_until_tip_moves(2.0)
    assert wound < 0.1 * cold
    assert cold - wound == pytest.approx(a0, rel=0.05)  # what the cold start spends winding up


def test_the_wind_rate_is_bounded_and_zero_changes_nothing():
    sim = Simulator("gelatin", setup=gelatin_setup(0.0))
    sim.reset(0)
    assert sim.state.alpha_ref_rad == 0.0 and sim.chain.data.time == 0.0  # no wind: nothing ran
    assert "prewind_rad" not in gelatin_setup(0.0).model_dump()  # (manifests without it still match)
    assert gelatin_setup(0.5).model_dump()["prewind_rad"] == 0.5
    assert math.ceil(2.0 / (PREWIND_RATE_RAD_PER_S * T)) == 13  # 2 rad: 13 periods at ≤ 2π rad/s


@pytest.mark.parametrize("bad", [-0.1, float("nan"), 291.0, 1e12])
def test_bad_prewind_is_refused(bad):
    with pytest.raises((ConfigError, ValueError)):
        SetupParams(prewind_rad=bad)


def test_the_prewind_bound_is_the_needles_elastic_twist():
    """Issue 24 (6): 1e12 rad spun for ever. The refuse limit is the most twist the paper's tube
    holds elastically, 2γ_max·L/OD, and between two turns and that limit it only warns."""
    limit = C.NITINOL_MAX_SHEAR_STRAIN * 2 * C.NEEDLE_LENGTH_M / C.NEEDLE_OUTER_DIAMETER_M
    assert C.PREWIND_BOUNDS.refuse_above == limit == -C.PREWIND_BOUNDS.refuse_below
    assert 280 < limit < 300  # 46 turns: γ ≈ 14 % over the 1.3 m, 1.24 mm tube
    with pytest.warns(PlausibilityWarning, match="prewind_rad = 100 rad is unusual"):
        SetupParams(prewind_rad=100.0)
    with pytest.raises(ConfigError, match="prewind_rad: .* cannot be physical"):
        validated(SetupParams, "setup", prewind_rad=limit * 1.001)
