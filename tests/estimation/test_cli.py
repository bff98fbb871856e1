"""`needle-mj train` and `needle-mj score` as a user runs them: exit codes, one-line errors,
the JSON contract, and a tiny training run that clearly beats the rigid baseline."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

SCORE_KEYS = {"rmse", "mean_angular_error_rad", "n_insertions", "per_insertion"}


def cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "needle_mj.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


def _one_error_line(proc):
    assert proc.returncode == 2, proc.stderr
    lines = [l for l in proc.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), proc.stderr
    assert "Traceback" not in proc.stderr
    return lines[0]


def _score(*args):
    proc = cli("score", *args, "--json")
    assert proc.returncode == 0, proc.stderr
    obj = json.loads(proc.stdout)  # stdout is exactly one JSON object
    assert set(obj) == SCORE_KEYS
    for row in obj["per_insertion"]:
        assert set(row) == {"insertion", "rmse", "mean_angular_error_rad"}
    assert obj["n_insertions"] == len(obj["per_insertion"])
    return obj


@pytest.fixture(scope="module")
def tiny_model(gel24, tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "model"
    proc = cli("train", gel24, "--out", out, "--seed", 0, "--epochs", 40, "--learning-rate", 0.01, "--no-tune-ekf",
               "--threads", 1)  # one thread: the suite shares 2 cores
    assert proc.returncode == 0, proc.stderr
    assert "validation RMSE" in proc.stdout
    return out


def test_train_writes_the_model_directory_contract(tiny_model):
    metrics = json.loads((tiny_model / "metrics.json").read_text())
    assert {"val_rmse", "train_rmse", "epochs", "n_train", "n_val"} <= set(metrics)
    assert (metrics["n_train"], metrics["n_val"]) == (21, 3) and 1 <= metrics["epochs"] <= 40
    cfg = json.loads((tiny_model / "config.json").read_text())
    assert cfg["training"]["seed"] == 0 and cfg["features"]["z_max_m"] == 0.075
    assert (tiny_model / "weights.safetensors").is_file() and not (tiny_model / "ekf.json").exists()


def test_tiny_training_clearly_beats_rigid_on_unseen_insertions(tiny_model, gel_test):
    lstm, rigid = _score(tiny_model, gel_test), _score("rigid", gel_test)
    assert lstm["rmse"] < 0.5 * rigid["rmse"], (lstm["rmse"], rigid["rmse"])
    assert lstm["mean_angular_error_rad"] < 0.5 * rigid["mean_angular_error_rad"]


def test_score_baselines_by_name(gel_test, synthetic):
    ekf = _score("ekf", gel_test)
    assert ekf["n_insertions"] == 8 and 0 < ekf["rmse"] < 1.5
    rigid = _score("rigid", synthetic)  # roll = α there
    assert rigid["rmse"] == pytest.approx(0, abs=1e-12)
    table = cli("score", "rigid", synthetic)
    assert table.returncode == 0 and "overall: rmse 0.0000" in table.stdout


@pytest.mark.parametrize(
    "args,match",
    [
        (["score", "nonsense", "{syn}"], "neither a model directory nor an estimator name"),
        (["score", "rigid", "{tmp}/no_such_dataset"], "dataset not found"),
        (["score", "lstm", "{syn}"], "needs a trained model directory"),
        (["score", "ekf", "{syn}", "--kappa-per-m", "-1"], "--kappa-per-m must be a positive"),
        (["score", "{tmp}", "{syn}"], "lacks config.json"),
        (["train", "{tmp}/no_such_dataset", "--out", "{tmp}/m"], "dataset not found"),
        (["train", "{missing_alpha}", "--out", "{tmp}/m"], "lacks required column 'alpha'"),
        (["train", "{syn}", "--out", "{tmp}/occupied"], "exists and is not a model directory"),
        (["train", "{syn}", "--out", "{tmp}/m", "--learning-rate", "nan"], "--learning-rate"),
    ],
)
def test_bad_input_gives_one_error_line_and_exit_2(tmp_path, synthetic, args, match):
    from .helpers import synthetic_dataset

    missing = synthetic_dataset(tmp_path / "missing_alpha", n_insertions=1, n_steps=20, drop_column="alpha")
    (tmp_path / "occupied").mkdir()
    (tmp_path / "occupied" / "data.txt").write_text("keep me")
    subs = {"{syn}": str(synthetic), "{tmp}": str(tmp_path), "{missing_alpha}": str(missing)}
    argv = []
    for a in args:
        for k, v in subs.items():
            a = a.replace(k, v)
        argv.append(a)
    line = _one_error_line(cli(*argv))
    assert match in line, line
    assert (tmp_path / "occupied" / "data.txt").read_text() == "keep me"
    assert not (tmp_path / "m").exists()
