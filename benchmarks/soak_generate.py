"""Soak test of `needle-mj generate` (issue 14): N insertions through `generate --workers K`,
killed with SIGKILL at random moments and restarted until it finishes, then compared byte
for byte with an uninterrupted run.

    nice python benchmarks/soak_generate.py --out /tmp/soak                 # 2,000 gelatin, 2 workers
    python benchmarks/soak_generate.py --out DIR --insertions 200 --kills 3 --seed 0 --results FILE.md

Each run is the real command line (`python -m needle_mj.cli generate ...`) in a subprocess.
The kill hits the driver only (`kill -9 PID`), as a crash or an OOM kill would; after each
kill the script checks, through /proc, that the driver's pool workers exit by themselves
(they poll their parent) and counts any that outlive it (then kills them, so that nothing
is left running). At the end it checks that:
- the killed-and-resumed dataset is byte-identical to the uninterrupted one (every file);
- no temporary file of a shard write is left in data/;
- no worker outlived its driver.
It prints a markdown block (machine, date, command, load, outcome) and writes it to
--results if given. Nothing here is a test: it runs for minutes. Linux only (/proc).
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from needle_mj import proctable
from needle_mj.proctable import child_pids, is_alive, pool_worker_pids


def generate_cmd(out: Path, args) -> list[str]:
    return [sys.executable, "-m", "needle_mj.cli", "generate", "--tissue", args.tissue, "--insertions", str(args.insertions),
            "--seed", str(args.seed), "--out", str(out), "--workers", str(args.workers)]


def n_shards(out: Path) -> int:
    return len(list((out / "data").glob("insertion_*.parquet"))) if (out / "data").is_dir() else 0


def files(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="scratch directory (made fresh; deleted with --clean)")
    ap.add_argument("--insertions", type=int, default=2000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="dataset seed")
    ap.add_argument("--tissue", default="gelatin")
    ap.add_argument("--kills", type=int, default=8, help="at most this many kills (fewer if the run finishes first)")
    ap.add_argument("--kill-after", type=float, nargs=2, default=(0.0, 20.0), metavar=("MIN_S", "MAX_S"),
                    help="each kill comes a uniform random time after the (re)started run wrote its first shard")
    ap.add_argument("--rng-seed", type=int, default=14, help="seed of the kill times")
    ap.add_argument("--results", type=Path, help="also write the markdown block here")
    ap.add_argument("--clean", action="store_true", help="delete both datasets at the end")
    args = ap.parse_args()
    if not proctable.available():
        print("needs Linux /proc", file=sys.stderr)
        return 2
    rng = random.Random(args.rng_seed)
    if args.out.exists():
        shutil.rmtree(args.out)
    args.out.mkdir(parents=True)
    ref, soak = args.out / "uninterrupted", args.out / "killed"
    load0 = os.getloadavg()
    started = dt.datetime.now(dt.timezone.utc)

    t0 = time.perf_counter()
    res = subprocess.run(generate_cmd(ref, args), capture_output=True, text=True)
    ref_s = time.perf_counter() - t0
    if res.returncode != 0:
        print(res.stderr, file=sys.stderr)
        return 1

    kills, orphans, restarts, at_kill = 0, 0, 0, []
    t0 = time.perf_counter()
    while True:
        proc = subprocess.Popen(generate_cmd(soak, args), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        restarts += 1
        have = n_shards(soak)
        workers: set[int] = set()
        # the clock of a kill starts once this start has written a shard of its own, so that
        # every kill lands mid-run (on a loaded machine the start-up alone can take seconds)
        while proc.poll() is None and n_shards(soak) <= have:
            workers |= set(child_pids(proc.pid)) | set(pool_worker_pids(proc.pid))
            time.sleep(0.05)
        deadline = time.monotonic() + (rng.uniform(*args.kill_after) if kills < args.kills else float("inf"))
        while proc.poll() is None and time.monotonic() < deadline:
            workers |= set(child_pids(proc.pid)) | set(pool_worker_pids(proc.pid))
            time.sleep(0.05)
        if proc.poll() is not None:
            err = proc.stderr.read()
            if proc.returncode != 0:
                print(f"run {restarts} failed (exit {proc.returncode}): {err.strip()}", file=sys.stderr)
                return 1
            break
        workers |= set(child_pids(proc.pid)) | set(pool_worker_pids(proc.pid))
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        proc.stderr.close()
        kills += 1
        at_kill.append(n_shards(soak))
        grace = time.monotonic() + 15
        while any(is_alive(w) for w in workers) and time.monotonic() < grace:
            time.sleep(0.1)
        left = [w for w in workers if is_alive(w)]
        orphans += len(left)
        for w in left:  # never leave them running, whatever the outcome
            os.kill(w, signal.SIGKILL)
    soak_s = time.perf_counter() - t0
    a, b = files(ref), files(soak)
    identical = a == b
    stale = [p.name for p in (soak / "data").iterdir() if p.name.startswith(".")]
    load1 = os.getloadavg()
    ok = identical and not stale and orphans == 0 and kills > 0
    cmd = f"nice {Path(sys.executable).name} benchmarks/soak_generate.py " + " ".join(sys.argv[1:])
    block = "\n".join([
        f"### Soak: `generate --workers {args.workers}` killed with SIGKILL and resumed ({'PASS' if ok else 'FAIL'})",
        "",
        f"- Machine: {platform.node()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, {platform.system()} {platform.release()}",
        f"- Date: {started:%Y-%m-%d %H:%M} UTC; load average {load0[0]:.1f} at the start, {load1[0]:.1f} at the end (shared machine)",
        f"- Command: `{cmd}`",
        f"- Uninterrupted run: {args.insertions} {args.tissue} insertions (seed {args.seed}) in {ref_s:.0f} s",
        f"- Killed run: {kills} kill -9 of the driver, each a uniform {args.kill_after[0]:g}–{args.kill_after[1]:g} s "
        "after that start's first new shard, "
        f"{restarts} starts, {soak_s:.0f} s in all; shards on disk at each kill: {', '.join(map(str, at_kill)) or '–'}",
        f"- Outcome: {len(b)} files, byte-identical to the uninterrupted run: {'yes' if identical else 'NO'}"
        + ("" if identical else f" ({len(set(a) ^ set(b))} names differ, "
                                  f"{sum(a[k] != b[k] for k in set(a) & set(b))} contents differ)")
        + f"; stale temporaries left: {len(stale)}; pool workers that outlived a killed driver: {orphans}",
        "",
    ])
    print(block)
    if args.results:
        args.results.parent.mkdir(parents=True, exist_ok=True)
        args.results.write_text(block)
    if args.clean:
        shutil.rmtree(args.out)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
