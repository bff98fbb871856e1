"""Figures of a closed-loop evaluation, after the paper's Figs. 3, 4 and 6 (matplotlib, PNG).

All inputs are SI (rad, m); the figures show degrees and millimetres. Each function writes
its PNG atomically and returns the path.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: figures are files, never windows
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from needle_mj.io import atomic_path  # noqa: E402

COLOURS = {"lstm": "#2ca02c", "ekf": "#1f77b4", "rigid": "#d62728", "oracle": "#7f7f7f"}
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
    """Per-step angular error Ω over all trials, one histogram per estimator (Fig. 3)."""
    names = list(omega_rad)
    fig, axes = plt.subplots(1, len(names), figsize=(3.2 * len(names), 2.8), sharey=True, squeeze=False)
    bins = np.linspace(0, 180, 37)
    for i, (ax, name) in enumerate(zip(axes[0], names)):
        deg = np.degrees(np.asarray(omega_rad[name]))
        ax.hist(deg, bins=bins, color=colour(name, i), alpha=0.85, density=True)
        ax.axvline(deg.mean(), color="k", lw=1, ls="--")
        ax.set_title(f"{name}: mean {deg.mean():.1f}°", fontsize=10)
        ax.set_xlabel("Ω (deg)")
    axes[0][0].set_ylabel("density")
    fig.suptitle(title, fontsize=11)
    return _save(fig, path)


def targeting_errors(errors_m: Mapping[str, np.ndarray], title: str, path: Path) -> Path:
    """Targeting error per trial with each estimator's mean as a line, and a 0–2 mm inset
    (Fig. 4)."""
    fig, (ax, inset) = plt.subplots(1, 2, figsize=(9, 3.2), gridspec_kw={"width_ratios": [3, 2]})
    for i, (name, err) in enumerate(errors_m.items()):
        mm = 1e3 * np.asarray(err)
        trials = np.arange(1, len(mm) + 1)
        for a in (ax, inset):
            a.plot(trials, mm, "o", color=colour(name, i), label=f"{name} (mean {mm.mean():.2f} mm)", ms=4)
            a.axhline(mm.mean(), color=colour(name, i), lw=1)
    ax.set_xlabel("trial")
    ax.set_ylabel("targeting error (mm)")
    ax.legend(fontsize=8)
    inset.set_ylim(0, 2)
    inset.set_xlabel("trial")
    inset.set_title("0–2 mm", fontsize=9)
    fig.suptitle(title, fontsize=11)
    return _save(fig, path)


def roll_timeseries(
    t_s: np.ndarray,
    theta_rad: np.ndarray,
    alpha_rad: np.ndarray,
    estimates_rad: Mapping[str, np.ndarray],
    omega_rad: Mapping[str, np.ndarray],
    title: str,
    path: Path,
) -> Path:
    """True roll θ, each estimate θ̃, the actuator roll α, and Ω per estimator (Fig. 6).

    Angles are drawn wrapped to (−180°, 180°] so estimates that differ by turns overlay.
    Each estimator's θ̃ comes from its own closed-loop trial; θ and α shown are those of the
    first estimator's trial when the trials differ."""
    wrap = lambda a: np.degrees(np.angle(np.exp(1j * np.asarray(a))))  # noqa: E731
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 5), sharex=True, gridspec_kw={"height_ratios": [3, 2]})
    top.plot(t_s, wrap(theta_rad), color="k", lw=2, label="θ true")
    top.plot(t_s, wrap(alpha_rad), color="0.6", lw=1, ls=":", label="α actuator")
    for i, (name, est) in enumerate(estimates_rad.items()):
        top.plot(t_s[: len(est)], wrap(est), color=colour(name, i), lw=1.2, label=f"θ̃ {name}")
    top.set_ylabel("roll (deg, wrapped)")
    top.legend(fontsize=8, ncol=3)
    for i, (name, om) in enumerate(omega_rad.items()):
        deg = np.degrees(np.asarray(om))
        bottom.plot(t_s[: len(deg)], deg, color=colour(name, i), lw=1.2, label=f"Ω {name}")
        bottom.axhline(deg.mean(), color=colour(name, i), lw=1, ls="--")
    bottom.set_ylabel("Ω (deg)")
    bottom.set_xlabel("time (s)")
    fig.suptitle(title, fontsize=11)
    return _save(fig, path)
