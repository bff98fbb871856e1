"""Simulation speed and physics validation figures for benchmarks/RESULTS.md.

    OMP_NUM_THREADS=1 taskset -c 0 .venv/bin/python benchmarks/bench_sim.py

Prints markdown: (1) simulated seconds per wall second for one default steering-like
insertion (60 mm, 481 control periods) on one core, per preset; (2) cost versus the number
of links N, as a ratio to the default N within the same run; (3) the mechanics validation
errors against the closed forms; (4) lag statistics |θ − α| per preset.
Timings are medians over repeats; the machine is noisy, so compare ratios within a run.
"""

from __future__ import annotations

import platform
import statistics
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from needle_mj import constants as C  # noqa: E402
from needle_mj.config import NeedleParams  # noqa: E402
from needle_mj.experiments.pipeline.demo import lag_statistics, run_open_loop  # noqa: E402
from needle_mj.simulator import Simulator  # noqa: E402
from needle_mj.validation import (  # noqa: E402
    dead_band, measured_dead_band, rotate, steady_lag, straight_chain, tip_twist,
)


def realtime_factor(sim: Simulator, repeats: int = 5) -> float:
    rates = []
    for r in range(repeats):
        t0 = time.perf_counter()
        obs = run_open_loop(sim, seed=r, depth_m=0.06)
        wall = time.perf_counter() - t0
        rates.append((len(obs) - 1) * C.CONTROL_PERIOD_S / wall)
    return statistics.median(rates)


def main() -> None:
    print(f"### Simulation ({datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.processor() or platform.machine()}, "
          f"python {platform.python_version()})\n")
    print("Command: `OMP_NUM_THREADS=1 taskset -c 0 .venv/bin/python benchmarks/bench_sim.py`\n")
    print("| preset | N | simulated s / wall s (one insertion, one core) | budget |")
    print("|---|---|---|---|")
    for tissue in ("gelatin", "brain", "lung"):
        f = realtime_factor(Simulator(tissue))
        print(f"| {tissue} | {C.DEFAULT_N_LINKS} | {f:.0f}× | ≥ 200× |")

    print("\n| N | simulated s / wall s (gelatin) | cost relative to N = 16 |")
    print("|---|---|---|")
    base = None
    for n in (8, 16, 24, 32, 48, 64):
        f = realtime_factor(Simulator("gelatin", needle=NeedleParams(n_links=n)), repeats=3)
        base = base or (f if n == 16 else None)
        rel = "" if base is None else f"{base / f:.2f}×"
        print(f"| {n} | {f:.0f}× | {rel} |")

    print("\n| validation (uniform rod, N = 16) | closed form | simulated | error |")
    print("|---|---|---|---|")
    needle = NeedleParams()
    for m_f, speed in ((1.5e-3, 1.0), (4e-3, 2 * np.pi)):
        chain = straight_chain(needle, m_f)
        exp = steady_lag(m_f, needle)
        rows = rotate(chain, speed, 2 * exp / speed + 0.6)
        got = rows[-1, 0] - rows[-1, 1]
        print(f"| steady lag, m_f={m_f:g} N·m/m, {speed:.2f} rad/s | {np.degrees(exp):.2f}° | {np.degrees(got):.2f}° | {100 * (got / exp - 1):+.2f} % |")
        after = rotate(chain, -speed, 1.5 * dead_band(m_f, needle) / speed)
        db = measured_dead_band(rows, after, 1e-3 * dead_band(m_f, needle))
        exp_db = dead_band(m_f, needle)
        print(f"| dead band, m_f={m_f:g} N·m/m, {speed:.2f} rad/s | {np.degrees(exp_db):.2f}° | {np.degrees(db):.2f}° | {100 * (db / exp_db - 1):+.2f} % |")
    chain = straight_chain(needle, 0.0)
    chain.apply_tip_torque(5e-4)
    rows = rotate(chain, 0.0, 0.5)
    exp = tip_twist(5e-4, needle)
    got = rows[-1, 1] - rows[-1, 0]
    print(f"| frictionless twist, T=5e-4 N·m | {np.degrees(exp):.3f}° | {np.degrees(got):.3f}° | {100 * (got / exp - 1):+.3f} % |")

    print("\n| preset | mean \\|θ−α\\| | p95 | max | reversals / insertion |")
    print("|---|---|---|---|---|")
    for tissue in ("gelatin", "brain", "lung"):
        s = lag_statistics(Simulator(tissue), list(range(20)))
        print(f"| {tissue} | {np.degrees(s.mean_rad):.1f}° | {np.degrees(s.p95_rad):.1f}° | {np.degrees(s.max_rad):.1f}° | {s.reversals_per_insertion:.1f} |")
    print("\n(20 steering-like open-loop insertions to 60 mm per preset: ±2π rad/s with reversals every 0.3–0.9 s, 5 mm/s.)")


if __name__ == "__main__":
    main()
