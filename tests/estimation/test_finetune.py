"""Warm start and fine-tuning (estimation.finetune; `train --init`): it adapts faster than
training from scratch, freezes what it is told to, records a complete lineage, and refuses a
bad base model with one line before any training."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest

from estimation.finetune import (
    FREEZE_GROUPS,
    InitError,
    dataset_fingerprint,
    file_sha256,
    lineage_of,
    parse_freeze,
    prepare_warm_start,
)
from estimation.lstm import Architecture, NumpyEnsemble, features_from_columns, targets_from_columns
from estimation.modeldir import load_model_dir
from estimation.training import TrainSettings, load, train, write_model
from tests.cli import assert_refused, invoke

from .helpers import synthetic_dataset

ARCH = Architecture(hidden_size=8, fc_size=8)
SHIFT_RAD = 0.3


def settings(epochs: int, lr: float = 5e-3, seed: int = 0) -> TrainSettings:
    return TrainSettings(seed=seed, max_epochs=epochs, patience=1000, batch_size=4, learning_rate=lr, threads=1,
                         tune_ekf=False)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A base dataset (θ = α) and a shifted one (θ = α + 0.3 rad), and a model of the base."""
    d = tmp_path_factory.mktemp("ft")
    base_ds = synthetic_dataset(d / "base_ds", n_insertions=8, n_steps=200, roll_offset_rad=0.0, seed=1)
    shifted = synthetic_dataset(d / "shifted_ds", n_insertions=8, n_steps=200, roll_offset_rad=SHIFT_RAD, seed=2)
    ds, ins = load(base_ds)
    write_model(d / "base", train(ds, ins, ARCH, settings(150, lr=1e-2)))
    return {"dir": d, "base_ds": base_ds, "shifted": shifted, "base": d / "base"}


def test_fine_tuning_adapts_to_a_shifted_dataset_faster_than_training_from_scratch(data):
    ds, ins = load(data["shifted"])
    budget = 10  # epochs, same seed, split and learning rate for both arms
    tuned = train(ds, ins, ARCH, settings(budget), warm=prepare_warm_start(data["base"], ARCH))
    scratch = train(ds, ins, ARCH, settings(budget))
    assert tuned.members[0].val_ids == scratch.members[0].val_ids
    # the base alone errs by the shift: RMSE of (sin, cos) for a constant offset d is √2·sin(d/2)
    unadapted = math.sqrt(2.0) * math.sin(SHIFT_RAD / 2)
    assert tuned.val_rmse < 0.5 * unadapted
    assert tuned.val_rmse < 0.5 * scratch.val_rmse


def test_the_base_is_a_candidate_so_fine_tuning_never_ends_worse_on_validation(data):
    ds, ins = load(data["shifted"])
    # a learning rate far too high wrecks the weights; early stopping keeps the base (epoch 0)
    res = train(ds, ins, ARCH, settings(3, lr=5.0), warm=prepare_warm_start(data["base"], ARCH))
    m = res.members[0]
    # the base's own raw-output RMSE on this validation split, computed independently in numpy
    val = [c for c in ins if int(c["insertion"][0]) in m.val_ids]
    core = NumpyEnsemble(ARCH, load_model_dir(data["base"]).members)
    err = [core.forward(features_from_columns(c)[None])[0, :, 0] - targets_from_columns(c) for c in val]
    base_on_val = float(np.sqrt(np.mean(np.concatenate(err) ** 2)))
    assert all(h["val_rmse"] > base_on_val for h in m.history)  # every epoch made it worse
    assert m.best_epoch == 0
    assert m.val_rmse == pytest.approx(base_on_val, rel=1e-5)


@pytest.mark.parametrize("freeze", ["lstm", "lstm,fc", "out"])
def test_frozen_groups_keep_the_base_weights_and_the_others_move(data, freeze):
    ds, ins = load(data["shifted"])
    warm = prepare_warm_start(data["base"], ARCH, freeze)
    res = train(ds, ins, ARCH, settings(4), warm=warm)
    assert res.members[0].best_epoch >= 1  # otherwise nothing moved and the test proves nothing
    base = load_model_dir(data["base"]).members[0]
    new = res.members[0].arrays
    for name in base:
        group = name.split(".")[0]
        same = np.array_equal(base[name], new[name])
        assert same == (group in warm.freeze), name


def test_freeze_names_are_the_models_layer_groups():
    assert FREEZE_GROUPS == ("lstm", "fc", "out")
    assert parse_freeze("fc, lstm") == ("lstm", "fc")
    assert parse_freeze(None) == ()
    with pytest.raises(InitError, match="unknown layer group"):
        parse_freeze("lstm,conv")
    with pytest.raises(InitError, match="nothing would be trained"):
        parse_freeze("lstm,fc,out")


def test_dataset_fingerprint_follows_content_not_path(data, tmp_path):
    fp = dataset_fingerprint(data["base_ds"])
    copy = shutil.copytree(data["base_ds"], tmp_path / "copy")
    assert dataset_fingerprint(copy) == fp
    assert dataset_fingerprint(data["shifted"]) != fp
    shard = sorted((copy / "data").glob("*.parquet"))[0]
    shard.write_bytes(shard.read_bytes() + b"\0")
    assert dataset_fingerprint(copy) != fp


def test_train_init_writes_a_complete_lineage(data, tmp_path):
    out = tmp_path / "tuned"
    proc = invoke("train", str(data["shifted"]), "--init", str(data["base"]), "--out", str(out), "--hidden-size", "8",
               "--freeze", "lstm", "--finetune-lr", "0.004", "--epochs", "3", "--no-tune-ekf", "--threads", "1")
    assert proc.returncode == 0, proc.stderr
    lin = lineage_of(out)
    base_cfg = json.loads((data["base"] / "config.json").read_text())
    assert lin["kind"] == "fine-tuned"
    b = lin["base_model"]
    assert b["path"] == str(data["base"].resolve())
    assert b["weights_sha256"] == file_sha256(data["base"] / "weights.safetensors")
    assert b["config_sha256"] == file_sha256(data["base"] / "config.json")
    assert b["architecture"] == base_cfg["architecture"]
    assert b["metrics"]["val_rmse"] == base_cfg["metrics"]["val_rmse"]
    assert lin["base_dataset"]["fingerprint"] == dataset_fingerprint(data["base_ds"])
    assert lin["dataset"] == {"path": str(data["shifted"].resolve()), "fingerprint": dataset_fingerprint(data["shifted"])}
    s = lin["settings"]
    assert s["freeze"] == ["lstm"] and s["trainable"] == ["fc", "out"]
    assert s["learning_rate"] == 0.004 and s["max_epochs"] == 3
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["training"]["learning_rate"] == 0.004
    assert "lineage" not in base_cfg  # trained from scratch: no lineage
    load_model_dir(out)  # and the fine-tuned directory is a valid model directory


def test_bad_init_is_refused_with_one_line_before_training(data, tmp_path):
    # another feature definition: the base's z_max differs from the code's
    wrong_features = shutil.copytree(data["base"], tmp_path / "wrong_features")
    cfg = json.loads((wrong_features / "config.json").read_text())
    cfg["features"]["z_max_m"] = 0.1
    (wrong_features / "config.json").write_text(json.dumps(cfg))
    cases = [
        ([str(data["base_ds"])], "is not a model directory"),               # a dataset, not a model
        ([str(wrong_features), "--hidden-size", "8"], "wrong feature definition"),
        ([str(data["base"])], "another architecture: its hidden_size is 8, this run asks for 30"),
    ]
    for init, fragment in cases:
        out = tmp_path / "never"
        # the dataset does not exist either: the --init check must come first
        res = invoke("train", str(tmp_path / "no_dataset"), "--out", str(out), "--init", *init)
        assert_refused(res, fragment)
        assert "--init" in res.stderr
        assert not out.exists()


def test_freeze_without_init_and_out_equal_to_init_are_refused(data):
    res = invoke("train", str(data["shifted"]), "--out", str(data["dir"] / "x"), "--freeze", "lstm")
    assert_refused(res, "need --init")
    before = file_sha256(data["base"] / "weights.safetensors")
    res = invoke("train", str(data["shifted"]), "--out", str(data["base"]), "--init", str(data["base"]), "--hidden-size", "8")
    assert_refused(res, "is the --init model")
    assert file_sha256(data["base"] / "weights.safetensors") == before
