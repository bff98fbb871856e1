"""The elastic tissue grip (`TissueFriction.presliding_rad`) against its closed forms.

A tip link held by friction F through a grip of stiffness k = F/φ_p, driven through the shaft
(stiffness K = GJ/L from the drive to the tip), quasi-static:
- steady sliding: the grip is stretched by F/k = φ_p and the shaft by F/K, so the tip lags α by
  F·L/GJ exactly as without the grip (the grip moves the tissue, not the needle);
- after a reversal the tip turns back at once, at dq/dα = K/(K + k), while the collar sticks;
- the collar slips again once the grip torque has gone from +F to −F: after α has turned back
  by 2·(F·L/GJ + φ_p) (the Coulomb dead band 2·F·L/GJ plus the grip's 2·φ_p).
Off (φ_p = 0) the model has no collars, and the dumped preset no new key.
"""

import math

import numpy as np
import pytest

from needle_mj.batch import BatchSimulator
from needle_mj.config import NeedleParams, NumericsParams, load_tissue
from needle_mj.model import build_spec
from needle_mj.simulator import Simulator
from needle_mj.torsion import TorsionChain

TOL = 0.02  # the torsion validation's 2 % (tests/needle_mj/test_torsion.py)


def _tip_held_chain(needle: NeedleParams, F: float, phi: float) -> TorsionChain:
    numerics = NumericsParams()
    chain = TorsionChain(build_spec(needle, numerics, elastic_grip=True).compile(), needle, numerics)
    chain.reset()
    held = np.zeros(needle.n_links)
    held[-1] = F
    chain.set_friction(held, np.zeros(needle.n_links))
    chain.set_grip(held, np.zeros(needle.n_links), phi)
    return chain


def _run(chain: TorsionChain, u: float, duration_s: float, collar_q: int) -> np.ndarray:
    """Rows (α, q_tip, collar angle) after each MuJoCo step."""
    n = int(round(duration_s / chain.model.opt.timestep))
    out = np.empty((n, 3))
    for k in range(n):
        chain.advance(u, 1)
        out[k] = chain.alpha_rad, chain.tip_roll, chain.data.qpos[collar_q]
    return out


@pytest.mark.parametrize("n_links", [8, 16])
@pytest.mark.parametrize("phi", [0.1, 0.3])
def test_tip_grip_closed_forms(n_links, phi):
    needle = NeedleParams(n_links=n_links)
    GJ, L = needle.torsional_rigidity_nm2, needle.length_m
    lag = 0.3  # rad of steady twist
    F = lag * GJ / L
    K, k = GJ / L, F / phi
    chain = _tip_held_chain(needle, F, phi)
    cq = int(chain.collar_qadr[-1])
    speed = 1.0
    before = _run(chain, speed, 2 * (lag + phi) / speed + 1.0, cq)
    steady = before[-30:, 0] - before[-30:, 1]
    assert np.ptp(steady) < 1e-3 * lag, "lag has not settled"
    assert steady.mean() == pytest.approx(lag, rel=TOL)  # unchanged by the grip
    stretch = before[-1, 1] - before[-1, 2]
    assert stretch == pytest.approx(phi, rel=TOL)  # the grip carries F at F/k = φ_p
    after = _run(chain, -speed, 3 * (lag + phi) / speed, cq)
    turned = before[-1, 0] - after[:, 0]
    # the tip comes back at once, at K/(K + k), while the collar sticks
    early = turned < 0.5 * (lag + phi)
    slope = np.polyfit(turned[early], before[-1, 1] - after[early, 1], 1)[0]
    assert slope == pytest.approx(K / (K + k), rel=TOL)
    # the collar slips once α has turned back by 2(F·L/GJ + φ_p)
    moved = before[-1, 2] - after[:, 2]
    j = int(np.argmax(moved > 1e-3 * phi))
    assert moved[j] > 1e-3 * phi, "the collar never slipped"
    assert turned[j] == pytest.approx(2 * (lag + phi), rel=TOL)


def test_off_adds_nothing():
    needle, numerics = NeedleParams(n_links=8), NumericsParams()
    assert build_spec(needle, numerics).compile().nv == 8
    assert build_spec(needle, numerics, elastic_grip=True).compile().nv == 16
    brain = load_tissue("brain")
    assert brain.friction.presliding_rad == 0.0
    assert "presliding_rad" not in brain.model_dump()["friction"]
    assert Simulator(brain).model.nv == NeedleParams().n_links


def test_batch_matches_simulator_with_grip():
    """The batched step (BatchSimulator) gives the Simulator's bits with the grip on."""
    pre = load_tissue("gelatin")
    fr = pre.friction.model_copy(update={"presliding_rad": 0.4})
    pre = pre.model_copy(update={"friction": fr})
    needle = NeedleParams(n_links=8)
    seeds = [3, 4]
    alone = [Simulator(pre, needle=needle) for _ in seeds]
    for s, seed in zip(alone, seeds):
        s.reset(seed)
    batch = BatchSimulator([Simulator(pre, needle=needle) for _ in seeds])
    batch.reset(seeds)
    for p in range(120):
        u_roll = 2 * math.pi if (p // 18) % 2 == 0 else -2 * math.pi
        got = batch.step(np.full(2, 0.005), np.full(2, u_roll))
        want = [s.step(0.005, u_roll) for s in alone]
        for g, w in zip(got, want):
            assert g.roll_rad == w.roll_rad and g.alpha_rad == w.alpha_rad
            np.testing.assert_array_equal(g.tip_position_m, w.tip_position_m)
    batch.sync()
    for s, b in zip(alone, batch.sims):
        np.testing.assert_array_equal(s.chain.data.qpos, b.chain.data.qpos)
