"""What a user waits for: whole commands, old tree against new tree in one run.

    .venv/bin/python benchmarks/bench_commands.py --tree old=/path/to/old --tree new=. \
        --rows calibrate,generate,reproduce,train,tests --real FIT_DATASET --out DIR [--rounds 1]

Each tree is a checkout with its own `.venv` (the commands' entry points and plugins are the
tree's own, so a tree is only comparable through its own install). Each row runs once per round
and tree, trees alternating and their order reversed every round, so a load that drifts during
the run is shared. Every measurement records the load average before and after it, the wall
time and the children's user CPU (`resource.getrusage(RUSAGE_CHILDREN)`), which says more than
wall time on a shared machine.

Rows (the issue's table, benchmarks/RESULTS.md "the commands a user waits for"):
- calibrate: `needle-mj calibrate REAL --out CAL.toml --links 8 --max-evals N` (`--calibrate-evals`);
  REAL is an imported recording set (nothing of it is written into the results).
- generate: `needle-mj generate --tissue gelatin --insertions 96 --seed 0 --out D --workers W`, W = 1
  and 2; its speed is the simulated time of the written insertions (the manifest's samples × the
  control period) over the wall time.
- reproduce: `needle-mj reproduce --out D --quick` (README command 1's main job).
- train: `needle-mj train D --out M --threads 1 --epochs E` on a `generate`d dataset of 60 randomized
  insertions, with the EKF's Q grid.
- tests: the tree's README test command (with `-n auto --dist worksteal` where the tree's venv has
  pytest-xdist, else serial, as its README said) on a fresh clone of the tree (`git clone`, the
  tree's own venv: the clone runs with PYTHONPATH pointing at itself).

Each tree first compiles its kernels (`warm_up`). Prints a markdown table; `--out` keeps every command's output under DIR (never deleted).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

from machine import cpu_model, load_average

CONTROL_PERIOD_S = 0.025  # needle_mj.constants.CONTROL_PERIOD_S (not imported: each tree is its own)


def run(cmd: list[str], cwd: Path, env: dict[str, str] | None = None, log: Path | None = None) -> dict:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    l0, t0 = load_average(), time.perf_counter()
    with open(log, "w") if log else open(os.devnull, "w") as fh:
        res = subprocess.run(cmd, cwd=cwd, env=env, stdout=fh, stderr=subprocess.STDOUT)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed with {res.returncode} (log: {log})")
    return {"wall_s": wall, "user_s": after.ru_utime - before.ru_utime, "load_before": l0, "load_after": load_average()}


def simulated_s(dataset: Path) -> float:
    """The simulated time of a dataset: its samples × the control period (one sample per period)."""
    import pyarrow.parquet as pq

    n = sum(pq.read_metadata(p).num_rows for p in sorted((dataset / "data").glob("*.parquet")))
    return n * CONTROL_PERIOD_S


def row_jobs(args, tree: Path, work: Path) -> dict[str, list[str]]:
    nm = str(tree / ".venv" / "bin" / "needle-mj")
    jobs = {
        "calibrate": [nm, "calibrate", str(args.real), "--out", str(work / "cal" / "CAL.toml"), "--links", "8",
                      "--max-evals", str(args.calibrate_evals)],
        "generate-1": [nm, "generate", "--tissue", "gelatin", "--insertions", "96", "--seed", "0", "--out",
                       str(work / "gen1"), "--workers", "1"],
        "generate-2": [nm, "generate", "--tissue", "gelatin", "--insertions", "96", "--seed", "0", "--out",
                       str(work / "gen2"), "--workers", "2"],
        "reproduce": [nm, "reproduce", "--out", str(work / "repro"), "--quick"],
        "train": [nm, "train", str(args.train_data), "--out", str(work / "model"), "--threads", "1", "--epochs",
                  str(args.train_epochs)],
    }
    return jobs


def measure(args, label: str, tree: Path, row: str, work: Path) -> dict:
    work.mkdir(parents=True)
    if row == "tests":
        clone = work / "clone"
        subprocess.run(["git", "clone", "-q", str(tree), str(clone)], check=True)
        env = dict(os.environ, PYTHONPATH=str(clone))
        py = str(tree / ".venv" / "bin" / "python")
        # each tree's own README command: on every core where the tree installs pytest-xdist
        has_xdist = subprocess.run([py, "-c", "import xdist"], capture_output=True).returncode == 0
        parallel = ["-n", "auto", "--dist", "worksteal"] if has_xdist else []
        return run([py, "-m", "pytest", "-q", *parallel, "-p", "no:cacheprovider"], clone, env, work / "log.txt")
    rows = row_jobs(args, tree, work)
    names = ["generate-1", "generate-2"] if row == "generate" else [row]
    out = {}
    for name in names:
        r = run(rows[name], tree, None, work / f"{name}.log")
        if name.startswith("generate"):
            r["speed_x"] = simulated_s(work / ("gen1" if name == "generate-1" else "gen2")) / r["wall_s"]
        out[name] = r
    return out if len(out) > 1 else out[names[0]]


def warm_up(tree: Path, work: Path) -> None:
    """Compile and cache each tree's numba kernels first (a tree whose kernels changed compiles
    them on its first run, about 10 s of CPU, which is no part of the command's cost): a
    two-insertion `generate` (the period) and `score ekf` on it (the EKF, where compiled)."""
    work.mkdir(parents=True)
    nm = str(tree / ".venv" / "bin" / "needle-mj")
    run([nm, "generate", "--tissue", "gelatin", "--insertions", "2", "--seed", "0", "--out", str(work / "d")], tree,
        None, work / "generate.log")
    subprocess.run([nm, "score", "ekf", str(work / "d")], cwd=tree, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", action="append", required=True, metavar="LABEL=PATH")
    ap.add_argument("--rows", default="calibrate,generate,reproduce,train,tests")
    ap.add_argument("--real", type=Path, help="an imported recording set (calibrate's input)")
    ap.add_argument("--calibrate-evals", type=int, default=100)
    ap.add_argument("--train-data", type=Path, help="a generated dataset (train's input)")
    ap.add_argument("--train-epochs", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--out", type=Path, required=True, help="a new directory for every command's output")
    args = ap.parse_args(argv)
    trees = [(lab, Path(p).resolve()) for lab, p in (t.split("=", 1) for t in args.tree)]
    rows = [r for r in args.rows.split(",") if r]
    if "calibrate" in rows and args.real is None:
        ap.error("--real is needed for the calibrate row")
    if "train" in rows and args.train_data is None:
        ap.error("--train-data is needed for the train row")
    if args.out.exists():
        ap.error(f"--out {args.out} exists: give a new directory")
    results: dict[str, dict[str, list]] = {r: {lab: [] for lab, _ in trees} for r in rows}
    for lab, tree in trees:
        warm_up(tree, args.out / f"warm-{lab}")
    for k in range(args.rounds):
        for row in rows:
            order = trees if k % 2 == 0 else trees[::-1]
            for lab, tree in order:
                got = measure(args, lab, tree, row, args.out / f"{row}-{lab}-{k}")
                results[row][lab].append(got)
                print(json.dumps({"row": row, "tree": lab, "round": k, **({"result": got})}), flush=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=1))
    print(f"\nmachine: {cpu_model()}, {os.cpu_count()} CPUs; python {sys.version.split()[0]}; "
          f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")
    print("\n| row | " + " | ".join(lab for lab, _ in trees) + " |")
    print("|---|" + "---|" * len(trees))
    for row in rows:
        cells = []
        for lab, _ in trees:
            rs = results[row][lab]
            parts = []
            for r in rs:
                if "wall_s" in r:
                    parts.append(f"{r['wall_s']:.0f} s wall, {r['user_s']:.0f} s user (load {r['load_before']}→{r['load_after']})")
                else:
                    parts.append("; ".join(f"{n}: {v['wall_s']:.1f} s, {v['speed_x']:.0f}× (load {v['load_before']})"
                                           for n, v in r.items()))
            cells.append("<br>".join(parts))
        print(f"| {row} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
