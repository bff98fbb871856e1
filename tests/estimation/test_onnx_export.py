"""ONNX export of the LSTM: the graph in onnxruntime equals the numpy online step.

Models are made from seeded random weights through the model-directory writer (the
contract a trained model also goes through), so the check covers every weight tensor, not
a trained network's particular values.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from estimation.lstm import FEATURE_SPEC, TARGET_SPEC, Architecture, LSTMEstimator, features_from_columns, weight_shapes
from estimation.modeldir import MODEL_SCHEMA, save_model_dir
from estimation.onnx_export import EXPORT_SCHEMA, OPSET, OnnxStep, export_onnx, model_fingerprint
from estimation.training import load, measurements
from tests.cli import assert_refused, invoke

from .helpers import open_loop_dataset


def random_model(out, arch: Architecture, seed: int = 0):
    """A valid model directory holding seeded random weights (scale like a trained net)."""
    rng = np.random.default_rng(seed)
    members = []
    for _ in range(arch.n_members):
        m = {k: (rng.normal(0.0, 0.4, s)).astype(np.float32) for k, s in weight_shapes(arch).items()}
        m["lstm.bias_ih"][arch.hidden_size:2 * arch.hidden_size] += 1.0  # forget gate open, as trained nets are
        members.append(m)
    config = {
        "schema_version": MODEL_SCHEMA, "kind": "lstm", "architecture": arch.model_dump(mode="json"),
        "features": dict(FEATURE_SPEC), "target": dict(TARGET_SPEC),
        "split": {"members": [{"train": [0], "val": [1]} for _ in range(arch.n_members)]},
        "training": {"note": "random weights for the export test"}, "metrics": {},
    }
    metrics = {"val_rmse": 1.0, "train_rmse": 1.0, "epochs": 0, "n_train": 1, "n_val": 1}
    save_model_dir(out, config, members, metrics)
    return out


@pytest.fixture(scope="module")
def insertions(tmp_path_factory):
    """Two whole simulated open-loop gelatin insertions (40–75 mm)."""
    _, ins = load(open_loop_dataset(tmp_path_factory.mktemp("onnx_ds"), 2, seed=3))
    return ins


def onnx_theta(step: OnnxStep, X: np.ndarray, alpha0: float) -> tuple[np.ndarray, np.ndarray]:
    """Run the graph over X (T, 8) one sample at a time; (sin, cos) (T, 2) and θ̃ unwrapped."""
    step.reset(1)
    ys = np.array([step.step(x)[0] for x in X], dtype=float)
    raw = np.arctan2(ys[:, 0], ys[:, 1])
    th = np.empty(len(raw))
    prev = alpha0
    for k, r in enumerate(raw):
        prev = prev + math.remainder(r - prev, 2 * math.pi)
        th[k] = prev
    return ys, th


@pytest.mark.parametrize("arch", [Architecture(), Architecture(hidden_size=12, fc_size=7, fc_activation="tanh", n_members=3)],
                         ids=["paper", "ensemble3-tanh"])
def test_onnxruntime_matches_numpy_step_over_whole_insertions(tmp_path, insertions, arch):
    model = random_model(tmp_path / "model", arch)
    onnx_file, js = export_onnx(model, tmp_path / "roll.onnx")
    est = LSTMEstimator.from_model_dir(model)
    step = OnnxStep(onnx_file, threads=1)
    for cols in insertions:
        ms = measurements(cols)
        assert len(ms) > 300  # a whole insertion, not a few samples
        X = features_from_columns(cols).astype(float)
        # reference: the numpy online core, member by member, and the estimator's θ̃
        h, c = est.core.zero_state(1)
        ref = []
        for x in X:
            y, h, c = est.core.step(x[None], h, c)
            ref.append(y[0].mean(0))
        ref = np.array(ref)
        theta_np = np.array([est.reset(ms[0]).theta_rad] + [est.update(m).theta_rad for m in ms[1:]])
        ys, theta_onnx = onnx_theta(step, X, float(cols["alpha"][0]))
        assert np.max(np.abs(ys - ref)) < 1e-5
        assert np.max(np.abs(theta_onnx - theta_np)) < 1e-5
        # the carried state agrees too (K, B, H) vs (B, K, H)
        assert np.max(np.abs(step.h[:, 0] - h[0])) < 1e-5 and np.max(np.abs(step.c[:, 0] - c[0])) < 1e-5


def test_batched_inputs_equal_single_runs(tmp_path, insertions):
    model = random_model(tmp_path / "model", Architecture(hidden_size=10, fc_size=6, n_members=2), seed=4)
    onnx_file, _ = export_onnx(model, tmp_path / "roll.onnx")
    X = np.stack([features_from_columns(c)[:200] for c in insertions])  # (B, T, 8)
    batch = OnnxStep(onnx_file)
    batch.reset(len(X))
    yb = np.stack([batch.step(X[:, t]) for t in range(X.shape[1])], 1)
    single = OnnxStep(onnx_file)
    for b in range(len(X)):
        single.reset(1)
        ys = np.stack([single.step(x)[0] for x in X[b]])
        assert np.max(np.abs(ys - yb[b])) < 1e-6


def test_sidecar_and_determinism(tmp_path):
    arch = Architecture(hidden_size=8, fc_size=5)
    model = random_model(tmp_path / "model", arch)
    f1, js = export_onnx(model, tmp_path / "a.onnx")
    f2, _ = export_onnx(model, tmp_path / "b.onnx")
    assert f1.read_bytes() == f2.read_bytes()  # the same model gives the same bytes
    assert js == tmp_path / "a.json"
    meta = json.loads(js.read_text())
    assert meta["schema_version"] == EXPORT_SCHEMA and meta["opset"] == OPSET
    assert meta["features"] == FEATURE_SPEC and meta["z_max_m"] == FEATURE_SPEC["z_max_m"]
    assert meta["inputs"] == {"features": ["B", 8], "h": [1, "B", 8], "c": [1, "B", 8]}
    assert set(meta["outputs"]) == {"sincos", "h_out", "c_out", "member_sincos"}
    assert meta["source_model_sha256"] == model_fingerprint(model)
    import onnx

    g = onnx.load(str(f1)).graph
    assert [i.name for i in g.input] == ["features", "h", "c"]


def test_cli_export_and_refusals(tmp_path):
    model = random_model(tmp_path / "model", Architecture(hidden_size=6, fc_size=4))
    out = tmp_path / "est.onnx"
    res = invoke("export", str(model), "--format", "onnx", "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert out.is_file() and (tmp_path / "est.json").is_file()
    good = out.read_bytes()
    # bad MODEL: one line, and the existing export is untouched
    (tmp_path / "notamodel").mkdir()
    assert_refused(invoke("export", str(tmp_path / "notamodel"), "--format", "onnx", "--out", str(out)), "lacks config.json")
    assert_refused(invoke("export", str(tmp_path / "missing"), "--format", "onnx", "--out", str(out)), "not found")
    assert_refused(invoke("export", str(model), "--format", "tflite", "--out", str(out)), "onnx")
    assert_refused(invoke("export", str(model), "--format", "onnx", "--out", str(tmp_path / "x.json")), "sidecar")
    assert_refused(invoke("export", str(model), "--format", "onnx", "--out", str(tmp_path / "nodir" / "x.onnx")), "does not exist")
    assert out.read_bytes() == good
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_export_replaces_only_the_graph_and_sidecar_it_wrote(tmp_path):
    """Issue 24, defect 1: export overwrote whatever --out named (a foreign file, a sibling
    X.json next to X.onnx, the model's own weights) and replaced a linked --out by a file."""
    model = random_model(tmp_path / "model", Architecture(hidden_size=4, fc_size=4))
    weights = model / "weights.safetensors"
    foreign, mydata_js, mine = tmp_path / "foreign.onnx", tmp_path / "mydata.json", tmp_path / "mine.onnx"
    foreign.write_text("mine\n")
    mydata_js.write_text('{"mine": true}\n')
    mine.write_text("mine\n")
    link = tmp_path / "link.onnx"
    link.symlink_to(mine)
    before = {p: p.read_bytes() for p in (foreign, mydata_js, mine, weights)}
    assert_refused(invoke("export", str(model), "--out", str(foreign)), "foreign.onnx exists and was not written by needle-mj export")
    assert_refused(invoke("export", str(model), "--out", str(tmp_path / "mydata.onnx")), "mydata.json exists and was not written")
    assert_refused(invoke("export", str(model), "--out", str(weights)), "weights.safetensors")
    assert_refused(invoke("export", str(model), "--out", str(link)), "is a symbolic link")
    assert {p: p.read_bytes() for p in before} == before and link.is_symlink()
    assert not (tmp_path / "mydata.onnx").exists() and not (tmp_path / "foreign.json").exists()
    out = tmp_path / "est.onnx"
    export_onnx(model, out)
    (tmp_path / "est.json").write_text(json.dumps({**json.loads((tmp_path / "est.json").read_text()), "opset": -1}))
    res = invoke("export", str(model), "--out", str(out))  # its own export, graph and sidecar, is replaced
    assert res.returncode == 0, res.stderr
    assert json.loads((tmp_path / "est.json").read_text())["opset"] == OPSET
