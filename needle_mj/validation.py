"""The closed forms the torsion chain is validated against, and the helpers that measure the
chain the same way (a uniform rod of length L, torsional rigidity GJ, uniform Coulomb friction
m_f per unit length, free tip; docs/literature.md "Standard mechanics").

Used by the tests (tests/needle_mj/test_torsion.py, test_convergence.py), the estimator tests and
benchmarks/bench_sim.py, so that a benchmark never imports test code.
"""

from __future__ import annotations

import numpy as np

from needle_mj.config import NeedleParams, NumericsParams
from needle_mj.model import build_spec, link_spans_m
from needle_mj.torsion import TorsionChain


def steady_lag(m_f: float, needle: NeedleParams) -> float:
    """m_f·L²/(2GJ) (rad): base-to-tip lag under constant-rate base rotation."""
    return m_f * needle.length_m**2 / (2 * needle.torsional_rigidity_nm2)


def dead_band(m_f: float, needle: NeedleParams) -> float:
    """m_f·L²/GJ (rad): base rotation after a reversal before the tip moves."""
    return m_f * needle.length_m**2 / needle.torsional_rigidity_nm2


def tip_twist(torque_nm: float, needle: NeedleParams) -> float:
    """T·L/GJ (rad): twist of a frictionless rod under tip torque T."""
    return torque_nm * needle.length_m / needle.torsional_rigidity_nm2


def straight_chain(needle: NeedleParams, m_f: float, numerics: NumericsParams | None = None) -> TorsionChain:
    """A bare chain (no path) with uniform Coulomb friction m_f (N·m/m), no viscous term."""
    numerics = numerics or NumericsParams()
    chain = TorsionChain(build_spec(needle, numerics).compile(), needle, numerics)
    chain.reset()
    spans = link_spans_m(needle)
    chain.set_friction(m_f * (spans[:, 1] - spans[:, 0]), np.zeros(needle.n_links))
    return chain


def rotate(chain: TorsionChain, u: float, duration_s: float) -> np.ndarray:
    """Advance one MuJoCo step at a time; returns rows (α, q_tip) after each step."""
    n = int(round(duration_s / chain.model.opt.timestep))
    out = np.empty((n, 2))
    for k in range(n):
        chain.advance(u, 1)
        out[k] = chain.alpha_rad, chain.tip_roll
    return out


def measured_dead_band(before: np.ndarray, after: np.ndarray, eps: float) -> float:
    """Base rotation after a reversal until the tip has moved back by `eps` from its
    extreme value (the first crossing, interpolated). `after` rows follow the reversal."""
    alpha0 = before[-1, 0]
    q = after[:, 1]
    direction = np.sign(before[-1, 1] - before[-2, 1])  # the tip's motion before reversal
    extreme = np.maximum.accumulate(direction * q)
    moved = extreme - direction * q
    k = int(np.argmax(moved > eps))
    assert moved[k] > eps, "tip never moved after the reversal"
    f = (eps - moved[k - 1]) / (moved[k] - moved[k - 1])
    a = after[k - 1, 0] + f * (after[k, 0] - after[k - 1, 0])
    return abs(a - alpha0)
