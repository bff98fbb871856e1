"""Warm start and fine-tuning of the LSTM from a trained model directory (issue 15).

    needle-mj train DATASET --init BASE --out MODEL [--freeze lstm,fc] [--finetune-lr LR] [--epochs E]

A lab with few real recordings pretrains on simulated insertions and fine-tunes on its own.

Checks, all made before any training (`prepare_warm_start`), each refusal one line:
- BASE is a valid model directory (`modeldir.load_model_dir`: the files, no pickles, the
  feature definition this code computes, tensor shapes);
- BASE's architecture is the requested one in everything that shapes or reads the weights
  (hidden_size, fc_size, fc_activation). Dropout may differ: it has no weights. The member
  count may differ: member k of the new model starts from BASE's member k mod K_base.
- the frozen groups exist and leave something to train.

Layer groups (the attributes of `estimation.lstm.torch_module`'s network): "lstm" (the
recurrent layer), "fc" (the first fully connected layer), "out" (the regression layer).

Training is `estimation.training.train` with a `WarmStart`: each member's network is built
as usual, then loaded with the base weights, the frozen groups get requires_grad = False,
and Adam sees only the trainable tensors. Early stopping on the new dataset's validation
split, as for training from scratch; the base weights themselves (epoch 0) are a candidate,
so a fine-tuned model is never worse than its base on that split.

Lineage (config.json "lineage"): the base model (resolved path, SHA-256 of its weights and
of its config.json, architecture, training target ("roll" for a base written before
training.target), metrics, its own dataset provenance and lineage), the
fingerprint of the dataset the base was trained on (from the base's record, else computed
from its recorded path if it is still there, else null), the fingerprint of the fine-tuning
dataset, and the fine-tuning settings.

Dataset fingerprint: SHA-256 over manifest.json and every data/*.parquet shard (sorted by
name; name and bytes), so a copy of a dataset has the same fingerprint and any changed
sample changes it.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from estimation.lstm import Architecture, module_from_arrays
from estimation.modeldir import (
    CONFIG_FILE,
    WEIGHTS_FILE,
    ModelBundle,
    ModelDirError,
    is_model_dir,
    load_model_dir,
    training_target,
)
from needle_mj import constants as C
from needle_mj.dataset import dataset_fingerprint, file_sha256  # noqa: F401  (re-exported for the lineage's users)

FREEZE_GROUPS: tuple[str, ...] = ("lstm", "fc", "out")
"""Layer groups that can be frozen, named as the network's attributes."""

SHAPE_FIELDS: tuple[str, ...] = ("hidden_size", "fc_size", "fc_activation")
"""Architecture fields that must match the base model's (they shape or read the weights)."""

DEFAULT_FINETUNE_LR = C.DEFAULT_FINETUNE_LR
"""Adam learning rate for fine-tuning (`needle_mj.constants.DEFAULT_FINETUNE_LR`, 1e-3)."""


class InitError(ModelDirError):
    """An --init model that cannot warm-start this training run (one line)."""


# ------------------------------------------------------------------------------ fingerprints
def model_fingerprint(directory: str | Path) -> dict[str, str]:
    """SHA-256 of a model directory's weights and of its config.json."""
    d = Path(directory)
    return {"weights_sha256": file_sha256(d / WEIGHTS_FILE), "config_sha256": file_sha256(d / CONFIG_FILE)}


# ------------------------------------------------------------------------------ checks
def parse_freeze(text: str | Iterable[str] | None) -> tuple[str, ...]:
    """'lstm,fc' (or a sequence of names) → ('lstm', 'fc') in FREEZE_GROUPS order; refuses
    unknown names and freezing every group."""
    if text is None:
        return ()
    names = [s.strip() for s in (text.split(",") if isinstance(text, str) else text)]
    names = [s for s in names if s]
    unknown = [s for s in names if s not in FREEZE_GROUPS]
    if unknown:
        raise InitError(f"--freeze: unknown layer group(s) {', '.join(unknown)} (groups: {', '.join(FREEZE_GROUPS)})")
    out = tuple(g for g in FREEZE_GROUPS if g in names)
    if len(out) == len(FREEZE_GROUPS):
        raise InitError(f"--freeze {','.join(out)} freezes every layer: nothing would be trained")
    return out


def check_base(base: ModelBundle, arch: Architecture) -> None:
    """Refuse a base model whose architecture differs from `arch` in a SHAPE_FIELDS field."""
    b, a = base.architecture, arch
    for f in SHAPE_FIELDS:
        if getattr(b, f) != getattr(a, f):
            flag = f"--{f.replace('_', '-')}"
            raise InitError(
                f"--init {base.path}: another architecture: its {f} is {getattr(b, f)!r}, this run asks for "
                f"{getattr(a, f)!r}" + (f" (pass {flag} {getattr(b, f)})" if f == "hidden_size" else "")
            )


def load_base(path: str | Path) -> ModelBundle:
    """Load and validate the --init model directory; every problem is one `InitError` line."""
    p = Path(path)
    if not p.exists():
        raise InitError(f"--init {p}: model directory not found")
    if not p.is_dir() or not (p / CONFIG_FILE).is_file() or not is_model_dir(p):
        raise InitError(f"--init {p} is not a model directory (no needle-mj config.json)")
    try:
        return load_model_dir(p)
    except ModelDirError as err:
        raise InitError(f"--init {p}: {err}") from None


# ------------------------------------------------------------------------------ warm start
@dataclass(frozen=True)
class WarmStart:
    """A validated base model and what to freeze; `apply` puts it into a fresh network."""

    base: ModelBundle
    freeze: tuple[str, ...] = ()
    base_fingerprint: Mapping[str, str] | None = None
    architecture: Architecture | None = None
    """The checked architecture to train (None: the caller's own)."""

    @property
    def n_base_members(self) -> int:
        return len(self.base.members)

    def base_member(self, member: int) -> dict[str, np.ndarray]:
        return self.base.members[member % self.n_base_members]

    def apply(self, model, member: int) -> None:
        """Load base member (member mod K_base) into `model` (a `torch_module` network) and
        freeze the chosen groups."""
        src = module_from_arrays(self.base.architecture, self.base_member(member))
        model.load_state_dict(src.state_dict())
        for group in FREEZE_GROUPS:
            for p in getattr(model, group).parameters():
                p.requires_grad_(group not in self.freeze)

    def lineage(self, dataset_path: str | Path, settings: Mapping[str, Any]) -> dict[str, Any]:
        """The lineage record for config.json (see the module docstring)."""
        cfg = self.base.config
        base_ds = dict(cfg.get("dataset") or {})
        fp = base_ds.get("fingerprint")
        source = "recorded by the base model"
        if fp is None:
            p = base_ds.get("path")
            if p and Path(p, "manifest.json").is_file():
                fp, source = dataset_fingerprint(p), f"computed at fine-tuning time from {p}"
            else:
                source = "unknown: the base model records no fingerprint and its dataset path is gone"
        base_fp = dict(self.base_fingerprint or model_fingerprint(self.base.path))
        return {
            "kind": "fine-tuned",
            "base_model": {
                "path": str(Path(self.base.path).resolve()),
                **base_fp,
                "architecture": self.base.architecture.model_dump(),
                "target": training_target(cfg),
                "metrics": {k: self.base.metrics.get(k) for k in ("val_rmse", "train_rmse", "epochs", "n_train", "n_val")},
                "dataset": base_ds,
                "lineage": cfg.get("lineage"),
            },
            "base_dataset": {"path": base_ds.get("path"), "fingerprint": fp, "fingerprint_source": source},
            "dataset": {"path": str(Path(dataset_path).resolve()), "fingerprint": dataset_fingerprint(dataset_path)},
            "settings": {
                "freeze": list(self.freeze),
                "trainable": [g for g in FREEZE_GROUPS if g not in self.freeze],
                "member_init": f"member k starts from base member k mod {self.n_base_members}",
                **{k: settings[k] for k in ("learning_rate", "max_epochs", "patience", "batch_size", "seed", "target") if k in settings},
            },
        }


def prepare_warm_start(init: str | Path, arch: Architecture, freeze: str | Sequence[str] | None = None,
                       out: str | Path | None = None, inherit: Sequence[str] = ()) -> WarmStart:
    """Every --init check, before any training: returns the `WarmStart` or raises `InitError`.

    `inherit`: SHAPE_FIELDS taken from the base instead of `arch` (those the command line
    cannot set); the architecture to train is then `WarmStart.architecture`."""
    groups = parse_freeze(freeze)
    if out is not None and Path(out).resolve() == Path(init).resolve():
        raise InitError(f"--out {out} is the --init model: write the fine-tuned model elsewhere")
    base = load_base(init)
    unknown = set(inherit) - set(SHAPE_FIELDS)
    if unknown:
        raise ValueError(f"only {', '.join(SHAPE_FIELDS)} can be inherited, not {', '.join(sorted(unknown))}")
    arch = arch.model_copy(update={f: getattr(base.architecture, f) for f in inherit})
    check_base(base, arch)
    return WarmStart(base, groups, model_fingerprint(base.path), arch)


def lineage_of(model_dir: str | Path) -> dict[str, Any] | None:
    """The lineage record of a model directory (None for a model trained from scratch)."""
    return json.loads((Path(model_dir) / CONFIG_FILE).read_text()).get("lineage")
