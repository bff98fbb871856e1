"""Doubling the number of links changes results by less than 2 % (docs/design.md validation).

This is the study that fixes the default N (needle_mj.constants.DEFAULT_N_LINKS)."""

import numpy as np
import pytest

from needle_mj import constants as C
from needle_mj.config import NeedleParams
from needle_mj.demo import run_open_loop
from needle_mj.simulator import Simulator

from .helpers import PRESETS
from needle_mj.validation import dead_band, measured_dead_band, rotate, steady_lag, straight_chain


def lag_trace(tissue, n_links, seeds=(0, 1)):
    sim = Simulator(tissue, needle=NeedleParams(n_links=n_links))
    return np.concatenate([[o.roll - o.alpha for o in run_open_loop(sim, s, depth_m=0.06)] for s in seeds])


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
