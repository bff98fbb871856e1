"""How many real insertions does sim-pretraining save? The learning curve of issue 15.

    needle-mj learning-curve REAL --sim SIM --sizes 5,10,20,40 --out DIR
                             [--draws 3] [--seed 0] [--workers 2] [--ensemble K] [--heldout HELDOUT]

For each size n and each draw d, n insertions are drawn from the real dataset's *fitting*
part, and two estimators are trained on exactly those n (same train/validation split by
insertion, same seed, same epoch budget, early stopping on the validation insertions):

- "scratch": the paper's LSTM from its MATLAB initialisation (learning rate 5e-3);
- "finetuned": the sim-pretrained model, fine-tuned (`estimation.finetune`; learning rate
  `DEFAULT_FINETUNE_LR`, optional frozen groups).

Both are scored online, as `needle-mj score` does, on the real dataset's *held-out* part,
which never trains anything. Horizontal references: θ̃ = α (rigid) and the sim-only model,
scored on the same held-out insertions.

The split. A full dataset is split by `needle_mj.experiments.realdata.split.holdout_split(ids, 0, 0.3)`
(the project's one held-out split). A dataset that is already the fitting part of that
split (its manifest's "subset" has part "fit", as `needle-mj import` writes) trains as a
whole and is scored on `--heldout`, the matching held-out part (same parent fingerprint,
disjoint ids). A held-out part given as REAL is refused.

Draws are nested: draw d is a seeded permutation of the fitting ids (`stream(child(seed,
d), "split")`) and size n takes its first n, so one draw's sizes grow by adding insertions.
"all" in --sizes is the whole fitting part (the paper's situation: train on all there is).

--sim is one of
- a model directory: the pretrained model, used as it is (cheapest);
- a dataset directory: pretrained into DIR/sim/model (`train` defaults but the curve's --epochs and
  --patience; seed --sim-seed; 2 threads);
- a preset name or .toml: --sim-insertions insertions generated with seed --sim-seed into
  DIR/sim/data (`needle-mj generate`), then pretrained into DIR/sim/model.

Output, all atomic, DIR locked while written (filelock), resumable:
    DIR/request.json                 what this directory computes; another request is refused
    DIR/runs/<arm>_n<n>_d<d>.json    one per (arm, n, draw); a rerun skips those that exist
    DIR/curve.json                   per arm and n: held-out RMSE per draw, mean, std, min,
                                     max; baselines; the size at which "finetuned" matches
                                     "scratch" at the largest size
    DIR/curve.png                    RMSE against n, both arms (mean, min–max band), θ = α and
                                     the sim-only model as horizontal lines

With --ensemble K each network is a K-member ensemble on disjoint folds of the n; each run
then also records, per held-out insertion, the mean member spread (rad) beside its angular
RMS error, and their Spearman rank correlation (does the spread predict the real error?).

Workers: processes (`needle_mj.workers`, forked from a fork server that never loads torch),
one torch thread each, so a result is the same for any worker count; a dead worker stops the curve with one line, and a rerun resumes. RMSE is that of `score`: of (sin θ̃, cos θ̃) against (sin θ, cos θ), pooled over all
held-out samples.

Cost. The default run (sizes 5, 10, 20, 40; 3 draws; 24 runs; --sim a model directory) on
pts1to60 (41 fitting / 17 held-out insertions), 2 workers on 2 cores: 1 min 43 s on a quiet
machine, 8 min 24 s when it was shared with other jobs (load ≈ 6); the same numbers both
times. A preset --sim adds generation and pretraining:
for 270 gelatin insertions, 12 s + 144 s of LSTM training on 2 threads of a quiet machine, but
1 min + 28 min when the 2 cores were shared at load ≈ 10.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from estimation.finetune import DEFAULT_FINETUNE_LR, FREEZE_GROUPS, dataset_fingerprint, model_fingerprint
from needle_mj.config import validation_error_line
from needle_mj.experiments.realdata.split import DEFAULT_HOLDOUT_FRACTION, holdout_split
from needle_mj.io import write_json_atomic
from needle_mj.seeding import child, stream

ARMS = ("scratch", "finetuned")
DEFAULT_SIZES = (5, 10, 20, 40)
DEFAULT_DRAWS = 3
SCHEMA = "needle-mj/learning-curve/1"
SCRATCH_LR = 5e-3
"""The from-scratch learning rate: `train`'s default."""


class CurveError(ValueError):
    """A learning-curve request that cannot run (one line)."""


class CurveSettings(BaseModel):
    """Everything that determines one (arm, n, draw) result, except n and d themselves."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    seed: int = Field(default=0, ge=0)
    ensemble: int = Field(default=1, ge=1, le=16)
    max_epochs: int = Field(default=300, ge=1, le=100_000)
    patience: int = Field(default=40, ge=1)
    batch_size: int = Field(default=16, ge=1)
    scratch_lr: float = Field(default=SCRATCH_LR, gt=0, allow_inf_nan=False)
    finetune_lr: float = Field(default=DEFAULT_FINETUNE_LR, gt=0, allow_inf_nan=False)
    freeze: tuple[str, ...] = ()
    holdout_seed: int = Field(default=0, ge=0)
    holdout_fraction: float = Field(default=DEFAULT_HOLDOUT_FRACTION, gt=0, lt=1)


# ------------------------------------------------------------------------------ the split
@dataclass(frozen=True)
class RealSplit:
    """Which real insertions may train (fit_ids, in `real`) and which score (heldout_ids, in `heldout`)."""

    real: Path
    heldout: Path
    fit_ids: list[int]
    heldout_ids: list[int]
    how: str


def _subset(manifest: Mapping[str, Any]) -> Mapping[str, Any]:
    s = manifest.get("subset")
    return s if isinstance(s, Mapping) else {}


def resolve_split(real: Path, heldout: Path | None, settings: CurveSettings) -> RealSplit:
    """The fitting and held-out insertion ids (see the module docstring); refuses a held-out
    part as REAL, a fitting part without --heldout, and a --heldout that overlaps REAL."""
    from needle_mj.dataset import read_dataset

    ds = read_dataset(real)
    ids = [int(i) for i in ds.insertion_ids]
    part = _subset(ds.manifest).get("part")
    if part == "heldout":
        raise CurveError(f"{real} is a held-out part (manifest subset.part 'heldout'): it never trains; give the fitting part or the full dataset")
    if part == "fit":
        if heldout is None:
            raise CurveError(f"{real} is the fitting part of a split: give its held-out part with --heldout")
        hd = read_dataset(heldout)
        hid = [int(i) for i in hd.insertion_ids]
        hs = _subset(hd.manifest)
        if hs.get("part") != "heldout":
            raise CurveError(f"--heldout {heldout} is not a held-out part (its manifest subset.part is {hs.get('part')!r})")
        if hs.get("parent_fingerprint") != _subset(ds.manifest).get("parent_fingerprint"):
            raise CurveError(f"--heldout {heldout} was split from another dataset than {real} (parent fingerprints differ)")
        overlap = sorted(set(ids) & set(hid))
        if overlap:
            raise CurveError(f"--heldout {heldout} shares insertion(s) {overlap[:5]} with {real}")
        return RealSplit(real, heldout, sorted(ids), sorted(hid), f"{real} is the fitting part; held out: {heldout}")
    if heldout is not None:
        raise CurveError(f"{real} is a full dataset: its held-out part is drawn by holdout_split; do not pass --heldout")
    fit, held = holdout_split(ids, settings.holdout_seed, settings.holdout_fraction)
    how = f"holdout_split(ids, seed={settings.holdout_seed}, fraction={settings.holdout_fraction})"
    return RealSplit(real, real, fit, held, how)


def draw_ids(fit_ids: Sequence[int], seed: int, draw: int, n: int) -> list[int]:
    """Draw d's first n fitting ids (nested in n), sorted."""
    order = stream(child(seed, draw), "split").permutation(len(fit_ids))
    return sorted(int(fit_ids[k]) for k in order[:n])


def train_seed(seed: int, draw: int) -> int:
    """The training seed (split of the n into train/val, initialisation, batch order) of draw d;
    both arms use it, so they are paired."""
    return int(stream(child(seed, draw), "init").integers(2**31))


def parse_sizes(text: str | None, n_fit: int) -> list[int]:
    """'5,10,all' → sorted distinct sizes; 'all' is n_fit. Each size must be in [2, n_fit].
    None: DEFAULT_SIZES up to n_fit, and n_fit itself where a default size is larger."""
    if text is None:
        keep = [n for n in DEFAULT_SIZES if n <= n_fit]
        return sorted(set(keep + ([n_fit] if len(keep) < len(DEFAULT_SIZES) and n_fit >= 2 else [])))
    out = set()
    for tok in (t.strip() for t in text.split(",")):
        if not tok:
            continue
        if tok == "all":
            out.add(n_fit)
            continue
        try:
            n = int(tok)
        except ValueError:
            raise CurveError(f"--sizes: {tok!r} is neither an integer nor 'all'") from None
        if n < 2:
            raise CurveError(f"--sizes: {n} is too small (training needs 2 insertions: 1 to train, 1 to validate)")
        if n > n_fit:
            raise CurveError(f"--sizes: {n} exceeds the {n_fit} insertions the fitting part holds (use 'all')")
        out.add(n)
    if not out:
        raise CurveError("--sizes is empty")
    return sorted(out)


# ------------------------------------------------------------------------------ the sim model
@dataclass(frozen=True)
class SimSource:
    kind: str  # "model" | "dataset" | "preset"
    path: Path | None
    identity: dict[str, Any]
    """What makes the pretrained model what it is: its hash, or the dataset's or preset's content."""


def classify_sim(sim: str, sim_insertions: int, sim_seed: int) -> SimSource:
    from estimation.modeldir import is_model_dir

    p = Path(sim)
    if p.is_dir() and is_model_dir(p):
        return SimSource("model", p, {"kind": "model", **model_fingerprint(p)})
    if p.is_dir() and (p / "manifest.json").is_file():
        return SimSource("dataset", p, {"kind": "dataset", "fingerprint": dataset_fingerprint(p), "seed": sim_seed})
    if p.is_dir():
        raise CurveError(f"--sim {sim} is a directory but neither a model nor a dataset directory")
    from needle_mj.experiments.pipeline.generate import GenerateSpec

    spec = GenerateSpec.create(sim, seed=sim_seed, n_insertions=sim_insertions)  # a bad preset: one line
    digest = hashlib.sha256(spec.model_dump_json().encode()).hexdigest()
    return SimSource("preset", None, {"kind": "preset", "name": spec.tissue.name, "generate_spec_sha256": digest,
                                      "n_insertions": sim_insertions, "seed": sim_seed})


def pretrained_model(src: SimSource, sim: str, out: Path, sim_insertions: int, sim_seed: int,
                     workers: int, note: Callable[[str], None], settings: CurveSettings,
                     epoch_progress: Callable[[dict[str, Any]], None] | None = None) -> Path:
    """The pretrained model directory: --sim itself, or trained (and generated) under out/sim
    with `train`'s defaults except the curve's epoch budget (max_epochs, patience)."""
    from estimation.modeldir import is_model_dir

    if src.kind == "model":
        return src.path
    data = src.path if src.kind == "dataset" else out / "sim" / "data"
    model = out / "sim" / "model"
    if src.kind == "preset":
        from needle_mj.experiments.pipeline.generate import GenerateSpec, generate

        spec = GenerateSpec.create(sim, seed=sim_seed, n_insertions=sim_insertions)
        note(f"generating {sim_insertions} simulated insertions ({spec.tissue.name}, seed {sim_seed}) into {data}")
        generate(spec, data, workers=workers)
    if not is_model_dir(model):
        from estimation.training import TrainSettings, load, train, write_model

        note(f"pretraining on {data} into {model}")
        ds, ins = load(data)
        ts = TrainSettings(seed=sim_seed, max_epochs=settings.max_epochs, patience=settings.patience, tune_ekf=False, threads=2)
        write_model(model, train(ds, ins, None, ts, progress=epoch_progress))
    return model


# ------------------------------------------------------------------------------ one run
_WORKER: dict[str, Any] = {}


def _worker_init(real: str, heldout: str, base: str) -> None:
    """Load the real data and the base once per worker process."""
    from estimation.training import load

    ds, ins = load(real)
    _WORKER["ds"] = ds
    _WORKER["by_id"] = {int(c["insertion"][0]): c for c in ins}
    if heldout == real:
        _WORKER["held_by_id"] = _WORKER["by_id"]
    else:
        _, hins = load(heldout)
        _WORKER["held_by_id"] = {int(c["insertion"][0]): c for c in hins}
    _WORKER["base"] = base
    from estimation.modeldir import load_model_dir

    _WORKER["base_arch"] = load_model_dir(base).architecture


def run_one(job: Mapping[str, Any]) -> dict[str, Any]:
    """Train one (arm, n, draw) and score it on the held-out insertions (in a worker)."""
    from estimation.finetune import prepare_warm_start
    from estimation.lstm import LSTMEstimator, NumpyEnsemble, combine, features_from_columns
    from estimation.training import TrainSettings, score_estimator, train

    s = CurveSettings(**job["settings"])
    if set(job["train_ids"]) & set(job["heldout_ids"]):  # a guard: the driver draws from the fitting part only
        raise CurveError(f"run {job['arm']} n={job['n']} draw {job['draw']} would train on held-out insertions")
    t0 = time.perf_counter()
    train_ins = [_WORKER["by_id"][i] for i in job["train_ids"]]
    held = [_WORKER["held_by_id"][i] for i in job["heldout_ids"]]
    # both arms use the base's layer sizes, so the arms differ only in where training starts
    arch = _WORKER["base_arch"].model_copy(update={"n_members": s.ensemble})
    warm = prepare_warm_start(_WORKER["base"], arch, s.freeze) if job["arm"] == "finetuned" else None
    ts = TrainSettings(seed=job["train_seed"], max_epochs=s.max_epochs, patience=s.patience, batch_size=s.batch_size,
                       learning_rate=s.finetune_lr if warm else s.scratch_lr, threads=1, tune_ekf=False)
    res = train(_WORKER["ds"], train_ins, arch, ts, warm=warm)
    est = LSTMEstimator(arch, [m.arrays for m in res.members])
    score = score_estimator(est, held).to_json()
    out: dict[str, Any] = {
        "arm": job["arm"], "n": job["n"], "draw": job["draw"], "request": job["request"],
        "train_seed": job["train_seed"], "insertions": job["train_ids"],
        "train_ids": res.members[0].train_ids, "val_ids": res.members[0].val_ids,
        "val_rmse": res.val_rmse, "train_rmse": res.train_rmse,
        "epochs": [m.epochs for m in res.members], "best_epoch": [m.best_epoch for m in res.members],
        "heldout": score, "wall_s": time.perf_counter() - t0,
    }
    if warm is not None:
        out["base_model"] = {"path": str(Path(_WORKER["base"]).resolve()), **dict(warm.base_fingerprint or {})}
    if s.ensemble > 1:
        core = NumpyEnsemble(arch, [m.arrays for m in res.members])
        spread = []
        for c in held:
            _, sp = combine(core.forward(features_from_columns(c)[None].astype(float))[0])
            spread.append(float(np.mean(sp)))
        err = [float(r["mean_angular_error_rad"]) for r in score["per_insertion"]]
        out["spread"] = {"per_insertion_mean_spread_rad": spread, "per_insertion_mean_angular_error_rad": err,
                         "spearman": _spearman(spread, err)}
    return out


def _spearman(a: Sequence[float], b: Sequence[float]) -> float | None:
    if len(a) < 3 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return None
    from scipy.stats import spearmanr

    return float(spearmanr(a, b).statistic)


# ------------------------------------------------------------------------------ the curve
def run_path(out: Path, arm: str, n: int, draw: int) -> Path:
    return out / "runs" / f"{arm}_n{n:03d}_d{draw:02d}.json"


def _json_object(path: Path, what: str) -> dict[str, Any]:
    """A JSON object from `path`, or CurveError naming the file (unreadable, not JSON, not an object)."""
    try:
        obj = json.loads(path.read_bytes().decode("utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CurveError(f"corrupt {what} {path}: {err}") from None
    except OSError as err:
        raise CurveError(f"cannot read {what} {path}: {err.strerror or err}") from None
    if not isinstance(obj, dict):
        raise CurveError(f"corrupt {what} {path}: a JSON {type(obj).__name__}, not an object")
    return obj


_FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]


class _Heldout(BaseModel):
    model_config = ConfigDict(extra="allow")
    rmse: _FiniteFloat
    mean_angular_error_rad: _FiniteFloat


class _Spread(BaseModel):
    model_config = ConfigDict(extra="allow")
    spearman: _FiniteFloat | None


class _RunFile(BaseModel):
    """What `summarize` reads of a runs/*.json; the rest is the run's own report."""

    model_config = ConfigDict(extra="allow")
    arm: str
    n: int
    draw: int
    request: str
    val_rmse: _FiniteFloat
    heldout: _Heldout
    spread: _Spread | None = None


def read_run(out: Path, arm: str, n: int, draw: int, request: str) -> dict[str, Any]:
    """runs/ARM_nN_dD.json of this request, checked before anything is summarized from it:
    CurveError naming the file for one that is damaged or belongs to another request."""
    path = run_path(out, arm, n, draw)
    r = _json_object(path, "learning-curve run")
    if r.get("request") != request:
        raise CurveError(f"{path} belongs to another request; use another --out")
    try:
        rec = _RunFile.model_validate(r, strict=True)
    except ValidationError as err:
        raise CurveError(validation_error_line(err, f"learning-curve run {path}") + "; delete it and rerun") from None
    if (rec.arm, rec.n, rec.draw) != (arm, n, draw):
        raise CurveError(f"{path} holds the run {rec.arm} n={rec.n} draw {rec.draw}; delete it and rerun")
    return r


def summarize(runs: Sequence[Mapping[str, Any]], sizes: Sequence[int], baselines: Mapping[str, float]) -> dict[str, Any]:
    """Per arm and size: held-out RMSE over draws; the match size; the spread calibration."""
    arms: dict[str, list[dict[str, Any]]] = {}
    for arm in ARMS:
        rows = []
        for n in sizes:
            rs = sorted((r for r in runs if r["arm"] == arm and r["n"] == n), key=lambda r: r["draw"])
            if not rs:
                continue
            v = np.array([r["heldout"]["rmse"] for r in rs])
            om = np.array([r["heldout"]["mean_angular_error_rad"] for r in rs])
            rows.append({"n": n, "draws": len(rs), "rmse": v.tolist(), "rmse_mean": float(v.mean()),
                         "rmse_std": float(v.std(ddof=1)) if len(v) > 1 else 0.0, "rmse_min": float(v.min()),
                         "rmse_max": float(v.max()), "mean_angular_error_rad_mean": float(om.mean()),
                         "val_rmse_mean": float(np.mean([r["val_rmse"] for r in rs]))})
        arms[arm] = rows
    match: dict[str, Any] = {}
    if arms["scratch"] and arms["finetuned"]:
        ref = arms["scratch"][-1]
        hit = next((r["n"] for r in arms["finetuned"] if r["rmse_mean"] <= ref["rmse_mean"]), None)
        match = {"reference_n": ref["n"], "scratch_rmse_at_reference": ref["rmse_mean"],
                 "finetuned_n_to_match": hit,
                 "note": "smallest size in the grid whose mean finetuned held-out RMSE is at most the mean "
                         "from-scratch RMSE at the largest size (null: none in the grid)"}
    calib: dict[str, Any] = {}
    for arm in ARMS:
        rhos = [r["spread"]["spearman"] for r in runs if r["arm"] == arm and r.get("spread") and r["spread"]["spearman"] is not None]
        if rhos:
            calib[arm] = {"spearman_mean": float(np.mean(rhos)), "spearman_min": float(np.min(rhos)),
                          "spearman_max": float(np.max(rhos)), "runs": len(rhos)}
    return {"arms": arms, "baselines": dict(baselines), "match": match, "spread_calibration": calib}


def plot(curve: Mapping[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FormatStrFormatter, NullLocator

    from needle_mj.io import atomic_path

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for arm, color, label in (("scratch", "tab:blue", "from scratch on n real"), ("finetuned", "tab:red", "sim-pretrained, fine-tuned on n real")):
        rows = curve["arms"].get(arm) or []
        if not rows:
            continue
        n = [r["n"] for r in rows]
        ax.plot(n, [r["rmse_mean"] for r in rows], "o-", color=color, label=label)
        ax.fill_between(n, [r["rmse_min"] for r in rows], [r["rmse_max"] for r in rows], color=color, alpha=0.2, lw=0)
    b = curve["baselines"]
    ax.axhline(b["rigid"], color="0.3", ls="--", label="θ̃ = α (rigid)")
    ax.axhline(b["sim_only"], color="tab:green", ls=":", label="sim-only model")
    # log-log: the baselines sit far above the trained arms, which still must stay apart
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks(curve["sizes"], [str(n) for n in curve["sizes"]])
    ax.xaxis.set_minor_locator(NullLocator())
    ax.yaxis.set_major_formatter(FormatStrFormatter("%.2g"))
    ax.yaxis.set_minor_formatter(FormatStrFormatter("%.2g"))
    ax.set_xlabel("real training insertions n (train + validation)")
    ax.set_ylabel("held-out RMSE of (sin θ, cos θ)")
    ax.set_title(f"{curve['n_heldout']} held-out real insertions; band: min–max over draws", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)


ProgressFn = Callable[[int, int, str], None]


def learning_curve(
    real: str | Path, sim: str, out: str | Path, *, sizes: str | None = None,
    draws: int = DEFAULT_DRAWS, settings: CurveSettings | None = None, heldout: str | Path | None = None,
    sim_insertions: int = 270, sim_seed: int = 0, workers: int = 1,
    progress: ProgressFn | None = None, note: Callable[[str], None] | None = None,
    pretrain_progress: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Run (or resume) the learning curve into `out`; returns curve.json's object.
    `pretrain_progress` gets `train`'s per-epoch events while a sim model is pretrained."""
    from filelock import FileLock, Timeout

    settings = settings or CurveSettings()
    note = note or (lambda _msg: None)
    out, real = Path(out), Path(real)
    if draws < 1:
        raise CurveError(f"--draws must be at least 1, got {draws}")
    if workers < 1:
        raise CurveError(f"--workers must be at least 1, got {workers}")
    bad = [g for g in settings.freeze if g not in FREEZE_GROUPS]
    if bad:
        raise CurveError(f"--freeze: unknown layer group(s) {', '.join(bad)} (groups: {', '.join(FREEZE_GROUPS)})")
    from needle_mj.io import check_output_path

    # needle_mj.io's rule (never through a symbolic link); a directory with our request.json is resumed
    check_output_path(out, ours=lambda d: None if (d / "request.json").is_file() and not (d / "request.json").is_symlink()
                      else "is not a learning-curve directory")
    split = resolve_split(real, Path(heldout) if heldout is not None else None, settings)
    n_sizes = parse_sizes(sizes, len(split.fit_ids))
    try:
        from estimation.training import split_folds

        split_folds(range(n_sizes[0]), 0, settings.ensemble)
    except ValueError as err:
        raise CurveError(f"--sizes {n_sizes[0]}: {err}") from None
    src = classify_sim(sim, sim_insertions, sim_seed)
    request = {
        "schema": SCHEMA,
        "real": {"path": str(real.resolve()), "fingerprint": dataset_fingerprint(real)},
        "heldout": {"path": str(split.heldout.resolve()), "fingerprint": dataset_fingerprint(split.heldout)},
        "split": split.how, "fit_ids": split.fit_ids, "heldout_ids": split.heldout_ids,
        "sim": src.identity, "settings": settings.model_dump(mode="json"),
    }
    fp = hashlib.sha256(json.dumps(request, sort_keys=True).encode()).hexdigest()
    out.mkdir(parents=True, exist_ok=True)
    lock = FileLock(str(out / ".learning-curve.lock"))
    try:
        lock.acquire(timeout=0)
    except Timeout:
        raise CurveError(f"another learning-curve run is writing {out}") from None
    try:
        req_file = out / "request.json"
        if req_file.is_file():
            from needle_mj.dataset import manifest_difference

            old = _json_object(req_file, "learning-curve request")
            diff = manifest_difference({k: v for k, v in old.items() if k != "fingerprint"}, request)
            if diff:
                raise CurveError(f"{out} holds a learning curve of another request ({diff}); use another --out")
        else:
            write_json_atomic(req_file, {**request, "fingerprint": fp})
        base = pretrained_model(src, sim, out, sim_insertions, sim_seed, workers, note, settings, pretrain_progress)
        jobs = []
        for n in n_sizes:
            for d in range(draws):
                ids = draw_ids(split.fit_ids, settings.seed, d, n)
                for arm in ARMS:
                    if run_path(out, arm, n, d).is_file():
                        read_run(out, arm, n, d, fp)  # a damaged one now, before the others train
                        continue
                    jobs.append({"arm": arm, "n": n, "draw": d, "train_ids": ids, "train_seed": train_seed(settings.seed, d),
                                 "heldout_ids": split.heldout_ids, "settings": settings.model_dump(mode="json"), "request": fp})
        total = len(n_sizes) * draws * len(ARMS)
        done = total - len(jobs)
        if progress:
            progress(done, total, f"{done} already done")
        jobs.sort(key=lambda j: -j["n"])  # longest first: better packing on the workers

        def finish(res: dict[str, Any]) -> None:
            nonlocal done
            write_json_atomic(run_path(out, res["arm"], res["n"], res["draw"]), res)
            done += 1
            if progress:
                progress(done, total, f"{res['arm']} n={res['n']} draw {res['draw']}: held-out RMSE {res['heldout']['rmse']:.4f}")

        init_args = (str(real), str(split.heldout), str(base))
        if workers == 1 or len(jobs) <= 1:
            _worker_init(*init_args)
            for j in jobs:
                finish(run_one(j))
        elif jobs:
            _run_pool(jobs, min(workers, len(jobs)), init_args, finish)
        runs = []
        for n in n_sizes:
            for d in range(draws):
                for arm in ARMS:
                    runs.append(read_run(out, arm, n, d, fp))
        baselines = _baselines(base, split)
        curve = {
            "schema": SCHEMA, "request_fingerprint": fp, "real": request["real"], "heldout": request["heldout"],
            "split": split.how, "n_fit": len(split.fit_ids), "n_heldout": len(split.heldout_ids),
            "heldout_ids": split.heldout_ids, "sizes": n_sizes, "draws": draws,
            "sim": {**src.identity, "model": str(Path(base).resolve()), **model_fingerprint(base)},
            "settings": settings.model_dump(mode="json"),
            **summarize(runs, n_sizes, baselines),
            "metric": "held-out RMSE of (sin θ̃, cos θ̃), pooled over samples, as `needle-mj score`",
        }
        write_json_atomic(out / "curve.json", curve)
        plot(curve, out / "curve.png")
        return curve
    finally:
        lock.release()


def _run_pool(jobs: list[dict[str, Any]], workers: int, init_args: tuple[str, str, str],
              finish: Callable[[dict[str, Any]], None]) -> None:
    """The jobs on `workers` worker processes (`needle_mj.workers`: forked from a clean fork
    server, never from this process, whose torch threads do not survive a fork); a dead worker
    or a failed run is one line, as with one worker."""
    from needle_mj.workers import WorkerDied, WorkerFailed, run_jobs

    try:
        run_jobs(run_one, jobs, lambda _job, res: finish(res), workers=workers, initializer=_worker_init,
                 initargs=init_args, describe=lambda j: f"the {j['arm']} run n={j['n']} draw {j['draw']}")
    except WorkerDied as err:
        raise CurveError(f"{err}; the runs finished so far are kept: rerun to resume") from None
    except WorkerFailed as err:
        if isinstance(err.exception, (ValueError, OSError)):  # what one worker would raise (e.g. a corrupt --sim model)
            raise err.exception from None
        raise CurveError(str(err)) from None


def _baselines(base: str | Path, split: RealSplit) -> dict[str, float]:
    from estimation.base import RigidEstimator
    from estimation.lstm import LSTMEstimator
    from estimation.training import load, score_estimator

    _, ins = load(split.heldout)
    held = set(split.heldout_ids)
    ins = [c for c in ins if int(c["insertion"][0]) in held]
    return {"rigid": score_estimator(RigidEstimator(), ins).rmse,
            "sim_only": score_estimator(LSTMEstimator.from_model_dir(base), ins).rmse}
