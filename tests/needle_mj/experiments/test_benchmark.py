"""The estimator benchmark on a tiny protocol override (test-only sizes).

Truths checked: its offline figures are `needle-mj score --json`'s on the same data, its
closed-loop figures are `evaluate`'s results.json summary, a rerun reuses and equals the
first, a plugin estimator appears beside the built-ins, and bad requests are refused
before any work without touching the output.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from needle_mj.experiments.benchmark import PROTOCOL, SCHEMA, BenchmarkError, Protocol, run_benchmark
from tests.cli import assert_refused, invoke, run

def score_json(name, dataset) -> dict:
    """`needle-mj score NAME DATASET --json`, in process (the same command as the CLI's)."""
    from typer.testing import CliRunner

    from needle_mj.cli.app import app

    res = CliRunner().invoke(app, ["score", name, str(dataset), "--json"])
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


TINY = Protocol(version="test", tissues=("gelatin",), offline_insertions=3, offline_seed=7,
                closed_loop_trials=2, closed_loop_seed=8)


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "b"
    return out, run_benchmark(["rigid", "ekf"], out, protocol=TINY)


def test_json_keys_and_table(bench):
    out, res = bench
    doc = json.loads((out / "benchmark.json").read_text())
    assert doc == res.results
    assert doc["schema_version"] == SCHEMA and doc["protocol"]["version"] == "test" and doc["standard_protocol"] is False
    assert doc["estimators"] == ["rigid", "ekf"] and doc["baselines"] == ["oracle"]
    for name in ("rigid", "ekf", "oracle"):
        r = doc["results"][name]
        assert set(r["offline"]["gelatin"]) >= {"rmse", "mean_angular_error_rad", "n_insertions"}
        assert set(r["closed_loop"]["gelatin"]) >= {"targeting_error_m", "mean_angular_error_rad", "collisions", "n_trials"}
        assert set(r["closed_loop"]["gelatin"]["targeting_error_m"]) == {"mean", "median", "max"}
        assert r["offline"]["gelatin"]["n_insertions"] == 3 and r["closed_loop"]["gelatin"]["n_trials"] == 2
        assert r["real"] is None
    md = (out / "benchmark.md").read_text()
    assert "protocol test (non-standard sizes)" in md and "| **rigid** |" in md and "| oracle |" in md
    # the oracle reads the 6-DOF sensor: offline it is off the bevel by the shipped gelatin's
    # coil mount (rotation angle |M|), give or take the tracker's latency and noise
    from needle_mj import constants as C
    from needle_mj.config import load_tissue
    from needle_mj.sensors import coil_mount_angle_rad

    sensor = load_tissue("gelatin").sensor_params()
    mount = coil_mount_angle_rad(sensor)
    bound = sensor.latency_steps * C.CONTROL_PERIOD_S * C.ROLL_SPEED_RAD_PER_S + 3 * sensor.roll_rms_6dof_rad + np.radians(1.0)
    assert abs(doc["results"]["oracle"]["offline"]["gelatin"]["mean_angular_error_rad"] - mount) < bound


def test_figures_equal_score_and_evaluate(bench):
    out, res = bench
    data = out / "datasets" / "gelatin"
    for name in ("rigid", "ekf", "oracle"):
        sc = score_json(name, data)
        off = res.results["results"][name]["offline"]["gelatin"]
        assert off["rmse"] == sc["rmse"] and off["mean_angular_error_rad"] == sc["mean_angular_error_rad"]
        ev = json.loads((out / "closed_loop" / name / "gelatin" / "results.json").read_text())
        cl = res.results["results"][name]["closed_loop"]["gelatin"]
        assert ev["seed"] == TINY.closed_loop_seed and ev["n_trials"] == 2
        assert cl["targeting_error_m"] == {k: ev["summary"][name]["targeting_error_m"][k] for k in ("mean", "median", "max")}


def test_rerun_resumes_with_the_same_figures(bench):
    out, res = bench
    cache = out / "results" / "rigid.json"
    before = cache.stat().st_mtime_ns
    again = run_benchmark(["rigid", "ekf"], out, protocol=TINY)
    assert again.results["results"] == res.results["results"]
    assert cache.stat().st_mtime_ns == before


def test_plugin_estimator_is_benchmarked_beside_the_builtins(tmp_path, monkeypatch):
    from tests.estimation.test_registry import install_plugin

    root = tmp_path / "site"
    root.mkdir()
    install_plugin(root, "needle_bench_plugin", "needle_bench_plugin_mod", {"offset": "needle_bench_plugin_mod:factory"})
    monkeypatch.syspath_prepend(str(root))
    tiny = Protocol(version="test", tissues=("gelatin",), offline_insertions=2, offline_seed=7,
                    closed_loop_trials=1, closed_loop_seed=8)
    res = run_benchmark(["offset"], tmp_path / "b", protocol=tiny)
    assert res.results["estimators"] == ["offset"] and res.results["baselines"] == ["oracle", "rigid", "ekf"]
    assert "| **offset** |" in res.markdown and "| rigid |" in res.markdown
    ident = json.loads((tmp_path / "b" / "results" / "offset.json").read_text())["identity"]
    assert "needle_bench_plugin 0.1" in ident["plugin"]


def test_refusals_touch_nothing(tmp_path):
    with pytest.raises(BenchmarkError, match="unknown estimator 'nope'"):
        run_benchmark(["nope"], tmp_path / "x", protocol=TINY)
    with pytest.raises(BenchmarkError, match="needs a trained model"):
        run_benchmark(["lstm"], tmp_path / "x", protocol=TINY)
    assert not (tmp_path / "x").exists()
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="did not write"):
        run_benchmark(["rigid"], mine, protocol=TINY)
    assert [p.name for p in mine.iterdir()] == ["notes.txt"]
    # the CLI: one line, exit 2, before any work
    assert_refused(invoke("benchmark", "nope", "--out", str(tmp_path / "y")), "unknown estimator 'nope'")
    assert_refused(invoke("benchmark", "rigid", "--out", str(mine)), "did not write")
    assert_refused(invoke("benchmark", "rigid", "--out", str(tmp_path / "y"), "--real", str(tmp_path / "missing")), "missing")
    assert not (tmp_path / "y").exists() and (mine / "notes.txt").read_text() == "keep me"
    # a second writer of the same DIR is refused at once, naming the holder: this process holds
    # the lock, so the command must be another process (`run`, not `invoke`)
    from needle_mj.io import output_lock

    with output_lock(tmp_path / "z"):
        assert_refused(run("benchmark", "rigid", "--out", str(tmp_path / "z")), f"pid {os.getpid()}")
    assert not (tmp_path / "z").exists()


def test_standard_protocol_is_frozen():
    # changing a seed or size must come with a new version: this pins version 1
    assert PROTOCOL.version == "1"
    assert PROTOCOL.to_json() == {"version": "1", "tissues": ["gelatin", "brain", "lung"], "offline_insertions": 40,
                                  "offline_seed": 20201, "closed_loop_trials": 30, "closed_loop_seed": 20202}


def test_real_recordings_are_scored_as_score_does(tmp_path):
    from tests.estimation.helpers import synthetic_dataset

    real = synthetic_dataset(tmp_path / "real", n_insertions=2, n_steps=80, roll_offset_rad=0.2)
    only_real = Protocol(version="test", tissues=(), offline_insertions=1, offline_seed=7,
                         closed_loop_trials=1, closed_loop_seed=8)
    res = run_benchmark(["rigid"], tmp_path / "b", real=real, protocol=only_real)
    # the synthetic recordings have no 6-DOF columns: the oracle is n/a, with why, and the rest goes on
    assert "6-DOF" in res.results["results"]["oracle"]["real"]["error"] and "oracle n/a on them" in res.markdown
    for name in ("rigid", "ekf"):
        got = res.results["results"][name]["real"]
        sc = score_json(name, real)
        assert got["rmse"] == sc["rmse"] and got["n_insertions"] == 2
    # the synthetic truth is α + 0.2 rad: rigid's Ω is that offset
    assert res.results["results"]["rigid"]["real"]["mean_angular_error_rad"] == pytest.approx(0.2, rel=1e-9)
    assert res.results["real"]["path"] == str(real.resolve()) and "| real |" in res.markdown
