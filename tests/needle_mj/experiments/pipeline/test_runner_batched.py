"""run_batch through the batched simulator gives every insertion exactly what running it
alone gives, whatever the batch, its order, the thread count or the mix of presets."""

import numpy as np
import pytest

from needle_mj.experiments.pipeline.runner import MIN_BATCH, run_batch, run_insertion
from estimation.base import OracleEstimator, RigidEstimator
from needle_mj.experiments.pipeline.generate import GenerateSpec
from needle_mj.simulator import Simulator

from tests.needle_mj.test_batch import assert_obs_equal, assert_state_equal


def assert_records_equal(a, b):
    assert len(a.observations) == len(b.observations)
    for x, y in zip(a.observations, b.observations):
        assert_obs_equal(x, y)
    for x, y in zip(a.estimates, b.estimates):
        assert x.theta_rad == y.theta_rad
        np.testing.assert_array_equal(x.position_m, y.position_m)
        np.testing.assert_array_equal(x.rotation, y.rotation)
    np.testing.assert_array_equal(a.sigma_rad, b.sigma_rad)
    sa, sb = a.summary, b.summary
    for f in ("targeting_error_m", "closest_approach_m", "reversals", "steps", "insert_len_m", "stop_reason",
              "mean_angular_error_rad", "mean_abs_lag_rad", "max_abs_lag_rad", "collisions"):
        assert getattr(sa, f) == getattr(sb, f), f


@pytest.mark.parametrize("tissue", ["gelatin", "brain", "lung"])
def test_batched_closed_loop_equals_one_insertion_at_a_time(tissue):
    n = MIN_BATCH + 2  # batched at first, the last few handed back to their Simulators
    spec = GenerateSpec.create(tissue, seed=4, n_insertions=n)
    targets = np.array([spec.target(i) for i in range(n)])
    seeds = [spec.insertion_seed(i) for i in range(n)]
    sims = [spec.simulator() for _ in range(n)]
    recs = run_batch(sims, OracleEstimator(), targets, seeds)
    assert len({r.summary.steps for r in recs}) > 1  # they ended at different periods
    for i in range(n):
        alone = spec.simulator()
        ref = run_insertion(alone, OracleEstimator(), targets[i], seeds[i])
        assert_records_equal(recs[i], ref)
        assert_state_equal(sims[i], alone, f"insertion {i}")


def test_threads_order_and_mixed_presets_do_not_change_results():
    spec = GenerateSpec.create("gelatin", seed=9, n_insertions=6)
    targets = np.array([spec.target(i) for i in range(6)])
    seeds = [spec.insertion_seed(i) for i in range(6)]
    base = run_batch([spec.simulator() for _ in range(6)], RigidEstimator(), targets, seeds)
    order = [4, 1, 5, 0, 3, 2]
    two = run_batch([spec.simulator() for _ in range(6)], RigidEstimator(), targets[order], [seeds[i] for i in order],
                    threads=2)
    for j, i in enumerate(order):
        assert_records_equal(two[j], base[i])
    # a batch that cannot share one MuJoCo batch (two presets) runs each Simulator itself
    mixed = [spec.simulator() for _ in range(5)] + [Simulator("brain")]
    recs = run_batch(mixed, RigidEstimator(), targets, seeds)
    for i in range(5):
        assert_records_equal(recs[i], base[i])
