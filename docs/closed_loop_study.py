"""The closed-loop study behind docs/closed-loop.md: why the paper's EKF misses in the loop.

    .venv/bin/python docs/closed_loop_study.py --model runs/repro-full/model --trials 20 \
        --out runs/closed-loop-study

Paired trials (`needle_mj.experiments.evaluate.run_trial`: every estimator of a trial shares
its tissue realization, target, sensor noise and start-state draws) of the LSTM, the paper's
EKF, the better-informed EKF, θ = α and the oracle, and of EKF variants that change one piece
of knowledge at a time, in gelatin, brain and lung:
- H1, the EKF's knowledge: κ (gelatin-calibrated or the tissue's own), the roll's start (the
  tracker's first reading or the bevel's true roll) and the Q ranking (innovation likelihood
  or roll RMSE against the 6-DOF truth), both Q from the model's ekf.json;
- H4, the coil's mount: the same trials with the coil axis on the tangent (no tilt);
- H5, the start state: the same trials without the `[randomize]` draws.
Writes OUT/study.json (every trial row) and OUT/study.md (the tables with 95 % confidence
intervals of the mean and of the paired difference against the paper's EKF). Nothing here
is part of the package; it only calls its public API.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from estimation.ekf import EKFEstimator, load_params
from needle_mj.experiments.evaluate import EvaluateSpec, build_estimators, run_trial, trial_rows

TISSUES = ("gelatin", "brain", "lung")
SEEDS = {"gelatin": 1, "brain": 2, "lung": 3}  # reproduce's evaluation seeds


def ekf_variant(spec: EvaluateSpec, model: Path, *, kappa: str, start: str, q: str) -> EKFEstimator:
    """An EKF with one choice per piece of knowledge (see the module docstring)."""
    from estimation.training import ekf_params

    base = load_params(model / "ekf.json", objective=q)[0]
    k = spec.kappa_calibrated_per_m if kappa == "gelatin" else spec.kappa_nominal_per_m
    p = ekf_params(base, kappa_per_m=k, position_rms_m=spec.sensor.position_rms_5dof_m,
                   angle_rms_rad=spec.sensor.angle_rms_5dof_rad)
    return EKFEstimator(p.model_copy(update={"start_roll": "tracker" if start == "tracker" else "actuator"}))


def estimators_for(spec: EvaluateSpec, model: Path, with_variants: bool) -> dict:
    ests = dict(build_estimators(spec))
    if with_variants:
        # one piece of the paper's knowledge replaced by the informed one at a time
        ests["ekf κ=tissue"] = ekf_variant(spec, model, kappa="tissue", start="tracker", q="likelihood")
        ests["ekf start=bevel"] = ekf_variant(spec, model, kappa="gelatin", start="bevel", q="likelihood")
        ests["ekf Q=rmse"] = ekf_variant(spec, model, kappa="gelatin", start="tracker", q="rmse")
    return ests


def run(tissue: str, n: int, model: Path, *, randomize: bool = True, tilt: bool = True, variants: bool = True) -> list[dict]:
    spec = EvaluateSpec.create(tissue, seed=SEEDS[tissue], n_trials=n, estimators=("lstm", "ekf", "ekf-informed", "rigid", "oracle"),
                               model_dir=model, recordings=False, figures=False, randomize=randomize)
    if not tilt:
        spec = spec.model_copy(update={"sensor": spec.sensor.model_copy(update={"axis_tilt_rad": (0.0, 0.0)})})
    ests = estimators_for(spec, model, variants)
    rows = []
    for k in range(n):
        out = run_trial(spec, k, ests)
        for r in trial_rows(out):
            rows.append({key: r[key] for key in ("trial", "estimator", "targeting_error_m", "tracker_frame_error_m",
                                                  "mean_angular_error_rad", "reversals", "mean_abs_lag_rad", "collisions")})
    return rows


def ci95(x: np.ndarray) -> tuple[float, float]:
    """Mean and the half-width of its 95 % t-interval (normal quantile above 30 trials)."""
    from scipy import stats

    x = np.asarray(x, dtype=float)
    if len(x) < 2:
        return float(x.mean()), float("nan")
    return float(x.mean()), float(stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x)))


def table(rows: list[dict], title: str) -> list[str]:
    names = list(dict.fromkeys(r["estimator"] for r in rows))
    by = {n: sorted((r for r in rows if r["estimator"] == n), key=lambda r: r["trial"]) for n in names}
    ref = np.array([r["targeting_error_m"] for r in by["ekf"]]) * 1e3
    L = [f"#### {title}", "",
         "| estimator | targeting mean ± 95 % CI (mm) | median | max | EM-tracker frame mean (mm) | paired Δ vs ekf (mm) | mean Ω (deg) | reversals |",
         "|---|---|---|---|---|---|---|---|"]
    for n in names:
        te = np.array([r["targeting_error_m"] for r in by[n]]) * 1e3
        tf = np.array([r["tracker_frame_error_m"] for r in by[n]]) * 1e3
        om = np.degrees([r["mean_angular_error_rad"] for r in by[n]])
        rv = np.array([r["reversals"] for r in by[n]])
        m, h = ci95(te)
        dm, dh = ci95(te - ref)
        delta = "–" if n == "ekf" else f"{dm:+.2f} ± {dh:.2f}"
        L.append(f"| {n} | {m:.2f} ± {h:.2f} | {np.median(te):.2f} | {te.max():.2f} | {tf.mean():.2f} | {delta} | "
                 f"{om.mean():.1f} | {rv.mean():.0f} |")
    return L + [""]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, required=True, help="a model directory from `needle-mj train` (with ekf.json)")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--tissues", default=",".join(TISSUES))
    a = ap.parse_args()
    if not (a.model / "ekf.json").is_file():
        print(f"error: {a.model} has no ekf.json (train it with --tune-ekf)", file=sys.stderr)
        return 2
    if "params_likelihood" not in json.loads((a.model / "ekf.json").read_text()):
        print(f"error: {a.model}/ekf.json predates the likelihood ranking; retrain the model", file=sys.stderr)
        return 2
    a.out.mkdir(parents=True, exist_ok=True)
    results: dict[str, list[dict]] = {}
    md = ["# Closed-loop study: tables", "", f"{a.trials} paired trials per tissue, model {a.model}.", ""]
    t0 = time.perf_counter()
    for tissue in a.tissues.split(","):
        for label, kw in (("H1: the EKF's knowledge (start state drawn, coil tilted)", {}),
                          ("H4: the coil's axis on the tangent (no tilt)", {"tilt": False, "variants": False}),
                          ("H5: no start-state draws (every trial at the preset's values)", {"randomize": False, "variants": False})):
            rows = run(tissue, a.trials, a.model, **kw)
            results[f"{tissue}: {label}"] = rows
            md += table(rows, f"{tissue} — {label}")
            print(f"{tissue}: {label}: {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    for name, text in (("study.json", json.dumps(results, indent=1) + "\n"), ("study.md", "\n".join(md) + "\n")):
        tmp = a.out / f".{name}.tmp"
        tmp.write_text(text)
        tmp.replace(a.out / name)  # atomic: a reader sees the old file or the new one
    print(f"wrote {a.out / 'study.md'} in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
