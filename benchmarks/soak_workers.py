"""Soak test of the worker pool (issue 24): `generate --workers 2` with one pool *worker*
SIGKILLed at a random point, again and again, each run under a hard timeout; counts hangs
(the goal is 0).

    nice python benchmarks/soak_workers.py --kills 500                     # in-process, fast
    nice python benchmarks/soak_workers.py --kills 100 --mode cli --append benchmarks/RESULTS.md

Each run resumes one dataset; a worker is killed at one of four points, drawn in turn: in its
start-up (before the first result), a random moment after the run's first new shard (mostly
mid-batch), in the driver right after shard k (between results), or after the last shard (the
pool's shutdown). Every run must end within --timeout; a failed one must say, in one line,
"a worker died (SIGKILL, signal 9) while running insertion(s) ..." naming insertions whose
shards are not on disk; nothing else may be on disk but whole shards of the uninterrupted
dataset; no worker or zombie may be left. When the dataset is complete it must be byte-identical
to the uninterrupted one; it is then deleted and a new one begun.

--mode api: runs `generate()` in this process (each run spawns a fresh pool; SIGALRM is the
hard timeout), with 24 short insertions (5–10 mm). --mode cli: each run is the real command line
(`python -m needle_mj.cli generate ...`) in a subprocess, default depths, and the hard timeout
kills it; the one-line check reads its stderr. It prints a markdown block (machine, date,
command, load, outcome) and appends it to --append if given. Nothing here is a test: it runs for
minutes. Linux only (/proc).
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from needle_mj import proctable
from needle_mj.proctable import child_pids, is_alive, pool_worker_pids

DIED = re.compile(r"a worker died \(SIGKILL, signal 9\) while running insertion\(s\) (\d+(?:, \d+)*); .*rerun to resume")
PHASES = ("start-up", "mid-batch", "between", "shutdown")


class Hang(BaseException):
    pass


def files(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()} if d.exists() else {}


def n_shards(out: Path) -> int:
    return len(list((out / "data").glob("insertion_*.parquet"))) if (out / "data").is_dir() else 0


def workers_of(pid: int) -> list[int]:
    return pool_worker_pids(pid)


class Killer:
    """Kills one pool worker of `driver`, once, at `phase` (see the module docstring)."""

    def __init__(self, rng: random.Random, phase: str, driver: int, out: Path, n: int, start_s: float, shard_s: float):
        self.rng, self.phase, self.driver, self.out = rng, phase, driver, out
        self.delay = rng.uniform(0, start_s) if phase == "start-up" else rng.uniform(0, shard_s)
        self.at = n if phase == "shutdown" else rng.randint(1, max(1, n - 1))  # n: this run's pending insertions
        self.base = n_shards(out)
        self.killed: int | None = None
        self.seen: set[int] = set()
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def kill(self) -> None:
        victims = workers_of(self.driver)
        if victims and self.killed is None and not self.done.is_set():
            self.killed = self.rng.choice(victims)
            os.kill(self.killed, signal.SIGKILL)

    def _wait(self, cond) -> bool:
        while not cond():
            self.seen |= set(workers_of(self.driver))
            if self.done.wait(0.002):
                return False
        return True

    def _run(self) -> None:
        if self.phase == "start-up":
            ok = self._wait(lambda: workers_of(self.driver))
        elif self.phase == "mid-batch":
            ok = self._wait(lambda: n_shards(self.out) > self.base)
        else:  # between results / at shutdown: shard number `at` of this run is on disk
            ok = self._wait(lambda: n_shards(self.out) >= self.base + self.at)
        end = time.monotonic() + (self.delay if self.phase in ("start-up", "mid-batch") else 0)
        while ok and time.monotonic() < end and not self.done.is_set():
            self.seen |= set(workers_of(self.driver))
            time.sleep(0.002)
        if ok:
            self.kill()
        self._wait(lambda: False)  # keep recording the workers until the run ends

    def start(self) -> None:
        self.thread.start()

    def stop(self) -> None:
        self.done.set()
        self.thread.join()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kills", type=int, default=500)
    ap.add_argument("--mode", choices=("api", "cli"), default="api")
    ap.add_argument("--insertions", type=int, default=None, help="per dataset (api: 24 short ones; cli: 12)")
    ap.add_argument("--timeout", type=float, default=120.0, help="hard timeout of each run, s")
    ap.add_argument("--max-minutes", type=float, default=None, help="stop early after this long (the block says so)")
    ap.add_argument("--rng-seed", type=int, default=24)
    ap.add_argument("--out", type=Path, help="scratch directory (default: a fresh temporary one, deleted)")
    ap.add_argument("--append", type=Path, help="append the markdown block to this file")
    args = ap.parse_args()
    if not proctable.available():
        print("needs Linux /proc", file=sys.stderr)
        return 2
    from control.targets import Workspace
    from needle_mj.dataset import shard_name
    from needle_mj.experiments.pipeline.generate import GenerateError, GenerateSpec, generate

    n = args.insertions or (24 if args.mode == "api" else 12)
    workspace = Workspace(depth_min_m=0.005, depth_max_m=0.01) if args.mode == "api" else None
    spec = GenerateSpec.create("gelatin", seed=24, n_insertions=n, workspace=workspace)
    scratch = args.out or Path(tempfile.mkdtemp(prefix="soak-workers-"))
    if scratch.exists():
        shutil.rmtree(scratch)
    scratch.mkdir(parents=True)
    ref, out = scratch / "uninterrupted", scratch / "killed"
    load0 = Path("/proc/loadavg").read_text().split()[:3]
    started = dt.datetime.now(dt.timezone.utc)
    generate(spec, ref, workers=1)
    reference = files(ref)
    t_run = time.perf_counter()
    generate(spec, scratch / "timing", workers=2)  # how long a clean 2-worker run takes here
    run_s = time.perf_counter() - t_run
    shutil.rmtree(scratch / "timing")
    cmd = [sys.executable, "-m", "needle_mj.cli", "generate", "--tissue", "gelatin", "--insertions", str(n), "--seed", "24",
           "--out", str(out), "--workers", "2"]

    rng = random.Random(args.rng_seed)
    c = dict(runs=0, kills=0, hangs=0, one_line=0, completed=0, datasets=0, identical=0, bad_message=0, bad_prefix=0,
             named_on_disk=0, leftovers=0, missed=0, completed_after_kill=0)
    by_phase = {p: 0 for p in PHASES}
    durations: list[float] = []
    soak_t0 = time.perf_counter()
    stopped_early = False
    while c["kills"] < args.kills:
        if args.max_minutes is not None and time.perf_counter() - soak_t0 > 60 * args.max_minutes:
            stopped_early = True
            break
        phase = PHASES[c["runs"] % 4]
        c["runs"] += 1
        have = n_shards(out)
        killer = Killer(rng, phase, os.getpid(), out, n - have, start_s=min(1.0, run_s / 2), shard_s=run_s / 3)
        err_line, hung = None, False
        r0 = time.perf_counter()
        if args.mode == "api":
            def alarm(*_):
                raise Hang()

            old = signal.signal(signal.SIGALRM, alarm)
            killer.start()
            signal.setitimer(signal.ITIMER_REAL, args.timeout)
            try:
                generate(spec, out, workers=2)
            except GenerateError as e:
                err_line = str(e)
            except Hang:
                hung = True
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
                signal.signal(signal.SIGALRM, old)
                killer.stop()
            left = pool_worker_pids(os.getpid()) + [k for k in child_pids(os.getpid()) if not is_alive(k)]
        else:
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            killer.driver = proc.pid
            killer.start()
            try:
                _, stderr = proc.communicate(timeout=args.timeout)
            except subprocess.TimeoutExpired:
                hung = True
                proc.kill()
                _, stderr = proc.communicate()
            killer.stop()
            lines = [ln for ln in stderr.splitlines() if ln.strip()]
            if proc.returncode != 0 and not hung:
                err_line = lines[0].removeprefix("error: ") if len(lines) == 1 and lines[0].startswith("error: ") else "\n".join(lines)
            time.sleep(0.05)
            left = [k for k in killer.seen if is_alive(k)]
        durations.append(time.perf_counter() - r0)
        for k in left:  # never leave them running, whatever the outcome
            os.kill(k, signal.SIGKILL)
        c["leftovers"] += len(left)
        c["hangs"] += hung
        if killer.killed is None:
            c["missed"] += 1  # the run ended before its kill point
        else:
            c["kills"] += 1
            by_phase[phase] += 1
        on_disk = files(out)
        if any(reference.get(k) != v for k, v in on_disk.items()):
            c["bad_prefix"] += 1
        if err_line is not None:
            m = DIED.fullmatch(err_line)
            if m and killer.killed is not None:
                c["one_line"] += 1
                if any((out / "data" / shard_name(int(i))).exists() for i in m.group(1).split(", ")):
                    c["named_on_disk"] += 1
            else:
                c["bad_message"] += 1
                print(f"run {c['runs']} ({phase}): {err_line!r}", file=sys.stderr)
        elif not hung:
            c["completed"] += 1
            c["completed_after_kill"] += killer.killed is not None
        if n_shards(out) == n and err_line is None and not hung:
            c["datasets"] += 1
            c["identical"] += on_disk == reference
            shutil.rmtree(out)
        if c["runs"] % 50 == 0:
            print(f"{c['runs']} runs, {c['kills']} kills, {c['hangs']} hangs, {time.perf_counter() - soak_t0:.0f} s", file=sys.stderr)
    soak_s = time.perf_counter() - soak_t0
    load1 = Path("/proc/loadavg").read_text().split()[:3]
    ok = (c["hangs"] == 0 and c["leftovers"] == 0 and c["bad_message"] == 0 and c["bad_prefix"] == 0
          and c["named_on_disk"] == 0 and c["identical"] == c["datasets"])
    durations.sort()
    command = f"nice {Path(sys.executable).name} benchmarks/soak_workers.py " + " ".join(sys.argv[1:])
    block = "\n".join([
        f"### Soak: pool workers of `generate --workers 2` killed with SIGKILL ({args.mode}; {'PASS' if ok else 'FAIL'})",
        "",
        f"- Machine: {platform.node()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, {platform.system()} {platform.release()}",
        f"- Date: {started:%Y-%m-%d %H:%M} UTC; /proc/loadavg {' '.join(load0)} at the start, {' '.join(load1)} at the end",
        f"- Command: `{command}`",
        f"- {c['kills']} worker kills"
        + (f" (stopped by --max-minutes {args.max_minutes:g} before the {args.kills} asked for)" if stopped_early else "")
        + f" in {c['runs']} runs ({', '.join(f'{p} {k}' for p, k in by_phase.items())}; "
        f"{c['missed']} runs ended before their kill point), {soak_s:.0f} s in all; each run's wall time: median "
        f"{durations[len(durations) // 2]:.2f} s, max {durations[-1]:.2f} s (hard timeout {args.timeout:g} s); "
        f"a clean 2-worker run of {n} insertions: {run_s:.2f} s",
        f"- Hangs: {c['hangs']}. One-line 'a worker died' errors: {c['one_line']}; other messages: {c['bad_message']}; "
        f"named insertions found on disk: {c['named_on_disk']}; runs that completed: {c['completed']} "
        f"({c['completed_after_kill']} after a kill whose victim held no job)",
        f"- Workers or zombies left after a run: {c['leftovers']}; runs that left anything but whole shards of the "
        f"uninterrupted dataset: {c['bad_prefix']}; datasets completed by resuming: {c['datasets']}, byte-identical: "
        f"{c['identical']}",
        "",
    ])
    print(block)
    if args.append:
        with args.append.open("a") as f:
            f.write("\n" + block)
    if args.out is None:
        shutil.rmtree(scratch)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
