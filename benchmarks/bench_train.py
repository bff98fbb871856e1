"""`train`'s two costs, old tree against new tree in one run (issue 22): seconds per LSTM epoch
and the wall time of the EKF's Q grid, on a dataset you give (paper size: 270 insertions, the
240/30 split).

    .venv/bin/python benchmarks/bench_train.py DATASET --old-tree DIR [--epochs 6] [--ekf-insertions 60]

DIR is an extracted older tree (`git archive COMMIT | tar -x -C DIR`). Each measurement runs in a
fresh subprocess with `PYTHONPATH=<tree>` first, so it imports that tree's packages; the trees
alternate (old, new, old, new). Per tree:
- lstm: `train_member` of member 0 for `--epochs` epochs with one torch thread (s per epoch);
- ekf: the Q grid on the first `--ekf-insertions` training insertions, as `train` runs it: the old
  tree in this process (`tune_ekf`), the new one on the worker processes (`BackgroundTune`).
The machine's load is printed with the figures. Nothing here is a test.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def worker(dataset: str, epochs: int, n_ekf: int, what: str) -> dict:
    import estimation.training as T
    from estimation.lstm import Architecture, features_from_columns

    ds, ins = T.load(dataset)
    ids = [int(c["insertion"][0]) for c in ins]
    fold = T.split_folds(ids, 0)[0]
    out: dict = {"tree": str(Path(T.__file__).parents[1])}
    if what == "lstm":
        s = T.TrainSettings(max_epochs=epochs, patience=epochs + 1, threads=1, tune_ekf=False)
        X = [features_from_columns(c) for c in ins]
        Y = T.training_targets(ins)
        t0 = time.perf_counter()
        with T.torch_determinism(1):
            m = T.train_member(Architecture(), s, X, Y, ids, fold["train"], fold["val"], 0)
        out.update(s_per_epoch=(time.perf_counter() - t0) / m.epochs, val_rmse=m.val_rmse)
    else:
        train = set(fold["train"])
        sel = [c for c in ins if int(c["insertion"][0]) in train][:n_ekf]
        t0 = time.perf_counter()
        if hasattr(T, "BackgroundTune"):
            from needle_mj.workers import usable_cpus

            rec, _ = T.BackgroundTune(sel, ds.manifest, "roll", None, workers=usable_cpus()).wait()
        else:
            rec = T.tune_ekf(sel, ds.manifest)
        out.update(ekf_wall_s=time.perf_counter() - t0, best=rec["params"], best_rmse=rec["best_rmse"])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--old-tree", required=True)
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--ekf-insertions", type=int, default=60)
    ap.add_argument("--worker", nargs=2, metavar=("TREE", "WHAT"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        print(json.dumps(worker(a.dataset, a.epochs, a.ekf_insertions, a.worker[1])))
        return 0
    trees = {"old": Path(a.old_tree).resolve(), "new": REPO}
    print("load at start:", os.getloadavg())
    res: dict = {}
    for what in ("lstm", "ekf"):
        for label, tree in trees.items():
            env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"}
            p = subprocess.run([sys.executable, __file__, a.dataset, "--old-tree", a.old_tree, "--epochs", str(a.epochs),
                                "--ekf-insertions", str(a.ekf_insertions), "--worker", str(tree), what],
                               capture_output=True, text=True, env=env, cwd="/tmp")
            if p.returncode:
                sys.stderr.write(p.stderr)
                return 1
            r = json.loads(p.stdout.strip().splitlines()[-1])
            if Path(r["tree"]).resolve() != tree:
                raise SystemExit(f"{label}: imported {r['tree']}, not {tree}")
            res[(label, what)] = r
            print(label, what, {k: v for k, v in r.items() if k != "tree"}, "load", os.getloadavg(), flush=True)
    lo, ln = res[("old", "lstm")]["s_per_epoch"], res[("new", "lstm")]["s_per_epoch"]
    eo, en = res[("old", "ekf")]["ekf_wall_s"], res[("new", "ekf")]["ekf_wall_s"]
    print(f"| LSTM s/epoch | {lo:.3f} | {ln:.3f} | {lo / ln:.2f}× |")
    print(f"| EKF Q grid wall s ({a.ekf_insertions} insertions) | {eo:.1f} | {en:.1f} | {eo / en:.2f}× |")
    print("same EKF choice:", res[("old", "ekf")]["best"] == res[("new", "ekf")]["best"])
    print("load at end:", os.getloadavg())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
