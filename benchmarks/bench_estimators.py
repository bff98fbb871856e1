"""Per-update latency of the estimators on one core, for benchmarks/RESULTS.md.

    OMP_NUM_THREADS=1 taskset -c 0 .venv/bin/python benchmarks/bench_estimators.py [--model MODEL] [--updates N]

One "update" is what the control loop pays each 25 ms period: `Estimator.update(m)` with a
`Measurement` in and an `Estimate` (θ̃, p̃, R̃) out, features and the rebuild of R̃
included. The measurements replay a real simulated gelatin insertion (open-loop steering,
60 mm, 481 samples), cycled; each update is timed on its own with perf_counter_ns after a
warm-up, so p99 includes the machine's jitter (it is shared: compare within a run).

Rows: lstm (numpy online step, the estimator itself), its bare numpy LSTM step, the same
network stepped in torch eager (inference_mode, for reference), an ensemble of 3, the EKF
(one insertion: its compiled step at a batch of one), the same EKF over 30 insertions in
lockstep (cost per insertion), the torsion-aware filter (one insertion, and vectorised over 30), and rigid.
Budgets: ≤ 50 µs (lstm) and ≤ 100 µs (ekf, torsion) at p99.
Without --model the LSTM has the paper's architecture with MATLAB-initialised weights (the
latency does not depend on the values).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before numpy/torch load their thread pools
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from datetime import datetime, timezone  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from estimation.base import Measurement, RigidEstimator  # noqa: E402
from estimation.ekf import EKFEstimator, EKFParams  # noqa: E402
from estimation.lstm import Architecture, LSTMEstimator, module_to_arrays, torch_module  # noqa: E402
from needle_mj.experiments.pipeline.demo import run_open_loop  # noqa: E402
from needle_mj.simulator import Simulator  # noqa: E402


def replay() -> list[Measurement]:
    sim = Simulator("gelatin")
    return [Measurement.from_observation(o) for o in run_open_loop(sim, seed=0, depth_m=0.06)]


def time_updates(reset, update, ms: list[Measurement], n_updates: int, warmup: int = 2000) -> np.ndarray:
    """Latency (µs) of each of n_updates calls update(m), cycling through the insertion."""
    out = np.empty(n_updates)
    clock = time.perf_counter_ns
    k = 0
    reset(ms[0])
    for i in range(warmup + n_updates):
        k += 1
        if k == len(ms):
            reset(ms[0])
            k = 1
        m = ms[k]
        t0 = clock()
        update(m)
        t1 = clock()
        if i >= warmup:
            out[i - warmup] = (t1 - t0) * 1e-3
    return out


def paper_members(arch: Architecture) -> list[dict[str, np.ndarray]]:
    import torch

    out = []
    for k in range(arch.n_members):
        m = torch_module(arch)
        m.init_matlab(torch.Generator().manual_seed(k))
        out.append(module_to_arrays(m))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, help="a trained model directory (default: the paper's architecture)")
    ap.add_argument("--updates", type=int, default=20000)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    ms = replay()
    N = args.updates
    rows: list[tuple[str, np.ndarray, str]] = []

    if args.model:
        lstm = LSTMEstimator.from_model_dir(args.model)
    else:
        arch = Architecture()
        lstm = LSTMEstimator(arch, paper_members(arch))
    rows.append(("lstm (numpy online, `update`)", time_updates(lstm.reset, lstm.update, ms, N), "≤ 50 µs"))

    core = lstm.core
    x = np.zeros(8)
    st = {"h": np.zeros(core.H), "c": np.zeros(core.H)}

    def bare(m):
        _, st["h"], st["c"] = core.step1(0, x, st["h"], st["c"])

    rows.append(("lstm bare numpy step (no features, no R̃)", time_updates(lambda m: None, bare, ms, N), "–"))

    net = torch_module(lstm.arch)
    net.eval()
    tstate = {"s": None}
    xt = torch.zeros(1, 1, 8)

    def torch_step(m):
        with torch.inference_mode():
            _, tstate["s"] = net(xt, tstate["s"])

    rows.append(("lstm torch eager step, nn.LSTM module (reference)", time_updates(lambda m: tstate.update(s=None), torch_step, ms, N // 4), "–"))

    arch3 = lstm.arch.model_copy(update={"n_members": 3})
    ens = LSTMEstimator(arch3, paper_members(arch3))
    rows.append(("lstm ensemble of 3 (numpy online)", time_updates(ens.reset, ens.update, ms, N // 2), "–"))

    ekf = EKFEstimator(EKFParams())
    rows.append(("ekf (one insertion: the compiled step at n = 1)", time_updates(ekf.reset, ekf.update, ms, N), "≤ 100 µs"))

    nb = 30
    batch = ekf.batch(nb)

    def b_reset(m):
        batch.reset([m] * nb)

    def b_update(m):
        batch.update([m] * nb)

    per = time_updates(b_reset, b_update, ms, N // 20, warmup=200) / nb
    rows.append((f"ekf compiled over {nb} insertions (per insertion)", per, "–"))

    from estimation.torsion_aware import TorsionEstimator, TorsionParams

    tor = TorsionEstimator(TorsionParams.from_preset("gelatin"))
    rows.append(("torsion (8-element shaft model + 7-state EKF)", time_updates(tor.reset, tor.update, ms, N), "≤ 100 µs"))
    tbatch = tor.batch(nb)
    per = time_updates(lambda m: tbatch.reset([m] * nb), lambda m: tbatch.update([m] * nb), ms, N // 20, warmup=200) / nb
    rows.append((f"torsion vectorised over {nb} insertions (per insertion)", per, "–"))

    rigid = RigidEstimator()
    rows.append(("rigid (θ̃ = α)", time_updates(rigid.reset, rigid.update, ms, N // 2), "–"))

    print(f"### Estimator latency ({datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, "
          f"{platform.processor() or platform.machine()}, python {platform.python_version()}, numpy {np.__version__}, "
          f"torch {torch.__version__})\n")
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else "?"
    print(f"Command: `{' '.join(['OMP_NUM_THREADS=' + os.environ.get('OMP_NUM_THREADS', '?'), 'python'] + sys.argv)}` "
          f"(CPU affinity {cpus}, torch threads {torch.get_num_threads()}; load average "
          f"{' / '.join(f'{x:.2f}' for x in os.getloadavg())} at the end)\n")
    print("One update = `Estimator.update(Measurement) → Estimate` per 25 ms control period, one core, "
          f"{N} timed updates replaying a simulated gelatin insertion.\n")
    print("| estimator | p50 (µs) | p99 (µs) | mean (µs) | budget at p99 | within |")
    print("|---|---|---|---|---|---|")
    for name, t, budget in rows:
        p50, p99 = np.percentile(t, [50, 99])
        ok = "–"
        if budget != "–":
            ok = "yes" if p99 <= float(budget.split()[1]) else "**no**"
        print(f"| {name} | {p50:.1f} | {p99:.1f} | {t.mean():.1f} | {budget} | {ok} |")
    print("\nThe control period is 25 ms: 50 µs is 0.2 % of it (docs/design.md: well under 1 %).")


if __name__ == "__main__":
    main()
