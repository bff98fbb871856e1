"""`needle-mj train` and `needle-mj score` as a user runs them: exit codes, one-line errors,
the JSON contract, and a tiny training run that clearly beats the rigid baseline. The commands
run in-process (`tests.cli.invoke`, the same `main()`)."""

from __future__ import annotations

import json

import pytest

from tests.cli import invoke
from tests.shared import build_once

SCORE_KEYS = {"rmse", "mean_angular_error_rad", "n_insertions", "per_insertion"}


def cli(*args):
    # in-process (the same main(), its exit code and stderr); torch and the CLI load once per worker
    return invoke(*args)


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


def _train_tiny_model(gel24, root):
    out = root / "model"
    proc = cli("train", gel24, "--out", out, "--seed", 0, "--epochs", 40, "--learning-rate", 0.01, "--no-tune-ekf",
               "--threads", 1)  # one thread: the suite shares 2 cores
    assert proc.returncode == 0, proc.stderr
    assert "validation RMSE" in proc.stdout
    return out


@pytest.fixture(scope="module")
def tiny_model(gel24, tmp_path_factory):
    # once per run: xdist may hand this module's tests to both workers
    return build_once(tmp_path_factory, "cli_model", lambda root: _train_tiny_model(gel24, root))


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
        (["train", "{syn}", "--out", "{tmp}/m", "--target", "truth"], "--target must be one of roll, tracker, got 'truth'"),
        (["train", "{syn}", "--out", "{tmp}/m", "--target", "tracker"], "--target tracker needs the 6-DOF tracker columns"),
    ],
)
def test_bad_input_gives_one_error_line_and_exit_2(tmp_path, synthetic, args, match):
    from tests.estimation.helpers import synthetic_dataset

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


# ------------------------------------------------------------ issue 14: score regressions
def _refused(res, fragment):
    from tests.cli import assert_refused

    assert res.returncode == 2, res.stderr
    assert_refused(res, fragment)
    return res.stderr.strip()


def _with_sensor6(path, nan_at=None):
    """Add the oracle's 6-DOF columns (= the truth) to a synthetic dataset; NaN in one sample."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    for shard in sorted((path / "data").glob("*.parquet")):
        t = pq.read_table(shard)
        for src, dst in [(f"tip_quat_{a}", f"sensor6_quat_{a}") for a in "wxyz"] + [
                (f"tip_pos_{a}", f"sensor6_pos_{a}") for a in "xyz"]:
            v = t.column(src).to_numpy().copy()
            if nan_at is not None and dst == "sensor6_quat_w" and shard.name.endswith("000001.parquet"):
                v[nan_at] = np.nan
            t = t.append_column(dst, pa.array(v))
        pq.write_table(t, shard)
    return path


def test_score_oracle_refuses_nan_in_the_6dof_columns_naming_file_and_column(tmp_path):
    """Issue 14 case 7: it printed rmse nan with exit 0 (and --json named neither file nor column)."""
    from tests.estimation.helpers import synthetic_dataset

    clean = _with_sensor6(synthetic_dataset(tmp_path / "clean", n_insertions=2, n_steps=30))
    assert _score("oracle", clean)["rmse"] == pytest.approx(0, abs=1e-9)  # the oracle reads the truth here
    bad = _with_sensor6(synthetic_dataset(tmp_path / "bad", n_insertions=2, n_steps=30), nan_at=7)
    for extra in ([], ["--json"]):
        res = invoke("score", "oracle", str(bad), *extra)
        _refused(res, "insertion_000001.parquet: column 'sensor6_quat_w' has non-finite values")
        assert res.stdout == ""


def test_score_ekf_with_a_model_dir_lacking_ekf_json_is_refused(tmp_path, synthetic):
    """Issue 14 case 11: it fell back to the default Q silently. Refused, with what to do."""
    (tmp_path / "m").mkdir()
    line = _refused(invoke("score", "ekf", str(synthetic), "--model-dir", str(tmp_path / "m")), "has no ekf.json")
    assert "leave out --model-dir" in line


def test_an_estimator_name_wins_over_a_directory_of_that_name_unless_written_as_a_path(tmp_path, synthetic):
    """Issue 14 case 11: a directory `rigid` in the working directory shadowed the estimator."""
    (tmp_path / "rigid").mkdir()
    by_name = invoke("score", "rigid", str(synthetic), "--json", cwd=tmp_path)
    assert by_name.returncode == 0, by_name.stderr
    assert json.loads(by_name.stdout)["rmse"] == pytest.approx(0, abs=1e-12)  # roll = α in `synthetic`
    _refused(invoke("score", "./rigid", str(synthetic), cwd=tmp_path), "lacks config.json")
    assert "./rigid" in invoke("score", "--help").stdout  # the rule is stated where users look


def test_absurd_learning_rate_is_refused_before_training(tmp_path, synthetic):
    """Issue 14 case 10: `train --learning-rate 1e6` ran and printed nonsense."""
    _refused(invoke("train", str(synthetic), "--out", str(tmp_path / "m"), "--learning-rate", "1e6"),
             "--learning-rate: 1e+06 cannot train")
    assert not (tmp_path / "m").exists()


def test_score_refuses_an_estimator_that_returns_nan(synthetic, monkeypatch):
    """The other half of case 7: an estimator (a plugin, say) that returns NaN gets one line
    naming it and the first insertion, not `rmse nan` with exit 0 or a JSON error."""
    import numpy as np
    from typer.testing import CliRunner

    import estimation.registry as registry
    from estimation import Estimate, Estimator
    from needle_mj.cli.app import app

    class NaNAfterTen(Estimator):
        name = "nan_after_ten"

        def reset(self, m):
            self.k = 0
            return self.update(m)

        def update(self, m):
            self.k += 1
            theta = m.alpha_rad if self.k < 10 else float("nan")
            return Estimate(theta, m.position_m, np.eye(3))

    # offered for this test only (register() would leave it in the registry for the session)
    real_available, real_make = registry.available, registry.make_estimator
    monkeypatch.setattr(registry, "available", lambda: real_available() + ["nan_after_ten"])
    monkeypatch.setattr(registry, "make_estimator", lambda name, model_dir=None, **o: (
        NaNAfterTen() if name == "nan_after_ten" else real_make(name, model_dir=model_dir, **o)))
    for extra in ([], ["--json"]):
        res = CliRunner().invoke(app, ["score", "nan_after_ten", str(synthetic), *extra])
        assert res.exit_code == 2, res.output
        assert "nan_after_ten gave non-finite estimates" in res.output and "insertion 0" in res.output


def test_train_target_tracker_is_recorded_in_config(tmp_path):
    """`--target tracker` on a dataset with the 6-DOF columns trains and says so in training.target."""
    from tests.estimation.helpers import synthetic_dataset

    data = _with_sensor6(synthetic_dataset(tmp_path / "syn6", n_insertions=3, n_steps=40))
    out = tmp_path / "m"
    proc = cli("train", data, "--out", out, "--target", "tracker", "--epochs", 1, "--hidden-size", 4, "--no-tune-ekf",
               "--threads", 1)
    assert proc.returncode == 0, proc.stderr
    assert json.loads((out / "config.json").read_text())["training"]["target"] == "tracker"


# ------------------------------------------------------------ issue 24: nested manifest params
def _with_params(src, tmp_path, edit):
    """A copy of dataset `src` whose manifest params were changed by `edit(params)`."""
    import shutil

    dst = tmp_path / "edited"
    shutil.copytree(src, dst)
    m = json.loads((dst / "manifest.json").read_text())
    edit(m["params"])
    (dst / "manifest.json").write_text(json.dumps(m))
    return dst


@pytest.mark.parametrize("kappa,fragment", [
    (1e6, "params.tissue.curvature.mean_per_m: 1e+06 1/m cannot be physical"),  # the EKF ran with it
    ("x", "params.tissue.curvature.mean_per_m: Input should be a valid number"),  # fell back to the default κ
    (-3, "params.tissue.curvature.mean_per_m: Input should be greater than 0"),   # fell back to the default κ
])
def test_score_ekf_refuses_an_invalid_manifest_curvature_naming_file_and_field(gel6, tmp_path, kappa, fragment):
    ds = _with_params(gel6, tmp_path, lambda p: p["tissue"]["curvature"].update(mean_per_m=kappa))
    _refused(cli("score", "ekf", ds), f"invalid manifest {ds / 'manifest.json'}: {fragment}")


@pytest.mark.parametrize("section,value,fragment", [
    ("needle", {"length_m": -1.0}, "params.needle.length_m: Input should be greater than 0"),
    ("tissue", {"name": "t"}, "params.tissue.curvature: Field required"),
    ("sensor", {"bogus": 1}, "params.sensor.bogus: Extra inputs are not permitted"),
    ("sensor", "x", "params.sensor must be an object of SensorParams fields, got str"),
])
def test_score_torsion_refuses_invalid_manifest_sections_instead_of_dropping_them(gel6, tmp_path, section, value, fragment):
    ds = _with_params(gel6, tmp_path, lambda p: p.update({section: value}))
    _refused(cli("score", "torsion", ds), f"invalid manifest {ds / 'manifest.json'}: {fragment}")


def test_train_prints_progress_lines_when_stdout_is_not_a_terminal(gel6, tmp_path):
    """Redirected (here: captured), `train` prints a line every 10 epochs with the epoch, the losses
    and an ETA, and one per returned job of the EKF's Q grid, which ran beside the LSTM."""
    out = tmp_path / "m"
    proc = cli("train", gel6, "--out", out, "--epochs", 12, "--hidden-size", 4, "--threads", 1)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    epochs = [l for l in lines if l.startswith("epoch ")]
    assert [l.split()[1] for l in epochs] == ["1/12", "10/12", "12/12"], proc.stdout
    assert all("train " in l and "val " in l and "best " in l for l in epochs)
    assert "ETA at most" in epochs[1] and epochs[-1].endswith("done")
    grid = [l for l in lines if l.startswith("EKF Q grid points ")]
    done, total = grid[-1].split()[4].split("/")
    assert done == total and int(total) % 150 == 0, proc.stdout  # TUNING_GRID: 10 × 5 × 3 points per search
    rec = json.loads((out / "ekf.json").read_text())
    assert len(rec["results"]) == 150 and rec["best_rmse"] == min(r["rmse"] for r in rec["results"])
