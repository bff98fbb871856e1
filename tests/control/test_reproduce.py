"""The reproduce pipeline on a tiny plan: every stage, the report beside the paper's
numbers, reuse of finished stages, and refusal of another plan's directory."""

from __future__ import annotations

import json
import math

import pytest

from control.reproduce import PAPER, ReproduceError, ReproducePlan, Reporter, inspect_out, reproduce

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
    assert full.estimators == quick.estimators == ("lstm", "ekf", "rigid", "oracle")
    assert set(quick.trials) == set(full.trials) and quick.quick and not full.quick
