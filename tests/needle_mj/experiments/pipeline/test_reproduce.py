"""The reproduce pipeline on a tiny plan: every stage, the report beside the paper's
numbers, reuse of finished stages, and refusal of another plan's directory."""

from __future__ import annotations

import json
import math
import shutil
import threading

import pytest

from needle_mj.experiments.pipeline.reproduce import (
    PAPER,
    ReproduceError,
    ReproducePlan,
    Reporter,
    inspect_out,
    model_reusable,
    prepare_out,
    reproduce,
)

TINY = ReproducePlan(
    quick=True, n_insertions=4, max_epochs=1, patience=1, tune_ekf=False,
    trials={"gelatin": 1, "lung": 1}, estimators=("lstm", "ekf", "rigid"), record_3d_hz=2.0,
)


class Log(Reporter):
    def __init__(self):
        self.events = []

    def stage(self, key, description, total=None):
        self.events.append(("stage", key))

    def done(self, key, note):
        self.events.append(("done", key))


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("repro") / "run"
    log = Log()
    result = reproduce(TINY, out, workers=1, reporter=log)
    return out, result, log


def test_every_stage_runs_and_writes_its_outputs(tiny_run):
    out, result, log = tiny_run
    assert [s.name for s in result.stages] == ["dataset", "model", "evaluate gelatin", "evaluate lung"]
    assert all(s.status == "ran" for s in result.stages)
    assert len(list((out / "dataset" / "data").glob("*.parquet"))) == 4
    assert (out / "model" / "weights.safetensors").is_file()
    for tissue in ("gelatin", "lung"):
        res = json.loads((out / tissue / "results.json").read_text())
        assert res["tissue"] == tissue and set(res["summary"]) == {"lstm", "ekf", "rigid"}
        assert (out / tissue / "trial_000.rrd").is_file() and (out / tissue / "fig4_targeting_error.png").is_file()
    marker = json.loads((out / "reproduce.json").read_text())
    assert marker["complete"] and marker["plan"] == TINY.model_dump(mode="json")
    assert ("done", "report") in log.events and ("stage", "dataset") in log.events


def test_the_report_puts_the_papers_numbers_beside_the_simulation(tiny_run):
    out, result, _ = tiny_run
    report = (out / "report.md").read_text()
    m = json.loads((out / "model" / "metrics.json").read_text())
    row = next(r for r in result.table if r["measure"].startswith("validation RMSE"))
    assert row["paper"] == {"lstm": "0.0457"} and row["simulation"] == {"lstm": f"{m['val_rmse']:.4f}"}
    lung = json.loads((out / "lung" / "results.json").read_text())
    om = next(r for r in result.table if r["measure"] == "lung: mean angular error Ω (deg)")
    assert om["paper"] == {"lstm": "19.0", "ekf": "156.7"} and set(om["simulation"]) == {"lstm", "ekf", "rigid"}
    for name, text in om["simulation"].items():
        assert float(text) == pytest.approx(math.degrees(lung["summary"][name]["mean_angular_error_rad"]), abs=0.05)
    gel = json.loads((out / "gelatin" / "results.json").read_text())
    te = next(r for r in result.table if r["measure"].startswith("gelatin: targeting error"))
    assert te["paper"] == {"lstm": "0.43", "ekf": "11.34"}
    assert float(te["simulation"]["rigid"]) == pytest.approx(1e3 * gel["summary"]["rigid"]["targeting_error_m"]["mean"], abs=0.005)
    for needle in ("0.0457", f"{PAPER['targeting_error_mm']['gelatin']['ekf']:.2f}", "steers with a collision",
                   "registration error", "gelatin/fig3_angular_error.png", "--quick run", "## Stages"):
        assert needle in report, needle
    # the table rows appear in the report as Markdown rows, paper column beside simulation column
    assert "| measure | paper lstm | sim lstm | paper ekf | sim ekf | sim rigid | note |" in report
    assert f"| {row['measure']} | 0.0457 | {row['simulation']['lstm']} | – | – | – |" in report


def test_a_rerun_reuses_every_finished_stage(tiny_run):
    out, first, _ = tiny_run
    stamp = {t: (out / t / "results.json").stat().st_mtime_ns for t in ("gelatin", "lung")}
    weights = (out / "model" / "weights.safetensors").read_bytes()
    again = reproduce(TINY, out, workers=1)
    assert [s.status for s in again.stages] == ["reused"] * 4
    # the report keeps the time each stage took when it was computed
    assert [s.computed_wall_s for s in again.stages] == [s.computed_wall_s for s in first.stages]
    assert all(s.computed_wall_s == s.wall_s for s in first.stages)
    assert {t: (out / t / "results.json").stat().st_mtime_ns for t in stamp} == stamp
    assert (out / "model" / "weights.safetensors").read_bytes() == weights
    assert again.table == first.table


def test_another_plan_in_the_same_directory_is_refused_unless_forced(tiny_run):
    out, _, _ = tiny_run
    other = TINY.model_copy(update={"trials": {"gelatin": 2, "lung": 1}})
    with pytest.raises(ReproduceError, match="other settings"):
        inspect_out(out, other, force=False)
    assert inspect_out(out, other, force=True) == "redo"
    assert inspect_out(out, TINY, force=False) == "reuse"


def test_a_stale_tissue_result_is_redone(tmp_path):
    out = tmp_path / "r"
    plan = TINY.model_copy(update={"trials": {"gelatin": 1}, "estimators": ("rigid", "lstm")})
    reproduce(plan, out, workers=1)
    res = json.loads((out / "gelatin" / "results.json").read_text())
    res["fingerprint"] = "stale"
    (out / "gelatin" / "results.json").write_text(json.dumps(res))
    again = reproduce(plan, out, workers=1)
    assert [s.status for s in again.stages] == ["reused", "reused", "ran"]
    forced = reproduce(plan, out, workers=1, force=True)
    assert [s.status for s in forced.stages] == ["ran", "ran", "ran"]


def test_the_plans_seeds_keep_evaluation_apart_from_training():
    with pytest.raises(ValueError, match="differ from the dataset seed"):
        TINY.model_copy(update={"eval_seeds": {"gelatin": 0, "lung": 3}}).check()
    full, quick = ReproducePlan.paper_sizes(), ReproducePlan.quick_sizes()
    assert (full.n_insertions, full.trials) == (270, {"gelatin": 30, "brain": 10, "lung": 8})
    assert full.estimators == quick.estimators == ("lstm", "ekf", "ekf-informed", "rigid", "oracle")
    assert full.randomize and quick.randomize  # training insertions and trials start as real ones do
    assert set(quick.trials) == set(full.trials) and quick.quick and not full.quick


# ------------------------------------------------------------------------------ issue 14: what --force may delete
def _snapshot(d):
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def test_force_never_deletes_a_path_named_in_reproduce_json(tmp_path):
    """Issue 14, defect 1: a marker whose plan names $PWD/victim made --force rmtree it."""
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "thesis.tex").write_text("years of work")
    (tmp_path / "sibling.txt").write_text("keep")
    d = tmp_path / "d"
    d.mkdir()
    marker = {"schema_version": "needle-mj/reproduce/1",
              "plan": {"quick": True, "trials": {str(victim): 1, "../sibling.txt": 1, "/": 1}}}
    (d / "reproduce.json").write_text(json.dumps(marker))
    assert prepare_out(d, ReproducePlan.quick_sizes(), force=True) == "redo"
    assert (victim / "thesis.tex").read_text() == "years of work" and (tmp_path / "sibling.txt").read_text() == "keep"


def test_force_removes_only_what_needle_mj_wrote(tiny_run, tmp_path):
    d = tmp_path / "run"
    shutil.copytree(tiny_run[0], d)
    (d / "model" / "my-notes.md").write_text("mine")
    (d / "dataset" / "data" / "README.txt").write_text("mine too")
    (d / "top-level.txt").write_text("and this")
    with pytest.raises(ReproduceError, match="kept what needle-mj did not write") as err:
        prepare_out(d, TINY, force=True)
    assert "dataset/data/README.txt" in str(err.value) and "model/my-notes.md" in str(err.value)
    left = _snapshot(d)
    assert left.pop("model/my-notes.md") == b"mine" and left.pop("dataset/data/README.txt") == b"mine too"
    assert left.pop("top-level.txt") == b"and this"
    assert set(left) == {"reproduce.json"}  # every file the run wrote is gone, and nothing else


def test_force_never_deletes_through_a_symbolic_link(tiny_run, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "results.json").write_text("{}")
    d = tmp_path / "run"
    shutil.copytree(tiny_run[0], d)
    shutil.rmtree(d / "gelatin")
    (d / "gelatin").symlink_to(elsewhere)
    with pytest.raises(ReproduceError, match="is a symbolic link"):
        prepare_out(d, TINY, force=True)
    assert (elsewhere / "results.json").read_text() == "{}"


def test_a_killed_runs_temporary_directories_are_removed_on_the_next_run(tiny_run, tmp_path):
    """Issue 14, defect 6: a killed reproduce left .<tissue>.*.tmp directories for good."""
    d = tmp_path / "run"
    shutil.copytree(tiny_run[0], d)
    stale = [d / ".gelatin.k1ll3d_x.tmp", d / ".lung.needle-mj-0123abcd.tmp", d / ".model.ab12cd34.old"]
    for p in stale:
        p.mkdir()
        (p / "results.json").write_text("half")
    users = [d / ".gelatin.mine.tmp", d / ".notes.abcdefgh.tmp"]  # not needle-mj's pattern or stage
    for p in users:
        p.mkdir()
    again = reproduce(TINY, d, workers=1)
    assert [s.status for s in again.stages] == ["reused"] * 4
    assert not any(p.exists() for p in stale) and all(p.is_dir() for p in users)


def test_a_model_trained_with_another_thread_count_is_not_reused(tiny_run, tmp_path):
    """Issue 14, item 11: the weights depend on torch's thread count, so reuse must compare it."""
    d = tmp_path / "model"
    shutil.copytree(tiny_run[0] / "model", d)
    assert model_reusable(d, TINY)
    cfg = json.loads((d / "config.json").read_text())
    cfg["training"]["threads"] = 2
    (d / "config.json").write_text(json.dumps(cfg))
    assert not model_reusable(d, TINY) and model_reusable(d, TINY.model_copy(update={"train_threads": 2}))


def test_a_locked_run_directory_is_refused(tmp_path):
    from needle_mj.io import OutputError, output_lock

    out = tmp_path / "r"
    errors = []

    def other():
        try:
            reproduce(TINY, out, workers=1)
        except OutputError as err:
            errors.append(str(err))

    with output_lock(out):
        t = threading.Thread(target=other)
        t.start()
        t.join(timeout=60)
    assert errors and "is being written by another needle-mj process" in errors[0] and not out.exists()


def test_plan_tissue_names_must_be_plain_names():
    with pytest.raises(ValueError, match="plain preset names"):
        TINY.model_copy(update={"trials": {"../x": 1}, "eval_seeds": {"../x": 1}}).check()
