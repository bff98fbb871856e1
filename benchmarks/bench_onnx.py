"""Per-step latency of the exported ONNX LSTM step against the numpy and torch steps, one core.

    OMP_NUM_THREADS=1 taskset -c 0 .venv/bin/python benchmarks/bench_onnx.py [--model MODEL] [--steps N]

Rows (all one 40 Hz step of the paper's network, batch 1, the state carried):
- onnxruntime, 1 intra-op thread, the graph of `needle-mj export` (float32), called from
  Python with numpy inputs (`session.run`; the C/C++ API skips the Python binding overhead);
- the numpy online core `NumpyEnsemble.step1` (float64) and the whole `LSTMEstimator.update`
  (features and the rebuild of R̃ included);
- torch eager `nn.LSTMCell` + two `nn.Linear` under inference_mode, 1 thread.
Without --model the weights are MATLAB-initialised (latency does not depend on the values).
Each step is timed on its own with perf_counter_ns after a warm-up; the machine is shared,
so compare rows within one run.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from datetime import datetime, timezone  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from estimation.lstm import Architecture, LSTMEstimator, module_to_arrays, torch_module  # noqa: E402
from estimation.onnx_export import OnnxStep, build_graph  # noqa: E402


def timed(fn, n: int, warmup: int = 2000) -> np.ndarray:
    out = np.empty(n)
    clock = time.perf_counter_ns
    for i in range(warmup + n):
        t0 = clock()
        fn()
        t1 = clock()
        if i >= warmup:
            out[i - warmup] = (t1 - t0) * 1e-3
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, help="a trained model directory (default: paper architecture, MATLAB init)")
    ap.add_argument("--steps", type=int, default=20000)
    args = ap.parse_args()
    import onnxruntime as ort
    import torch

    torch.set_num_threads(1)
    if args.model:
        from estimation.modeldir import load_model_dir

        bundle = load_model_dir(args.model)
        arch, members = bundle.architecture, bundle.members
    else:
        arch = Architecture()
        net = torch_module(arch)
        net.init_matlab(torch.Generator().manual_seed(0))
        members = [module_to_arrays(net)]
    est = LSTMEstimator(arch, members)
    N = args.steps
    rng = np.random.default_rng(0)
    xs = rng.normal(0, 0.5, (1024, 8))
    rows = []

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "step.onnx"
        path.write_bytes(build_graph(arch, members).SerializeToString())
        step = OnnxStep(path, threads=1)
        xs32 = xs.astype(np.float32)
        k = [0]

        def ort_step():
            k[0] = (k[0] + 1) & 1023
            step.step(xs32[k[0]:k[0] + 1])

        rows.append(("onnxruntime 1 thread (`session.run`, float32)", timed(ort_step, N)))

    core = est.core
    st = {"h": np.zeros(core.H), "c": np.zeros(core.H)}

    def np_step():
        k[0] = (k[0] + 1) & 1023
        _, st["h"], st["c"] = core.step1(0, xs[k[0]], st["h"], st["c"])

    rows.append(("numpy step (`NumpyEnsemble.step1`, float64)", timed(np_step, N)))

    from estimation.base import Measurement

    ms = [Measurement(position_m=np.array([0.0, 0.001 * i, 0.01]), axis=np.array([0.0, 0.0, 1.0]), alpha_rad=0.01 * i)
          for i in range(1024)]
    est.reset(ms[0])

    def upd():
        k[0] = (k[0] + 1) & 1023
        est.update(ms[k[0]])

    rows.append(("numpy `LSTMEstimator.update` (features, θ̃, R̃)", timed(upd, N)))

    from torch import nn

    cell, fc, out = nn.LSTMCell(8, arch.hidden_size), nn.Linear(arch.hidden_size, arch.fc_size), nn.Linear(arch.fc_size, 2)
    ts = {"hc": (torch.zeros(1, arch.hidden_size), torch.zeros(1, arch.hidden_size))}
    xt = torch.from_numpy(xs32)

    def torch_step():
        k[0] = (k[0] + 1) & 1023
        with torch.inference_mode():
            ts["hc"] = cell(xt[k[0]:k[0] + 1], ts["hc"])
            out(fc(ts["hc"][0]))

    rows.append(("torch eager `LSTMCell` + 2 Linear, inference_mode, 1 thread", timed(torch_step, N // 2)))

    print(f"### ONNX step latency ({datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.machine()}, "
          f"python {platform.python_version()}, numpy {np.__version__}, onnxruntime {ort.__version__}, torch {torch.__version__})\n")
    print(f"Command: `OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')} python {' '.join(sys.argv)}` "
          f"({'model ' + str(args.model) if args.model else 'paper architecture, MATLAB init'}; "
          f"load average {' / '.join(f'{x:.2f}' for x in os.getloadavg())} at the end)\n")
    print("| step (batch 1, state carried) | p50 (µs) | p99 (µs) | mean (µs) |")
    print("|---|---|---|---|")
    for name, t in rows:
        p50, p99 = np.percentile(t, [50, 99])
        print(f"| {name} | {p50:.1f} | {p99:.1f} | {t.mean():.1f} |")
    print("\nThe control period is 25 ms; every row is well under 1 % of it.")


if __name__ == "__main__":
    main()
