"""The issue-11 budget table, before and after, in one run: µs per control period and
simulated seconds per wall second, on one core, for two (or more) source trees.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_budget.py [--rounds 5] [--out FILE]

By default the trees are the commit before issue 11's work (`--old-commit`, extracted with
`git archive` into a temporary directory) and the working tree this script lives in.
`--tree LABEL=PATH` (repeatable) names the trees instead; the first is the reference of the
ratio columns.

Each measurement runs in a fresh subprocess of this script (`--worker`) with
`PYTHONPATH=<tree>` first on the path, so it imports that tree's `needle_mj` even though the
venv has the project installed editable (the editable install's hook for the MJCF package
`needle_mj.models` is dropped in the worker, so the tree's own models/ is used); the worker
reports `needle_mj.__file__` and `models_dir()`, and the parent refuses a result from the wrong
tree. The trees alternate within every round (old, new, old, new, ...), so a change in machine
load affects them alike, and each figure is the median (or `--stat min`) over the rounds. The
worker pins itself to one CPU (the first the parent may use, or `--cpu`).

Per preset and tree the worker measures, with a workload defined here (so both trees run the
same commands whatever their own benchmark helpers are):
- single: `Simulator(preset)`, `--single` insertions one after the other (reset + 480 periods
  of a steering-like profile: 5 mm/s, ±2π rad/s reversing every 0.3–0.9 s);
- batched: `BatchSimulator` of B = `--batch` insertions, the same profile per insertion, and a
  `BatchSimulator` of one (the single insertions again);
- MuJoCo: `mj_step` alone on the preset's model for the same periods (the friction of the
  single run's last period, the profile's roll command), i.e. the step's share of a period.
Budgets (DESIGN.md, issue 22): single ≥ 300×, batched ≥ 600× real time. `--clock cpu` times the
worker's CPU time instead of wall time, for a loaded machine. Nothing here is a test.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before numpy loads its BLAS thread pool
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import shlex  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from datetime import datetime, timezone  # noqa: E402
from pathlib import Path  # noqa: E402

from machine import cpu_model, load_average  # noqa: E402 (benchmarks/machine.py: this script's folder)

REPO = Path(__file__).resolve().parents[1]
OLD_COMMIT = "e5c908a"
"""The last commit before issue 11's restructuring and MuJoCo settings (2026-12-17)."""
PERIOD_S = 0.025  # the 40 Hz control period (needle_mj.constants.CONTROL_PERIOD_S); trees may differ in layout
PERIODS = 480  # 60 mm at 5 mm/s, as benchmarks/bench_sim.py and bench_batch.py
SPEED_M_PER_S = 5e-3  # λ1 (needle_mj.constants.INSERTION_SPEED_M_PER_S)
ROLL_RAD_PER_S = 6.283185307179586  # λ2 = 2π rad/s
REVERSAL_S = (0.3, 0.9)  # as needle_mj's steering-like demo profile
BUDGET = {"single": 300.0, "batched": 600.0}  # DESIGN.md's performance budget (issue 22)
CLOCKS = {"wall": "wall time (perf_counter)", "cpu": "the worker's CPU time (process_time)"}


# ------------------------------------------------------------------------------ worker
def profile(seed: int, n: int):
    """±λ2 with reversals at seeded random intervals: the same in every tree (own stream)."""
    import numpy as np

    rng = np.random.default_rng(np.random.SeedSequence([20261217, seed]))
    u = np.empty(n)
    sign = 1.0 if rng.random() < 0.5 else -1.0
    t_next = rng.uniform(*REVERSAL_S)
    for k in range(n):
        t = k * PERIOD_S
        if t >= t_next:
            sign = -sign
            t_next = t + rng.uniform(*REVERSAL_S)
        u[k] = sign * ROLL_RAD_PER_S
    return u


def worker(args: argparse.Namespace) -> dict:
    os.sched_setaffinity(0, {args.cpu})
    # CPU time of this process (--clock cpu) leaves out the time a loaded machine keeps it waiting
    clock = time.process_time if args.clock == "cpu" else time.perf_counter
    # The venv's editable install maps `needle_mj.models` (the MJCF) to the checkout's models/
    # by its own import hook, which PYTHONPATH does not override: drop the hook, so the tree's
    # needle_mj finds its own models/ (`models_dir()` falls back to <tree>/models).
    sys.meta_path[:] = [f for f in sys.meta_path if not getattr(f, "__module__", "").startswith("__editable__")]
    import mujoco
    import numpy as np

    import needle_mj
    from needle_mj.model import models_dir
    from needle_mj.simulator import Simulator

    out: dict = {"needle_mj": needle_mj.__file__, "models": str(models_dir()), "mujoco": mujoco.__version__,
                 "numpy": np.__version__}
    preset, n_single, B = args.preset, args.single, args.batch

    # single insertions, one after the other, in one Simulator (compiled before the clock)
    sim = Simulator(preset)
    u = [profile(s, PERIODS) for s in range(max(n_single, B))]
    sim.reset(1000)
    for k in range(20):  # warm caches and lazy imports
        sim.step(SPEED_M_PER_S, u[0][k])
    t0 = clock()
    for s in range(n_single):
        sim.reset(s)
        for k in range(PERIODS):
            sim.step(SPEED_M_PER_S, u[s][k])
    out["single_us"] = 1e6 * (clock() - t0) / (n_single * PERIODS)
    warn = getattr(sim, "mujoco_warnings", lambda: {})()

    # batched
    # (the 2026-12-14 API: BatchSimulator(sims), reset(seeds), step(u_insert (B,), u_roll (B,));
    # a tree without it gets "n/a" and the reason, not a failed run)
    try:
        from needle_mj.batch import BatchSimulator

        bs = BatchSimulator([Simulator(preset) for _ in range(B)])
        uB = np.array(u[:B])
        v = np.full(B, SPEED_M_PER_S)
        t0 = clock()
        bs.reset(list(range(B)))
        for k in range(PERIODS):
            bs.step(v, uB[:, k])
        out["batched_us"] = 1e6 * (clock() - t0) / (B * PERIODS)
        # a batch of one: the same period code as the Simulator's since issue 21 item 2 (before it, the
        # batch's own, 2.3–3.1× slower than the Simulator's)
        b1 = BatchSimulator([Simulator(preset)])
        v1 = np.full(1, SPEED_M_PER_S)
        t0 = clock()
        for s in range(n_single):
            b1.reset([s])
            for k in range(PERIODS):
                b1.step(v1, u[s][k : k + 1])
        out["batch1_us"] = 1e6 * (clock() - t0) / (n_single * PERIODS)
    except (ImportError, TypeError, ValueError, AttributeError) as err:
        out["batched_error"] = f"{type(err).__name__}: {err}"

    # MuJoCo alone on the preset's model: the last period's friction, the profile's command
    m = sim.model
    d = mujoco.MjData(m)
    nstep = int(round(PERIOD_S / m.opt.timestep))
    t0 = clock()
    for s in range(n_single):
        mujoco.mj_resetData(m, d)
        for k in range(PERIODS):
            d.ctrl[0] = u[s][k]
            mujoco.mj_step(m, d, nstep=nstep)
    out["mujoco_us"] = 1e6 * (clock() - t0) / (n_single * PERIODS)
    out["substeps"] = nstep
    out["jacobian"] = int(m.opt.jacobian)
    out["n_links"] = int(sim.needle.n_links)
    for name, w in mujoco.mjtWarning.__members__.items():
        if name != "mjNWARNING" and d.warning[int(w)].number:
            warn[name] = warn.get(name, 0) + int(d.warning[int(w)].number)
    out["warnings"] = warn
    return out


# ------------------------------------------------------------------------------ parent
def run_worker(tree: Path, preset: str, args: argparse.Namespace, cpu: int) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(tree)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    env["OMP_NUM_THREADS"] = "1"
    env["OPENBLAS_NUM_THREADS"] = "1"
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--preset", preset, "--cpu", str(cpu),
           "--single", str(args.single), "--batch", str(args.batch), "--clock", args.clock]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=tree)
    if res.returncode != 0:
        tail = (res.stderr.strip().splitlines() or ["no output"])[-1]
        raise SystemExit(f"worker for {tree} ({preset}) failed: {tail}")
    got = json.loads(res.stdout.strip().splitlines()[-1])
    for what in ("needle_mj", "models"):
        where = Path(got[what]).resolve()
        if tree.resolve() not in where.parents:
            raise SystemExit(f"worker for {tree} took {what} from {where}: PYTHONPATH did not take precedence")
    return got


def extract(commit: str, into: Path) -> Path:
    dest = into / f"tree-{commit}"
    dest.mkdir()
    archive = subprocess.run(["git", "-C", str(REPO), "archive", commit], capture_output=True, check=False)
    if archive.returncode != 0:
        raise SystemExit(f"git archive {commit} failed: {archive.stderr.decode(errors='replace').strip()}")
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive.stdout, check=True)
    return dest


def describe(tree: Path) -> str:
    res = subprocess.run(["git", "-C", str(tree), "describe", "--always", "--dirty"], capture_output=True, text=True)
    return res.stdout.strip() if res.returncode == 0 else "not a git checkout"


def fmt(us: float | None) -> tuple[str, str]:
    if us is None:
        return "n/a", "n/a"
    return f"{us:.1f}", f"{1e6 * PERIOD_S / us:.0f}×"


def table(labels: list[str], results: dict, presets: list[str], args) -> list[str]:
    ref = labels[0]
    head = ["preset", "measure"]
    for lab in labels:
        head += [f"{lab} µs/period", f"{lab} × real time"]
    head += [f"{lab} / {ref} speed" for lab in labels[1:]] + ["budget"]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for p in presets:
        for key, name in (("single_us", "single insertion"), ("batch1_us", "`BatchSimulator` of one"),
                          ("batched_us", f"batched, B = {args.batch}"),
                          ("mujoco_us", "MuJoCo alone (`mj_step` on `Simulator.model`)")):
            med = {}
            for lab in labels:
                vals = [r[key] for r in results[lab][p] if key in r]
                med[lab] = (min(vals) if args.stat == "min" else statistics.median(vals)) if vals else None
            cells = [p, name]
            for lab in labels:
                cells += list(fmt(med[lab]))
            for lab in labels[1:]:
                cells.append(f"{med[ref] / med[lab]:.2f}×" if med[ref] and med[lab] else "n/a")
            budget = BUDGET.get(key.removesuffix("_us"))
            cells.append(f"≥ {budget:.0f}×" if budget else "–")
            rows.append("| " + " | ".join(cells) + " |")
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--preset", default="gelatin", help=argparse.SUPPRESS)
    ap.add_argument("--cpu", type=int, default=None, help="the CPU every measurement is pinned to (default: the first allowed)")
    ap.add_argument("--old-commit", default=OLD_COMMIT, help=f"the 'old' tree's commit (default {OLD_COMMIT})")
    ap.add_argument("--tree", action="append", default=[], metavar="LABEL=PATH",
                    help="a source tree to measure (repeatable; default: old=<--old-commit>, new=<this checkout>)")
    ap.add_argument("--presets", default="gelatin,brain,lung")
    ap.add_argument("--rounds", type=int, default=5, help="measurements per tree and preset")
    ap.add_argument("--single", type=int, default=3, help="insertions of the single-insertion figure")
    ap.add_argument("--batch", type=int, default=32, help="batch size B")
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                    help="wall time (perf_counter) or the worker's CPU time (process_time: robust on a loaded machine)")
    ap.add_argument("--stat", choices=("median", "min"), default="median",
                    help="figure over the rounds: median (default), or min (the least disturbed round, on a loaded machine)")
    ap.add_argument("--out", type=Path, default=None, help="also write the markdown block to this file (atomically)")
    args = ap.parse_args(argv)
    if args.cpu is None:
        args.cpu = min(os.sched_getaffinity(0))
    if args.worker:
        print(json.dumps(worker(args)))
        return 0
    if args.rounds < 1 or args.single < 1 or args.batch < 1:
        print("--rounds, --single and --batch must be at least 1", file=sys.stderr)
        return 2
    presets = [p for p in args.presets.split(",") if p]

    with tempfile.TemporaryDirectory(prefix="bench-budget-") as tmp:
        trees: dict[str, Path] = {}
        for spec in args.tree:
            label, sep, path = spec.partition("=")
            if not sep or not label or not Path(path).is_dir():
                print(f"--tree {spec!r}: give LABEL=PATH with an existing directory", file=sys.stderr)
                return 2
            trees[label] = Path(path).resolve()
        if not trees:
            trees = {"old": extract(args.old_commit, Path(tmp)), "new": REPO}
        labels = list(trees)
        start_load, started = load_average(), datetime.now(timezone.utc)
        results: dict = {lab: {p: [] for p in presets} for lab in labels}
        for r in range(args.rounds):
            for p in presets:
                for lab in labels:
                    results[lab][p].append(run_worker(trees[lab], p, args, args.cpu))
            print(f"round {r + 1}/{args.rounds} done ({load_average()})", file=sys.stderr, flush=True)
        end_load = load_average()

    first = results[labels[0]][presets[0]][0]
    desc = {lab: (f"commit {args.old_commit}" if lab == "old" and not args.tree else describe(t)) for lab, t in trees.items()}
    lines = [
        f"### Budget table, before and after ({started:%Y-%m-%d %H:%M} UTC)",
        "",
        f"- Machine: {cpu_model()}, {os.cpu_count()} CPUs, {platform.system()} {platform.release()}; "
        f"Python {platform.python_version()}, numpy {first['numpy']}, MuJoCo {first['mujoco']}",
        "- Command: `" + " ".join(["OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_budget.py",
                                   *map(shlex.quote, argv if argv is not None else sys.argv[1:])]) + "`",
        f"- Load average (1 / 5 / 15 min): {start_load} at the start, {end_load} at the end",
        "- Trees: " + "; ".join(f"{lab} = {desc[lab]} ({results[lab][presets[0]][0]['substeps']} substeps, "
                                f"jacobian {['dense', 'sparse', 'auto'][results[lab][presets[0]][0]['jacobian']]}, "
                                f"N = {results[lab][presets[0]][0]['n_links']})" for lab in labels),
        f"- Each figure: {args.stat} of {args.rounds} rounds, trees alternating within each round, one core "
        f"(CPU {args.cpu}); single = {args.single} insertions of {PERIODS} periods, batched B = {args.batch}; clock: {CLOCKS[args.clock]}.",
        "",
    ]
    lines += table(labels, results, presets, args)
    warned = {f"{lab}/{p}": r["warnings"] for lab in labels for p in presets for r in results[lab][p] if r["warnings"]}
    errors = {f"{lab}/{p}": r["batched_error"] for lab in labels for p in presets for r in results[lab][p] if "batched_error" in r}
    lines += ["", f"MuJoCo warnings over the runs: {warned or 'none'}."]
    if errors:
        lines.append(f"Batched not measured: {errors}.")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out is not None:
        tmp_out = args.out.with_name(f".{args.out.name}.tmp-{os.getpid()}")
        tmp_out.write_text(text)
        os.replace(tmp_out, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
