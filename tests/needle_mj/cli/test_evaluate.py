"""`needle-mj evaluate` and `needle-mj reproduce` as a user meets them: exit codes, one-line
errors, outputs, and nothing written where a request was refused (in-process: `tests.cli.invoke`)."""

from __future__ import annotations

import json
import shutil

import pytest

from tests.cli import assert_refused, invoke


def test_evaluate_writes_results_and_prints_the_summary(tmp_path, tiny_model):
    out = tmp_path / "ev"
    res = invoke("evaluate", "--model", str(tiny_model), "--tissue", "brain", "--trials", "1",
              "--estimators", "lstm,rigid", "--seed", "4", "--out", str(out), "--no-figures", "--record-hz", "2")
    assert res.returncode == 0, res.stderr
    assert "targeting error (mm)" in res.stdout and "mean Ω" in res.stdout and "lstm" in res.stdout
    data = json.loads((out / "results.json").read_text())
    assert data["tissue"] == "brain" and data["seed"] == 4 and set(data["summary"]) == {"lstm", "rigid"}
    assert (out / "trial_000.rrd").is_file() and not list(out.glob("*.png"))


@pytest.mark.parametrize(
    "args,fragment",
    [
        (["--estimators", "lstm,kalman"], "unknown estimator 'kalman'"),
        (["--estimators", "lstm,,rigid"], "--estimators"),
        (["--trials", "0"], "--trials must be at least 1"),
        (["--trials", "three"], "--trials must be an integer"),
        (["--seed", "-2"], "--seed must be at least 0"),
        (["--tissue", "liver"], "unknown tissue 'liver'"),
        (["--record-hz", "0"], "--record-hz"),
    ],
)
def test_evaluate_bad_input_is_refused_with_one_line(args, fragment, tmp_path, tiny_model):
    out = tmp_path / "ev"
    res = invoke("evaluate", "--model", str(tiny_model), "--trials", "1", "--out", str(out), *args)
    assert_refused(res, fragment)
    assert not out.exists()


def test_evaluate_refuses_lstm_without_a_model_and_a_model_of_other_features(tmp_path, tiny_model):
    out = tmp_path / "ev"
    assert_refused(invoke("evaluate", "--estimators", "lstm,ekf", "--trials", "1", "--out", str(out)), "needs a trained model")
    bad = tmp_path / "other_features"
    shutil.copytree(tiny_model, bad)
    cfg = json.loads((bad / "config.json").read_text())
    cfg["features"]["names"][0] = "p_x"
    (bad / "config.json").write_text(json.dumps(cfg))
    assert_refused(invoke("evaluate", "--model", str(bad), "--trials", "1", "--out", str(out)), "feature definition")
    assert_refused(invoke("evaluate", "--model", str(tmp_path / "nope"), "--trials", "1", "--out", str(out)), "not found")
    assert not out.exists()


def test_evaluate_refuses_an_output_that_is_not_an_evaluation(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    assert_refused(invoke("evaluate", "--estimators", "rigid", "--trials", "1", "--out", str(f)), "not a directory")
    d = tmp_path / "d"
    d.mkdir()
    (d / "keep.txt").write_text("mine")
    assert_refused(invoke("evaluate", "--estimators", "rigid", "--trials", "1", "--out", str(d)), "exists and is not an evaluation")
    assert [p.name for p in d.iterdir()] == ["keep.txt"]
    assert_refused(invoke("evaluate", "--estimators", "rigid", "--trials", "1"), "--out is required")


def test_reproduce_refuses_bad_output_directories(tmp_path):
    assert_refused(invoke("reproduce"), "--out is required")
    f = tmp_path / "file"
    f.write_text("x")
    assert_refused(invoke("reproduce", "--quick", "--out", str(f)), "not a directory")
    d = tmp_path / "d"
    d.mkdir()
    (d / "keep.txt").write_text("mine")
    assert_refused(invoke("reproduce", "--quick", "--out", str(d)), "holds no reproduce run")
    assert_refused(invoke("reproduce", "--quick", "--force", "--out", str(d)), "holds no reproduce run")
    assert [p.name for p in d.iterdir()] == ["keep.txt"]
    assert_refused(invoke("reproduce", "--quick", "--workers", "0", "--out", str(tmp_path / "new")), "--workers")
    assert not (tmp_path / "new").exists()
