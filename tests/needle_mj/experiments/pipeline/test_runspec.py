"""One run specification (`RunSpec`) under generate and evaluate: the same request gives the
same shared fields, seeds, targets and simulator in both, and each spec keeps its own errors
and its output layout."""

from __future__ import annotations

import numpy as np
import pytest

from control.sliding_mode import SlidingModeConfig
from needle_mj.config import NeedleParams, load_tissue
from needle_mj.experiments.pipeline.evaluate import PARAMS_ORDER, EvaluateError, EvaluateSpec
from needle_mj.experiments.pipeline.generate import GenerateError, GenerateSpec
from needle_mj.experiments.pipeline.runspec import RunSpec

SHARED = list(RunSpec.model_fields)
KW = dict(needle=NeedleParams(n_links=12), controller=SlidingModeConfig(boundary_layer_rad=0.1), curvature_margin_sigmas=1.0)


def _pair(tissue="brain", seed=11):
    gen = GenerateSpec.create(tissue, seed=seed, n_insertions=4, **KW)
    ev = EvaluateSpec.create(tissue, seed=seed, n_trials=4, estimators=("rigid", "oracle"), **KW)
    return gen, ev


def test_both_specs_are_run_specs_with_the_shared_fields_first():
    assert SHARED == ["tissue", "seed", "needle", "setup", "sensor", "numerics", "controller", "workspace",
                      "curvature_margin_sigmas", "randomize"]
    for cls in (GenerateSpec, EvaluateSpec):
        assert issubclass(cls, RunSpec) and list(cls.model_fields)[: len(SHARED)] == SHARED


@pytest.mark.parametrize("tissue", ["gelatin", "lung"])
def test_the_same_request_gives_the_same_run_in_both(tissue):
    gen, ev = _pair(tissue)
    # both keep the preset's randomize ranges in the spec, not in the preset; evaluate draws
    # its trials' start states by default, generate only with randomize=True
    assert gen.tissue == ev.tissue and gen.tissue.randomize is None
    assert gen.randomize is None and ev.randomize == load_tissue(tissue).randomize is not None
    for name in SHARED[1:]:
        if name != "randomize":
            assert getattr(gen, name) == getattr(ev, name), name
    assert gen.needle.n_links == 12 and gen.setup == gen.tissue.setup_params() and gen.sensor == gen.tissue.sensor_params()
    for i in range(4):
        np.testing.assert_array_equal(gen.target(i), ev.target(i))
        assert gen.insertion_seed(i).spawn_key == ev.insertion_seed(i).spawn_key == (i,)
    assert gen.curvature_floor_per_m == ev.curvature_floor_per_m == pytest.approx(
        ev.tissue.curvature.mean_per_m - ev.tissue.curvature.spread_per_m)
    assert len({tuple(gen.target(i)) for i in range(4)}) == 4  # per insertion, not one draw


def test_each_spec_raises_its_own_error_with_the_shared_messages():
    for bad in (-1, 1.5, True):
        with pytest.raises(GenerateError, match="seed must be a non-negative integer"):
            GenerateSpec.create("gelatin", seed=bad, n_insertions=1)
        with pytest.raises(EvaluateError, match="seed must be a non-negative integer"):
            EvaluateSpec.create("gelatin", seed=bad, n_trials=1, estimators=("rigid",))
    with pytest.raises(GenerateError, match="the number of insertions must be an integer in 1–1000000, got 0"):
        GenerateSpec.create("gelatin", seed=0, n_insertions=0)
    with pytest.raises(EvaluateError, match="the number of trials must be an integer in 1–10000, got 10001"):
        EvaluateSpec.create("gelatin", seed=0, n_trials=10_001, estimators=("rigid",))


def test_results_params_keep_their_key_order():
    _, ev = _pair()
    keys = list(ev.params())
    assert keys[: len(PARAMS_ORDER)] == list(PARAMS_ORDER)
    assert keys[len(PARAMS_ORDER):] == ["randomize", "target_curvature_floor_per_m", "alignment_lead_m", "ekf_kappa_per_m",
                                        "ekf_informed_kappa_per_m", "ekf_q_source"]
    assert ev.params()["workspace"] == ev.workspace_record() == GenerateSpec.create(
        "brain", seed=11, n_insertions=1).manifest()["params"]["targets"]["workspace"]
