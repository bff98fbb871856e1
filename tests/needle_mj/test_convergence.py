"""Doubling the number of links, or halving the MuJoCo timestep, changes results by less than
2 % (docs/design.md validation); the solver settings chosen for speed change nothing.

These are the studies that fix the default N (needle_mj.constants.DEFAULT_N_LINKS) and the
substeps per control period (needle_mj.constants.DEFAULT_TIMESTEP_S); models/needle.xml's
jacobian and island settings are checked against MuJoCo's sparse, island-splitting solve."""

import mujoco
import numpy as np
import pytest

from needle_mj import constants as C
from needle_mj.config import NeedleParams, NumericsParams
from needle_mj.experiments.pipeline.demo import run_open_loop
from needle_mj.simulator import Simulator

from .helpers import PRESETS
from needle_mj.validation import dead_band, measured_dead_band, rotate, steady_lag, straight_chain


def lag_trace(tissue, n_links, seeds=(0, 1), substeps=None):
    numerics = NumericsParams() if substeps is None else NumericsParams(timestep_s=C.CONTROL_PERIOD_S / substeps)
    sim = Simulator(tissue, needle=NeedleParams(n_links=n_links), numerics=numerics)
    return np.concatenate([[o.roll_rad - o.alpha_rad for o in run_open_loop(sim, s, depth_m=0.06)] for s in seeds])


@pytest.mark.parametrize("tissue", PRESETS)
@pytest.mark.parametrize("n_links", [C.DEFAULT_N_LINKS, 2 * C.DEFAULT_N_LINKS])
def test_doubling_links_changes_steering_lag_by_under_2_percent(tissue, n_links):
    a, b = lag_trace(tissue, n_links), lag_trace(tissue, 2 * n_links)
    mean_a, mean_b = np.abs(a).mean(), np.abs(b).mean()
    assert mean_a == pytest.approx(mean_b, rel=0.02)
    assert np.percentile(np.abs(a), 95) == pytest.approx(np.percentile(np.abs(b), 95), rel=0.02)
    # the whole roll trajectory, not just its statistics
    assert np.sqrt(np.mean((a - b) ** 2)) < 0.02 * mean_b


@pytest.mark.parametrize("n_links", [8, 16, 32])
def test_doubling_links_changes_rod_lag_and_dead_band_by_under_2_percent(n_links):
    m_f = 3e-3
    out = []
    for n in (n_links, 2 * n_links):
        needle = NeedleParams(n_links=n)
        chain = straight_chain(needle, m_f)
        before = rotate(chain, 1.0, steady_lag(m_f, needle) * 2 + 0.5)
        after = rotate(chain, -1.0, 1.5 * dead_band(m_f, needle))
        out.append((before[-1, 0] - before[-1, 1], measured_dead_band(before, after, 1e-3 * dead_band(m_f, needle))))
    assert out[0][0] == pytest.approx(out[1][0], rel=0.02)
    assert out[0][1] == pytest.approx(out[1][1], rel=0.02)


@pytest.mark.parametrize("tissue", PRESETS)
def test_halving_the_timestep_changes_steering_lag_by_under_2_percent(tissue):
    k = NumericsParams().substeps
    a = lag_trace(tissue, C.DEFAULT_N_LINKS, substeps=k)
    b = lag_trace(tissue, C.DEFAULT_N_LINKS, substeps=2 * k)
    mean_b = np.abs(b).mean()
    assert np.abs(a).mean() == pytest.approx(mean_b, rel=0.02)
    assert np.percentile(np.abs(a), 95) == pytest.approx(np.percentile(np.abs(b), 95), rel=0.02)
    assert np.sqrt(np.mean((a - b) ** 2)) < 0.02 * mean_b


def test_halving_the_timestep_changes_rod_lag_and_dead_band_by_under_2_percent():
    m_f, needle = 3e-3, NeedleParams()
    k = NumericsParams().substeps
    out = []
    for n in (k, 2 * k):
        chain = straight_chain(needle, m_f, NumericsParams(timestep_s=C.CONTROL_PERIOD_S / n))
        before = rotate(chain, 1.0, steady_lag(m_f, needle) * 2 + 0.5)
        after = rotate(chain, -1.0, 1.5 * dead_band(m_f, needle))
        out.append((before[-1, 0] - before[-1, 1], measured_dead_band(before, after, 1e-3 * dead_band(m_f, needle))))
    assert out[0][0] == pytest.approx(out[1][0], rel=0.02)
    assert out[0][1] == pytest.approx(out[1][1], rel=0.02)


def test_dense_jacobian_without_islands_is_the_sparse_island_solve():
    """needle.xml picks the dense constraint Jacobian and turns island discovery off only for
    speed: with nv = N it is the same Newton solve, so the roll trajectory through reversals
    under Coulomb friction must equal MuJoCo's sparse, island-splitting one to rounding."""
    needle, m_f = NeedleParams(), 4e-3
    rows = []
    for jacobian, island in ((None, False), (mujoco.mjtJacobian.mjJAC_SPARSE, True)):
        chain = straight_chain(needle, m_f)
        if jacobian is not None:  # the MJCF's choice, undone
            chain.model.opt.jacobian = int(jacobian)
            chain.model.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_ISLAND)
        assert (chain.model.opt.jacobian == mujoco.mjtJacobian.mjJAC_DENSE) == (jacobian is None)
        assert bool(chain.model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_ISLAND) == (not island)
        rows.append(np.vstack([rotate(chain, u, 0.6) for u in (2 * np.pi, -2 * np.pi, 1.0, -4.0)]))
    lag = steady_lag(m_f, needle)
    assert np.ptp(rows[0][:, 1]) > lag  # the tip moved, not just the base inside the dead band
    # to the Newton tolerance (sparse differs by 2e-9 rad); settings that change the solve move
    # the tip far more here: CG by 9e-3 rad, ls_iterations 10 instead of 50 by 3e-5 rad
    np.testing.assert_allclose(rows[0], rows[1], rtol=0, atol=1e-6 * lag)

