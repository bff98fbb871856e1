"""Batched simulation figures for benchmarks/RESULTS.md: single vs batched vs a plain
per-substep loop, cost against links N and insertions B, threads, the closed loop of
`generate`, and the estimators' batched updates.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_batch.py [--quick]

The script pins itself: every "one core" figure runs with CPU affinity {first CPU}, the
"2 threads" figures with the first two CPUs. Workload: steering-like open-loop insertions
(5 mm/s, ±2π rad/s with reversals every 0.3–0.9 s, 60 mm = 480 control periods, as
benchmarks/bench_sim.py), every insertion with its own seed. Simulated seconds per wall
second = insertions × periods × 25 ms / wall time. Each figure is the median of repeats,
and variants that are compared are interleaved within one run, so the ratios are the
figures to read on a shared machine; the load average is printed at the start and end.
Nothing here is a test: it measures (the bit-identity is checked by tests/ and, for the
replayed physics, asserted here).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before numpy loads its BLAS thread pool
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from datetime import datetime, timezone  # noqa: E402
from pathlib import Path  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from machine import cpu_model, load_average  # noqa: E402 (benchmarks/machine.py: this script's folder)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from needle_mj import constants as C  # noqa: E402
from needle_mj.batch import BatchSimulator  # noqa: E402
from needle_mj.config import NeedleParams  # noqa: E402
from needle_mj.experiments.pipeline.demo import steering_profile  # noqa: E402
from needle_mj.seeding import stream  # noqa: E402
from needle_mj.simulator import Simulator  # noqa: E402
from needle_mj.torsion import stick_slip_frictionloss  # noqa: E402

PERIODS = 480
T = C.CONTROL_PERIOD_S
V = C.INSERTION_SPEED_M_PER_S
CPUS = sorted(os.sched_getaffinity(0))


def pin(n: int) -> None:
    os.sched_setaffinity(0, set(CPUS[:n]))


def profiles(seeds) -> np.ndarray:
    return np.array([steering_profile(stream(s, "profile"), PERIODS) for s in seeds])


# ------------------------------------------------------------------------------ runners
def run_single(make, seeds, u2) -> float:
    """Wall seconds to run the insertions one after the other, each in one Simulator."""
    sim = make()
    t0 = time.perf_counter()
    for s, u in zip(seeds, u2):
        sim.reset(s)
        for k in range(PERIODS):
            sim.step(V, u[k])
    return time.perf_counter() - t0


def run_plain(make, seeds, u2) -> float:
    """The same, with the chain advanced by one Python `mj_step` call per substep and the
    friction written from Python before each (the Simulator's stick–slip path, for every
    preset): the plain per-step loop."""
    sim = make()
    ch = sim.chain

    def advance(u_roll, n_substeps):
        ch.data.ctrl[ch.act_id] = u_roll
        qvel = ch.data.qvel[ch.dofs]
        fs = ch.friction_state  # (the chain's public friction state; constant within the period)
        for _ in range(n_substeps):
            if fs.static_extra_nm.any():
                ch.model.dof_frictionloss[ch.dofs] = stick_slip_frictionloss(
                    fs.kinetic_nm, fs.static_extra_nm, qvel, fs.stick_velocity_rad_per_s)
            mujoco.mj_step(ch.model, ch.data)

    ch.advance = advance
    return run_single(lambda: sim, seeds, u2)


def run_batch(make, seeds, u2, nthread=1, bs=None) -> float:
    bs = bs or BatchSimulator([make() for _ in seeds], nthread=nthread)
    u1 = np.full(len(seeds), V)
    t0 = time.perf_counter()
    bs.reset(seeds)
    for k in range(PERIODS):
        bs.step(u1, u2[:, k])
    return time.perf_counter() - t0


def rate(n_insertions: int, wall: float) -> float:
    return n_insertions * PERIODS * T / wall


def interleave(fns: dict, repeats: int) -> dict[str, float]:
    """Median wall time of each variant, the variants run in turn `repeats` times."""
    walls: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            walls[k].append(f())
    return {k: statistics.median(v) for k, v in walls.items()}


# ------------------------------------------------------------------------------ sections
def section_presets(repeats: int, B: int) -> list[str]:
    pin(1)
    rows = [
        f"#### One core: single insertion, plain per-substep loop, batched (B = {B}); N = {C.DEFAULT_N_LINKS} links",
        "",
        "| preset | single: sim s / wall s | plain loop | batched, B = " + str(B) + " | batched / single | batched / plain | MuJoCo share of batched |",
        "|---|---|---|---|---|---|---|",
    ]
    for tissue in ("gelatin", "brain", "lung"):
        make = lambda t=tissue: Simulator(t)  # noqa: E731
        seeds1 = list(range(4))
        u1 = profiles(seeds1)
        seedsB = list(range(B))
        uB = profiles(seedsB)
        bs = BatchSimulator([make() for _ in seedsB])
        w = interleave({
            "single": lambda: run_single(make, seeds1, u1),
            "plain": lambda: run_plain(make, seeds1, u1),
            "batch": lambda: run_batch(make, seedsB, uB, bs=bs),
        }, repeats)
        f1, fp, fb = rate(len(seeds1), w["single"]), rate(len(seeds1), w["plain"]), rate(B, w["batch"])
        share = mujoco_share(bs, make, seedsB, uB)
        rows.append(f"| {tissue} | {f1:.0f}× | {fp:.0f}× | {fb:.0f}× | {fb / f1:.2f}× | {fb / fp:.2f}× | {100 * share:.0f} % |")
    rows += ["", "Budgets: single ≥ 200×, batched ≥ 500× on one core, batched ≥ 5× the plain loop. "
             "MuJoCo share: the fraction of the batched wall time spent inside `mujoco.batch.Batch.step` (the C physics).", ""]
    return rows


def mujoco_share(bs, make, seeds, u2) -> float:
    from mujoco.batch import Batch

    spent = [0.0]
    orig = Batch.step

    def timed(self, *a, **k):
        t0 = time.perf_counter()
        orig(self, *a, **k)
        spent[0] += time.perf_counter() - t0

    Batch.step = timed
    try:
        wall = run_batch(make, seeds, u2, bs=bs)
    finally:
        Batch.step = orig
    return spent[0] / wall


def section_physics(repeats: int, B: int) -> list[str]:
    """MuJoCo alone, with identical inputs: per-substep friction, damping and the drive
    command recorded from real gelatin insertions, replayed (a) by a Python loop over the
    insertions and substeps calling mj_step, (b) by one Batch.step per substep."""
    pin(1)
    from mujoco.batch import Batch

    sims = [Simulator("gelatin") for _ in range(B)]
    u = profiles(range(B))
    F = np.zeros((B, PERIODS, 3, sims[0].model.nv))
    D = np.zeros((B, PERIODS, sims[0].model.nv))
    for i, sim in enumerate(sims):
        ch = sim.chain
        rec = []
        orig = ch.advance

        def advance(u_roll, n, ch=ch, rec=rec):
            ch.data.ctrl[ch.act_id] = u_roll
            qvel = ch.data.qvel[ch.dofs]
            fs = []
            st = ch.friction_state
            for _ in range(n):
                if st.static_extra_nm.any():
                    ch.model.dof_frictionloss[ch.dofs] = stick_slip_frictionloss(
                        st.kinetic_nm, st.static_extra_nm, qvel, st.stick_velocity_rad_per_s)
                fs.append(ch.model.dof_frictionloss.copy())
                mujoco.mj_step(ch.model, ch.data)
            rec.append((np.array(fs), ch.model.dof_damping.copy()))

        ch.advance = advance
        sim.reset(i)
        for k in range(PERIODS):
            sim.step(V, u[i, k])
        ch.advance = orig
        for k, (fs, dm) in enumerate(rec):
            F[i, k], D[i, k] = fs, dm
    m = sims[0].model
    datas = [mujoco.MjData(m) for _ in range(B)]

    def loop():
        out = np.zeros((B, m.nq))
        t0 = time.perf_counter()
        for i, d in enumerate(datas):
            mujoco.mj_resetData(m, d)
            for k in range(PERIODS):
                m.dof_damping[:] = D[i, k]
                d.ctrl[0] = u[i, k]
                for s in range(3):
                    m.dof_frictionloss[:] = F[i, k, s]
                    mujoco.mj_step(m, d)
            out[i] = d.qpos
        loop.out = out
        return time.perf_counter() - t0

    def batched(nthread=1):
        b = Batch(m, B, nthread=nthread)
        fl, dm, ctrl = b.expand("dof_frictionloss"), b.expand("dof_damping"), b.bind("ctrl")
        t0 = time.perf_counter()
        b.reset(stage=mujoco.mjtStage.mjSTAGE_NONE)
        for k in range(PERIODS):
            dm[:] = D[:, k]
            ctrl[:, 0] = u[:, k]
            for s in range(3):
                fl[:] = F[:, k, s]
                b.step()
        batched.out = b.bind("qpos").copy()
        return time.perf_counter() - t0

    w = interleave({"loop": loop, "batch": batched}, repeats)
    assert np.array_equal(loop.out, batched.out), "replayed physics differs between the loop and the batch"
    per = lambda wall: wall / (B * PERIODS) * 1e6  # noqa: E731
    rows = [
        f"#### MuJoCo alone, one core: {B} recorded gelatin insertions replayed (identical inputs, bit-identical qpos)",
        "",
        "| stepping | µs per insertion-period (3 substeps) | sim s / wall s | vs loop |",
        "|---|---|---|---|",
        f"| Python loop, `mj_step` per substep | {per(w['loop']):.1f} | {rate(B, w['loop']):.0f}× | 1.00× |",
        f"| `mujoco.batch.Batch.step`, one call per substep for all {B} | {per(w['batch']):.1f} | {rate(B, w['batch']):.0f}× | {w['loop'] / w['batch']:.2f}× |",
    ]
    if len(CPUS) >= 2:
        pin(2)
        w2 = interleave({"b1": batched, "b2": lambda: batched(2)}, repeats)
        assert np.array_equal(loop.out, batched.out)
        rows.append(f"| the same, 2 threads (2 cores) | {per(w2['b2']):.1f} | {rate(B, w2['b2']):.0f}× | "
                    f"{w['loop'] / w['batch'] * w2['b1'] / w2['b2']:.2f}× |")
        pin(1)
    rows += ["", f"The ceiling on one core is {T * 1e6 / per(w['batch']):.0f}× real time: MuJoCo's own cost for the "
             "default needle, before any Python.", ""]
    return rows


def section_links(repeats: int, B: int) -> list[str]:
    pin(1)
    rows = [
        f"#### Cost against the number of links N (gelatin, one core; batched B = {B})",
        "",
        "| N | single: µs / period | batched: µs / insertion-period | single sim s / wall s | batched sim s / wall s | batched / single |",
        "|---|---|---|---|---|---|",
    ]
    for n in (8, 16, 32, 64):
        needle = NeedleParams(n_links=n)
        make = lambda needle=needle: Simulator("gelatin", needle=needle)  # noqa: E731
        s1, sB = list(range(2)), list(range(B))
        u1, uB = profiles(s1), profiles(sB)
        bs = BatchSimulator([make() for _ in sB])
        w = interleave({"single": lambda: run_single(make, s1, u1), "batch": lambda: run_batch(make, sB, uB, bs=bs)}, repeats)
        us1, usB = w["single"] / (2 * PERIODS) * 1e6, w["batch"] / (B * PERIODS) * 1e6
        rows.append(f"| {n} | {us1:.0f} | {usB:.0f} | {rate(2, w['single']):.0f}× | {rate(B, w['batch']):.0f}× | {us1 / usB:.2f}× |")
    return rows + [""]


def section_insertions(repeats: int, sizes) -> list[str]:
    rows = [
        f"#### Cost against the number of insertions B (gelatin, N = {C.DEFAULT_N_LINKS})",
        "",
        "| B | one core: µs / insertion-period | one core: sim s / wall s | 2 threads: µs / insertion-period | 2 threads: sim s / wall s | 2 threads / 1 |",
        "|---|---|---|---|---|---|",
    ]
    make = lambda: Simulator("gelatin")  # noqa: E731
    pin(1)
    single = interleave({"s": lambda: run_single(make, [0, 1], profiles([0, 1]))}, repeats)["s"]
    rows.append(f"| single Simulator | {single / (2 * PERIODS) * 1e6:.0f} | {rate(2, single):.0f}× | – | – | – |")
    for B in sizes:
        seeds = list(range(B))
        u = profiles(seeds)
        rep = max(1, repeats if B <= 32 else repeats // 2)
        b1 = BatchSimulator([make() for _ in seeds])
        pin(1)
        w1 = interleave({"b": lambda: run_batch(make, seeds, u, bs=b1)}, rep)["b"]
        cells = [f"{w1 / (B * PERIODS) * 1e6:.0f}", f"{rate(B, w1):.0f}×"]
        if len(CPUS) >= 2 and B >= 2:
            pin(2)  # first: MuJoCo's batch threads inherit the affinity they are created with
            b2 = BatchSimulator([make() for _ in seeds], nthread=2)
            w = interleave({"1": lambda: run_batch(make, seeds, u, bs=b1), "2": lambda: run_batch(make, seeds, u, bs=b2)}, rep)
            cells += [f"{w['2'] / (B * PERIODS) * 1e6:.0f}", f"{rate(B, w['2']):.0f}×", f"{w['1'] / w['2']:.2f}×"]
            pin(1)
        else:
            cells += ["–", "–", "–"]
        rows.append(f"| {B} | " + " | ".join(cells) + " |")
    return rows + ["", "2 threads: `BatchSimulator(nthread=2)` (MuJoCo's batch threads across the insertions; "
                   "the Python part stays on one thread).", ""]


def section_closed_loop(repeats: int, sizes) -> list[str]:
    """What `generate` does per worker: closed-loop insertions with the oracle, columns out."""
    from needle_mj.experiments.pipeline.generate import GenerateSpec, simulate_batch

    pin(1)
    n = max(sizes)
    spec = GenerateSpec.create("gelatin", seed=0, n_insertions=n)
    sims = [spec.simulator() for _ in range(n)]
    steps = {}

    def run(b):
        t0 = time.perf_counter()
        total = 0
        for k in range(0, n, b):
            out = simulate_batch(spec, list(range(k, min(n, k + b))), sims)
            total += sum(s.steps for _, s in out)
        steps[b] = total
        return time.perf_counter() - t0

    w = interleave({b: (lambda b=b: run(b)) for b in sizes}, repeats)
    rows = [
        f"#### Closed loop as in `generate` (gelatin, oracle in the loop, {n} insertions, one core; columns included)",
        "",
        "| insertions per batch | wall s | sim s / wall s | vs one at a time |",
        "|---|---|---|---|",
    ]
    for b in sizes:
        rows.append(f"| {b}{' (one at a time: the unbatched Simulator)' if b == 1 else ''} | {w[b]:.2f} | "
                    f"{steps[b] * T / w[b]:.0f}× | {w[1] / w[b]:.2f}× |")
    return rows + [""]


def section_estimators(B: int) -> list[str]:
    """Batched estimator updates per insertion (the single-update latencies are in
    benchmarks/bench_estimators.py)."""
    pin(1)
    from estimation.base import Measurement, OracleEstimator
    from estimation.ekf import EKFEstimator, EKFParams
    from estimation.lstm import Architecture, LSTMEstimator, weight_shapes

    sims = [Simulator("gelatin") for _ in range(B)]
    bs = BatchSimulator(sims)
    u = profiles(range(B))
    obs = [bs.reset(list(range(B)))]
    for k in range(PERIODS):
        obs.append(bs.step(np.full(B, V), u[:, k]))
    ms = [[Measurement.from_observation(o, with_6dof=True) for o in row] for row in obs]
    arch = Architecture()
    rng = np.random.default_rng(0)
    members = [{k: rng.normal(0, 0.1, s).astype(np.float32) for k, s in weight_shapes(arch).items()}]  # values do not matter
    rows = [
        f"#### Batched estimator updates (B = {B} insertions per call, one core; per insertion)",
        "",
        "| estimator | p50 µs / insertion | p99 µs / insertion |",
        "|---|---|---|",
    ]
    for name, batch in (("lstm (`LSTMBatch`)", LSTMEstimator(arch, members).batch(B)),
                        ("ekf (`EKFBatch`)", EKFEstimator(EKFParams()).batch(B)),
                        ("oracle (`OracleBatch`)", OracleEstimator().batch(B))):
        times = []
        for rep in range(4):
            batch.reset(ms[0])
            for k in range(1, len(ms)):
                t0 = time.perf_counter_ns()
                batch.update(ms[k])
                times.append((time.perf_counter_ns() - t0) / 1e3 / B)
        p50, p99 = np.percentile(times, [50, 99])
        rows.append(f"| {name} | {p50:.1f} | {p99:.1f} |")
    return rows + [""]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats and sizes (a smoke run, not figures)")
    ap.add_argument("--only", default="", help="comma-separated sections: presets,physics,links,insertions,closed,estimators")
    args = ap.parse_args()
    rep = 1 if args.quick else 3
    only = set(filter(None, args.only.split(",")))
    want = lambda s: not only or s in only  # noqa: E731
    start_load = load_average()
    out = [
        f"### Batched simulation ({datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC)",
        "",
        f"Machine: {os.cpu_count()} CPUs ({cpu_model()}); Python {platform.python_version()}, numpy {np.__version__}, "
        f"MuJoCo {mujoco.__version__}. Load average at start {start_load}.",
        f"Command: `OMP_NUM_THREADS=1 python benchmarks/bench_batch.py{' --quick' if args.quick else ''}"
        f"{' --only ' + args.only if args.only else ''}` (it pins itself: one-core rows on CPU {CPUS[0]}, "
        f"2-thread rows on CPUs {CPUS[:2]}). Medians of {rep} interleaved repeats.",
        "",
    ]
    B = 8 if args.quick else 32
    if want("presets"):
        out += section_presets(rep, B)
    if want("physics"):
        out += section_physics(rep, B)
    if want("links"):
        out += section_links(rep, B)
    if want("insertions"):
        out += section_insertions(rep, (1, 4, 16) if args.quick else (1, 2, 4, 8, 16, 32, 64, 128))
    if want("closed"):
        out += section_closed_loop(rep, (1, 8) if args.quick else (1, 4, 8, 16, 32))
    if want("estimators"):
        out += section_estimators(B)
    out.append(f"Load average at the end: {load_average()}.")
    pin(len(CPUS))
    print("\n".join(out))


if __name__ == "__main__":
    main()
