"""Worker start-up: a pool of spawned interpreters against workers forked from the preloaded
fork server (`needle_mj.workers.worker_context`), in one run.

    .venv/bin/python benchmarks/bench_workers.py [--reps 5] [--insertions 8]

Each repetition generates the same small dataset (gelatin, seed 3, insertions 5–10 mm deep:
the fault tests' kill spec, so a run is mostly the workers' start-up) on 2 workers into a new
directory, first with spawn, then from the fork server, alternating; it prints the wall time
and the workers' CPU per run, and the medians. The fork server's first start is
reported on its own (it is paid once per driver process). CPU is the workers' (for the
fork server: its children's, which it waits for), from the process table.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import resource
import statistics
import tempfile
import time
from pathlib import Path

from machine import cpu_model, load_average

import needle_mj.workers as workers
from control.targets import Workspace
from needle_mj.experiments.pipeline.generate import GenerateSpec, generate
from needle_mj.proctable import child_pids, cmdline, stat_fields

SHALLOW = Workspace(depth_min_m=0.005, depth_max_m=0.01)


def children_cpu_s() -> float:
    """CPU of this process's finished children, and of its fork server's (the server, not this
    process, waits for the workers it forks: their time is in its cutime/cstime)."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    total = r.ru_utime + r.ru_stime
    tick = os.sysconf("SC_CLK_TCK")
    for k in child_pids(os.getpid()):
        if "multiprocessing.forkserver" in cmdline(k):
            fields = stat_fields(k)  # after the name: [state, ppid, ...]; cutime, cstime at 13, 14
            if fields is not None:
                total += (int(fields[13]) + int(fields[14])) / tick
    return total


def one_run(spec: GenerateSpec, root: Path, tag: str) -> tuple[float, float]:
    cpu0, t0 = children_cpu_s(), time.perf_counter()
    generate(spec, root / f"{tag}-{time.perf_counter_ns()}", workers=2)
    return time.perf_counter() - t0, children_cpu_s() - cpu0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--insertions", type=int, default=8)
    args = ap.parse_args()
    spec = GenerateSpec.create("gelatin", seed=3, n_insertions=args.insertions, workspace=SHALLOW)
    print(f"machine: {cpu_model()}, {multiprocessing.cpu_count()} CPUs; load before: {load_average()}")
    forkserver_context = workers.worker_context
    spawn = lambda: multiprocessing.get_context("spawn")  # noqa: E731
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        wall, cpu = one_run(spec, root, "first")
        print(f"first run from the fork server (its start included: imports and numba's tables, once per "
              f"driver): {wall:.2f} s, its workers' CPU {cpu:.2f} s")
        rows: dict[str, list[tuple[float, float]]] = {"spawn": [], "forkserver": []}
        for _ in range(args.reps):
            workers.worker_context = spawn  # the pools' context before this change
            rows["spawn"].append(one_run(spec, root, "spawn"))
            workers.worker_context = forkserver_context
            rows["forkserver"].append(one_run(spec, root, "fork"))
        workers.worker_context = forkserver_context
    print(f"generate, {args.insertions} short gelatin insertions on 2 workers, {args.reps} runs each (alternating):")
    print("| workers started by | wall per run, median (min–max) | workers' CPU per run, median |")
    print("|---|---|---|")
    for name, rs in rows.items():
        walls = [w for w, _ in rs]
        cpus = [c for _, c in rs]
        print(f"| {name} | {statistics.median(walls):.2f} s ({min(walls):.2f}–{max(walls):.2f}) | {statistics.median(cpus):.2f} s |")
    print(f"load after: {load_average()}")


if __name__ == "__main__":
    main()
