"""Closing figures of `needle-mj generate`: the paper's dataset (270 gelatin insertions,
seed 0) with 1 and 2 workers.

    python benchmarks/bench_generate.py                      # → /tmp/gel270, prints markdown
    python benchmarks/bench_generate.py --out DIR --insertions 270 --seed 0 --workers 1,2

Each worker count runs the real command line (`python -m needle_mj.cli generate ...`) in a
subprocess into its own fresh directory, timed from launch to exit. The first run's
directory is `--out` and is kept; the others must come out byte-identical to it and are
then deleted (`--keep` keeps them). The statistics come from the dataset's columns alone:
targeting error ‖tip(last) − target‖, |θ − α| over all samples, reversals of u_roll.

Nothing here is a test: it measures. The machine may be shared, so the load average at the
start is printed with the timings.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from machine import cpu_model  # benchmarks/machine.py: this script's folder


def _files(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}




def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/gel270"))
    ap.add_argument("--tissue", default="gelatin")
    ap.add_argument("--insertions", type=int, default=270)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts, e.g. 1,2")
    ap.add_argument("--keep", action="store_true", help="keep the datasets of the other worker counts")
    ap.add_argument("--noise-study", type=int, default=0, metavar="N",
                    help="also steer the first N insertions under four 6-DOF sensor-noise levels (in-process, nothing written)")
    args = ap.parse_args()
    counts = [int(k) for k in args.workers.split(",")]

    from needle_mj import __version__
    from needle_mj.dataset import read_dataset
    from needle_mj.experiments.pipeline.generate import dataset_stats

    outs = {k: args.out if j == 0 else args.out.with_name(f"{args.out.name}-w{k}") for j, k in enumerate(counts)}
    for d in outs.values():
        if d.exists():
            print(f"error: {d} exists; the benchmark times fresh runs only (remove it first)", file=sys.stderr)
            return 2
    load = os.getloadavg()
    walls: dict[int, float] = {}
    for k, d in outs.items():
        cmd = [sys.executable, "-m", "needle_mj.cli", "generate", "--tissue", args.tissue, "--insertions",
               str(args.insertions), "--seed", str(args.seed), "--out", str(d), "--workers", str(k)]
        t0 = time.perf_counter()
        res = subprocess.run(cmd, capture_output=True, text=True)
        walls[k] = time.perf_counter() - t0
        if res.returncode != 0:
            print(res.stderr, file=sys.stderr)
            return res.returncode
        print(f"workers={k}: {walls[k]:.1f} s", file=sys.stderr)

    reference = _files(outs[counts[0]])
    identical = all(_files(d) == reference for d in list(outs.values())[1:])
    if not args.keep:
        for d in list(outs.values())[1:]:
            shutil.rmtree(d)

    t0 = time.perf_counter()
    ds = read_dataset(args.out)
    read_s = time.perf_counter() - t0
    st = dataset_stats(ds)
    te_mm = st.targeting_error_m * 1e3
    sim_s = st.steps.sum() / 40.0
    deg = math.degrees
    w1 = walls.get(1)

    lines = [
        f"### `needle-mj generate` — {args.insertions} {args.tissue} insertions, seed {args.seed} (oracle in the loop)",
        "",
        f"Machine: {os.cpu_count()} cores, {cpu_model()}; load average at start {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} "
        f"(shared machine). needle-mj {__version__}, Python {platform.python_version()}.",
        f"Command: `needle-mj generate --tissue {args.tissue} --insertions {args.insertions} --seed {args.seed} --out {args.out} --workers K`. "
        f"Rerun (into directories that do not exist yet): `python benchmarks/bench_generate.py --out DIR"
        f"{f' --noise-study {args.noise_study}' if args.noise_study else ''}`.",
        "",
        "| quantity | value |",
        "|---|---|",
        f"| insertions / samples | {st.n_insertions} / {st.n_samples} ({sim_s:.0f} s simulated, {st.steps.mean():.0f} periods per insertion) |",
        f"| oracle targeting error, mean / median / max | {te_mm.mean():.3f} / {np.median(te_mm):.3f} / {te_mm.max():.3f} mm |",
        f"| insertions with targeting error < 1 mm | {int((te_mm < 1).sum())} of {st.n_insertions} ({100 * (te_mm < 1).mean():.1f} %) |",
        f"| targeting error p90 / p99 | {np.percentile(te_mm, 90):.3f} / {np.percentile(te_mm, 99):.3f} mm |",
        f"| \\|θ − α\\| mean / p95 / max (all samples) | {deg(st.lag_mean_rad):.1f} / {deg(st.lag_p95_rad):.1f} / {deg(st.lag_max_rad):.1f} ° |",
        f"| actuator reversals per insertion, mean / median / max | {st.reversals.mean():.1f} / {np.median(st.reversals):.0f} / {st.reversals.max()} |",
    ]
    for k in counts:
        speed = f", {w1 / walls[k]:.2f}× vs 1 worker" if w1 and k != 1 else ""
        lines.append(f"| wall time, {k} worker{'s' if k > 1 else ''} (launch to exit) | {walls[k]:.1f} s ({sim_s / walls[k]:.0f}× real time{speed}) |")
    lines += [
        f"| datasets of {', '.join(map(str, counts))} workers byte-identical | {'yes' if identical else 'NO'} |",
        f"| `read_dataset` of the result | {read_s:.2f} s |",
    ]
    if args.noise_study:
        lines += ["", *noise_study(args.tissue, args.seed, args.noise_study)]
    print("\n".join(lines))
    return 0 if identical else 1


def noise_study(tissue: str, seed: int, n: int) -> list[str]:
    """The same first n insertions (same targets, tissue draws and noise streams) steered with
    the oracle under four levels of 6-DOF tracker noise: what the noise does to the loop."""
    import math

    from needle_mj.config import load_tissue
    from needle_mj.experiments.pipeline.generate import GenerateSpec, simulate_insertion

    base = load_tissue(tissue).sensor_params()
    conditions = [
        (f"preset: {base.position_rms_6dof_m * 1e3:.2f} mm, {math.degrees(base.angle_rms_6dof_rad):.2f}° RMS white per sample", {}),
        (f"position 0.14 mm (Aurora jitter), angle {math.degrees(base.angle_rms_6dof_rad):.2f}°", {"position_rms_6dof_m": 0.14e-3}),
        (f"position 0, angle {math.degrees(base.angle_rms_6dof_rad):.2f}°", {"position_rms_6dof_m": 0.0}),
        ("noise-free", {"position_rms_6dof_m": 0.0, "angle_rms_6dof_rad": 0.0}),
    ]
    rows = [
        f"Oracle loop vs 6-DOF sensor noise: the first {n} insertions of seed {seed} in {tissue} (same targets and tissue draws)",
        "",
        "| 6-DOF noise | targeting error mean / median / max (mm) | < 1 mm | reversals / insertion |",
        "|---|---|---|---|",
    ]
    for label, change in conditions:
        spec = GenerateSpec.create(tissue, seed=seed, n_insertions=n, sensor=base.model_copy(update=change))
        sim = spec.simulator()
        summaries = [simulate_insertion(spec, i, sim)[1] for i in range(n)]
        te = np.array([s.targeting_error_m for s in summaries]) * 1e3
        rev = np.array([s.reversals for s in summaries])
        rows.append(f"| {label} | {te.mean():.3f} / {np.median(te):.3f} / {te.max():.3f} | {int((te < 1).sum())}/{n} | {rev.mean():.1f} |")
    return rows


if __name__ == "__main__":
    sys.exit(main())
