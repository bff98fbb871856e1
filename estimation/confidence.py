"""A calibrated confidence for the LSTM's roll: split-conformal intervals on the angular roll error.

Why. The ensemble's spread (`LSTMEstimator.spread_rad`, the RMS disagreement of the members)
is a confidence in name only: on the authors' held-out gelatin recordings its rank correlation
with the real error was 0.05–0.13 (docs/guide/real-data.md), and nothing says how many degrees
of error a given spread means. A user steering on the estimate needs a statement that holds:
"the tip roll is within θ̃ ± w with 90 % probability".

What. Split conformal prediction (Vovk et al. 2005; Lei et al., JASA 2018) on the score
e = |wrap(θ̃ − θ)| (rad, in [0, π]), on insertions the model never trained on (the
*calibration* insertions: the unused part of the user's own recordings). With n calibration
scores, the ⌈(n + 1)·c⌉-th smallest is a bound w that a new score from the same distribution
stays under with probability ≥ c (c the coverage, default 0.9). Conditioned (Mondrian) form:
the calibration samples are binned by one feature known at run time, and each bin gets its own
bound, so the interval is wide where the estimator is unsure and narrow where it is not;
coverage then holds within each bin, hence overall. The features (all online, per step):

- ``spread_rad``: the ensemble's spread (needs ≥ 2 members);
- ``time_since_reversal_s``: time since the actuator last reversed (after a reversal the tip
  stands still in the dead band while α turns back: the hard part of the roll);
- ``none``: one bound for every step.

Bin edges are quantiles of the feature over the calibration samples (errors play no part in
them), so each bin holds about n/B samples.

What the guarantee is. Conformal coverage needs the calibration and test scores to be
exchangeable. Samples within one insertion are not independent (the error is slow), so the
statement is the marginal one over insertions drawn like the calibration ones: pooled over
many such insertions, ≥ c of the samples lie inside. One insertion's own coverage scatters
about it. A set-up that differs from the calibration recordings (another phantom, another
needle) breaks it: recalibrate on a few of its recordings.

Stored as MODEL/confidence.json (JSON only, never a pickle), beside the weights, so that
`config.json` and its SHA-256 (a fine-tuned model's lineage) stay as `train` wrote them; it
records the calibration dataset's fingerprint and ids. `needle-mj confidence MODEL DATASET`
writes it (`estimation.confidence_run`, which runs the model; this module imports nothing of
the estimators, so the LSTM and the model directory can read a calibration);
`LSTMEstimator.interval_rad` then gives the bound at every step, and `needle-mj score MODEL
DATASET --json` adds a ``confidence`` object (coverage, width, rank correlations).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

CONFIDENCE_FILE = "confidence.json"  # estimation.modeldir.CONFIDENCE_FILE (an allowed file there)
CONFIDENCE_SCHEMA = "needle-mj/confidence/1"
CONDITIONS: tuple[str, ...] = ("spread_rad", "time_since_reversal_s", "none")
DEFAULT_COVERAGE = 0.9
DEFAULT_BINS = 4
MIN_SAMPLES_PER_BIN = 20
"""A bin with fewer calibration samples than this cannot give a 90 % bound finer than its
largest score; bins are merged to keep at least this many."""


class ConfidenceError(ValueError):
    """A calibration that cannot be made or read; the message is one line."""


# ---------------------------------------------------------------------------- features
class ReversalClock:
    """Time since the actuator last reversed (s), online: a reversal is a sign change of the
    α increment (zero increments keep the last direction). Before the first reversal it is
    the time since the start, when the shaft winds up from rest, as after a reversal."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._alpha: float | None = None
        self._dir = 0
        self.since_s = 0.0

    def update(self, alpha_rad: float, dt_s: float) -> float:
        if self._alpha is not None:
            self.since_s += dt_s
            d = alpha_rad - self._alpha
            s = 1 if d > 0 else (-1 if d < 0 else 0)
            if s and self._dir and s != self._dir:
                self.since_s = 0.0
            if s:
                self._dir = s
        self._alpha = alpha_rad
        return self.since_s


def time_since_reversal_s(alpha_rad: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """`ReversalClock` over one insertion's α (T,) and t (T,): (T,) s."""
    clock = ReversalClock()
    dt = np.concatenate([[0.0], np.diff(np.asarray(t_s, dtype=float))])
    return np.array([clock.update(float(a), float(d)) for a, d in zip(alpha_rad, dt)])


def conformal_quantile(scores: np.ndarray, coverage: float) -> float:
    """The split-conformal bound: the ⌈(n + 1)·coverage⌉-th smallest of n scores, or π (the
    largest possible roll error, a bound that always holds) where n is too small for it."""
    s = np.sort(np.asarray(scores, dtype=float))
    k = math.ceil((len(s) + 1) * coverage)
    return float(s[k - 1]) if 1 <= k <= len(s) else math.pi


def roll_error_rad(theta_rad: np.ndarray, truth_rad: np.ndarray) -> np.ndarray:
    """|wrap(θ̃ − θ)| (rad, in [0, π])."""
    d = np.asarray(theta_rad, dtype=float) - np.asarray(truth_rad, dtype=float)
    return np.abs(np.arctan2(np.sin(d), np.cos(d)))


# ---------------------------------------------------------------------------- the calibration
@dataclass(frozen=True)
class Calibration:
    """Per-bin conformal bounds on the roll error. ``edges`` (B − 1,) split the feature's range;
    bin b holds values in [edges[b−1], edges[b]); ``bounds_rad`` (B,) their bounds."""

    coverage: float
    condition: str
    edges: tuple[float, ...]
    bounds_rad: tuple[float, ...]
    counts: tuple[int, ...]
    source: Mapping[str, Any]

    def interval_rad(self, feature: np.ndarray | float) -> np.ndarray:
        """The bound on |θ̃ − θ| (rad) for feature value(s); one bound when ``condition`` is none."""
        f = np.asarray(feature, dtype=float)
        return np.asarray(self.bounds_rad)[np.searchsorted(np.asarray(self.edges), f, side="right")]

    def to_json(self) -> dict[str, Any]:
        return {"schema_version": CONFIDENCE_SCHEMA, "score": "|wrap(theta_est - theta)| (rad)", "method": "split conformal, Mondrian bins on the condition",
                "coverage": self.coverage, "condition": self.condition, "edges": list(self.edges),
                "bounds_rad": list(self.bounds_rad), "counts": list(self.counts), "source": dict(self.source)}

    @classmethod
    def from_json(cls, obj: Any, where: str = "confidence") -> "Calibration":
        def bad(msg: str) -> ConfidenceError:
            return ConfidenceError(f"{where}: {msg}")

        if not isinstance(obj, dict) or obj.get("schema_version") != CONFIDENCE_SCHEMA:
            raise bad(f"not a {CONFIDENCE_SCHEMA} object")
        try:
            cov, cond = float(obj["coverage"]), obj["condition"]
            edges = tuple(float(v) for v in obj["edges"])
            bounds = tuple(float(v) for v in obj["bounds_rad"])
            counts = tuple(int(v) for v in obj["counts"])
        except (KeyError, TypeError, ValueError) as err:
            raise bad(f"missing or malformed field ({err})") from None
        if not 0.0 < cov < 1.0:
            raise bad(f"coverage {cov} is not in (0, 1)")
        if cond not in CONDITIONS:
            raise bad(f"condition {cond!r} is not one of {', '.join(CONDITIONS)}")
        if len(bounds) != len(edges) + 1 or len(counts) != len(bounds) or (cond == "none" and edges):
            raise bad("edges, bounds_rad and counts do not match")
        if not all(math.isfinite(v) for v in edges + bounds) or any(b < 0 or b > math.pi for b in bounds):
            raise bad("bounds must be finite and in [0, π], edges finite")
        if any(b <= a for a, b in zip(edges, edges[1:])):
            raise bad("edges must increase")
        return cls(cov, cond, edges, bounds, counts, obj.get("source") or {})


def fit(errors_rad: np.ndarray, feature: np.ndarray | None, coverage: float = DEFAULT_COVERAGE,
        condition: str = "none", n_bins: int = DEFAULT_BINS, source: Mapping[str, Any] | None = None) -> Calibration:
    """Split-conformal bounds from calibration scores (n,) and their feature values (n,)."""
    e = np.asarray(errors_rad, dtype=float)
    if not 0.0 < coverage < 1.0:
        raise ConfidenceError(f"coverage must be in (0, 1), got {coverage}")
    if condition not in CONDITIONS:
        raise ConfidenceError(f"condition must be one of {', '.join(CONDITIONS)}, got {condition!r}")
    if e.size == 0 or not np.all(np.isfinite(e)):
        raise ConfidenceError("no finite calibration errors")
    if condition == "none" or n_bins <= 1:
        return Calibration(coverage, condition if condition == "none" else condition, (), (conformal_quantile(e, coverage),),
                           (int(e.size),), dict(source or {}))
    f = np.asarray(feature, dtype=float)
    # edges from the feature alone (quantiles), so the errors do not choose the bins;
    # ties (a spread of 0, a clock stuck at 0) collapse repeated edges
    edges = np.unique(np.quantile(f, np.arange(1, n_bins) / n_bins))
    idx = np.searchsorted(edges, f, side="right")
    counts = np.bincount(idx, minlength=len(edges) + 1)
    while len(edges) and counts.min() < MIN_SAMPLES_PER_BIN:  # merge the smallest bin into a neighbour
        b = int(np.argmin(counts))
        edges = np.delete(edges, b - 1 if b == len(edges) else b)
        idx = np.searchsorted(edges, f, side="right")
        counts = np.bincount(idx, minlength=len(edges) + 1)
    bounds = tuple(conformal_quantile(e[idx == b], coverage) for b in range(len(edges) + 1))
    return Calibration(coverage, condition, tuple(float(x) for x in edges), bounds, tuple(int(c) for c in counts),
                       dict(source or {}))


def spearman(a: np.ndarray, b: np.ndarray) -> float | None:
    """Spearman's rank correlation, None where either side is constant."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.size < 3 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return None
    from scipy.stats import spearmanr

    return float(spearmanr(a, b).statistic)


def assess(cal: Calibration, errors_rad: np.ndarray, feature: np.ndarray | None, spread_rad: np.ndarray,
           per_insertion_errors: Sequence[np.ndarray] | None = None) -> dict[str, Any]:
    """How the stated interval does on scored samples: coverage, width, rank correlations of
    the spread and of the width with the error (the JSON `score` adds as ``confidence``)."""
    e = np.asarray(errors_rad, dtype=float)
    w = cal.interval_rad(np.zeros(e.shape) if feature is None else feature) * np.ones(e.shape)
    inside = e <= w
    out = {"coverage_target": cal.coverage, "condition": cal.condition, "coverage": float(inside.mean()),
           "mean_interval_rad": float(w.mean()), "median_interval_rad": float(np.median(w)),
           "spearman_spread_error": spearman(spread_rad, e), "spearman_interval_error": spearman(w, e),
           "n_samples": int(e.size)}
    if per_insertion_errors is not None:
        cov = []
        k = 0
        for pe in per_insertion_errors:
            cov.append(float(inside[k:k + len(pe)].mean()))
            k += len(pe)
        out["per_insertion_coverage"] = {"min": float(min(cov)), "median": float(np.median(cov)), "max": float(max(cov))}
    return out


# ---------------------------------------------------------------------------- the model directory
def read(model_dir: str | Path) -> Calibration | None:
    """MODEL/confidence.json, validated, or None where the model has none."""
    p = Path(model_dir) / CONFIDENCE_FILE
    if not p.is_file():
        return None
    try:
        obj = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ConfidenceError(f"corrupt {p}: {str(err).splitlines()[0]}") from None
    return Calibration.from_json(obj, str(p))
