"""The calibrated confidence (estimation.confidence) against known cases: synthetic errors with
known quantiles, the conformal rank, the online interval against the offline one, and the
model-directory and command-line plumbing."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from estimation import confidence as cf
from estimation import confidence_run as cf_run
from estimation.confidence_run import ensemble_outputs
from estimation.lstm import LSTMEstimator
from estimation.training import load, measurements
from tests.cli import invoke as cli
from tests.shared import build_once

Z90 = 1.6448536269514722  # the standard normal's 95th percentile: |N(0, σ)| has its 90 % quantile at Z90·σ


def _synthetic(seed: int, n: int, sigmas: tuple[float, ...]):
    """Errors |N(0, σ_b)| (rad) with the feature b + U(0, 1) telling the bin: known quantiles per bin."""
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    b = rng.integers(0, len(sigmas), n)
    f = b + rng.uniform(0.0, 1.0, n)
    return np.abs(rng.normal(0.0, np.asarray(sigmas)[b])), f, b


def test_conformal_rank_is_the_finite_sample_one():
    """⌈(n + 1)·c⌉-th smallest: 9 scores at 90 % give the largest; 8 cannot, so the bound is π."""
    s = np.arange(1.0, 10.0) / 10
    assert cf.conformal_quantile(s, 0.9) == pytest.approx(0.9)
    assert cf.conformal_quantile(s[:8], 0.9) == math.pi
    assert cf.conformal_quantile(np.arange(100.0), 0.5) == 50.0  # ⌈101·0.5⌉ = 51st smallest


def test_coverage_of_known_quantiles_is_recovered_within_sampling_tolerance():
    """Calibrated on 8000 synthetic errors whose spread grows with a feature, each bin's bound
    is that bin's true 90 % quantile (Z90·σ_b) and fresh errors are covered 90 % in every bin,
    within sampling tolerance (bin n ≈ 2000: the coverage's sd is √(0.09/2000) ≈ 0.007). One
    global bound covers the same total but not the bins: the narrow bins over, the wide under."""
    sigmas = (0.02, 0.05, 0.1, 0.3)
    e, f, _ = _synthetic(1, 8000, sigmas)
    cal = cf.fit(e, f, 0.9, "time_since_reversal_s", n_bins=4)
    assert len(cal.bounds_rad) == 4 and sum(cal.counts) == 8000
    np.testing.assert_allclose(cal.bounds_rad, Z90 * np.asarray(sigmas), rtol=0.08)
    e2, f2, b2 = _synthetic(2, 80000, sigmas)
    inside = e2 <= cal.interval_rad(f2)
    assert inside.mean() == pytest.approx(0.9, abs=0.015)
    for b in range(4):
        assert inside[b2 == b].mean() == pytest.approx(0.9, abs=0.03)
    glob = cf.fit(e, None, 0.9, "none")
    gin = e2 <= glob.interval_rad(np.zeros(e2.size))
    assert gin.mean() == pytest.approx(0.9, abs=0.015)
    assert gin[b2 == 0].mean() > 0.99 and gin[b2 == 3].mean() < 0.75
    # and a width that follows the feature ranks the error; one width cannot
    assert cf.spearman(cal.interval_rad(f2), e2) > 0.4
    assert cf.spearman(glob.interval_rad(np.zeros(e2.size)) * np.ones(e2.size), e2) is None


def test_small_bins_are_merged_and_edges_ignore_the_errors():
    e, f, _ = _synthetic(3, 50, (0.1, 0.2))
    cal = cf.fit(e, f, 0.9, "spread_rad", n_bins=8)
    assert min(cal.counts) >= cf.MIN_SAMPLES_PER_BIN and sum(cal.counts) == 50
    # the same features with other errors give the same edges
    assert cf.fit(e[::-1], f, 0.9, "spread_rad", n_bins=8).edges == cal.edges


def test_calibration_json_round_trip_and_refusals():
    e, f, _ = _synthetic(4, 400, (0.1, 0.3))
    cal = cf.fit(e, f, 0.9, "spread_rad", 2, {"insertions": [1, 2]})
    back = cf.Calibration.from_json(json.loads(json.dumps(cal.to_json())))
    assert back == cal
    for key, value, fragment in [("coverage", 1.5, "coverage"), ("condition", "depth", "condition"),
                                 ("bounds_rad", [0.1], "do not match"), ("bounds_rad", [0.1, 7.0], "[0, π]"),
                                 ("schema_version", "x", "not a")]:
        bad = {**cal.to_json(), key: value}
        with pytest.raises(cf.ConfidenceError, match=fragment.replace("[", r"\[").replace("]", r"\]")):
            cf.Calibration.from_json(bad)


def test_reversal_clock_online_equals_offline():
    t = np.arange(12) * 0.025
    alpha = np.array([0, 1, 2, 2, 3, 2, 1, 1, 1, 2, 3, 4], dtype=float)
    since = cf.time_since_reversal_s(alpha, t)
    # reversals at samples 5 (up → down) and 9 (down → up); a pause (sample 3, 7–8) is not one
    np.testing.assert_allclose(since, np.array([0, 1, 2, 3, 4, 0, 1, 2, 3, 0, 1, 2]) * 0.025, atol=1e-12)
    clock = cf.ReversalClock()
    online = [clock.update(a, 0.0 if k == 0 else 0.025) for k, a in enumerate(alpha)]
    np.testing.assert_allclose(online, since, atol=1e-12)


def _ensemble(root):
    from estimation.lstm import Architecture
    from estimation.training import TrainSettings, train, write_model
    from tests.estimation.helpers import open_loop_dataset

    open_loop_dataset(root / "train", 6, seed=5, depth_range_m=(0.02, 0.03))
    open_loop_dataset(root / "cal", 4, seed=6, depth_range_m=(0.02, 0.03))
    ds, ins = load(root / "train")
    res = train(ds, ins, Architecture(hidden_size=8, fc_size=8, n_members=2),
                TrainSettings(seed=0, max_epochs=2, patience=2, tune_ekf=False, threads=1))
    return write_model(root / "model", res)


@pytest.fixture(scope="module")
def ensemble(tmp_path_factory):
    model = build_once(tmp_path_factory, "confidence_ensemble", _ensemble)
    return model, model.parent / "train", model.parent / "cal"


def test_cli_calibrates_reports_and_steps_the_interval(ensemble, tmp_path):
    import shutil

    src, train_dir, cal_dir = ensemble
    model = tmp_path / "model"
    shutil.copytree(src, model)
    refused = cli("confidence", str(model), str(train_dir))
    assert refused.returncode != 0 and "trained or validated this model" in refused.stderr
    ok = cli("confidence", str(model), str(cal_dir), "--coverage", "0.8", "--bins", "2")
    assert ok.returncode == 0, ok.stderr
    cal = cf.read(model)
    assert cal.coverage == 0.8 and cal.condition == "spread_rad"
    # in-sample, the conformal bound covers at least the target (the rank is ⌈(n+1)c⌉ per bin)
    proc = cli("score", str(model), str(cal_dir), "--json")
    out = json.loads(proc.stdout)
    assert {"rmse", "mean_angular_error_rad", "n_insertions", "per_insertion"} <= set(out)
    assert out["confidence"]["coverage"] >= 0.8 and out["confidence"]["coverage_target"] == 0.8
    # the online estimator states the same bound at each step as the offline run
    est = LSTMEstimator.from_model_dir(model)
    _, ins = load(cal_dir)
    (theta, spread), = ensemble_outputs(est.core, ins[:1])
    ms = measurements(ins[0])
    got = []
    for k, m in enumerate(ms):
        e = est.reset(m) if k == 0 else est.update(m)
        got.append((e.theta_rad, est.spread_rad, est.interval_rad))
    got = np.array(got)
    np.testing.assert_allclose(got[:, 0], theta, atol=1e-6)
    np.testing.assert_allclose(got[:, 1], spread, atol=1e-6)
    np.testing.assert_allclose(got[:, 2], cal.interval_rad(spread), atol=0)
    b = est.batch(2)
    b.reset([ms[0], ms[0]])
    b.update([ms[1], ms[1]])
    np.testing.assert_allclose(b.interval_rad, [got[1, 2]] * 2)
    # the directory still loads and a retrain may replace the calibration with the rest
    retrain = cli("train", str(train_dir), "--out", str(model), "--epochs", "1", "--hidden-size", "8",
                  "--no-tune-ekf", "--threads", "1")
    assert retrain.returncode == 0, retrain.stderr
    assert not (model / cf.CONFIDENCE_FILE).exists()


def test_in_sample_calibration_is_refused_across_subsets(tmp_path):
    """A model trained on one part of a split may be calibrated on the other part, not on the
    whole dataset (it holds the training insertions) nor on the part itself."""
    from needle_mj.experiments.realdata.importing import write_subset
    from tests.estimation.helpers import synthetic_dataset

    parent = synthetic_dataset(tmp_path / "all", n_insertions=6, n_steps=40)
    fit_ids, _ = write_subset(parent, tmp_path / "fit", part="fit", seed=0, fraction=0.5)
    held_ids, _ = write_subset(parent, tmp_path / "held", part="heldout", seed=0, fraction=0.5)
    config = {"split": {"members": [{"train": fit_ids[:-1], "val": fit_ids[-1:]}]},
              "dataset": {"path": str((tmp_path / "fit").resolve())}}
    cf_run.check_not_in_sample(config, tmp_path / "held", held_ids)  # never trained: fine
    for where, ids in ((parent, list(range(6))), (tmp_path / "fit", fit_ids)):
        with pytest.raises(cf.ConfidenceError, match="trained or validated this model"):
            cf_run.check_not_in_sample(config, where, ids)
