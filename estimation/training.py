"""Training the LSTM, tuning the EKF on the same training split, and scoring any estimator.

Both work on any dataset in the contract schema (docs/design.md "Contract: a dataset
directory"), whatever made it. They read only contract columns — sensor_pos_*,
sensor_axis_*, alpha, roll, u_insert, u_roll, insert_len, t, insertion, step and, for the
angular error, tip_quat_* — plus the optional extras sensor_valid (dropouts) and sensor6_*
(the oracle). Other columns are ignored.

Training (`train`)
------------------
- Split by insertion, seeded (`seeding.stream(seed, "split")`): n_val = max(1, round(n·30/270))
  validation insertions (30 of the paper's 270), the rest for training. An ensemble of K
  members uses K disjoint validation folds of that size, each member training on the rest.
- Loss: the RMSE of Y = [sin θ, cos θ] over every time step of every insertion in the
  mini-batch (padding masked out), as the paper states. Adam; gradient-norm clipping at 1
  (a guard against exploding BPTT gradients over 600-sample sequences); dropout as in the
  architecture; early stopping on the validation RMSE (the best epoch's weights are kept).
- Deterministic for a seed on CPU: torch.manual_seed from the seed's "init" stream, the
  mini-batch order from a Generator of the same stream, `torch.use_deterministic_algorithms`,
  and a fixed thread count (results are bit-identical for the same seed and thread count).
- Target (`TrainSettings.target`, `train --target`): θ of Y is the dataset's roll column
  ("roll", the default) or the 6-DOF tracker's roll made from sensor6_quat_* as the importer
  makes a recording's roll ("tracker", `training_roll`). The validation RMSE and the EKF's
  tuning use the same θ; `score` always uses the roll column.
- Fine-tuning (`train(..., warm=...)`, estimation.finetune): each member starts from a base
  model's weights, frozen groups are left out of Adam, the base itself is the epoch-0
  candidate of early stopping, and config.json records the lineage.
- Metrics: `val_rmse` (best epoch, eval mode, raw network outputs: the paper's 0.0457 is
  this number) and `train_rmse` (same weights, eval mode, training insertions). For an
  ensemble these are the means over members, each on its own fold; per-member values are
  kept too.

Scoring (`score_estimator`)
---------------------------
Runs the estimator online through its batched interface, sample by sample, exactly as it
would run in the loop, then reports per insertion and overall (pooled over all samples):
- rmse: RMSE of (sin θ̃, cos θ̃) against (sin θ, cos θ), averaged over both components,
  i.e. √(mean 2·sin²((θ̃ − θ)/2));
- mean_angular_error_rad: mean of Ω = arccos((tr(R̃ᵀR) − 1)/2) between the estimator's R̃
  (S(η_sensed)·Rz(θ̃) for the roll-only estimators, the filter's own orientation for the
  EKF) and the true tip orientation from tip_quat_*.
"""

from __future__ import annotations

import contextlib
import copy
import math
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from estimation.base import Estimator, Measurement
from estimation.finetune import WarmStart
from estimation.lstm_spec import TRAINING_TARGETS
from estimation.lstm import (
    FEATURE_SPEC,
    TARGET_SPEC,
    Architecture,
    features_from_columns,
    module_to_arrays,
    targets_from_columns,
    torch_module,
)
from needle_mj import constants as C
from needle_mj.dataset import Dataset, read_dataset
from needle_mj.geometry import angular_error, quat_to_mat, relative_roll
from needle_mj.seeding import child, stream

VAL_FRACTION = 30.0 / 270.0
"""The paper's split: 30 of 270 insertions for validation (≈ 11 %)."""


class TrainSettings(BaseModel):
    """Training settings (all recorded in config.json). Defaults: the paper where it says,
    otherwise the choices documented in the module docstring."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    seed: int = Field(default=0, ge=0)
    max_epochs: int = Field(default=300, ge=1, le=100_000)
    patience: int = Field(default=40, ge=1)
    """Stop after this many epochs without a better validation RMSE."""
    batch_size: int = Field(default=16, ge=1)
    """Insertions per mini-batch."""
    learning_rate: float = Field(default=5e-3, gt=0, allow_inf_nan=False)
    grad_clip_norm: float = Field(default=1.0, gt=0, allow_inf_nan=False)
    weight_decay: float = Field(default=0.0, ge=0, allow_inf_nan=False)
    val_fraction: float = Field(default=VAL_FRACTION, gt=0, lt=1)
    threads: int = Field(default=2, ge=1, le=2)
    """torch threads (the project's machines share 2 cores)."""
    tune_ekf: bool = True
    """Also tune the EKF's Q on the training split and write ekf.json."""
    target: Literal["roll", "tracker"] = "roll"
    """Where the training θ comes from (lstm_spec.TRAINING_TARGETS; `training_roll`), for the
    LSTM and the EKF's tuning alike. Validation RMSE is against the same θ."""


# ------------------------------------------------------------------------------ data
def insertion_list(ds: Dataset) -> list[dict[str, np.ndarray]]:
    """The dataset's insertions as column dicts, checked for what the estimators need."""
    out = []
    for cols in ds.insertions():
        # Rows come sorted by (insertion, step); gaps in `step` (dropped frames of a real
        # recording) are allowed, dt comes from t, which must increase.
        dt = np.diff(np.asarray(cols["t"], dtype=float))
        if np.any(dt <= 0):
            k = int(np.flatnonzero(dt <= 0)[0])
            raise ValueError(
                f"dataset {ds.path}: insertion {int(cols['insertion'][0])} has non-increasing t at step {int(cols['step'][k + 1])}"
            )
        out.append(cols)
    if not out:
        raise ValueError(f"dataset {ds.path} holds no insertions")
    return out


def load(path: str | Path) -> tuple[Dataset, list[dict[str, np.ndarray]]]:
    ds = read_dataset(path)
    return ds, insertion_list(ds)


def measurements(cols: Mapping[str, np.ndarray], with_6dof: bool = False) -> list[Measurement]:
    """One insertion's rows as `Measurement`s (dt from t; the oracle's 6-DOF from sensor6_*, on
    every row with `with_6dof`, else on the first row only where the columns exist: the tracker's
    starting pose, which an EKF started in the lab's frame reads at its reset)."""
    pos = np.stack([cols[f"sensor_pos_{a}"] for a in "xyz"], -1).astype(float)
    axis = np.stack([cols[f"sensor_axis_{a}"] for a in "xyz"], -1).astype(float)
    t = np.asarray(cols["t"], dtype=float)
    dt = np.concatenate([[C.CONTROL_PERIOD_S], np.diff(t)])
    valid = np.asarray(cols["sensor_valid"], dtype=bool) if "sensor_valid" in cols else np.ones(len(t), bool)
    rot6 = pos6 = None
    need = [f"sensor6_quat_{a}" for a in "wxyz"] + [f"sensor6_pos_{a}" for a in "xyz"]
    missing = [c for c in need if c not in cols]
    if with_6dof and missing:
        raise ValueError(f"the oracle needs the 6-DOF columns; the dataset lacks {', '.join(missing)}")
    n6 = len(t) if with_6dof else (1 if not missing and len(t) else 0)
    if n6:
        rot6 = quat_to_mat(np.stack([np.asarray(cols[f"sensor6_quat_{a}"][:n6]) for a in "wxyz"], -1).astype(float))
        pos6 = np.stack([np.asarray(cols[f"sensor6_pos_{a}"][:n6]) for a in "xyz"], -1).astype(float)
    alpha, u1, u2, L = (np.asarray(cols[k], dtype=float) for k in ("alpha", "u_insert", "u_roll", "insert_len"))
    cmd = np.asarray(cols["u_roll_command"], dtype=float) if "u_roll_command" in cols else None
    return [
        Measurement(
            position_m=pos[k], axis=axis[k], alpha_rad=float(alpha[k]), u_insert_m_per_s=float(u1[k]), u_roll_rad_per_s=float(u2[k]),
            insert_len_m=float(L[k]), valid=bool(valid[k]), dt_s=float(dt[k]),
            rotation6=None if k >= n6 else rot6[k], position6_m=None if k >= n6 else pos6[k],
            u_roll_command_rad_per_s=None if cmd is None else float(cmd[k]),
        )
        for k in range(len(t))
    ]


def padded(arrays: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Stack (T_i, d) arrays into (n, T_max, d) with zeros after each end, and the (n, T_max) mask."""
    T = max(len(a) for a in arrays)
    out = np.zeros((len(arrays), T) + arrays[0].shape[1:], dtype=arrays[0].dtype)
    mask = np.zeros((len(arrays), T), dtype=bool)
    for i, a in enumerate(arrays):
        out[i, : len(a)] = a
        mask[i, : len(a)] = True
    return out, mask


# ------------------------------------------------------------------------------ target
SENSOR6_QUAT_COLUMNS = tuple(f"sensor6_quat_{a}" for a in "wxyz")


def training_roll(cols: Mapping[str, np.ndarray], target: str = "roll") -> np.ndarray:
    """θ (T,) that training fits for one insertion: the roll column ("roll"), or the 6-DOF
    tracker's roll made from sensor6_quat_* exactly as the importer makes a recording's roll
    ("tracker": geometry.relative_roll, every sample, dropped ones as held). Raises ValueError
    (one line) for an unknown target or a dataset without the 6-DOF columns."""
    if target == "roll":
        return np.asarray(cols["roll"], dtype=float)
    if target != "tracker":
        raise ValueError(f"unknown training target {target!r} (targets: {', '.join(TRAINING_TARGETS)})")
    missing = [c for c in SENSOR6_QUAT_COLUMNS if c not in cols]
    if missing:
        raise ValueError(f"--target tracker needs the 6-DOF tracker columns; the dataset lacks {', '.join(missing)}")
    return relative_roll(np.stack([np.asarray(cols[c], dtype=float) for c in SENSOR6_QUAT_COLUMNS], -1))


def training_targets(insertions: Sequence[Mapping[str, np.ndarray]], target: str = "roll") -> list[np.ndarray]:
    """Y (T_i, 2) float32 per insertion for `target`; "roll" is exactly `targets_from_columns`."""
    if target == "roll":
        return [targets_from_columns(c) for c in insertions]
    return [targets_from_columns({TARGET_SPEC["column"]: training_roll(c, target)}) for c in insertions]


# ------------------------------------------------------------------------------ split
def split_folds(ids: Sequence[int], seed: int, n_members: int = 1, val_fraction: float = VAL_FRACTION) -> list[dict[str, list[int]]]:
    """Seeded split by insertion: for each member, its train and val insertion ids.

    n_val = max(1, round(n·val_fraction)); member k validates on the k-th block of n_val ids
    of a seeded permutation and trains on all the others."""
    ids = sorted(int(i) for i in ids)
    n = len(ids)
    if n < 2:
        raise ValueError(f"training needs at least 2 insertions (1 to train, 1 to validate), the dataset has {n}")
    n_val = max(1, int(round(n * val_fraction)))
    n_val = min(n_val, n - 1)
    if n_members * n_val > n or n - n_val < 1:
        raise ValueError(
            f"an ensemble of {n_members} members needs {n_members} disjoint validation folds of {n_val} insertions, "
            f"but the dataset has only {n}"
        )
    perm = stream(seed, "split").permutation(n)
    folds = []
    for k in range(n_members):
        val_idx = set(perm[k * n_val:(k + 1) * n_val].tolist())
        folds.append({
            "train": [ids[i] for i in range(n) if i not in val_idx],
            "val": sorted(ids[i] for i in val_idx),
        })
    return folds


# ------------------------------------------------------------------------------ torch
@contextlib.contextmanager
def torch_determinism(threads: int) -> Iterator[None]:
    """Deterministic algorithms and a fixed thread count for the block; restored after."""
    import torch

    import torch.utils.deterministic as tud

    prev_threads = torch.get_num_threads()
    prev_det = torch.are_deterministic_algorithms_enabled()
    prev_fill = tud.fill_uninitialized_memory
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True)
    # Deterministic mode also fills every new uninitialised tensor with NaN (a debugging aid:
    # no op here reads such memory, so the bits do not depend on it); that filling is a share of
    # every epoch (torch profiler: benchmarks/RESULTS.md, issue 22).
    tud.fill_uninitialized_memory = False
    try:
        yield
    finally:
        tud.fill_uninitialized_memory = prev_fill
        torch.use_deterministic_algorithms(prev_det)
        torch.set_num_threads(prev_threads)


def _masked_rmse(y, Y, mask):
    """√(Σ mask·(y − Y)² / (2·Σ mask)): RMSE over all real samples and both outputs."""
    import torch

    m = mask.unsqueeze(-1).to(y.dtype)
    return torch.sqrt(((y - Y) ** 2 * m).sum() / (m.sum() * y.shape[-1]))


@dataclass
class MemberResult:
    arrays: dict[str, np.ndarray]
    train_ids: list[int]
    val_ids: list[int]
    val_rmse: float
    train_rmse: float
    best_epoch: int
    epochs: int
    history: list[dict[str, float]]
    wall_s: float


@dataclass
class TrainResult:
    architecture: Architecture
    settings: TrainSettings
    members: list[MemberResult]
    ekf_record: dict[str, Any] | None
    wall_s: float
    dataset: dict[str, Any] = field(default_factory=dict)
    ekf_wall_s: float = 0.0
    lineage: dict[str, Any] | None = None
    """Base model, datasets and settings of a fine-tuned model (estimation.finetune); None from scratch."""

    @property
    def val_rmse(self) -> float:
        return float(np.mean([m.val_rmse for m in self.members]))

    @property
    def train_rmse(self) -> float:
        return float(np.mean([m.train_rmse for m in self.members]))

    def metrics(self) -> dict[str, Any]:
        ms = self.members
        out: dict[str, Any] = {
            "val_rmse": self.val_rmse,
            "train_rmse": self.train_rmse,
            "epochs": int(max(m.epochs for m in ms)),
            "best_epoch": int(ms[0].best_epoch) if len(ms) == 1 else [m.best_epoch for m in ms],
            "n_train": len(ms[0].train_ids),
            "n_val": len(ms[0].val_ids),
            "n_members": len(ms),
            "train_wall_s": self.wall_s,
            "lstm_wall_s": float(sum(m.wall_s for m in ms)),
            "ekf_tuning_wall_s": self.ekf_wall_s,
            "paper_val_rmse": 0.0457,
        }
        if len(ms) > 1:
            out["members"] = [
                {"val_rmse": m.val_rmse, "train_rmse": m.train_rmse, "epochs": m.epochs, "best_epoch": m.best_epoch}
                for m in ms
            ]
        if self.ekf_record is not None:
            out["ekf_train_rmse"] = self.ekf_record["best_rmse"]
        out["history"] = [m.history for m in ms] if len(ms) > 1 else ms[0].history
        return out

    def config(self) -> dict[str, Any]:
        s = self.settings
        return {
            "schema_version": "needle-mj/model/1",
            "kind": "lstm",
            "architecture": self.architecture.model_dump(),
            "features": copy.deepcopy(FEATURE_SPEC),
            "target": copy.deepcopy(TARGET_SPEC),
            "split": {
                "by": "insertion",
                "seed": s.seed,
                "val_fraction": s.val_fraction,
                "members": [{"train": m.train_ids, "val": m.val_ids} for m in self.members],
            },
            "training": {
                **s.model_dump(),
                "loss": "RMSE of [sin θ, cos θ] over all time steps of all insertions in the mini-batch (padding masked)",
                "optimizer": "Adam (β = 0.9, 0.999; ε = 1e-8)",
                "early_stopping": "on validation RMSE; best epoch kept",
                "initialisation": "MATLAB defaults: Glorot-uniform input/dense, orthogonal recurrent, unit forget-gate bias",
                "torch_version": _torch_version(),
            },
            "dataset": self.dataset,
            "metrics": {k: v for k, v in self.metrics().items() if k not in ("history", "members")},
            **({"lineage": self.lineage} if self.lineage is not None else {}),
        }


def _torch_version() -> str:
    import torch

    return str(torch.__version__)


ProgressFn = Callable[[dict[str, Any]], None]


def train_member(
    arch: Architecture, settings: TrainSettings, X: Sequence[np.ndarray], Y: Sequence[np.ndarray],
    ids: Sequence[int], train_ids: Sequence[int], val_ids: Sequence[int], member: int,
    progress: ProgressFn | None = None, warm: WarmStart | None = None,
) -> MemberResult:
    """Train one member; X[i] (T_i, 8), Y[i] (T_i, 2) float32 for insertion ids[i].
    With `warm`, start from its base model's weights and freeze its groups (estimation.finetune)."""
    import torch

    t0 = time.perf_counter()
    index = {int(i): j for j, i in enumerate(ids)}
    tr = [index[i] for i in train_ids]
    va = [index[i] for i in val_ids]
    Xtr, Mtr = padded([X[j] for j in tr])
    Ytr, _ = padded([Y[j] for j in tr])
    Xva, Mva = padded([X[j] for j in va])
    Yva, _ = padded([Y[j] for j in va])
    len_tr = Mtr.sum(1)
    Xtr_t, Ytr_t, Mtr_t = torch.from_numpy(Xtr), torch.from_numpy(Ytr), torch.from_numpy(Mtr)
    Xva_t, Yva_t, Mva_t = torch.from_numpy(Xva), torch.from_numpy(Yva), torch.from_numpy(Mva)

    rng = stream(child(settings.seed, member), "init")
    torch_seed = int(rng.integers(2**62))
    order_rng = np.random.default_rng(int(rng.integers(2**62)))
    torch.manual_seed(torch_seed)
    gen = torch.Generator().manual_seed(torch_seed)
    model = torch_module(arch)
    model.init_matlab(gen)
    if warm is not None:
        warm.apply(model, member)
    trainable = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.Adam(trainable, lr=settings.learning_rate, weight_decay=settings.weight_decay)

    def evaluate(Xt, Yt, Mt) -> float:
        model.eval()
        with torch.no_grad():
            y, _ = model(Xt)
            return float(_masked_rmse(y, Yt, Mt))

    best = (math.inf, 0, copy.deepcopy(model.state_dict()))
    if warm is not None:  # the base itself is a candidate: fine-tuning never ends worse on validation
        best = (evaluate(Xva_t, Yva_t, Mva_t), 0, best[2])
    history: list[dict[str, float]] = []
    epoch = 0
    for epoch in range(1, settings.max_epochs + 1):
        model.train()
        perm = order_rng.permutation(len(tr))
        losses, weights = [], []
        for b0 in range(0, len(perm), settings.batch_size):
            bi = perm[b0:b0 + settings.batch_size]
            T = int(len_tr[bi].max())  # crop the padding that no insertion of this batch needs
            xb, yb, mb = Xtr_t[bi, :T], Ytr_t[bi, :T], Mtr_t[bi, :T]
            opt.zero_grad(set_to_none=True)
            y, _ = model(xb)
            loss = _masked_rmse(y, yb, mb)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), settings.grad_clip_norm)
            opt.step()
            losses.append(float(loss.detach()))
            weights.append(float(mb.sum()))
        train_loss = float(np.sqrt(np.average(np.square(losses), weights=weights)))
        val = evaluate(Xva_t, Yva_t, Mva_t)
        if not math.isfinite(val):
            raise ValueError(f"training diverged at epoch {epoch} (validation RMSE {val}); lower --learning-rate")
        if val < best[0]:
            best = (val, epoch, copy.deepcopy(model.state_dict()))
        history.append({"epoch": epoch, "train_loss": train_loss, "val_rmse": val})
        if progress:
            progress({"member": member, "epoch": epoch, "max_epochs": settings.max_epochs, "train_loss": train_loss,
                      "val_rmse": val, "best_val_rmse": best[0], "best_epoch": best[1]})
        if epoch - best[1] >= settings.patience:
            break
    model.load_state_dict(best[2])
    train_rmse = evaluate(Xtr_t, Ytr_t, Mtr_t)
    return MemberResult(
        arrays=module_to_arrays(model), train_ids=[int(i) for i in train_ids], val_ids=[int(i) for i in val_ids],
        val_rmse=best[0], train_rmse=train_rmse, best_epoch=best[1], epochs=epoch, history=history,
        wall_s=time.perf_counter() - t0,
    )


def train(
    ds: Dataset, insertions: Sequence[Mapping[str, np.ndarray]], arch: Architecture | None = None,
    settings: TrainSettings | None = None, progress: ProgressFn | None = None,
    ekf_progress: Callable[[int, int], None] | None = None, warm: WarmStart | None = None,
) -> TrainResult:
    """Train the LSTM (all members) and, if settings.tune_ekf, tune the EKF on member 0's
    training insertions. Pure computation: nothing is written. `warm`: fine-tune from a base
    model (estimation.finetune.prepare_warm_start) and record the lineage."""
    arch = arch or Architecture()
    settings = settings or TrainSettings()
    t0 = time.perf_counter()
    ids = [int(c["insertion"][0]) for c in insertions]
    folds = split_folds(ids, settings.seed, arch.n_members, settings.val_fraction)
    Y = training_targets(insertions, settings.target)  # first: a missing tracker column fails before any work
    X = [features_from_columns(c) for c in insertions]
    members = []
    ekf_record, ekf_wall, background = None, 0.0, None
    ekf_train = [c for c in insertions if int(c["insertion"][0]) in set(folds[0]["train"])] if settings.tune_ekf else []
    if settings.tune_ekf and spare_core(settings.threads):
        # the Q grid is numpy, one core per process, and the LSTM torch on `threads`: the grid's
        # jobs run on every core beside the LSTM (and on all of them once it is done), so the
        # wall time is about the total CPU time over the cores, not the sum (same bits either way)
        from needle_mj.workers import usable_cpus

        background = BackgroundTune(ekf_train, ds.manifest, settings.target, ekf_progress, workers=usable_cpus())
    # (if the LSTM fails, a background search is left to end on its own: a daemon worker that
    # also exits with this process, so a Ctrl-C is not held up by it)
    with torch_determinism(settings.threads):
        for k, fold in enumerate(folds):
            members.append(train_member(arch, settings, X, Y, ids, fold["train"], fold["val"], k, progress, warm))
    if background is not None:
        ekf_record, ekf_wall = background.wait()
    elif settings.tune_ekf:
        t_ekf = time.perf_counter()
        ekf_record = tune_ekf(ekf_train, ds.manifest, ekf_progress, target=settings.target)
        ekf_wall = time.perf_counter() - t_ekf
    m = ds.manifest
    provenance = {
        "path": str(Path(ds.path).resolve()), "schema_version": m.get("schema_version"), "tissue": m.get("tissue"),
        "seed": m.get("seed"), "n_insertions": len(ids), "generator": m.get("generator"),
    }
    lineage = warm.lineage(ds.path, settings.model_dump()) if warm is not None else None
    return TrainResult(arch, settings, members, ekf_record, time.perf_counter() - t0, provenance, ekf_wall, lineage)


# ------------------------------------------------------------------------------ EKF
def spare_core(threads: int) -> bool:
    """Whether this process may use more CPUs than `threads`."""
    from needle_mj.workers import usable_cpus

    return usable_cpus() > threads


def manifest_ekf_options(manifest: Mapping[str, Any]) -> dict[str, float]:
    """What a dataset's manifest says about the EKF's inputs: the tissue's nominal κ
    (params.tissue.curvature.mean_per_m) and the 5-DOF sensor RMS (params.sensor), where given.
    The sections are validated by the presets' models (`needle_mj.config.params_sections`): a
    malformed or impossible value is refused (ConfigError, one line), never replaced by a default."""
    from needle_mj.config import params_sections

    params = manifest.get("params", {}) if isinstance(manifest, Mapping) else {}
    sections = params_sections(params, "dataset manifest")
    out: dict[str, float] = {}
    if "tissue" in sections:
        out["kappa_per_m"] = float(sections["tissue"].curvature.mean_per_m)
    if "sensor" in sections:
        for src, dst in (("position_rms_5dof_m", "position_rms_m"), ("angle_rms_5dof_rad", "angle_rms_rad")):
            if src in params["sensor"]:  # only what the manifest gives: the rest stays the EKF's own
                out[dst] = float(getattr(sections["sensor"], src))
    return out


def ekf_params(base: Any = None, kappa_per_m: float | None = None, position_rms_m: float | None = None,
               angle_rms_rad: float | None = None):
    """EKF parameters: `base` (tuned EKFParams, or None for the module defaults) with κ and
    the sensor noise replaced where given."""
    from estimation.ekf import EKFParams

    p = base or EKFParams()
    upd: dict[str, float] = {}
    if kappa_per_m is not None:
        upd["kappa_per_m"] = float(kappa_per_m)
    if position_rms_m is not None or angle_rms_rad is not None:
        ref = EKFParams.from_sensor(
            position_rms_m if position_rms_m is not None else p.position_std_m * math.sqrt(3.0),
            angle_rms_rad if angle_rms_rad is not None else p.axis_std_rad * math.sqrt(2.0),
        )
        upd["position_std_m"] = ref.position_std_m
        upd["axis_std_rad"] = ref.axis_std_rad
    return EKFParams(**{**p.model_dump(), **upd})


GRID_JOB_POINTS = 15
"""Grid points per job of the EKF's Q search (`tune_ekf`): fixed, so the record's bits do not
depend on how many processes ran the jobs."""


def _tune_setup(insertions: Sequence[Mapping[str, np.ndarray]], manifest: Mapping[str, Any], target: str):
    from estimation.ekf import SequenceInputs, grid_axes, grid_combos

    inputs = SequenceInputs.from_insertions(insertions)
    roll, _ = padded([training_roll(c, target)[:, None] for c in insertions])
    opts = manifest_ekf_options(manifest)
    base = ekf_params(None, **opts)
    commanded = bool(insertions) and all("u_roll_command" in c for c in insertions)
    axes = grid_axes(base)
    combos = grid_combos(axes)
    # the searches: the executed rates, and (recordings of a commanded drive) the commanded ones
    searches = [(inputs, base)]
    if commanded:
        # the paper's EKF is fed the commanded rates: its likelihood-ranked Q is tuned on them too
        # (the same grid; the RMSE-ranked `params` stay those of the executed rates)
        searches.append((SequenceInputs.from_insertions(insertions, "commanded"), base.model_copy(update={"roll_input": "commanded"})))
    jobs = [(k, c0, min(c0 + GRID_JOB_POINTS, len(combos))) for k in range(len(searches))
            for c0 in range(0, len(combos), GRID_JOB_POINTS)]
    return searches, roll[..., 0], opts, axes, combos, jobs


def _tune_finish(insertions, searches, opts, axes, combos, sq, nll) -> dict[str, Any]:
    """The ekf.json record from the searches' scores sq, nll (n_searches, n_points)."""
    from estimation.ekf import tune_record

    (inputs, base), *rest = searches
    _, record = tune_record(base, axes, combos, sq[0], nll[0], inputs.lengths)
    if rest:
        (cmd_inputs, cmd_base), = rest
        _, cmd = tune_record(cmd_base, axes, combos, sq[1], nll[1], cmd_inputs.lengths)
        record["likelihood_executed"] = {"params": record["params_likelihood"], "rmse": record["likelihood_rmse"],
                                         "nll_per_sample": record["likelihood_nll_per_sample"]}
        record.update(params_likelihood=cmd["params_likelihood"], likelihood_rmse=cmd["likelihood_rmse"],
                      likelihood_nll_per_sample=cmd["likelihood_nll_per_sample"], likelihood_roll_input="commanded",
                      results_commanded=cmd["results"])
    record["training_insertions"] = [int(c["insertion"][0]) for c in insertions]
    record["kappa_source"] = "dataset manifest params.tissue.curvature.mean_per_m" if "kappa_per_m" in opts else "default"
    return record


def tune_ekf(insertions: Sequence[Mapping[str, np.ndarray]], manifest: Mapping[str, Any],
             progress: Callable[[int, int], None] | None = None, target: str = "roll") -> dict[str, Any]:
    """Tune the EKF's Q on these (training) insertions against `target`'s θ (`training_roll`);
    returns the ekf.json record (`estimation.ekf.tune`'s search, run in fixed jobs of
    GRID_JOB_POINTS grid points: `BackgroundTune` runs the same jobs on other processes)."""
    from estimation.ekf import grid_scores

    searches, roll, opts, axes, combos, jobs = _tune_setup(insertions, manifest, target)
    sq, nll = np.zeros((len(searches), len(combos))), np.zeros((len(searches), len(combos)))
    for k, a, b in jobs:
        inputs, base = searches[k]
        sq[k, a:b], nll[k, a:b] = grid_scores(inputs, roll, base, combos[a:b])
        if progress:
            progress(k * len(combos) + b, len(searches) * len(combos))
    return _tune_finish(insertions, searches, opts, axes, combos, sq, nll)


_GRID: dict[str, Any] = {}
"""A worker's copy of the search's inputs (`_grid_init`)."""


def _grid_init(searches, roll, combos) -> None:
    _GRID.update(searches=searches, roll=roll, combos=combos)


def _grid_job(job: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """One job of the search in a worker: search k's scores of grid points a…b − 1."""
    from estimation.ekf import grid_scores

    k, a, b = job
    inputs, base = _GRID["searches"][k]
    return grid_scores(inputs, _GRID["roll"], base, _GRID["combos"][a:b])


class BackgroundTune:
    """`tune_ekf`'s jobs on `workers` spawned processes (needle_mj.workers.run_jobs, driven from
    a thread of this process) while the caller trains the LSTM: the search is the EKF's compiled
    step on one core per process, so beside the LSTM it costs little wall time. The record has the
    bits of `tune_ekf` (the same jobs, each deterministic). `progress(done, total)` is called
    (from that thread) as the jobs come back."""

    def __init__(self, insertions: Sequence[Mapping[str, np.ndarray]], manifest: Mapping[str, Any], target: str,
                 progress: Callable[[int, int], None] | None = None, workers: int = 2):
        import threading

        self.t0 = time.perf_counter()
        self._insertions = [{"insertion": np.asarray(c["insertion"][:1])} for c in insertions]
        self._setup = _tune_setup(insertions, manifest, target)
        searches, roll, _opts, _axes, combos, self._jobs = self._setup
        self.total = len(searches) * len(combos)
        self._sq, self._nll = np.zeros((len(searches), len(combos))), np.zeros((len(searches), len(combos)))
        self.progress = progress
        self._done = 0
        self._error: BaseException | None = None
        self._wall = 0.0
        self._thread = threading.Thread(target=self._run, args=(workers, (searches, roll, combos)),
                                        name="needle-mj-ekf-tuning", daemon=True)
        self._thread.start()

    def _run(self, workers: int, initargs: tuple) -> None:
        from needle_mj.workers import run_jobs

        def on_result(job: tuple[int, int, int], res: tuple[np.ndarray, np.ndarray]) -> None:
            k, a, b = job
            self._sq[k, a:b], self._nll[k, a:b] = res
            self._done += b - a
            if self.progress:
                self.progress(self._done, self.total)

        try:
            run_jobs(_grid_job, self._jobs, on_result, workers=workers, initializer=_grid_init, initargs=initargs,
                     describe=lambda job: f"EKF Q grid points {job[1]}-{job[2] - 1} (search {job[0]})")
        except BaseException as err:  # handed to the caller in wait()
            self._error = err
        self._wall = time.perf_counter() - self.t0

    def wait(self) -> tuple[dict[str, Any], float]:
        """The ekf.json record and the search's wall time (s, from its start); raises what a
        worker raised."""
        self._thread.join()
        if self._error is not None:
            from needle_mj.workers import WorkerFailed

            err = self._error
            if isinstance(err, WorkerFailed) and isinstance(err.exception, ValueError):
                raise err.exception  # the in-process search's own one-line error
            raise err
        searches, _roll, opts, axes, combos, _jobs = self._setup
        return _tune_finish(self._insertions, searches, opts, axes, combos, self._sq, self._nll), self._wall


# ------------------------------------------------------------------------------ writing
def write_model(out: str | Path, result: TrainResult) -> Path:
    """Publish the model directory atomically (needle_mj.io.publishing: a locked output, a
    temporary sibling, then a rename, with an ownership record). An earlier model directory
    at `out` is replaced only if it holds nothing but what `train` wrote; anything else
    there is refused, and nothing is written."""
    from estimation.modeldir import save_model_dir
    from needle_mj.io import publishing

    out = Path(out)
    with publishing(out, MODEL_WRITER) as tmp:
        save_model_dir(tmp, result.config(), [m.arrays for m in result.members], result.metrics(), result.ekf_record,
                       _note(result))
    return out


def _legacy_model_names(d: Path) -> set[str] | None:
    """A model directory written before ownership records: the files `train` writes."""
    from estimation.modeldir import OPTIONAL_FILES, REQUIRED_FILES, is_model_dir

    if not is_model_dir(d):
        return None
    return {p.name for p in d.iterdir() if p.name in (*REQUIRED_FILES, *OPTIONAL_FILES)}


def _model_file(name: str) -> bool:
    from estimation.modeldir import OPTIONAL_FILES, REQUIRED_FILES

    return name in (*REQUIRED_FILES, *OPTIONAL_FILES)


def _model_writer():
    from needle_mj.io import Writer

    return Writer("train", "a model directory", may_write=_model_file, legacy=_legacy_model_names)


MODEL_WRITER = _model_writer()
"""What `train` writes into a model directory (needle_mj.io.Writer): only these files are
ever replaced or deleted."""


def check_out(out: Path) -> None:
    """Refuse, before any work, an --out that cannot be written (a file, under a file, not
    writable, a symbolic link) or that holds anything `train` did not write (one line,
    OutputError)."""
    from needle_mj.io import prepare_publish

    prepare_publish(out, MODEL_WRITER, clean=False)


def _note(result: TrainResult) -> str:
    a = result.architecture
    return (
        "# needle-mj LSTM roll estimator\n\n"
        f"X (8) → LSTM ({a.hidden_size}) → FC ({a.fc_size}) → dropout ({a.dropout}) → FC (2); {a.n_members} member(s).\n"
        f"Validation RMSE {result.val_rmse:.4f} (paper: 0.0457), training RMSE {result.train_rmse:.4f}.\n"
        f"Trained on {result.dataset.get('path')} ({result.dataset.get('n_insertions')} insertions).\n"
        "Load with `estimation.make_estimator('lstm', model_dir=...)`; score with `needle-mj score MODEL DATASET`.\n"
    )


# ------------------------------------------------------------------------------ scoring
@dataclass(frozen=True)
class ScoreResult:
    rmse: float
    mean_angular_error_rad: float
    per_insertion: list[dict[str, float]]

    def to_json(self) -> dict[str, Any]:
        return {
            "rmse": self.rmse,
            "mean_angular_error_rad": self.mean_angular_error_rad,
            "n_insertions": len(self.per_insertion),
            "per_insertion": self.per_insertion,
        }


def run_estimator(estimator: Estimator, insertions: Sequence[Mapping[str, np.ndarray]], chunk: int = 256):
    """Run `estimator` online over every insertion, many at once through `estimator.batch`.

    Returns per insertion (θ̃ (T,), R̃ (T, 3, 3)). Shorter insertions are padded with their
    last measurement (zero commands) and the padded outputs discarded."""
    needs6 = getattr(estimator, "needs_6dof", False)
    out: list[tuple[np.ndarray, np.ndarray]] = []
    for c0 in range(0, len(insertions), chunk):
        group = insertions[c0:c0 + chunk]
        seqs = [measurements(c, with_6dof=needs6) for c in group]
        lengths = [len(s) for s in seqs]
        T = max(lengths)
        theta = [np.empty(L) for L in lengths]
        rot = [np.empty((L, 3, 3)) for L in lengths]
        b = estimator.batch(len(group))
        for k in range(T):
            ms = [s[k] if k < len(s) else _hold(s[-1]) for s in seqs]
            ests = b.reset(ms) if k == 0 else b.update(ms)
            for i, e in enumerate(ests):
                if k < lengths[i]:
                    theta[i][k] = e.theta_rad
                    rot[i][k] = e.rotation
        out.extend(zip(theta, rot))
    return out


def _hold(m: Measurement) -> Measurement:
    import dataclasses

    return dataclasses.replace(m, u_insert_m_per_s=0.0, u_roll_rad_per_s=0.0)


def score_outputs(insertions: Sequence[Mapping[str, np.ndarray]], outputs: Sequence[tuple[np.ndarray, np.ndarray]]) -> ScoreResult:
    """Score estimates (θ̃ (T,), R̃ (T, 3, 3)) per insertion against the dataset's truth."""
    from estimation.ekf import sincos_sq_error

    rows, sq_all, om_all = [], [], []
    for cols, (theta, R) in zip(insertions, outputs, strict=True):
        truth = np.asarray(cols["roll"], dtype=float)
        sq = sincos_sq_error(theta, truth)
        R_true = quat_to_mat(np.stack([cols[f"tip_quat_{a}"] for a in "wxyz"], -1).astype(float))
        om = angular_error(R, R_true)
        rows.append({"insertion": int(cols["insertion"][0]), "rmse": float(np.sqrt(sq.mean())),
                     "mean_angular_error_rad": float(om.mean())})
        sq_all.append(sq)
        om_all.append(om)
    return ScoreResult(float(np.sqrt(np.concatenate(sq_all).mean())), float(np.concatenate(om_all).mean()), rows)


def score_estimator(estimator: Estimator, insertions: Sequence[Mapping[str, np.ndarray]]) -> ScoreResult:
    return score_outputs(insertions, run_estimator(estimator, insertions))
