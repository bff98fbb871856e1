"""Property tests (hypothesis) of the model-directory loader on damaged model directories:
any JSON value of config.json, metrics.json or ekf.json replaced, dropped or added; files
truncated, flipped, removed, added or turned into directories; tensors reshaped, retyped,
poisoned with NaN, renamed. Each either loads or is refused with one ModelDirError line; no
other exception escapes (and loading never runs code)."""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from estimation.lstm import Architecture
from estimation.modeldir import ModelBundle, ModelDirError, load_model_dir
from estimation.training import TrainSettings, load, train, write_model
from tests.mutations import mutated_bytes, mutated_tree

SETTINGS = settings(max_examples=50, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    from .helpers import synthetic_dataset

    ds, ins = load(synthetic_dataset(tmp_path_factory.mktemp("syn_small"), n_insertions=3, n_steps=40))
    res = train(ds, ins, Architecture(hidden_size=3, fc_size=3),
                TrainSettings(max_epochs=1, threads=1, tune_ekf=True, batch_size=3))
    d = write_model(tmp_path_factory.mktemp("m") / "model", res)
    assert (d / "ekf.json").is_file()
    return d


def _load(d: Path) -> ModelBundle | ModelDirError:
    try:
        return load_model_dir(d)
    except ModelDirError as err:
        msg = str(err)
        assert msg and "\n" not in msg, msg
        return err


def _copy(model: Path, tmp: str) -> Path:
    d = Path(tmp) / "model"
    shutil.copytree(model, d)
    return d


def test_the_clean_model_loads(model):
    assert isinstance(_load(model), ModelBundle)


@SETTINGS
@given(st.sampled_from(["config.json", "metrics.json", "ekf.json"]), st.data())
def test_mutated_json_files_load_or_give_one_line(model, name, data):
    with tempfile.TemporaryDirectory() as tmp:
        d = _copy(model, tmp)
        tree = json.loads((d / name).read_text())
        (d / name).write_text(json.dumps(data.draw(mutated_tree(tree)), allow_nan=True))
        got = _load(d)
        if isinstance(got, ModelBundle):  # what loads still matches its weights
            assert len(got.members) == got.architecture.n_members


@SETTINGS
@given(st.sampled_from(["config.json", "metrics.json", "ekf.json", "weights.safetensors"]), st.data())
def test_damaged_files_load_or_give_one_line(model, name, data):
    with tempfile.TemporaryDirectory() as tmp:
        d = _copy(model, tmp)
        (d / name).write_bytes(data.draw(mutated_bytes((d / name).read_bytes())))
        _load(d)


@SETTINGS
@given(st.sampled_from(["remove", "add", "to_dir"]),
       st.sampled_from(["config.json", "metrics.json", "ekf.json", "weights.safetensors", "README.md", "model.pt",
                        "notes.txt", ".DS_Store", "weights.npz"]))
def test_file_layout_damage_loads_or_gives_one_line(model, how, name):
    with tempfile.TemporaryDirectory() as tmp:
        d = _copy(model, tmp)
        p = d / name
        if how == "remove" and p.exists():
            p.unlink()
        elif how == "add" and not p.exists():
            p.write_bytes(b"\x80\x04K\x01.")  # a pickle of the int 1
        elif how == "to_dir":
            if p.exists():
                p.unlink()
            p.mkdir()
        got = _load(d)
        if name.endswith((".pt", ".npz")) and p.exists():
            assert isinstance(got, ModelDirError) and "pickle-like" in str(got)


@SETTINGS
@given(st.data(), st.sampled_from(["shape", "dtype", "nan", "rename", "drop", "extra"]))
def test_tensor_damage_loads_or_gives_one_line(model, data, how):
    from safetensors.numpy import load_file, save_file

    with tempfile.TemporaryDirectory() as tmp:
        d = _copy(model, tmp)
        tensors = load_file(str(d / "weights.safetensors"))
        key = data.draw(st.sampled_from(sorted(tensors)))
        t = tensors[key]
        if how == "shape":
            tensors[key] = np.zeros((t.size + 1,), t.dtype)
        elif how == "dtype":
            tensors[key] = t.astype(np.int32)
        elif how == "nan":
            bad = t.copy().reshape(-1)
            bad[0] = np.nan
            tensors[key] = bad.reshape(t.shape)
        elif how == "rename":
            tensors[key + "_x"] = tensors.pop(key)
        elif how == "drop":
            del tensors[key]
        else:
            tensors["member9.extra"] = np.zeros(2, np.float32)
        save_file(tensors, str(d / "weights.safetensors"))
        got = _load(d)
        assert isinstance(got, ModelDirError), how  # every one of these breaks the contract


@pytest.mark.parametrize("value", [10**400, True, "0.075", None, float("nan")])
def test_a_feature_number_no_float_can_hold_is_refused_in_one_line(model, tmp_path, value):
    """Found by the JSON mutations: an integer beyond float range in features.z_max_m (JSON
    allows it) raised OverflowError instead of a ModelDirError."""
    d = _copy(model, str(tmp_path))
    cfg = json.loads((d / "config.json").read_text())
    cfg["features"]["z_max_m"] = value
    (d / "config.json").write_text(json.dumps(cfg))
    got = _load(d)
    assert isinstance(got, ModelDirError) and "features.z_max_m" in str(got)
