"""The model directory contract (docs/design.md "Contract"): save, load, validate.

    MODEL/config.json          schema_version, kind "lstm", architecture, features (the
                               feature definition incl. z_max and column names), target,
                               split (which insertion ids trained and validated each member),
                               training settings (training.target: where θ came from,
                               "roll" when absent), dataset provenance, metrics
    MODEL/weights.safetensors  every member's tensors, named "member{k}.<tensor>" (float32)
    MODEL/metrics.json         val_rmse, train_rmse, epochs, n_train, n_val, ... (+ history)
    MODEL/ekf.json             optional: the EKF's Q tuned on the same training split
    MODEL/README.md            optional: a human-readable note
    MODEL/confidence.json      optional: the calibrated roll-error interval
                               (estimation.confidence; written by `needle-mj confidence`)

Loading reads only JSON and safetensors, so it never runs code. A directory is refused,
with one line naming the problem, when a required file is missing, when it holds a
pickle-like file (.pt .pth .pkl .pickle .bin .ckpt .joblib .npy .npz) or any other
unexpected file, when its feature definition is not the one this code computes, or when a
tensor is missing, extra, non-finite or of the wrong shape.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from estimation.lstm_spec import DEFAULT_TRAINING_TARGET, FEATURE_SPEC, TARGET_SPEC, TRAINING_TARGETS, Architecture, weight_shapes

MODEL_SCHEMA = "needle-mj/model/1"
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "weights.safetensors"
METRICS_FILE = "metrics.json"
EKF_FILE = "ekf.json"
NOTE_FILE = "README.md"
CONFIDENCE_FILE = "confidence.json"  # estimation.confidence (kept in step there)

REQUIRED_FILES = (CONFIG_FILE, WEIGHTS_FILE, METRICS_FILE)
OPTIONAL_FILES = (EKF_FILE, NOTE_FILE, CONFIDENCE_FILE)
PICKLE_LIKE_SUFFIXES = (".pt", ".pth", ".pkl", ".pickle", ".bin", ".ckpt", ".joblib", ".npy", ".npz", ".h5", ".keras")
REQUIRED_METRICS = ("val_rmse", "train_rmse", "epochs", "n_train", "n_val")
REQUIRED_CONFIG_KEYS = ("schema_version", "kind", "architecture", "features", "target", "split", "training", "metrics")


class ModelDirError(ValueError):
    """A model directory that cannot be used; the message is one line naming the problem."""


@dataclass(frozen=True)
class ModelBundle:
    """A validated model directory, loaded: everything an `LSTMEstimator` needs."""

    path: Path
    config: dict[str, Any]
    architecture: Architecture
    members: list[dict[str, np.ndarray]]
    metrics: dict[str, Any]

    @property
    def z_max_m(self) -> float:
        return float(self.config["features"]["z_max_m"])


def member_key(k: int, name: str) -> str:
    return f"member{k}.{name}"


def is_model_dir(path: str | Path) -> bool:
    """True if `path` looks like a model directory (its config.json carries our schema)."""
    cfg = Path(path) / CONFIG_FILE
    try:
        return json.loads(cfg.read_text()).get("schema_version") == MODEL_SCHEMA
    except (OSError, ValueError, AttributeError):
        return False


# -------------------------------------------------------------------------------- write
def save_model_dir(
    directory: str | Path,
    config: dict[str, Any],
    members: list[dict[str, np.ndarray]],
    metrics: dict[str, Any],
    ekf_record: dict[str, Any] | None = None,
    note: str | None = None,
) -> None:
    """Write a model directory into `directory` (which must be new or empty; the caller
    makes the whole write atomic by writing a temporary directory and renaming it)."""
    from safetensors.numpy import save

    from needle_mj.io import write_bytes_atomic

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    if any(d.iterdir()):
        raise ModelDirError(f"refusing to write a model into non-empty directory {d}")
    arch = Architecture(**config["architecture"])
    shapes = weight_shapes(arch)
    tensors: dict[str, np.ndarray] = {}
    for k, m in enumerate(members):
        for name, shape in shapes.items():
            arr = np.ascontiguousarray(m[name], dtype=np.float32)
            if arr.shape != shape:
                raise ModelDirError(f"member {k} tensor {name} has shape {arr.shape}, expected {shape}")
            tensors[member_key(k, name)] = arr
    # serialised here and written by Python, so a failed write (a full disk, a file-size
    # limit) is an OSError naming the file, not safetensors' own error
    write_bytes_atomic(d / WEIGHTS_FILE, save(tensors, metadata={"schema_version": MODEL_SCHEMA}))
    write_bytes_atomic(d / CONFIG_FILE, (json.dumps(config, indent=2) + "\n").encode())
    write_bytes_atomic(d / METRICS_FILE, (json.dumps(metrics, indent=2) + "\n").encode())
    if ekf_record is not None:
        write_bytes_atomic(d / EKF_FILE, (json.dumps(ekf_record, indent=2) + "\n").encode())
    if note is not None:
        write_bytes_atomic(d / NOTE_FILE, note.encode())
    validate_model_dir(d)  # never leave a directory that the loader would refuse


# -------------------------------------------------------------------------------- read
def _read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        obj = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ModelDirError(f"corrupt {what} {path}: {str(err).splitlines()[0]}") from None
    if not isinstance(obj, dict):
        raise ModelDirError(f"corrupt {what} {path}: not a JSON object")
    return obj


def _check_files(d: Path) -> None:
    if not d.exists():
        raise ModelDirError(f"model directory not found: {d}")
    if not d.is_dir():
        raise ModelDirError(f"not a model directory: {d} is a file")
    entries = sorted(p for p in d.iterdir())
    for p in entries:
        if p.suffix.lower() in PICKLE_LIKE_SUFFIXES:
            raise ModelDirError(
                f"model directory {d} holds a pickle-like file {p.name}: refused, because loading it could run "
                "code (weights must be in weights.safetensors)"
            )
    for name in REQUIRED_FILES:
        if not (d / name).is_file():
            raise ModelDirError(f"model directory {d} lacks {name}")
    allowed = set(REQUIRED_FILES) | set(OPTIONAL_FILES)
    for p in entries:
        if p.name.startswith("."):
            continue  # editor and OS droppings (.DS_Store); pickle-like names were refused above
        if p.name not in allowed:
            raise ModelDirError(
                f"model directory {d} holds an unexpected file {p.name} (allowed: {', '.join(sorted(allowed))})"
            )


def _is_close(got: Any, want: float) -> bool:
    """`got` is a JSON number equal to `want` to 1e-12 (False for bools, strings and ints too
    large for a float, which JSON allows)."""
    if isinstance(got, bool) or not isinstance(got, (int, float)):
        return False
    try:
        return math.isclose(float(got), want, rel_tol=1e-12)
    except OverflowError:
        return False


def _check_config(d: Path, cfg: dict[str, Any]) -> Architecture:
    where = d / CONFIG_FILE
    missing = [k for k in REQUIRED_CONFIG_KEYS if k not in cfg]
    if missing:
        raise ModelDirError(f"{where} lacks key(s): {', '.join(missing)}")
    if cfg["schema_version"] != MODEL_SCHEMA:
        raise ModelDirError(f"{where}: schema_version {cfg['schema_version']!r} is not {MODEL_SCHEMA!r}")
    if cfg["kind"] != "lstm":
        raise ModelDirError(f"{where}: kind {cfg['kind']!r} is not 'lstm'")
    try:
        arch = Architecture(**cfg["architecture"]) if isinstance(cfg["architecture"], dict) else None
    except ValidationError as err:
        e = err.errors()[0]
        loc = ".".join(str(p) if str(p).isidentifier() else repr(str(p)) for p in e["loc"])
        raise ModelDirError(f"{where}: architecture.{loc}: {e['msg']}") from None
    if arch is None:
        raise ModelDirError(f"{where}: architecture must be an object")
    feats = cfg["features"]
    if not isinstance(feats, dict):
        raise ModelDirError(f"{where}: features must be an object")
    for key, want in FEATURE_SPEC.items():
        got = feats.get(key)
        same = (
            _is_close(got, float(want))
            if isinstance(want, float) else got == want
        )
        if not same:
            raise ModelDirError(
                f"{where}: wrong feature definition: features.{key} is {got!r}, this code computes {want!r}"
            )
    extra = sorted(set(feats) - set(FEATURE_SPEC))
    if extra:
        names = ", ".join(f"features.{k}" if k.isidentifier() else f"features.{k!r}" for k in extra)
        raise ModelDirError(f"{where}: wrong feature definition: unknown key(s) {names}")
    if cfg["target"] != TARGET_SPEC:
        raise ModelDirError(f"{where}: wrong target definition {cfg['target']!r}, expected {TARGET_SPEC!r}")
    if not isinstance(cfg["training"], dict):
        raise ModelDirError(f"{where}: training must be an object")
    target = cfg["training"].get("target", DEFAULT_TRAINING_TARGET)
    if target not in TRAINING_TARGETS:
        raise ModelDirError(f"{where}: training.target {target!r} is not one of {', '.join(TRAINING_TARGETS)}")
    split = cfg["split"]
    if not isinstance(split, dict) or not isinstance(split.get("members"), list) or len(split["members"]) != arch.n_members:
        raise ModelDirError(f"{where}: split.members must list the train/val insertion ids of each of the {arch.n_members} member(s)")
    return arch


def _load_weights(d: Path, arch: Architecture) -> list[dict[str, np.ndarray]]:
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    path = d / WEIGHTS_FILE
    try:
        tensors = load_file(str(path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as err:
        raise ModelDirError(f"corrupt weights {path}: {str(err).splitlines()[0] if str(err) else type(err).__name__}") from None
    shapes = weight_shapes(arch)
    expected = {member_key(k, n): s for k in range(arch.n_members) for n, s in shapes.items()}
    for key, shape in expected.items():
        if key not in tensors:
            raise ModelDirError(f"weights {path} lack tensor {key}")
        t = tensors[key]
        if tuple(t.shape) != shape:
            raise ModelDirError(
                f"weights {path}: tensor {key} has shape {tuple(t.shape)}, the architecture needs {shape}"
            )
        if t.dtype.kind != "f":
            raise ModelDirError(f"weights {path}: tensor {key} has dtype {t.dtype}, expected a float type")
        if not np.all(np.isfinite(t)):
            raise ModelDirError(f"weights {path}: tensor {key} has non-finite values")
    extra = sorted(set(tensors) - set(expected))
    if extra:
        raise ModelDirError(f"weights {path} hold unexpected tensor(s): {', '.join(repr(k) for k in extra[:4])}")
    return [{n: tensors[member_key(k, n)] for n in shapes} for k in range(arch.n_members)]


def _check_metrics(d: Path, metrics: dict[str, Any]) -> None:
    missing = [k for k in REQUIRED_METRICS if k not in metrics]
    if missing:
        raise ModelDirError(f"{d / METRICS_FILE} lacks key(s): {', '.join(missing)}")


def load_model_dir(directory: str | Path) -> ModelBundle:
    """Validate and load a model directory; raises `ModelDirError` naming the problem."""
    d = Path(directory)
    _check_files(d)
    cfg = _read_json(d / CONFIG_FILE, "model config")
    arch = _check_config(d, cfg)
    metrics = _read_json(d / METRICS_FILE, "metrics")
    _check_metrics(d, metrics)
    members = _load_weights(d, arch)
    if (d / EKF_FILE).is_file():
        from estimation.ekf import load_params

        try:
            load_params(d / EKF_FILE)
        except ValueError as err:
            raise ModelDirError(str(err)) from None
    if (d / CONFIDENCE_FILE).is_file():
        from estimation.confidence import ConfidenceError, read as read_confidence

        try:
            read_confidence(d)
        except ConfidenceError as err:
            raise ModelDirError(str(err)) from None
    return ModelBundle(path=d, config=cfg, architecture=arch, members=members, metrics=metrics)


def training_target(config: dict[str, Any]) -> str:
    """The training target of a model's config.json (lstm_spec.TRAINING_TARGETS): its
    training.target, or "roll" for a model written before that key existed."""
    training = config.get("training")
    return training.get("target", DEFAULT_TRAINING_TARGET) if isinstance(training, dict) else DEFAULT_TRAINING_TARGET


def validate_model_dir(directory: str | Path) -> None:
    load_model_dir(directory)
