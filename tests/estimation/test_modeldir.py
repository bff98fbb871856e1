"""The model directory contract: written atomically, loaded without running code, and
refused — with a message naming the problem — when anything is missing or wrong."""

from __future__ import annotations

import json
import pickle
import shutil

import numpy as np
import pytest

from estimation.lstm import Architecture, LSTMEstimator
from estimation.modeldir import ModelDirError, load_model_dir
from estimation.registry import make_estimator
from estimation.training import TrainSettings, load, train, write_model


@pytest.fixture(scope="module")
def model(gel6, tmp_path_factory):
    ds, ins = load(gel6)
    res = train(ds, ins, Architecture(hidden_size=6, fc_size=5),
                TrainSettings(max_epochs=2, threads=1, tune_ekf=True, batch_size=3))
    return write_model(tmp_path_factory.mktemp("m") / "model", res), res


@pytest.fixture
def copy(model, tmp_path):
    d = tmp_path / "model"
    shutil.copytree(model[0], d)
    return d


def _edit(path, fn):
    obj = json.loads(path.read_text())
    fn(obj)
    path.write_text(json.dumps(obj))


def test_round_trip(model):
    d, res = model
    assert sorted(p.name for p in d.iterdir()) == [
        ".needle-mj-owned.json", "README.md", "config.json", "ekf.json", "metrics.json", "weights.safetensors"]
    b = load_model_dir(d)
    for k, v in res.members[0].arrays.items():
        np.testing.assert_array_equal(b.members[0][k], v)
    metrics = json.loads((d / "metrics.json").read_text())
    for key in ("val_rmse", "train_rmse", "epochs", "n_train", "n_val"):
        assert key in metrics
    cfg = json.loads((d / "config.json").read_text())
    assert cfg["features"]["z_max_m"] == 0.075 and cfg["architecture"]["hidden_size"] == 6
    split = cfg["split"]["members"][0]
    assert len(split["train"]) == 5 and len(split["val"]) == 1
    # the EKF was tuned on exactly the training split, never on the validation insertions
    ekf = json.loads((d / "ekf.json").read_text())
    assert sorted(ekf["training_insertions"]) == sorted(split["train"])
    assert isinstance(make_estimator("lstm", model_dir=d), LSTMEstimator)
    # the paper's EKF takes the likelihood optimum, ekf-informed the RMSE optimum
    assert make_estimator("ekf", model_dir=d).params.q_roll_rad2_per_rad == ekf["params_likelihood"]["q_roll_rad2_per_rad"]
    assert make_estimator("ekf-informed", model_dir=d).params.q_roll_rad2_per_rad == ekf["params"]["q_roll_rad2_per_rad"]


@pytest.mark.parametrize("name", ["config.json", "weights.safetensors", "metrics.json"])
def test_missing_file_is_refused(copy, name):
    (copy / name).unlink()
    with pytest.raises(ModelDirError, match=f"lacks {name}"):
        load_model_dir(copy)


@pytest.mark.parametrize("name", ["model.pt", "weights.pth", "net.pkl", "pytorch_model.bin", "extra.ckpt", "w.npy"])
def test_pickle_like_file_is_refused(copy, name):
    (copy / name).write_bytes(pickle.dumps({"w": 1}))
    with pytest.raises(ModelDirError, match=f"pickle-like file {name}"):
        load_model_dir(copy)


def test_unexpected_file_is_refused(copy):
    (copy / "notes.py").write_text("print('hi')\n")
    with pytest.raises(ModelDirError, match="unexpected file notes.py"):
        load_model_dir(copy)


class _Boom:
    """Unpickling it creates the directory `marker`: the proof that the pickle ran."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        import os

        return (os.mkdir, (self.marker,))


def test_a_pickle_disguised_as_safetensors_is_refused_without_running_it(copy, tmp_path):
    import os

    # the marker is this test's own path: a fixed /tmp name would be shared by parallel runs
    marker = tmp_path / "pickle_was_run"
    pickle.loads(pickle.dumps(_Boom(marker)))  # the payload is live: unpickling it runs the code
    assert marker.is_dir()
    os.rmdir(marker)
    (copy / "weights.safetensors").write_bytes(pickle.dumps(_Boom(marker)))
    with pytest.raises(ModelDirError, match="corrupt weights"):
        load_model_dir(copy)
    assert not marker.exists()


@pytest.mark.parametrize(
    "edit,match",
    [
        (lambda c: c["features"].update(z_max_m=0.1), "features.z_max_m"),
        (lambda c: c["features"].update(names=c["features"]["names"][::-1]), "features.names"),
        (lambda c: c["features"]["columns"].update(alpha="u_roll"), "features.columns"),
        (lambda c: c["features"].pop("definition"), "features.definition"),
        (lambda c: c["features"].update(normalise=True), "features.normalise"),
    ],
)
def test_wrong_feature_definition_is_refused(copy, edit, match):
    _edit(copy / "config.json", edit)
    with pytest.raises(ModelDirError, match="wrong feature definition") as err:
        load_model_dir(copy)
    assert match in str(err.value)


@pytest.mark.parametrize(
    "edit,match",
    [
        (lambda c: c["architecture"].update(hidden_size=7), r"member0\.lstm\.weight_ih has shape \(24, 8\), the architecture needs \(28, 8\)"),
        (lambda c: c["architecture"].update(fc_size=9), r"member0\.fc\.weight has shape"),
        (lambda c: c["architecture"].update(n_members=2), "split.members"),
    ],
)
def test_mismatched_weight_shapes_are_refused(copy, edit, match):
    _edit(copy / "config.json", edit)
    with pytest.raises(ModelDirError, match=match):
        load_model_dir(copy)


@pytest.mark.parametrize(
    "file,edit,match",
    [
        ("config.json", lambda c: c.update(schema_version="other/1"), "schema_version"),
        ("config.json", lambda c: c.update(kind="gru"), "kind"),
        ("config.json", lambda c: c.pop("split"), "lacks key"),
        ("config.json", lambda c: c["architecture"].update(input_size=5), "architecture.input_size"),
        ("config.json", lambda c: c["training"].update(target="truth"), "training.target 'truth' is not one of roll, tracker"),
        ("metrics.json", lambda c: c.pop("val_rmse"), "lacks key.*val_rmse"),
        ("ekf.json", lambda c: c["params"].update(kappa_per_m=-1), "invalid EKF parameters"),
    ],
)
def test_bad_config_metrics_or_ekf_are_refused(copy, file, edit, match):
    _edit(copy / file, edit)
    with pytest.raises(ModelDirError, match=match):
        load_model_dir(copy)


def test_corrupt_json_is_refused(copy):
    (copy / "config.json").write_text("{not json")
    with pytest.raises(ModelDirError, match="corrupt model config"):
        load_model_dir(copy)


def test_not_a_directory(tmp_path):
    with pytest.raises(ModelDirError, match="not found"):
        load_model_dir(tmp_path / "nope")
    (tmp_path / "f").write_text("x")
    with pytest.raises(ModelDirError, match="is a file"):
        load_model_dir(tmp_path / "f")


def test_lstm_without_a_model_directory_is_a_clear_error():
    with pytest.raises(ValueError, match="needs a trained model directory"):
        make_estimator("lstm")


def test_write_replaces_a_model_but_refuses_anything_else(model, tmp_path):
    d, res = model
    target = tmp_path / "m"
    shutil.copytree(d, target)
    write_model(target, res)  # a model directory is replaced
    load_model_dir(target)
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.txt").write_text("precious")
    with pytest.raises(ValueError, match="not a model directory"):
        write_model(other, res)
    assert (other / "keep.txt").read_text() == "precious" and sorted(p.name for p in other.iterdir()) == ["keep.txt"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left behind
