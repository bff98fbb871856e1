"""Figures of a closed-loop evaluation, after the paper's Figs. 3, 4 and 6 (matplotlib, PNG).

All inputs are SI (rad, m); the figures show degrees and millimetres. Each function writes
its PNG atomically and returns the path.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless: figures are files, never windows
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from needle_mj.io import atomic_path  # noqa: E402

COLOURS = {"lstm": "#2ca02c", "ekf": "#1f77b4", "ekf-informed": "#17becf", "rigid": "#d62728", "oracle": "#7f7f7f"}
_FALLBACK = ["#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22"]


def colour(name: str, i: int = 0) -> str:
    return COLOURS.get(name, _FALLBACK[i % len(_FALLBACK)])


def _save(fig, path: Path) -> Path:
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=130, bbox_inches="tight")
    plt.close(fig)
    return path


def angular_error_histograms(omega_rad: Mapping[str, np.ndarray], title: str, path: Path) -> Path:
    """Per-step angular error Ω pooled over all trials, one histogram per estimator, with
    its mean as a dashed line (Fig. 3). omega_rad: name → Ω samples (rad)."""
    names = list(omega_rad)
    # own y scale per panel: the oracle's Ω piles up in the first bin and would flatten the rest
    fig, axes = plt.subplots(1, len(names), figsize=(3.2 * len(names), 3.0), squeeze=False, constrained_layout=True)
    bins = np.linspace(0, 180, 73)
    for i, (ax, name) in enumerate(zip(axes[0], names)):
        deg = np.degrees(np.asarray(omega_rad[name], dtype=float))
        deg = deg[np.isfinite(deg)]
        ax.hist(deg, bins=bins, color=colour(name, i), alpha=0.85, density=True)
        if len(deg):
            ax.axvline(deg.mean(), color="k", lw=1, ls="--")
            ax.set_title(f"{name}: mean {deg.mean():.1f}°", fontsize=10)
        else:
            ax.set_title(f"{name}: no finite samples", fontsize=10)
        ax.set_xlabel("Ω (deg)")
        ax.set_xlim(0, 180)
    axes[0][0].set_ylabel("density (1/deg)")
    fig.suptitle(title, fontsize=11)
    return _save(fig, path)


def targeting_errors(
    errors_m: Mapping[str, np.ndarray],
    title: str,
    path: Path,
    reference_m: np.ndarray | None = None,
    reference_label: str = "reference",
) -> Path:
    """Targeting error per trial, each estimator's mean as a line, and an inset with the
    0–2 mm range (Fig. 4). errors_m: name → per-trial errors (m), trials in order.
    reference_m: an optional per-trial series drawn as crosses (e.g. the lung's target
    registration error, the floor below which no estimator can get)."""
    from matplotlib.ticker import MaxNLocator

    fig, ax = plt.subplots(figsize=(8, 4.2))
    names = list(errors_m)
    peak = 0.0
    n_trials = max((len(v) for v in errors_m.values()), default=0)
    width = 0.5 / max(len(names), 1)
    series = []
    for i, name in enumerate(names):
        mm = 1e3 * np.asarray(errors_m[name], dtype=float)
        trials = np.arange(1, len(mm) + 1) + (i - (len(names) - 1) / 2) * width  # side by side per trial
        mean = float(np.nanmean(mm)) if len(mm) else float("nan")
        series.append((name, i, trials, mm, mean))
        peak = max(peak, float(np.nanmax(mm)) if len(mm) else 0.0)
    ref = None if reference_m is None else 1e3 * np.asarray(reference_m, dtype=float)
    if ref is not None and len(ref):
        peak = max(peak, float(np.nanmax(ref)))
    peak = max(peak, 2.0)
    inset = ax.inset_axes([0.08, 0.56, 0.86, 0.40])  # above the data: the main axis is stretched to 2.3 × peak
    for a in (ax, inset):
        for name, i, trials, mm, mean in series:
            label = f"{name} (mean {mean:.2f} mm)" if a is ax else None
            a.plot(trials, mm, "o", color=colour(name, i), ms=4, label=label)
            a.axhline(mean, color=colour(name, i), lw=1)
        if ref is not None and len(ref):
            a.plot(np.arange(1, len(ref) + 1), ref, "x", color="k", ms=5,
                   label=f"{reference_label} (mean {np.nanmean(ref):.2f} mm)" if a is ax else None)
    ax.set_ylim(0, 2.3 * peak)
    ax.set_xlim(0.4, n_trials + 0.6)
    ax.set_xlabel("trial")
    ax.set_ylabel("targeting error (mm)")
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5))  # outside: never over a point
    inset.set_ylim(0, 2)
    inset.set_xlim(0.4, n_trials + 0.6)
    inset.set_title("0–2 mm", fontsize=8, pad=2)
    for a in (ax, inset):
        a.xaxis.set_major_locator(MaxNLocator(integer=True))
    inset.tick_params(labelsize=7)
    ax.set_title(title, fontsize=11)
    return _save(fig, path)


def _nearest_turn(estimate: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """The estimate shifted by the whole number of turns that best overlays it on the
    reference (roll estimates are defined modulo 2π; the shift changes no error)."""
    est = np.asarray(estimate, dtype=float)
    ok = np.isfinite(est)
    if not ok.any():
        return est
    k = np.round(np.nanmedian(np.asarray(reference)[: len(est)][ok] - est[ok]) / (2 * np.pi))
    return est + 2 * np.pi * k


def roll_timeseries(runs: Mapping[str, Any], title: str, path: Path) -> Path:
    """One trial's roll time series (Fig. 6): for each estimator's run, the true tip roll θ,
    its estimate θ̃ and the actuator roll α (unwrapped, degrees); below, Ω of every run with
    its mean dashed. runs: name → an object with t_s, theta_rad, alpha_rad, theta_est_rad and
    omega_rad arrays (`needle_mj.experiments.pipeline.evaluate.RunSeries`). In paired trials each estimator steers
    its own run, so θ and α differ between the panels."""
    names = list(runs)
    fig, axes = plt.subplots(
        len(names) + 1, 1, figsize=(8.5, 1.9 * len(names) + 2.2), sharex=True,
        gridspec_kw={"height_ratios": [2] * len(names) + [2]}, squeeze=False,
    )
    axes = axes[:, 0]
    for i, name in enumerate(names):
        r, ax = runs[name], axes[i]
        ax.plot(r.t_s, np.degrees(r.theta_rad), color="k", lw=1.8, label="θ true")
        ax.plot(r.t_s, np.degrees(_nearest_turn(r.theta_est_rad, r.theta_rad)), color=colour(name, i), lw=1.2, label=f"θ̃ {name}")
        ax.plot(r.t_s, np.degrees(r.alpha_rad), color="0.55", lw=1, ls=":", label="α actuator")
        ax.set_ylabel(f"{name}\nroll (deg)", fontsize=9)
        ax.legend(fontsize=7, ncol=3, loc="upper left")
    bottom = axes[-1]
    for i, name in enumerate(names):
        r = runs[name]
        deg = np.degrees(np.asarray(r.omega_rad, dtype=float))
        bottom.plot(r.t_s[: len(deg)], deg, color=colour(name, i), lw=1.1, label=f"Ω {name} (mean {np.nanmean(deg):.1f}°)")
        bottom.axhline(np.nanmean(deg), color=colour(name, i), lw=1, ls="--")
    bottom.set_ylabel("Ω (deg)")
    bottom.set_ylim(0, 180)
    bottom.set_xlabel("time since insertion start (s)")
    bottom.legend(fontsize=7, ncol=2, loc="upper left")
    fig.suptitle(title, fontsize=11)
    return _save(fig, path)
