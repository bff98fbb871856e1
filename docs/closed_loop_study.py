"""The closed-loop study behind docs/closed-loop.md: why the paper's EKF misses in the loop.

    .venv/bin/python docs/closed_loop_study.py --model runs/repro-full/model --trials 20 \
        --out runs/closed-loop-study

Paired trials (`needle_mj.experiments.pipeline.evaluate.run_trial`: every estimator of a trial shares
its tissue realization, target, sensor noise and start-state draws) of the LSTM, the paper's
EKF, the better-informed EKF, θ = α and the oracle, and of EKF variants that change one piece
of knowledge at a time, in gelatin, brain and lung:
- H1, the EKF's knowledge: κ (gelatin-calibrated or the tissue's own), the roll's start (the
  tracker's first reading or the bevel's true roll) and the Q ranking (innovation likelihood
  or roll RMSE against the 6-DOF truth), both Q from the model's ekf.json;
- H4, the needle's structure: the same trials with the coil axis on the tangent (no tilt),
  and with the tip travelling along its axis (no sideslip);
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

from estimation.base import Estimate, Estimator
from estimation.ekf import H, EKFBatch, EKFEstimator, innovation, load_params, predict
from needle_mj.geometry import so3_exp, so3_log, twist_angle
from needle_mj.experiments.pipeline.evaluate import EvaluateSpec, RunSeries, build_estimators, run_trial, trial_rows

TISSUES = ("gelatin", "brain", "lung")
SEEDS = {"gelatin": 1, "brain": 2, "lung": 3}  # reproduce's evaluation seeds


class KappaEKF(Estimator):
    """H2: the paper's EKF with the curvature κ as a seventh state (study only, one insertion).

    Error state δ = (δp, δφ, δκ); nominal (R̂, p̂, κ̂). The pose propagates with the module's exact
    `predict`, at κ̂. F (7, 7) is the finite-difference Jacobian of that propagation in the
    error chart (central, ε = 1e-7), and Q adds q_kappa·Δs to δκ. The update is the
    module's measurement model (H with a zero κ column) with a Joseph covariance. (κ, θ) and
    (−κ, θ + π) predict the same heading, so nothing but the prior keeps κ̂ > 0."""

    name = "ekf-kappa"

    def __init__(self, params, kappa0_std_per_m: float = 3.0, q_kappa: float = 10.0):
        self.params, self.k_std, self.q_kappa = params, kappa0_std_per_m, q_kappa
        self._one = EKFBatch(params, 1)  # for the tracker start and the measurement covariance

    def reset(self, m):
        e = self._one.reset([m])[0]
        self.R, self.p, self.k = self._one.R[0].copy(), self._one.p[0].copy(), self.params.kappa_per_m
        self.P = np.zeros((7, 7))
        self.P[:6, :6] = self._one.P[0]
        self.P[6, 6] = self.k_std ** 2
        self.theta = e.theta_rad
        return e

    def _propagate(self, R, p, k, u1, u2, dt):
        Rn, pn, _ = predict(R, p, np.zeros(R.shape[:-2] + (6, 6)), u1, u2, dt, self.params, kappa_per_m=k)
        return Rn, pn

    def update(self, m):
        u1, u2, dt = m.u_insert_m_per_s, m.u_roll_rad_per_s, m.dt_s
        eps = 1e-7
        E = np.vstack([np.eye(7), -np.eye(7)]) * eps  # 14 perturbed states, then the nominal
        Rs = self.R @ so3_exp(E[:, 3:6])
        ps = self.p + E[:, 0:3]
        ks = self.k + E[:, 6]
        Rn, pn = self._propagate(np.concatenate([Rs, self.R[None]]), np.concatenate([ps, self.p[None]]),
                                 np.append(ks, self.k), np.full(15, u1), np.full(15, u2), np.full(15, dt))
        R0, p0 = Rn[-1], pn[-1]
        dx = np.concatenate([pn[:14] - p0, so3_log(R0.T @ Rn[:14]), (ks - self.k)[:, None]], -1)
        F = ((dx[:7] - dx[7:]) / (2 * eps)).T
        ds, da = abs(u1) * dt, abs(u2) * dt
        Q = np.diag([self.params.q_pos_m2_per_m * ds] * 3 + [self.params.q_bend_rad2_per_m * ds] * 2
                    + [self.params.q_roll_rad2_per_rad * da, self.q_kappa * ds])
        P = F @ self.P @ F.T + Q
        R, p = R0, p0
        if m.valid:
            y = innovation(R, p, np.asarray(m.position_m, float), np.asarray(m.axis, float))
            H7 = np.zeros((5, 7))
            H7[:, :6] = H
            S = H7 @ P @ H7.T + self.params.measurement_cov()
            K = P @ H7.T @ np.linalg.inv(S)
            d = K @ y
            IKH = np.eye(7) - K @ H7
            P = IKH @ P @ IKH.T + K @ self.params.measurement_cov() @ K.T
            R, p, self.k = R @ so3_exp(d[3:6]), p + d[0:3], self.k + d[6]
        self.R, self.p, self.P = R, p, P
        tw = float(twist_angle(R))
        self.theta += (tw - self.theta + math.pi) % (2 * math.pi) - math.pi
        return Estimate(self.theta, p.copy(), R.copy())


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
        # H2: the paper's EKF with κ estimated (starting from the gelatin κ)
        ests["ekf-kappa"] = KappaEKF(ekf_variant(spec, model, kappa="gelatin", start="tracker", q="likelihood").params)
    return ests


def run(tissue: str, n: int, model: Path, *, randomize: bool = True, tilt: bool = True, slip: bool = True,
        variants: bool = True) -> list[dict]:
    spec = EvaluateSpec.create(tissue, seed=SEEDS[tissue], n_trials=n, estimators=("lstm", "ekf", "ekf-informed", "rigid", "oracle"),
                               model_dir=model, recordings=False, figures=False, randomize=randomize)
    if not tilt:
        spec = spec.model_copy(update={"sensor": spec.sensor.model_copy(update={"axis_tilt_rad": (0.0, 0.0)})})
    if not slip:  # the tip on its axis: Webster's unicycle exactly
        cur = spec.tissue.curvature.model_copy(update={"sideslip_rad": (0.0, 0.0)})
        spec = spec.model_copy(update={"tissue": spec.tissue.model_copy(update={"curvature": cur})})
    ests = estimators_for(spec, model, variants)
    rows = []
    for k in range(n):
        out = run_trial(spec, k, ests)
        for r in trial_rows(out):
            om = RunSeries.of(out.records[r["estimator"]]).omega_rad
            rows.append({**{key: r[key] for key in ("trial", "estimator", "targeting_error_m", "tracker_frame_error_m",
                                                     "mean_angular_error_rad", "reversals", "mean_abs_lag_rad", "collisions")},
                         # near the (−κ, θ + π) mirror the estimate points the other way
                         "fraction_omega_above_150deg": float(np.mean(om > math.radians(150)))})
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
         "| estimator | targeting mean ± 95 % CI (mm) | median | max | EM-tracker frame mean (mm) | paired Δ vs ekf (mm) | mean Ω (deg) | Ω > 150° (%) | reversals |",
         "|---|---|---|---|---|---|---|---|---|"]
    for n in names:
        te = np.array([r["targeting_error_m"] for r in by[n]]) * 1e3
        tf = np.array([r["tracker_frame_error_m"] for r in by[n]]) * 1e3
        om = np.degrees([r["mean_angular_error_rad"] for r in by[n]])
        rv = np.array([r["reversals"] for r in by[n]])
        mirror = 100 * np.mean([r["fraction_omega_above_150deg"] for r in by[n]])
        m, h = ci95(te)
        dm, dh = ci95(te - ref)
        delta = "–" if n == "ekf" else f"{dm:+.2f} ± {dh:.2f}"
        L.append(f"| {n} | {m:.2f} ± {h:.2f} | {np.median(te):.2f} | {te.max():.2f} | {tf.mean():.2f} | {delta} | "
                 f"{om.mean():.1f} | {mirror:.0f} | {rv.mean():.0f} |")
    return L + [""]


def mechanism_figure(model: Path, path: Path, trial: int = 0) -> dict:
    """One gelatin trial, the paper's EKF against ekf-informed, with and without the coil's
    tilt: the true roll, the estimates and Ω over time (docs/closed-loop.md, "Mechanism")."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 6), sharex="col")
    out = {}
    for col, tilt in enumerate((True, False)):
        spec = EvaluateSpec.create("gelatin", seed=SEEDS["gelatin"], n_trials=trial + 1, estimators=("ekf", "ekf-informed"),
                                   model_dir=model, recordings=False, figures=False)
        if not tilt:
            spec = spec.model_copy(update={"sensor": spec.sensor.model_copy(update={"axis_tilt_rad": (0.0, 0.0)})})
        rec = run_trial(spec, trial, build_estimators(spec))
        for name, r in rec.records.items():
            s = RunSeries.of(r)
            if name == "ekf":  # each estimator steers its own run: the top row is the paper's EKF's run
                axes[0, col].plot(s.t_s, np.degrees(s.theta_rad), "k", lw=1.5, label="true θ (bevel)")
                axes[0, col].plot(s.t_s, np.degrees(s.alpha_rad), "0.6", lw=1, label="α")
                axes[0, col].plot(s.t_s, np.degrees(s.theta_est_rad), lw=1, label="θ̃ of the paper's EKF")
            axes[1, col].plot(s.t_s, np.degrees(s.omega_rad), lw=1, label=f"Ω {name} ({r.summary.targeting_error_m * 1e3:.1f} mm)")
            out[f"{'tilted' if tilt else 'no tilt'} {name}"] = r.summary.targeting_error_m
        axes[0, col].set_title("coil tilted 2.3° (as identified)" if tilt else "coil axis on the tangent")
        axes[1, col].axhline(90, color="r", lw=0.8, ls=":")
        axes[1, col].set_xlabel("t (s)")
        for a in axes[:, col]:
            a.legend(fontsize=7)
    axes[0, 0].set_ylabel("roll, the paper's EKF's run (deg)")
    axes[1, 0].set_ylabel("Ω (deg)")
    fig.suptitle(f"gelatin trial {trial} (seed {SEEDS['gelatin']}): the paper's EKF rolls its estimate to explain the coil's precession")
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(path)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, required=True, help="a model directory from `needle-mj train` (with ekf.json)")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--tissues", default=",".join(TISSUES))
    ap.add_argument("--figure", type=Path, help="also draw the mechanism figure here (PNG)")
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
    if a.figure is not None:
        print("mechanism figure:", mechanism_figure(a.model, a.figure), file=sys.stderr)
    for tissue in a.tissues.split(","):
        for label, kw in (("H1: the EKF's knowledge (start state drawn, coil tilted)", {}),
                          ("H4: the coil's axis on the tangent (no tilt)", {"tilt": False, "variants": False}),
                          ("H4: the tip on its axis (no sideslip)", {"slip": False, "variants": False}),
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
