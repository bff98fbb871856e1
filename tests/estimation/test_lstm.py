"""The paper's network: features, online stepping == full-sequence forward, ensembles,
the fast rebuild of R̃, the split, and deterministic training."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from estimation.base import Measurement
from estimation.lstm import (
    FEATURE_SPEC,
    Architecture,
    LSTMBatch,
    LSTMEstimator,
    NumpyEnsemble,
    combine,
    features,
    features_from_columns,
    module_from_arrays,
    module_to_arrays,
    torch_module,
    unwrap_sequence,
    weight_shapes,
)
from estimation.training import TrainSettings, load, split_folds, train
from needle_mj.dataset import read_dataset
from needle_mj.geometry import from_swing_twist


def _members(arch: Architecture, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Members with MATLAB-style initial weights, then jittered so that every weight matters."""
    out = []
    for k in range(arch.n_members):
        m = torch_module(arch)
        g = torch.Generator().manual_seed(seed * 100 + k)
        m.init_matlab(g)
        with torch.no_grad():
            for p in m.parameters():
                p.add_(0.3 * torch.randn(p.shape, generator=g))
        out.append(module_to_arrays(m))
    return out


def _insertion(gel_test):
    return next(read_dataset(gel_test).insertions())


def _measurements(cols):
    return [
        Measurement(position_m=np.array([cols[f"sensor_pos_{a}"][k] for a in "xyz"]),
                    axis=np.array([cols[f"sensor_axis_{a}"][k] for a in "xyz"]), alpha_rad=float(cols["alpha"][k]))
        for k in range(len(cols["t"]))
    ]


def test_features_are_the_papers_X():
    p, eta, a = np.array([0.0075, -0.015, 0.075]), np.array([0.0, 0.6, 0.8]), 2.0
    np.testing.assert_allclose(features(p, eta, a), [0.1, -0.2, 1.0, 0.0, 0.6, 0.8, math.sin(2.0), math.cos(2.0)])
    assert FEATURE_SPEC["z_max_m"] == 0.075 and len(FEATURE_SPEC["names"]) == 8


def test_default_architecture_is_the_papers():
    a = Architecture()
    assert (a.input_size, a.hidden_size, a.fc_size, a.output_size, a.n_members) == (8, 30, 30, 2, 1)
    m = torch_module(a)
    assert m.lstm.input_size == 8 and m.lstm.hidden_size == 30 and m.fc.out_features == 30 and m.out.out_features == 2
    shapes = {k: tuple(v.shape) for k, v in module_to_arrays(m).items()}
    assert shapes == weight_shapes(a)


def test_matlab_initialisation():
    a = Architecture()
    m = torch_module(a)
    m.init_matlab(torch.Generator().manual_seed(0))
    Whh = m.lstm.weight_hh_l0.detach().double()
    np.testing.assert_allclose((Whh.T @ Whh).numpy(), np.eye(30), atol=1e-5)  # orthogonal columns
    b = m.lstm.bias_ih_l0.detach().numpy()
    assert np.all(b[30:60] == 1.0) and np.all(b[:30] == 0) and np.all(b[60:] == 0)


@pytest.mark.parametrize("hidden,act,members", [(30, "none", 1), (7, "tanh", 1), (30, "relu", 3), (12, "none", 2)])
def test_online_numpy_step_equals_the_torch_full_sequence_forward(gel_test, hidden, act, members):
    arch = Architecture(hidden_size=hidden, fc_activation=act, n_members=members)
    ws = _members(arch)
    cols = _insertion(gel_test)
    X = features_from_columns(cols)
    with torch.no_grad():
        full = np.stack([module_from_arrays(arch, w)(torch.from_numpy(X)[None])[0][0].double().numpy() for w in ws], 1)
    # 1. the vectorised numpy core over the sequence
    np.testing.assert_allclose(NumpyEnsemble(arch, ws).forward(X[None].astype(float))[0], full, atol=1e-5)
    # 2. torch itself, one sample at a time carrying (h, c)
    m0 = module_from_arrays(arch, ws[0])
    state, ys = None, []
    with torch.no_grad():
        for t in range(len(X)):
            y, state = m0(torch.from_numpy(X[t:t + 1])[None], state)
            ys.append(y[0, 0].double().numpy())
    np.testing.assert_allclose(np.array(ys), full[:, 0], atol=1e-5)
    # 3. the estimator's online update path (single-insertion fast path)
    est = LSTMEstimator(arch, ws)
    ms = _measurements(cols)
    got = [est.reset(ms[0])] + [est.update(m) for m in ms[1:]]
    th_full, spread_full = combine(full)
    want = unwrap_sequence(th_full, cols["alpha"][0])
    np.testing.assert_allclose([e.theta_rad for e in got], want, atol=1e-4)  # atan2 of outputs equal to 1e-5
    assert est.spread_rad == pytest.approx(spread_full[-1], abs=1e-4)
    assert (est.spread_rad > 0) == (members > 1)
    # 4. the batch: two copies of the insertion in lockstep give the same as one
    b = est.batch(2)
    assert isinstance(b, LSTMBatch)
    out = [b.reset([ms[0], ms[0]])] + [b.update([m, m]) for m in ms[1:]]
    np.testing.assert_allclose([[e.theta_rad for e in row] for row in out], np.stack([want, want], 1), atol=1e-4)


def test_estimate_rebuilds_R_from_the_sensed_axis(gel_test):
    arch = Architecture()
    est = LSTMEstimator(arch, _members(arch))
    ms = _measurements(_insertion(gel_test))[:50]
    with pytest.raises(RuntimeError, match="call reset"):
        est.update(ms[0])
    for k, m in enumerate(ms):
        e = est.update(m) if k else est.reset(m)
        np.testing.assert_allclose(e.rotation, from_swing_twist(m.axis, e.theta_rad), atol=1e-12)
        np.testing.assert_allclose(e.position_m, m.position_m)


def test_first_estimate_is_on_alphas_branch_and_then_continuous():
    raw = np.array([0.1, 3.1, -3.1, -2.9])  # crosses ±π going up
    np.testing.assert_allclose(unwrap_sequence(raw, 4 * math.pi), 4 * math.pi + np.array([0.1, 3.1, 2 * math.pi - 3.1, 2 * math.pi - 2.9]))


# ----------------------------------------------------------------------------- split
@pytest.mark.parametrize("n,n_train,n_val", [(270, 240, 30), (24, 21, 3), (9, 8, 1), (2, 1, 1)])
def test_split_by_insertion_is_about_89_11_with_at_least_one_validation_insertion(n, n_train, n_val):
    ids = list(range(100, 100 + n))
    (fold,) = split_folds(ids, seed=3)
    assert (len(fold["train"]), len(fold["val"])) == (n_train, n_val)
    assert sorted(fold["train"] + fold["val"]) == ids
    assert split_folds(ids, seed=3) == [fold]  # seeded
    if n > 2:
        assert split_folds(ids, seed=4) != [fold]


def test_ensemble_folds_are_disjoint():
    folds = split_folds(range(60), seed=0, n_members=3)
    vals = [set(f["val"]) for f in folds]
    assert all(len(v) == 7 for v in vals) and not (vals[0] & vals[1] or vals[1] & vals[2] or vals[0] & vals[2])
    for f in folds:
        assert not set(f["train"]) & set(f["val"]) and len(f["train"]) + len(f["val"]) == 60


@pytest.mark.parametrize("n,members", [(1, 1), (10, 20)])
def test_split_refuses_too_few_insertions(n, members):
    with pytest.raises(ValueError, match="insertions"):
        split_folds(range(n), seed=0, n_members=members)


# ----------------------------------------------------------------------------- training
def _tiny(gel6, seed, threads=1, epochs=3):
    ds, ins = load(gel6)
    s = TrainSettings(seed=seed, max_epochs=epochs, patience=10, threads=threads, tune_ekf=False, batch_size=2)
    return train(ds, ins, Architecture(hidden_size=8, fc_size=8), s)


def test_training_is_deterministic_for_a_seed(gel6):
    a, b, c = _tiny(gel6, 0), _tiny(gel6, 0), _tiny(gel6, 1)
    for k in a.members[0].arrays:
        np.testing.assert_array_equal(a.members[0].arrays[k], b.members[0].arrays[k])
    assert a.val_rmse == b.val_rmse and [h["val_rmse"] for h in a.members[0].history] == [h["val_rmse"] for h in b.members[0].history]
    assert any(not np.array_equal(a.members[0].arrays[k], c.members[0].arrays[k]) for k in a.members[0].arrays)


def test_training_restores_torch_global_settings(gel6):
    threads, det = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    _tiny(gel6, 0, threads=2, epochs=1)
    assert torch.get_num_threads() == threads and torch.are_deterministic_algorithms_enabled() == det


def test_early_stopping_keeps_the_best_epoch(gel6):
    r = _tiny(gel6, 0, epochs=12)
    m = r.members[0]
    vals = [h["val_rmse"] for h in m.history]
    assert m.val_rmse == min(vals) and m.best_epoch == int(np.argmin(vals)) + 1
    # the saved weights are the best epoch's: re-evaluating them gives its validation RMSE
    ds, ins = load(gel6)
    byid = {int(c["insertion"][0]): c for c in ins}
    arch = r.architecture
    net = module_from_arrays(arch, m.arrays)
    se, n = 0.0, 0
    for i in m.val_ids:
        X = torch.from_numpy(features_from_columns(byid[i]))[None]
        Y = np.stack([np.sin(byid[i]["roll"]), np.cos(byid[i]["roll"])], -1)
        with torch.no_grad():
            y = net(X)[0][0].double().numpy()
        se += ((y - Y) ** 2).sum()
        n += Y.size
    assert math.sqrt(se / n) == pytest.approx(m.val_rmse, rel=1e-5)
