"""The paper end to end (`needle-mj reproduce`): generate, train, evaluate, report.

    result = reproduce(ReproducePlan.paper_sizes(), "runs/repro")      # or ReproducePlan.quick_sizes()

Stages, each under DIR:
1. dataset/   `needle_mj.experiments.pipeline.generate`: the paper's 270 gelatin insertions, oracle (6-DOF) in the
              loop, seed 0;
2. model/     `estimation.training`: the paper's LSTM on a seeded 240/30 split by insertion
              (and the EKF's Q tuned on the same 240 training insertions, model/ekf.json);
3. <tissue>/  `needle_mj.experiments.pipeline.evaluate`: paired closed-loop trials of lstm, ekf, rigid and oracle:
              30 in gelatin, 10 in brain, 8 in lung (the brief's counts; the paper ran 10
              and 5 per method in gelatin and brain and 8 steers in lung). Evaluation seeds
              differ from the dataset's, so no trial repeats a training insertion;
4. report.md  the table side by side with the paper's numbers, per-tissue tables, the
              figures, and the wall time of every stage; reproduce.json holds the same
              numbers for programs.

`ReproducePlan.quick_sizes()` runs the same stages at small sizes (40 insertions, at most 150
epochs, 4/2/2 trials): a check of the whole pipeline in about a minute, not a result.

Reuse. DIR/reproduce.json records the plan. A rerun with the same plan reuses every
finished stage: the dataset (generation resumes where it stopped and skips a complete
one), the model (when its config names this dataset and these training settings) and each
tissue (when its results.json carries the fingerprint of this evaluation, which includes
the model's content hash: a retrained model re-evaluates every tissue). The report is
always rewritten. `force=True` deletes this run's stage outputs and redoes everything: only
the files needle-mj wrote, under this code's stage names (never paths read from
reproduce.json), never through a symbolic link (`prepare_out`). A DIR that holds another
plan's run (quick against full) is refused unless forced; a non-empty DIR without
reproduce.json is always refused (nothing there is ours to delete). The whole run holds
`needle_mj.io.output_lock(DIR)`, and it removes the temporary directories a killed earlier
run left (`remove_stale_temporaries`).

Units: SI in every file; the report shows mm and degrees.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field

from needle_mj.experiments.pipeline.evaluate import EVALUATION_WRITER, RESULTS_FILE, EvaluateSpec, evaluate
from needle_mj import __version__
from needle_mj.io import (
    OutputError, atomic_path, check_output_path, is_simple_name, output_lock, remove_owned, write_json_atomic,
)

REPRODUCE_SCHEMA = "needle-mj/reproduce/1"
MARKER_FILE = "reproduce.json"
REPORT_FILE = "report.md"
DATASET_DIR = "dataset"
MODEL_DIR = "model"

PAPER: dict[str, Any] = {
    "source": "Emerson et al., ISER 2020 (arXiv 2101.04856); docs/literature.md",
    "n_insertions": 270,
    "split": "240/30",
    "val_rmse": 0.0457,
    "targeting_error_mm": {
        "gelatin": {"lstm": 0.43, "ekf": 11.34},
        "brain": {"lstm": 0.40, "ekf": 6.12},
        "lung": {"lstm": 0.46, "ekf": 17.6},
    },
    "trials": {"gelatin": "10 per method", "brain": "5 per method", "lung": "8 steers, 2 collision-free (1 per method)"},
    "lung_mean_angular_error_deg": {"lstm": 19.0, "ekf": 156.7},
    "lung_collision_free": "2 of 8",
    "lung_note": "lung numbers are from the one collision-free steer per method, in the EM tracker frame (registration error not included)",
}
"""The reference paper's numbers (docs/literature.md, checked against the .tex)."""


class ReproducePlan(BaseModel):
    """Sizes and seeds of a reproduce run. `paper_sizes()` is the paper's; `quick_sizes()` the check."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    quick: bool = False
    dataset_tissue: str = "gelatin"
    dataset_seed: Annotated[int, Field(ge=0)] = 0
    n_insertions: Annotated[int, Field(ge=2)] = 270
    train_seed: Annotated[int, Field(ge=0)] = 0
    max_epochs: Annotated[int, Field(ge=1)] = 600
    patience: Annotated[int, Field(ge=1)] = 40
    tune_ekf: bool = True
    train_threads: Annotated[int, Field(ge=1, le=2)] = 1
    """torch threads for training. One: on a 2-core machine shared with other work, two
    torch threads ran an epoch of the 240-insertion set 25× slower than one (7.2 s against
    0.29 s, measured), and one thread is as fast as two for this small network when idle."""
    trials: dict[str, Annotated[int, Field(ge=1)]] = {"gelatin": 30, "brain": 10, "lung": 8}
    eval_seeds: dict[str, Annotated[int, Field(ge=0)]] = {"gelatin": 1, "brain": 2, "lung": 3}
    """Evaluation seeds per tissue: each differs from the dataset seed (no trial repeats a
    training insertion) and from the others (independent targets per tissue)."""
    estimators: tuple[str, ...] = ("lstm", "ekf", "ekf-informed", "rigid", "oracle")
    """`ekf` is the paper's EKF (what its lab could know), `ekf-informed` a better-informed one
    (docs/closed-loop.md)."""
    randomize: bool = True
    """Training insertions and trials start as real insertions do: the preset's `[randomize]`
    draws (`generate --randomize`, `EvaluateSpec.create(randomize=...)`)."""
    record_3d_hz: Annotated[float, Field(gt=0, le=40)] = 10.0

    @classmethod
    def paper_sizes(cls) -> "ReproducePlan":
        return cls()

    @classmethod
    def quick_sizes(cls) -> "ReproducePlan":
        # sizes measured to finish in about a minute on 2 cores (see the report's wall times)
        return cls(quick=True, n_insertions=40, max_epochs=150, patience=40,
                   trials={"gelatin": 4, "brain": 2, "lung": 2}, record_3d_hz=5.0)

    def check(self) -> None:
        bad = [t for t in self.trials if not is_simple_name(t) or t in (DATASET_DIR, MODEL_DIR)]
        if bad:
            raise ValueError(f"tissue names must be plain preset names (they name subdirectories of --out), got {bad[0]!r}")
        missing = [t for t in self.trials if t not in self.eval_seeds]
        if missing:
            raise ValueError(f"no evaluation seed for tissue(s) {', '.join(missing)}")
        if self.dataset_seed in {self.eval_seeds[t] for t in self.trials}:
            raise ValueError("the evaluation seeds must differ from the dataset seed (trials would repeat training insertions)")


class ReproduceError(ValueError):
    """A reproduce request that cannot be carried out; the message is one line."""


# ------------------------------------------------------------------------------ progress
class Reporter:
    """Receives progress; the CLI draws it with rich. This base class is silent."""

    def stage(self, key: str, description: str, total: int | None = None) -> None:
        """A stage starts (total: its number of steps, if known)."""

    def update(self, key: str, completed: int, total: int | None = None, info: str = "") -> None:
        """A stage advanced."""

    def done(self, key: str, note: str) -> None:
        """A stage finished (or was reused); note says what it did."""


@dataclass
class StageRecord:
    """One stage of one invocation. wall_s: its time in this invocation; computed_wall_s:
    the time it took when its output was computed (this invocation's for "ran", the
    earlier run's for "reused", None if that run's record is gone)."""

    name: str
    status: str  # "ran" or "reused"
    wall_s: float
    note: str = ""
    computed_wall_s: float | None = None


@dataclass
class ReproduceResult:
    out: Path
    plan: ReproducePlan
    stages: list[StageRecord]
    results: dict[str, dict[str, Any]]
    metrics: dict[str, Any]
    wall_s: float
    table: list[dict[str, Any]] = field(default_factory=list)


# ------------------------------------------------------------------------------ the directory
def _read_marker(out: Path) -> dict[str, Any] | None:
    f = out / MARKER_FILE
    if not f.is_file():
        return None
    try:
        obj = json.loads(f.read_text())
    except (OSError, ValueError):
        raise ReproduceError(f"{f} is corrupt; remove it (or the whole --out) to start over") from None
    if not isinstance(obj, dict) or obj.get("schema_version") != REPRODUCE_SCHEMA:
        raise ReproduceError(f"{f} is not a needle-mj reproduce record; refusing to touch {out}")
    return obj


def inspect_out(out: str | Path, plan: ReproducePlan, force: bool) -> str:
    """Check DIR against the request without touching it: "new" (absent or empty), "reuse"
    (an earlier run of this plan) or "redo" (a run there, to be deleted: `force`). Raises
    ReproduceError (one line) for a DIR that cannot be used."""
    out = Path(out)
    try:  # needle_mj.io's rule; the marker's content is checked below
        check_output_path(out, ours=lambda d: None if (d / MARKER_FILE).is_file() and not (d / MARKER_FILE).is_symlink()
                          else f"is not empty and holds no reproduce run ({MARKER_FILE})")
    except OutputError as err:
        raise ReproduceError(str(err)) from None
    if not out.exists() or not any(out.iterdir()):
        return "new"
    marker = _read_marker(out)
    if marker is None:
        raise ReproduceError(f"--out {out} is not empty and holds no reproduce run ({MARKER_FILE}); choose another --out")
    if force:
        return "redo"
    if marker.get("plan") != plan.model_dump(mode="json"):
        was = "--quick" if (marker.get("plan") or {}).get("quick") else "full"
        now = "--quick" if plan.quick else "full"
        raise ReproduceError(
            f"--out {out} holds a {was} reproduce run with other settings than this {now} one; "
            "use another --out, or --force to redo it"
        )
    return "reuse"


def prepare_out(out: str | Path, plan: ReproducePlan, force: bool) -> str:
    """`inspect_out`, then, for "redo", delete the earlier run's stage outputs: only the
    files needle-mj wrote (a dataset's manifest and shards, the files a model or an
    evaluation directory records as its own, report.md), only under the stage names this
    code uses (never names read from a file), never through a symbolic link, and never
    outside `out`. Also removes the temporary directories of a killed earlier run. Raises
    ReproduceError naming what was left if anything else is in the way. The caller holds
    `output_lock(out)`."""
    out = Path(out)
    action = inspect_out(out, plan, force)
    if out.is_dir():
        remove_stale_temporaries(out, plan)
    if action == "redo":
        from estimation.training import MODEL_WRITER
        from needle_mj.experiments.pipeline.generate import remove_dataset

        left: list[str] = []
        for name, remove in [(DATASET_DIR, remove_dataset), (MODEL_DIR, lambda p: remove_owned(p, MODEL_WRITER)),
                             *((t, lambda p: remove_owned(p, EVALUATION_WRITER)) for t in plan.trials)]:
            p = _inside(out, name)
            if p.exists():
                left += [f"{name}/{n}" for n in remove(p)]
        for name in (REPORT_FILE,):
            p = _inside(out, name)
            if p.is_file():
                p.unlink()
        if left:
            shown = ", ".join(left[:3]) + (f" and {len(left) - 3} more" if len(left) > 3 else "")
            raise ReproduceError(f"--force removed this run's outputs in {out} but kept what needle-mj did not write ({shown}); "
                                 "move it away and rerun")
    return action


def _inside(out: Path, name: str) -> Path:
    """out/name, refused if it is a symbolic link or resolves anywhere but directly in out."""
    p = out / name
    if p.is_symlink():
        raise ReproduceError(f"{p} is a symbolic link; reproduce never deletes through one: remove it yourself")
    if p.exists() and p.resolve().parent != out.resolve():
        raise ReproduceError(f"{p} resolves outside {out}; refusing to touch it")
    return p


_STALE_TMP = r"([a-z0-9_]{8}\.(tmp|old)|needle-mj-[0-9a-f]{8}\.tmp)"
"""needle-mj's temporary directories beside a stage output: tempfile.mkdtemp's names as
earlier versions made them (.tmp and .old), and today's publisher's (needle_mj.io)."""


def remove_stale_temporaries(out: Path, plan: ReproducePlan) -> list[Path]:
    """Delete the temporary directories that a killed earlier run of needle-mj left in
    `out` beside its stage outputs (`.<stage>.XXXXXXXX.tmp`, by needle-mj's own naming
    patterns): only those names, for this plan's stages, only directories, and an old
    version's `.old` copy only where the stage output itself is in place. The caller holds
    `output_lock(out)`, so no live run is using them."""
    removed = []
    for stage in (MODEL_DIR, *plan.trials):
        pat = re.compile(rf"\.{re.escape(stage)}\.{_STALE_TMP}")
        for p in out.iterdir():
            if not pat.fullmatch(p.name) or not p.is_dir() or p.is_symlink():
                continue
            if p.name.endswith(".old") and not (out / stage).is_dir():
                continue  # an interrupted swap's previous output: not ours to drop while it is the only copy
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed


def _write_marker(out: Path, plan: ReproducePlan, stages: list[StageRecord], complete: bool, extra: dict | None = None) -> None:
    write_json_atomic(out / MARKER_FILE, {
        "schema_version": REPRODUCE_SCHEMA,
        "needle_mj_version": __version__,
        "plan": plan.model_dump(mode="json"),
        "complete": complete,
        "stages": [s.__dict__ for s in stages],
        **(extra or {}),
    })


# ------------------------------------------------------------------------------ stages
def _stage_dataset(out: Path, plan: ReproducePlan, workers: int, rep: Reporter) -> StageRecord:
    from needle_mj.experiments.pipeline.generate import GenerateSpec, generate

    t0 = time.perf_counter()
    # the training insertions vary as real ones do, like the trials (plan.randomize)
    spec = GenerateSpec.create(plan.dataset_tissue, seed=plan.dataset_seed, n_insertions=plan.n_insertions,
                               randomize=plan.randomize)
    key = "dataset"
    rep.stage(key, f"generate {plan.n_insertions} {plan.dataset_tissue} insertions (oracle in the loop)", plan.n_insertions)
    try:
        report = generate(spec, out / DATASET_DIR, workers=workers,
                          on_progress=lambda done, total, _i: rep.update(key, done, total))
    except ValueError as err:
        raise ReproduceError(f"{err} (dataset stage; --force regenerates it)") from None
    status = "reused" if report.n_written == 0 else "ran"
    note = (f"{report.n_insertions} insertions already there" if status == "reused"
            else f"wrote {report.n_written}, kept {report.n_skipped}, {report.workers} worker(s)")
    rec = StageRecord("dataset", status, time.perf_counter() - t0, note)
    rep.done(key, note)
    return rec


def _settings(plan: ReproducePlan):
    from estimation.training import TrainSettings

    return TrainSettings(seed=plan.train_seed, max_epochs=plan.max_epochs, patience=plan.patience, tune_ekf=plan.tune_ekf,
                         threads=plan.train_threads)


def model_reusable(model: Path, plan: ReproducePlan) -> bool:
    """A model directory there was trained on this plan's dataset with these settings."""
    from estimation.modeldir import ModelDirError, load_model_dir

    if not model.is_dir():
        return False
    try:
        cfg = load_model_dir(model).config
    except ModelDirError:
        return False
    ds, tr = cfg.get("dataset") or {}, cfg.get("training") or {}
    want = _settings(plan).model_dump()
    return (
        ds.get("tissue") == plan.dataset_tissue and ds.get("seed") == plan.dataset_seed
        and ds.get("n_insertions") == plan.n_insertions
        # the weights depend on the torch thread count too (estimation.training), so it must match
        and all(tr.get(k) == want[k] for k in ("seed", "max_epochs", "patience", "batch_size", "learning_rate", "tune_ekf",
                                               "threads"))
        and ((model / "ekf.json").is_file() or not plan.tune_ekf)
    )


def _stage_model(out: Path, plan: ReproducePlan, rep: Reporter) -> StageRecord:
    from estimation.lstm import Architecture
    from estimation.training import load, train, write_model

    t0 = time.perf_counter()
    model = out / MODEL_DIR
    if model_reusable(model, plan):
        m = json.loads((model / "metrics.json").read_text())
        note = f"trained model there (validation RMSE {m['val_rmse']:.4f})"
        rep.stage("train", "train the LSTM (240/30 split)", 1)
        rep.done("train", note)
        return StageRecord("model", "reused", time.perf_counter() - t0, note)
    ds, insertions = load(out / DATASET_DIR)
    settings = _settings(plan)
    rep.stage("train", f"train the LSTM on {len(insertions)} insertions", plan.max_epochs)

    def on_epoch(ev: dict) -> None:
        rep.update("train", ev["epoch"], ev["max_epochs"],
                   f"val {ev['val_rmse']:.4f}  best {ev['best_val_rmse']:.4f} @ {ev['best_epoch']}")

    started_ekf: list[bool] = []

    def on_ekf(done: int, total: int) -> None:
        if not started_ekf:
            rep.stage("ekf", "tune the EKF's Q on the training split", total)
            started_ekf.append(True)
        rep.update("ekf", done, total)

    result = train(ds, insertions, Architecture(), settings, progress=on_epoch, ekf_progress=on_ekf)
    write_model(model, result)
    m = result.metrics()
    note = (f"validation RMSE {m['val_rmse']:.4f} (paper {PAPER['val_rmse']}), {m['epochs']} epochs, "
            f"{m['n_train']}/{m['n_val']} split")
    rep.done("train", note)
    if started_ekf:
        rep.done("ekf", f"{m['ekf_tuning_wall_s']:.0f} s")
    return StageRecord("model", "ran", time.perf_counter() - t0, note)


def evaluation_spec(out: Path, plan: ReproducePlan, tissue: str) -> EvaluateSpec:
    return EvaluateSpec.create(
        tissue, seed=plan.eval_seeds[tissue], n_trials=plan.trials[tissue], estimators=plan.estimators,
        model_dir=out / MODEL_DIR, record_3d_hz=plan.record_3d_hz, randomize=plan.randomize,
    )


def _stage_tissue(out: Path, plan: ReproducePlan, tissue: str, rep: Reporter,
                  workers: int = 1) -> tuple[StageRecord, dict[str, Any]]:
    t0 = time.perf_counter()
    spec = evaluation_spec(out, plan, tissue)
    key = f"eval-{tissue}"
    rep.stage(key, f"evaluate in {tissue}: {spec.n_trials} paired trial(s) × {len(spec.estimators)} estimators", spec.n_trials)
    f = out / tissue / RESULTS_FILE
    if f.is_file():
        try:
            old = json.loads(f.read_text())
        except (OSError, ValueError):
            old = {}
        if old.get("fingerprint") == spec.fingerprint():
            rep.done(key, "finished evaluation there")
            return StageRecord(f"evaluate {tissue}", "reused", time.perf_counter() - t0, "finished evaluation there"), old

    def on_progress(done: int, total: int, last) -> None:
        info = ""
        if last and "lstm" in last:
            info = f"lstm {last['lstm']['targeting_error_m'] * 1e3:.2f} mm"
        rep.update(key, done, total, info)

    report = evaluate(spec, out / tissue, on_progress=on_progress, workers=workers)
    s = report.results["summary"]
    note = ", ".join(f"{n} {s[n]['targeting_error_m']['mean'] * 1e3:.2f} mm" for n in spec.estimators)
    rep.done(key, note)
    return StageRecord(f"evaluate {tissue}", "ran", time.perf_counter() - t0, note), report.results


# ------------------------------------------------------------------------------ the pipeline
def reproduce(plan: ReproducePlan, out: str | Path, *, force: bool = False, workers: int = 2,
              reporter: Reporter | None = None) -> ReproduceResult:
    """Run (or resume) the whole pipeline into `out` and write report.md. See the module
    docstring. Raises ReproduceError (one line) for an unusable `out` before any work."""
    plan.check()
    rep = reporter or Reporter()
    out = Path(out)
    with output_lock(out):  # the whole run; stages lock their own subdirectories too
        return _reproduce_locked(plan, out, force, workers, rep)


def _reproduce_locked(plan: ReproducePlan, out: Path, force: bool, workers: int, rep: Reporter) -> ReproduceResult:
    t0 = time.perf_counter()
    prepare_out(out, plan, force)
    out.mkdir(parents=True, exist_ok=True)
    stages: list[StageRecord] = []
    previous = {st.get("name"): st for st in ((_read_marker(out) or {}).get("stages") or []) if isinstance(st, dict)}

    def add(st: StageRecord) -> None:
        old = previous.get(st.name) or {}
        st.computed_wall_s = st.wall_s if st.status == "ran" else old.get("computed_wall_s")
        stages.append(st)
        _write_marker(out, plan, stages, complete=False)

    _write_marker(out, plan, stages, complete=False)
    add(_stage_dataset(out, plan, workers, rep))
    add(_stage_model(out, plan, rep))
    results: dict[str, dict[str, Any]] = {}
    for tissue in plan.trials:
        st, res = _stage_tissue(out, plan, tissue, rep, workers)
        add(st)
        results[tissue] = res
    metrics = json.loads((out / MODEL_DIR / "metrics.json").read_text())
    wall = time.perf_counter() - t0
    rep.stage("report", "write report.md", 1)
    table = comparison_table(plan, metrics, results)
    with atomic_path(out / REPORT_FILE) as f:
        f.write_text(render_report(plan, metrics, results, stages, table, wall))
    rep.done("report", str(out / REPORT_FILE))
    _write_marker(out, plan, stages, complete=True, extra={"wall_s": wall, "table": table, "paper": PAPER})
    return ReproduceResult(out, plan, stages, results, metrics, wall, table)


# ------------------------------------------------------------------------------ the report
def _mm(x: float | None, digits: int = 2) -> str:
    return "–" if x is None else f"{x * 1e3:.{digits}f}"


def _deg(x: float | None, digits: int = 1) -> str:
    return "–" if x is None else f"{math.degrees(x):.{digits}f}"


PAPER_COLUMNS = ("lstm", "ekf")
"""The estimators the paper reports numbers for."""


def table_columns(plan: ReproducePlan) -> list[tuple[str, str, str]]:
    """(key, source, estimator) per column of the side-by-side table: for an estimator the
    paper reports, its paper column then its simulation column; for the others, the
    simulation column only."""
    cols = []
    for n in plan.estimators:
        if n in PAPER_COLUMNS:
            cols.append((f"paper {n}", "paper", n))
        cols.append((f"sim {n}", "simulation", n))
    return cols


def comparison_table(plan: ReproducePlan, metrics: dict[str, Any], results: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """The side-by-side table: rows {"measure", "short" (a console label), "paper": {estimator: text},
    "simulation": {estimator: text}, "note"} (strings in the report's units; "–" where a
    value does not exist). Rows: the validation RMSE; per tissue the mean targeting error
    and mean Ω of every estimator; in the lung also the tracker-frame error (the paper's
    lung measure), its collision-free-trial mean, the collided steers and the TRE."""
    names = list(plan.estimators)
    rows: list[dict[str, Any]] = [{
        "measure": f"validation RMSE of (sin θ, cos θ), {metrics.get('n_train')}/{metrics.get('n_val')} split",
        "short": "validation RMSE",
        "paper": {"lstm": f"{PAPER['val_rmse']:.4f}"}, "simulation": {"lstm": f"{metrics['val_rmse']:.4f}"},
        "note": f"{metrics.get('epochs')} epochs, best {metrics.get('best_epoch')}",
    }]

    def per(summ, fn) -> dict[str, str]:
        return {n: fn(summ[n]) for n in names if n in summ}

    for tissue, res in results.items():
        summ, nt = res["summary"], res["n_trials"]
        paper_te = PAPER["targeting_error_mm"].get(tissue, {})
        lung = res.get("registration") is not None
        rows.append({
            "measure": f"{tissue}: targeting error, mean (mm) — to the true " + ("target" if lung else "tip"),
            "short": f"{tissue} targeting (mm) true",
            "paper": {n: f"{v:.2f}" for n, v in paper_te.items()} if not lung else {},
            "simulation": per(summ, lambda s: _mm(s["targeting_error_m"]["mean"])),
            "note": f"{nt} paired trials; the final true tip" + ("; includes the registration error" if lung else ""),
        })
        rows.append({
            "measure": f"{tissue}: targeting error, mean (mm) — in the EM tracker frame (the paper's measure)",
            "short": f"{tissue} tracker frame (mm)",
            "paper": {n: f"{v:.2f}" for n, v in paper_te.items()},
            "simulation": per(summ, lambda s: _mm(s["tracker_frame_error_m"]["mean"])),
            "note": "the tracker's final reading to the " + ("commanded (registered) target; paper: its one "
                                                              "collision-free steer per method" if lung else "target"),
        })
        rows.append({
            "measure": f"{tissue}: targeting error, median / max (mm) — to the true tip",
            "short": f"{tissue} median/max (mm)",
            "paper": {},
            "simulation": per(summ, lambda s: f"{_mm(s['targeting_error_m']['median'])} / {_mm(s['targeting_error_m']['max'])}"),
            "note": "",
        })
        if lung:
            rows.append({
                "measure": f"{tissue}: tracker-frame error over collision-free trials, mean (mm)",
                "short": f"{tissue} collision-free (n)",
                "paper": {n: f"{v:.2f}" for n, v in paper_te.items()},
                "simulation": per(summ, lambda s: f"{_mm(s['collision_free_tracker_frame_error_m']['mean'])} "
                                                 f"({s['collision_free_trials']})"),
                "note": "(number of collision-free trials)",
            })
        paper_om = PAPER["lung_mean_angular_error_deg"] if tissue == "lung" else {}
        rows.append({
            "measure": f"{tissue}: mean angular error Ω (deg)",
            "short": f"{tissue} mean Ω (deg)",
            "paper": {n: f"{v:.1f}" for n, v in paper_om.items()},
            "simulation": per(summ, lambda s: _deg(s["mean_angular_error_rad"])),
            "note": "mean over trials of each trial's mean Ω",
        })
        rows.append({
            "measure": f"{tissue}: samples with Ω > 90° (%)",
            "short": f"{tissue} Ω > 90° (%)",
            "paper": {},
            "simulation": per(summ, lambda s: f"{100 * s['fraction_omega_above_90deg']:.0f}" if "fraction_omega_above_90deg" in s else "–"),
            "note": "the estimated bending direction points away from the true one",
        })
        rows.append({
            "measure": f"{tissue}: actuator reversals per trial",
            "short": f"{tissue} reversals",
            "paper": {},
            "simulation": per(summ, lambda s: f"{s['reversals_per_trial']:.0f}"),
            "note": "",
        })
        if lung:
            rows.append({
                "measure": f"{tissue}: steers with a collision",
                "short": f"{tissue} collided steers",
                "paper": {"lstm": "6 of 8"},
                "simulation": per(summ, lambda s: f"{s['trials_with_collisions']} of {s['n_trials']}"),
                "note": "a link touched an airway or vessel; paper: 6 of its 8 steers, both methods together",
            })
            reg = res["registration"]
            rows.append({
                "measure": f"{tissue}: target registration error TRE, mean (mm)",
                "short": f"{tissue} TRE (mm)",
                "paper": {},
                "simulation": {names[0]: _mm(reg["tre_m"]["mean"])},
                "note": f"same for every estimator; FRE {_mm(reg['fre_m']['mean'])} mm, {reg['n_fiducials']} fiducials, "
                        f"FLE {reg['fiducial_noise_m'] * 1e3:.1f} mm RMS",
            })
    return rows


def table_markdown(plan: ReproducePlan, table: list[dict[str, Any]]) -> list[str]:
    cols = table_columns(plan)
    out = ["| measure | " + " | ".join(c[0] for c in cols) + " | note |", "|---|" + "---|" * len(cols) + "---|"]
    for r in table:
        cells = [r[src].get(n, "–") for _, src, n in cols]
        out.append(f"| {r['measure']} | " + " | ".join(cells) + f" | {r['note']} |")
    return out


def _tissue_section(tissue: str, res: dict[str, Any], plan: ReproducePlan) -> list[str]:
    summ = res["summary"]
    lines = [f"### {tissue} ({res['n_trials']} paired trials, seed {res['seed']})", ""]
    head = ["estimator", "targeting error mean / median / max (mm)", "EM-tracker-frame error mean (mm)"]
    head += ["final ‖p̃ − p‖ mean (mm)", "mean Ω (deg)", "Ω > 90° (% of samples)", "steers with a collision",
             "reversals / trial", "mean |θ − α| (deg)"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in plan.estimators:
        s = summ.get(name)
        if s is None:
            continue
        te = s["targeting_error_m"]
        cells = [name, f"{_mm(te['mean'])} / {_mm(te['median'])} / {_mm(te['max'])}",
                 _mm(s["tracker_frame_error_m"]["mean"])]
        cells += [
            _mm(s["final_position_estimate_error_m"]["mean"]),
            _deg(s["mean_angular_error_rad"]),
            f"{100 * s.get('fraction_omega_above_90deg', float('nan')):.0f}",
            f"{s['trials_with_collisions']} of {s['n_trials']}",
            f"{s['reversals_per_trial']:.0f}",
            _deg(s["mean_abs_lag_rad"]),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    figs = res.get("figures") or []
    captions = {
        "fig3": "Fig. 3: per-step angular error Ω",
        "fig4": "Fig. 4: targeting error per trial (0–2 mm inset)",
        "fig6": f"Fig. 6: roll time series of the representative trial {res.get('representative_trial')}",
    }
    for f in figs:
        cap = captions.get(f[:4], f)
        lines += [f"![{tissue}: {cap}]({tissue}/{f})", ""]
    recs = res.get("recordings") or []
    if recs:
        lines += [f"Recordings: {len(recs)} files `{tissue}/trial_NNN.rrd` (open with `needle-mj view {tissue}/{recs[0]}`).", ""]
    return lines


def render_report(plan: ReproducePlan, metrics: dict[str, Any], results: dict[str, dict[str, Any]],
                  stages: list[StageRecord], table: list[dict[str, Any]], wall_s: float) -> str:
    """report.md (Markdown)."""
    L: list[str] = ["# needle-mj reproduce: Emerson et al. (ISER 2020) in simulation", ""]
    if plan.quick:
        L += ["> **--quick run**: the whole pipeline at small sizes "
              f"({plan.n_insertions} insertions, ≤ {plan.max_epochs} epochs, "
              + ", ".join(f"{n} {t}" for t, n in plan.trials.items())
              + " trials). A check that every stage works, not a result: run without --quick for the paper's sizes.", ""]
    L += [
        f"needle-mj {__version__}. Dataset: {plan.n_insertions} {plan.dataset_tissue} insertions (seed {plan.dataset_seed}, "
        "oracle 6-DOF sensor in the loop); LSTM trained on a seeded split by insertion; paired closed-loop trials of "
        f"{', '.join(plan.estimators)} (each trial: the same tissue realization, target and sensor noise for every estimator). "
        f"Wall time of this invocation {wall_s:.0f} s"
        + (f"; the stages took {sum(x.computed_wall_s for x in stages):.0f} s when computed." if all(x.computed_wall_s is not None for x in stages) else "."),
        "",
        "## Side by side with the paper",
        "",
        *table_markdown(plan, table),
    ]
    L += [
        "",
        "Targeting error is given twice: from the final true tip to the target (in the lung, to the *true* target, so it "
        "includes the CT-to-tracker registration error), and in the EM tracker frame as the paper measured it: the "
        "tracker's final reading of the tip (the coil, with its noise) to the target as given in the tracker frame (the "
        "commanded, registered target in the lung). The paper's " + PAPER["lung_note"] + ". "
        "The paper ran 10 (gelatin) and 5 (brain) steers per method. `ekf` is the paper's EKF, configured only from what "
        "its lab could know (u2 = u_α; κ calibrated in gelatin; its roll starting at the tracker's; Q ranked by its "
        "innovations on gelatin training insertions); `ekf-informed` knows the tissue's κ and the bevel's start and has "
        "Q ranked against the roll truth. Trials start as real insertions do (pre-wind, coil mount, latency, friction "
        "and noise drawn per trial). docs/closed-loop.md.",
        "",
        "## Per tissue",
        "",
    ]
    for tissue, res in results.items():
        L += _tissue_section(tissue, res, plan)
    L += [
        "Final ‖p̃ − p‖ is how far the estimator's position was from the true tip at the end: the controller stops when the "
        "target plane is reached *as estimated*, so this error passes into the targeting error. Ω > 90° is where the estimated "
        "bending direction points away from the true one and the sliding mode rolls the wrong way.",
        "",
    ]
    L += ["## Stages", "", "| stage | status | wall time, this invocation (s) | wall time when computed (s) | note |",
          "|---|---|---|---|---|"]
    for s in stages:
        done = "–" if s.computed_wall_s is None else f"{s.computed_wall_s:.1f}"
        L.append(f"| {s.name} | {s.status} | {s.wall_s:.1f} | {done} | {s.note} |")
    L += ["", f"Outputs: `{DATASET_DIR}/` (dataset), `{MODEL_DIR}/` (model), "
          + ", ".join(f"`{t}/`" for t in results) + " (results.json, figures, recordings); "
          f"`{MARKER_FILE}` holds the plan, the stages and this table for programs.", ""]
    return "\n".join(L)


__all__ = ["PAPER", "REPORT_FILE", "ReproduceError", "ReproducePlan", "ReproduceResult", "Reporter", "StageRecord",
           "comparison_table", "evaluation_spec", "model_reusable", "table_columns", "table_markdown", "inspect_out", "prepare_out",
           "remove_stale_temporaries", "render_report", "reproduce"]
