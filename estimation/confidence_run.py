"""Running a model for its confidence: calibrate it on insertions it never trained on, write
MODEL/confidence.json, and assess a stored calibration on scored insertions (the method and
the guarantee: `estimation.confidence`)."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from estimation.confidence import (
    CONFIDENCE_FILE,
    DEFAULT_BINS,
    DEFAULT_COVERAGE,
    Calibration,
    ConfidenceError,
    assess,
    fit,
    read,
    roll_error_rad,
    time_since_reversal_s,
)


# ---------------------------------------------------------------------------- running the model
def ensemble_outputs(core, insertions: Sequence[Mapping[str, np.ndarray]], chunk: int = 64):
    """Per insertion (θ̃ (T,) unwrapped from α0, spread (T,) rad) for a `NumpyEnsemble`: the
    same numbers as stepping `LSTMEstimator` online (`NumpyEnsemble.forward` is that step)."""
    from estimation.lstm import combine, features_from_columns, unwrap_sequence
    from estimation.training import padded

    out = []
    for c0 in range(0, len(insertions), chunk):
        group = insertions[c0:c0 + chunk]
        X, _ = padded([features_from_columns(c) for c in group])
        raw, spread = combine(core.forward(X.astype(np.float64)))
        for i, c in enumerate(group):
            T = len(c["t"])
            out.append((unwrap_sequence(raw[i, :T], float(c["alpha"][0])), spread[i, :T]))
    return out


def condition_values(condition: str, cols: Mapping[str, np.ndarray], spread_rad: np.ndarray) -> np.ndarray | None:
    """One insertion's feature (T,) for `condition` (None for none)."""
    if condition == "spread_rad":
        return np.asarray(spread_rad, dtype=float)
    if condition == "time_since_reversal_s":
        return time_since_reversal_s(cols["alpha"], cols["t"])
    return None


def samples(core, insertions: Sequence[Mapping[str, np.ndarray]], condition: str):
    """(errors (n,), feature (n,) or None, spread (n,), per-insertion errors) over all samples."""
    outs = ensemble_outputs(core, insertions)
    errs, feats, spreads = [], [], []
    for cols, (theta, spread) in zip(insertions, outs, strict=True):
        errs.append(roll_error_rad(theta, cols["roll"]))
        feats.append(condition_values(condition, cols, spread))
        spreads.append(spread)
    feat = None if condition == "none" else np.concatenate(feats)
    return np.concatenate(errs), feat, np.concatenate(spreads), errs


def family(dataset_dir: str | Path) -> set[str]:
    """The fingerprints of a dataset and of every dataset it was cut from (`needle-mj subset`
    records its parent's, and the parent's own subset record, in the manifest). Subsets keep
    the insertion ids, so two datasets of one family share an id only where they share that
    insertion."""
    from needle_mj.dataset import dataset_fingerprint

    d = Path(dataset_dir)
    out = {dataset_fingerprint(d)}
    try:
        sub = json.loads((d / "manifest.json").read_text()).get("subset")
    except (OSError, ValueError, AttributeError):
        sub = None
    while isinstance(sub, dict):
        if isinstance(sub.get("parent_fingerprint"), str):
            out.add(sub["parent_fingerprint"])
        sub = sub.get("parent_subset")
    return out


def check_not_in_sample(config: Mapping[str, Any], dataset_dir: Path, ids: Sequence[int]) -> None:
    """Refuse calibration insertions that trained the model: their errors understate the error
    on new insertions, and the interval would undercover. Detected where the model's training
    dataset (config.json's dataset path, a fine-tuned model's lineage fingerprint) is the
    calibration dataset or of its family (`family`: a subset of it, or cut from the same parent)."""
    trained: set[int] = set()
    for m in (config.get("split") or {}).get("members") or []:
        trained.update(int(i) for i in m.get("train", []) + m.get("val", []))
    mine = family(dataset_dir)
    theirs: set[str] = set()
    path = (config.get("dataset") or {}).get("path")
    if isinstance(path, str) and (Path(path) / "manifest.json").is_file():
        theirs |= family(path)
    fp = ((config.get("lineage") or {}).get("dataset") or {}).get("fingerprint")
    if isinstance(fp, str):
        theirs.add(fp)
    same_path = isinstance(path, str) and path == str(Path(dataset_dir).resolve())
    overlap = trained & set(ids)
    if overlap and (same_path or mine & theirs):
        raise ConfidenceError(
            f"{dataset_dir} holds {len(overlap)} insertion(s) that trained or validated this model: calibrate on "
            "insertions it never saw, e.g. the rest of your recordings (needle-mj subset)")


def calibrate_model(model_dir: str | Path, dataset_dir: str | Path, coverage: float = DEFAULT_COVERAGE,
                    condition: str = "spread_rad", n_bins: int = DEFAULT_BINS) -> tuple[Calibration, dict[str, Any]]:
    """Fit the model's confidence on a dataset of insertions it never trained on; returns the
    calibration and its in-sample assessment (not written: see `write`)."""
    from estimation.lstm import NumpyEnsemble
    from estimation.modeldir import load_model_dir
    from estimation.training import load
    from needle_mj.dataset import dataset_fingerprint

    bundle = load_model_dir(model_dir)
    if condition == "spread_rad" and bundle.architecture.n_members < 2:
        raise ConfidenceError("condition spread_rad needs an ensemble (train --ensemble K, K ≥ 2); "
                              "use --condition time_since_reversal_s or none")
    ds, insertions = load(dataset_dir)
    ids = [int(c["insertion"][0]) for c in insertions]
    check_not_in_sample(bundle.config, Path(dataset_dir), ids)
    core = NumpyEnsemble(bundle.architecture, bundle.members)
    e, f, s, per = samples(core, insertions, condition)
    src = {"dataset": str(Path(dataset_dir).resolve()), "fingerprint": dataset_fingerprint(dataset_dir),
           "insertions": ids, "n_samples": int(e.size)}
    cal = fit(e, f, coverage, condition, n_bins, src)
    return cal, assess(cal, e, f, s, per)


def write(model_dir: str | Path, cal: Calibration) -> Path:
    """MODEL/confidence.json, atomically, and recorded in the directory's ownership record (so
    that `train` may later replace it with the rest of the model)."""
    from needle_mj.io import OWNERSHIP_FILE, output_lock, write_json_atomic

    d = Path(model_dir)
    with output_lock(d):
        write_json_atomic(d / CONFIDENCE_FILE, cal.to_json())
        rec = d / OWNERSHIP_FILE
        if rec.is_file() and not rec.is_symlink():
            obj = json.loads(rec.read_text())
            if isinstance(obj, dict) and isinstance(obj.get("files"), list) and CONFIDENCE_FILE not in obj["files"]:
                obj["files"] = sorted([*obj["files"], CONFIDENCE_FILE])
                write_json_atomic(rec, obj)
    return d / CONFIDENCE_FILE


def assess_model(model_dir: str | Path, insertions: Sequence[Mapping[str, np.ndarray]]) -> dict[str, Any] | None:
    """`assess` of a model's stored calibration on scored insertions, or None without one."""
    from estimation.lstm import NumpyEnsemble
    from estimation.modeldir import load_model_dir

    cal = read(model_dir)
    if cal is None:
        return None
    bundle = load_model_dir(model_dir)
    e, f, s, per = samples(NumpyEnsemble(bundle.architecture, bundle.members), insertions, cal.condition)
    return assess(cal, e, f, s, per)
