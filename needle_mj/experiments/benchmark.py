"""The standard estimator benchmark: a fixed, versioned protocol, any registered estimator.

    needle-mj benchmark ESTIMATOR... --out DIR [--model MODEL] [--real DATASET]
    run_benchmark(["rigid", "mine"], "runs/bench")           # Python

Protocol (`PROTOCOL`, frozen here; its version changes whenever a seed, size or rule does,
so figures under one version are comparable across estimators, machines and time):

1. Offline. For each tissue (gelatin, brain, lung) a simulated test set of
   `offline_insertions` closed-loop insertions is generated deterministically
   (`needle-mj generate --tissue T --insertions N --seed offline_seed`: oracle in the loop,
   the paper's data collection) into DIR/datasets/T/, and every estimator is scored on it
   exactly as `needle-mj score` scores it: RMSE of (sin θ, cos θ) and mean Ω.
   The seed differs from the training datasets' (seed 0), so no test insertion was trained on.
2. Closed loop. For each tissue, `closed_loop_trials` paired trials
   (`needle-mj evaluate --tissue T --trials K --seed closed_loop_seed`, no figures or
   recordings) into DIR/closed_loop/ESTIMATOR/T/: targeting error (mean, median, max),
   mean Ω, collisions. Each estimator runs on its own, yet the trials stay paired: trial k's
   target, tissue and noise come from child(seed, k) alone, whatever else ran beside it.
3. Real (optional). With --real DATASET, offline score on those recordings (an estimator
   that cannot read them, e.g. the oracle without 6-DOF columns, is reported n/a with why).

The built-in estimators (oracle, rigid, ekf, and lstm when a model is given) are always
run beside the requested ones, so benchmark.md puts a new estimator side by side with them.
An estimator gets the options `evaluate` gives it in the closed loop, and offline what
`score` gives it (`offline_options`: `estimation.registry.estimator_options` on the world the
dataset's manifest records), and the model directory.

Output (DIR is locked for the run; every file is written atomically; nothing is deleted):
    DIR/benchmark.json      schema_version, protocol (version and every seed and size),
                            estimators (requested), baselines, results (every figure per
                            estimator, tissue and part), datasets, real, model, versions
    DIR/benchmark.md        the tables
    DIR/results/NAME.json   one estimator's figures, reused when the protocol, the
                            estimator's identity (plugin distribution, model hash) and the
                            needle-mj version match: rerunning resumes
    DIR/datasets/T/, DIR/closed_loop/NAME/T/   what generate and evaluate wrote
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from needle_mj import __version__
from needle_mj.io import atomic_path, check_output_path, output_lock, write_json_atomic
from needle_mj.world import World

SCHEMA = "needle-mj/benchmark/1"
BUILTINS = ("oracle", "rigid", "ekf")
RESULT_SCHEMA = "needle-mj/benchmark-result/1"
_ALLOWED = {"benchmark.json", "benchmark.md", "results", "datasets", "closed_loop"}
_OWN_TMP = re.compile(r"\.benchmark\.(json|md)\..+\.tmp")
"""A temporary file of `atomic_path` that a killed run left (never user content)."""


class BenchmarkError(ValueError):
    """A benchmark request that cannot be carried out; one line."""


@dataclass(frozen=True)
class Protocol:
    """Seeds and sizes of the benchmark. `PROTOCOL` is the standard; other values are for
    tests and are marked non-standard in the output."""

    version: str
    tissues: tuple[str, ...]
    offline_insertions: int
    offline_seed: int
    closed_loop_trials: int
    closed_loop_seed: int

    def to_json(self) -> dict[str, Any]:
        return asdict(self) | {"tissues": list(self.tissues)}


PROTOCOL = Protocol(
    version="1",
    tissues=("gelatin", "brain", "lung"),
    offline_insertions=40,
    offline_seed=20201,
    closed_loop_trials=30,
    closed_loop_seed=20202,
)


@dataclass(frozen=True)
class BenchmarkResult:
    out: Path
    json_path: Path
    md_path: Path
    results: dict[str, Any]
    markdown: str


# ------------------------------------------------------------------------------ pieces
def offline_options(name: str, manifest: dict[str, Any]) -> dict[str, Any]:
    """Factory options for scoring `name` on a dataset: what `score` gives it, the registry's
    `estimator_options` on the world the manifest records (`needle_mj.world.World.from_manifest`:
    its tissue, needle, set-up and sensor, and whether it is a recording)."""
    from estimation.registry import estimator_options

    return estimator_options(name, World.from_manifest(manifest))


def score_dataset(name: str, dataset: str | Path, model_dir: str | Path | None = None) -> dict[str, Any]:
    """Offline figures of estimator `name` on a dataset: `score --json`'s rmse,
    mean_angular_error_rad and n_insertions."""
    from estimation.registry import make_estimator
    from estimation.training import load, score_estimator

    ds, insertions = load(dataset)
    est = make_estimator(name, model_dir=model_dir, **offline_options(name, ds.manifest))
    t0 = time.perf_counter()
    res = score_estimator(est, insertions).to_json()
    return {"rmse": res["rmse"], "mean_angular_error_rad": res["mean_angular_error_rad"],
            "n_insertions": res["n_insertions"], "wall_s": time.perf_counter() - t0}


def estimator_identity(name: str, model_dir: str | Path | None) -> dict[str, Any]:
    """What makes an estimator's figures what they are, besides the protocol."""
    from estimation.registry import plugins

    ident: dict[str, Any] = {"name": name, "plugin": plugins().get(name) if name not in _builtin_names() else None,
                             "needle_mj_version": __version__, "model_sha256": None}
    if model_dir is not None:
        from needle_mj.experiments.pipeline.evaluate import model_hash

        ident["model_sha256"] = model_hash(model_dir)
    return ident


def _builtin_names() -> set[str]:
    return set(BUILTINS) | {"lstm"}


def _check_out(out: Path) -> None:
    check_output_path(out, ours=_not_a_benchmark)


def _not_a_benchmark(out: Path) -> str | None:
    """None if `out` holds only what benchmark writes (no symbolic link among it), else why not."""
    foreign = sorted(p.name for p in out.iterdir()
                     if (p.name not in _ALLOWED and not _OWN_TMP.fullmatch(p.name)) or p.is_symlink())
    if foreign:
        return f"holds files that needle-mj benchmark did not write ({', '.join(foreign[:3])})"
    bj = out / "benchmark.json"
    if bj.exists():
        try:
            ok = json.loads(bj.read_text()).get("schema_version") == SCHEMA
        except (OSError, ValueError, AttributeError):
            ok = False
        if not ok:
            return f"holds a {bj.name} that is not a needle-mj benchmark"
    return None


def _offline_dataset(protocol: Protocol, tissue: str, out: Path, workers: int) -> Path:
    from needle_mj.experiments.pipeline.generate import GenerateSpec, generate

    d = out / "datasets" / tissue
    spec = GenerateSpec.create(tissue, seed=protocol.offline_seed, n_insertions=protocol.offline_insertions)
    generate(spec, d, workers=workers)  # resumes; refuses a different request in place
    return d


def _closed_loop(protocol: Protocol, name: str, tissue: str, model_dir, out: Path) -> dict[str, Any]:
    from needle_mj.experiments.pipeline.evaluate import EvaluateSpec, evaluate

    spec = EvaluateSpec.create(tissue, seed=protocol.closed_loop_seed, n_trials=protocol.closed_loop_trials,
                               estimators=(name,), model_dir=model_dir, recordings=False, figures=False)
    rep = evaluate(spec, out / "closed_loop" / name / tissue)
    s = rep.results["summary"][name]
    te = s["targeting_error_m"]
    return {"targeting_error_m": {k: te[k] for k in ("mean", "median", "max")},
            "mean_angular_error_rad": s["mean_angular_error_rad"], "collisions": s["collisions"],
            "trials_with_collisions": s["trials_with_collisions"],
            "tracker_frame_error_m": s["tracker_frame_error_m"], "n_trials": s["n_trials"], "wall_s": rep.wall_s}


# ------------------------------------------------------------------------------ the run
def run_benchmark(
    estimators: Sequence[str],
    out: str | Path,
    *,
    model_dir: str | Path | None = None,
    real: str | Path | None = None,
    protocol: Protocol = PROTOCOL,
    threads: int = 1,
    progress: Callable[[str], None] | None = None,
) -> BenchmarkResult:
    """Run (or resume) the benchmark of `estimators` into `out`; see the module docstring.
    Raises BenchmarkError / OutputError / ValueError (one line) before any work for an
    unknown estimator, lstm without a model, a bad model or real dataset, or a foreign out."""
    from estimation.registry import check_names

    say = progress or (lambda msg: None)
    out = Path(out)
    names = [str(n).strip() for n in estimators]
    check_names(names, BenchmarkError, "give at least one estimator name, e.g. rigid ekf")
    if len(set(names)) != len(names):
        raise BenchmarkError("an estimator is listed twice")
    if model_dir is not None:
        from needle_mj.experiments.pipeline.evaluate import check_model_dir

        check_model_dir(model_dir)
    elif "lstm" in names:
        raise BenchmarkError("the lstm estimator needs a trained model: pass --model MODEL")
    if real is not None:
        from needle_mj.dataset import read_dataset

        read_dataset(real)  # a bad dataset is refused now, with the file at fault
    baselines = [b for b in (*BUILTINS, *(["lstm"] if model_dir is not None else [])) if b not in names]
    run_names = names + baselines
    _check_out(out)
    t0 = time.perf_counter()
    with output_lock(out):
        out.mkdir(parents=True, exist_ok=True)
        datasets: dict[str, str] = {}
        for tissue in protocol.tissues:
            say(f"offline test set: {protocol.offline_insertions} {tissue} insertions (seed {protocol.offline_seed})")
            datasets[tissue] = str(_offline_dataset(protocol, tissue, out, max(1, threads)))
        results: dict[str, Any] = {}
        for name in run_names:
            results[name] = _estimator_figures(name, protocol, out, model_dir, real, datasets, say)
        doc = {
            "schema_version": SCHEMA,
            "protocol": protocol.to_json(),
            "standard_protocol": protocol == PROTOCOL,
            "estimators": names,
            "baselines": baselines,
            "results": results,
            "datasets": {t: {"path": p, "n_insertions": protocol.offline_insertions, "seed": protocol.offline_seed}
                         for t, p in datasets.items()},
            "real": None if real is None else {"path": str(Path(real).resolve())},
            "model": None if model_dir is None else {"path": str(Path(model_dir).resolve()),
                                                     "sha256": estimator_identity("lstm", model_dir)["model_sha256"]},
            "needle_mj_version": __version__,
            "units": {"rmse": "RMSE of (sin θ, cos θ), unitless", "mean_angular_error_rad": "rad",
                      "targeting_error_m": "m, final true tip to the true target", "wall_s": "s"},
            "wall_s": time.perf_counter() - t0,
        }
        md = markdown(doc)
        write_json_atomic(out / "benchmark.json", doc)
        with atomic_path(out / "benchmark.md") as f:
            f.write_text(md)
    return BenchmarkResult(out, out / "benchmark.json", out / "benchmark.md", doc, md)


def _estimator_figures(name: str, protocol: Protocol, out: Path, model_dir, real, datasets: dict[str, str],
                       say: Callable[[str], None]) -> dict[str, Any]:
    """One estimator's figures, from DIR/results/NAME.json when it matches, else computed."""
    ident = estimator_identity(name, model_dir)
    real_key = None
    if real is not None:
        real_key = _dataset_key(real)
    cache = out / "results" / f"{_safe(name)}.json"
    if cache.is_file():
        try:
            old = json.loads(cache.read_text())
        except (OSError, ValueError):
            old = None
        if (isinstance(old, dict) and old.get("schema_version") == RESULT_SCHEMA and old.get("protocol") == protocol.to_json()
                and old.get("identity") == ident and old.get("real_key") == real_key):
            say(f"{name}: reusing {cache}")
            return old["figures"]
    figs: dict[str, Any] = {"offline": {}, "closed_loop": {}, "real": None}
    for tissue in protocol.tissues:
        say(f"{name}: offline score on {tissue}")
        figs["offline"][tissue] = score_dataset(name, datasets[tissue], model_dir)
    for tissue in protocol.tissues:
        say(f"{name}: closed loop in {tissue}, {protocol.closed_loop_trials} trials")
        figs["closed_loop"][tissue] = _closed_loop(protocol, name, tissue, model_dir, out)
    if real is not None:
        say(f"{name}: offline score on the real recordings {real}")
        try:
            figs["real"] = score_dataset(name, real, model_dir)
        except ValueError as err:  # e.g. recordings without the 6-DOF columns the oracle reads
            figs["real"] = {"error": str(err).splitlines()[0] if str(err) else type(err).__name__}
            say(f"{name}: not scored on the real recordings: {figs['real']['error']}")
    write_json_atomic(cache, {"schema_version": RESULT_SCHEMA, "protocol": protocol.to_json(), "identity": ident,
                              "real_key": real_key, "figures": figs})
    return figs


def _dataset_key(path: str | Path) -> str:
    """A content key of a dataset: its manifest and its shards' names and sizes."""
    p = Path(path)
    h = hashlib.sha256((p / "manifest.json").read_bytes())
    for f in sorted((p / "data").glob("*.parquet")):
        h.update(f"{f.name}:{f.stat().st_size}".encode())
    return h.hexdigest()


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


# ------------------------------------------------------------------------------ report
def _deg(rad: float | None) -> str:
    return "–" if rad is None or not math.isfinite(rad) else f"{math.degrees(rad):.1f}"


def _mm(m: float | None) -> str:
    return "–" if m is None or not math.isfinite(m) else f"{m * 1e3:.2f}"


def markdown(doc: dict[str, Any]) -> str:
    """benchmark.md: the offline and closed-loop tables, requested estimators first."""
    p = doc["protocol"]
    tissues = p["tissues"]
    names = [*doc["estimators"], *doc["baselines"]]
    label = {n: (f"**{n}**" if n in doc["estimators"] else n) for n in names}
    lines = [
        f"# Estimator benchmark, protocol {p['version']}" + ("" if doc["standard_protocol"] else " (non-standard sizes)"),
        "",
        f"Offline: {p['offline_insertions']} simulated closed-loop insertions per tissue (generate seed "
        f"{p['offline_seed']}). Closed loop: {p['closed_loop_trials']} paired trials per tissue (evaluate seed "
        f"{p['closed_loop_seed']}). needle-mj {doc['needle_mj_version']}. Requested estimators in bold; the others "
        "are the built-in baselines.",
        "",
        "## Offline: RMSE of (sin θ, cos θ) / mean Ω (deg)",
        "",
    ]
    has_real = doc["real"] is not None
    head = ["estimator", *tissues, *(["real"] if has_real else [])]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for n in names:
        r = doc["results"][n]
        cells = [f"{r['offline'][t]['rmse']:.4f} / {_deg(r['offline'][t]['mean_angular_error_rad'])}" for t in tissues]
        if has_real:
            rr = r["real"]
            cells.append("n/a" if "error" in rr else f"{rr['rmse']:.4f} / {_deg(rr['mean_angular_error_rad'])}")
        lines.append("| " + " | ".join([label[n], *cells]) + " |")
    lines += ["", "## Closed loop: targeting error mean / median / max (mm), mean Ω (deg)", ""]
    head = ["estimator", *tissues]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for n in names:
        cells = []
        for t in tissues:
            c = doc["results"][n]["closed_loop"][t]
            te = c["targeting_error_m"]
            coll = f", {c['trials_with_collisions']}/{c['n_trials']} trials collided" if c["collisions"] else ""
            cells.append(f"{_mm(te['mean'])} / {_mm(te['median'])} / {_mm(te['max'])}, {_deg(c['mean_angular_error_rad'])}°{coll}")
        lines.append("| " + " | ".join([label[n], *cells]) + " |")
    if has_real:
        lines += ["", f"Real recordings: {doc['real']['path']}."]
        for n in names:
            if "error" in doc["results"][n]["real"]:
                lines.append(f"{n} n/a on them: {doc['results'][n]['real']['error']}")
    return "\n".join(lines) + "\n"


__all__ = [
    "BUILTINS", "PROTOCOL", "SCHEMA", "BenchmarkError", "BenchmarkResult", "Protocol",
    "estimator_identity", "markdown", "offline_options", "run_benchmark", "score_dataset",
]
