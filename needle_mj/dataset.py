"""Dataset directories in the contract schema (docs/design.md "Contract").

    DIR/manifest.json          schema_version, tissue, seed, n_insertions, rate_hz, generator,
                               params (needle, setup, sensor, tissue, numerics), units
    DIR/data/*.parquet         one row per control sample; this writer puts one insertion per
                               shard (data/insertion_000042.parquet) so that runs can resume

`read_dataset` validates any directory in this schema, whatever made it, and names the
file and column at fault: the manifest's contract keys and their JSON types
(`ManifestModel`), every contract column, and the extra columns an estimator reads
(`ESTIMATOR_EXTRA_COLUMNS`). Other extra columns are allowed and kept unchecked; columns are
matched by name, so their order in a shard does not matter.

Resumable writing (`plan_resume`, `prepare_dataset_dir`) is shared by every command that
writes a dataset (`generate`, `import`, `subset`): one rule for what an existing output may
hold, one order of writes (manifest first, then data/, then one shard per insertion, each
atomic), and one lock, `needle_mj.io.output_lock`, which the caller holds around both.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import re
import contextlib
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StrictInt, StrictStr, ValidationError

from needle_mj import constants as C
from needle_mj.config import ConfigError, params_sections
from needle_mj.geometry import mat_to_quat
from needle_mj.io import atomic_path

if TYPE_CHECKING:
    import pyarrow as pa

# pyarrow (about 0.13 s of a process's start-up, docs/conventions.md) is imported by the functions
# that read or write Parquet: the pool workers of `generate` import this module only for
# `observations_to_columns` (the pool's fork server preloads it, needle_mj.pool_preload).

SCHEMA_VERSION = "needle-mj/dataset/1"

COLUMN_UNITS: dict[str, str] = {
    "insertion": "-",
    "step": "-",
    "t": "s",
    "alpha": "rad",
    "insert_len": "m",
    "u_insert": "m/s",
    "u_roll": "rad/s",
    "tip_pos_x": "m", "tip_pos_y": "m", "tip_pos_z": "m",
    "tip_quat_w": "-", "tip_quat_x": "-", "tip_quat_y": "-", "tip_quat_z": "-",
    "roll": "rad",
    "sensor_pos_x": "m", "sensor_pos_y": "m", "sensor_pos_z": "m",
    "sensor_axis_x": "-", "sensor_axis_y": "-", "sensor_axis_z": "-",
    "target_x": "m", "target_y": "m", "target_z": "m",
}
"""The contract's columns, in order, with their units."""

EXTRA_COLUMN_UNITS: dict[str, str] = {
    "sensor_valid": "-",
    "sensor6_pos_x": "m", "sensor6_pos_y": "m", "sensor6_pos_z": "m",
    "sensor6_quat_w": "-", "sensor6_quat_x": "-", "sensor6_quat_y": "-", "sensor6_quat_z": "-",
    "tip_link_roll": "rad",
    "u_roll_command": "rad/s",
}
"""Extra columns this generator writes: dropout flag, the 6-DOF reading, the tip link's roll
against its path frame, and the roll rate the controller commanded for the period ending at
the sample (`u_roll` is the rate the drive executed: the command of `actuator_latency_steps`
periods earlier, unless the drive skipped it; 0 at the reset)."""

REQUIRED_MANIFEST_KEYS = ("schema_version", "tissue", "seed", "n_insertions", "rate_hz", "generator", "params", "units")
_INT_COLUMNS = ("insertion", "step")

ESTIMATOR_EXTRA_COLUMNS: tuple[str, ...] = (
    "sensor_valid",
    "sensor6_pos_x", "sensor6_pos_y", "sensor6_pos_z",
    "sensor6_quat_w", "sensor6_quat_x", "sensor6_quat_y", "sensor6_quat_z",
    "u_roll_command",
)
"""The extra columns an estimator reads when they are present (the dropout flag; the
oracle's 6-DOF reading; the commanded roll rate, which an EKF fed the controller's commands
reads). The reader checks them like contract columns, because a NaN there
would otherwise reach a score as `rmse nan`."""


class DatasetError(ValueError):
    """A dataset that is missing, corrupt or not in the schema; the message is one line."""


class ManifestModel(BaseModel):
    """The typed contract keys of manifest.json. Extra keys are allowed and kept (other
    writers add their own); JSON types are strict, so "10" is not a count and true is not 1.
    `seed` may be null: an imported real recording has none."""

    model_config = ConfigDict(extra="allow", strict=True)

    schema_version: StrictStr
    tissue: Annotated[StrictStr, Field(min_length=1)]
    seed: Annotated[StrictInt, Field(ge=0)] | None
    n_insertions: Annotated[StrictInt, Field(ge=1)]
    rate_hz: Annotated[float, Field(gt=0, allow_inf_nan=False)]  # strict: an int is fine, "40" is not
    generator: dict[str, Any]
    params: dict[str, Any]
    units: dict[str, StrictStr]


_SHARD_NAME = re.compile(r"insertion_(\d+)\.parquet")


def shard_name(insertion: int) -> str:
    return f"insertion_{insertion:06d}.parquet"


def shard_index(name: str) -> int | None:
    """The insertion id in a shard file name written by `shard_name`, or None for any other name."""
    m = _SHARD_NAME.fullmatch(name)
    return int(m.group(1)) if m else None


def not_a_dataset(directory: Path) -> str | None:
    """For `needle_mj.io.check_output_path(ours=...)` (generate, import, subset): None if the
    non-empty `directory` holds a dataset to resume into (its own manifest.json and data/,
    with no symbolic link where a shard is written), else why not. The manifest's content
    is compared with the request later, by the command."""
    mf, data = directory / "manifest.json", directory / "data"
    if mf.is_symlink() or data.is_symlink():
        return "holds a symbolic link where a dataset's manifest.json or data/ goes"
    if not mf.is_file() and _only_temporaries(directory):
        return None  # a writer between mkdir and its manifest's rename (live: the lock decides; killed: a fresh start)
    if not mf.is_file():
        return "is not empty and holds no dataset manifest"
    if data.exists() and (not data.is_dir() or any(p.is_symlink() for p in data.iterdir())):
        return "holds a data/ that is not a directory of shards (or holds a symbolic link)"
    return None


def manifest_difference(existing: Mapping[str, Any], requested: Mapping[str, Any]) -> str | None:
    """The first difference between an existing manifest and a requested one, as one line
    ('params.tissue.name: "gelatin" in the dataset, "brain" requested'), or None.

    Both sides are compared as JSON values (tuples and lists alike, numbers by value), so a
    manifest read back from disk equals the one it was written from.
    """
    return _first_difference(json.loads(json.dumps(existing)), json.loads(json.dumps(requested)), "")


def _first_difference(a: Any, b: Any, path: str) -> str | None:
    if isinstance(a, dict) and isinstance(b, dict):
        for key in list(a) + [k for k in b if k not in a]:
            sub = f"{path}.{key}" if path else str(key)
            if key not in b:
                return f"{sub}: {_short(a[key])} in the dataset, absent from the request"
            if key not in a:
                return f"{sub}: absent from the dataset, {_short(b[key])} requested"
            diff = _first_difference(a[key], b[key], sub)
            if diff:
                return diff
        return None
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return f"{path}: {len(a)} entries in the dataset, {len(b)} requested"
        for k, (x, y) in enumerate(zip(a, b)):
            diff = _first_difference(x, y, f"{path}[{k}]")
            if diff:
                return diff
        return None
    if isinstance(a, bool) or isinstance(b, bool):
        same = a is b
    elif isinstance(a, (int, float)) and isinstance(b, (int, float)):
        same = a == b  # JSON may write a whole float either way
    else:
        same = type(a) is type(b) and a == b
    return None if same else f"{path or 'manifest'}: {_short(a)} in the dataset, {_short(b)} requested"


def _short(v: Any, limit: int = 60) -> str:
    text = json.dumps(v, ensure_ascii=False)
    return text if len(text) <= limit else text[: limit - 1] + "…"


# ------------------------------------------------------------------------------ writing
def observations_to_columns(insertion: int, observations: list, target: np.ndarray,
                            u_roll_command: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Columns (contract + extras) for one insertion's list of `Observation`s; with
    `u_roll_command` (one per observation, rad/s), the commanded roll rate too."""
    n = len(observations)
    tgt = np.asarray(target, dtype=float).reshape(3)
    cols: dict[str, np.ndarray] = {
        "insertion": np.full(n, insertion, dtype=np.int64),
        "step": np.array([o.step for o in observations], dtype=np.int64),
        "t": np.array([o.t_s for o in observations]),
        "alpha": np.array([o.alpha_rad for o in observations]),
        "insert_len": np.array([o.insert_len_m for o in observations]),
        "u_insert": np.array([o.u_insert_m_per_s for o in observations]),
        "u_roll": np.array([o.u_roll_rad_per_s for o in observations]),
    }
    pos = np.array([o.tip_position_m for o in observations])
    # one batched conversion (bit-identical to each Observation.tip_quat, and much cheaper)
    quat = mat_to_quat(np.array([o.tip_rotation for o in observations]))
    s5p = np.array([o.sensor5.position_m for o in observations])
    s5a = np.array([o.sensor5.axis for o in observations])
    s6p = np.array([o.sensor6.position_m for o in observations])
    s6q = mat_to_quat(np.array([o.sensor6.rotation for o in observations]))
    for j, ax in enumerate("xyz"):
        cols[f"tip_pos_{ax}"] = pos[:, j]
    for j, ax in enumerate("wxyz"):
        cols[f"tip_quat_{ax}"] = quat[:, j]
    cols["roll"] = np.array([o.roll_rad for o in observations])
    for j, ax in enumerate("xyz"):
        cols[f"sensor_pos_{ax}"] = s5p[:, j]
    for j, ax in enumerate("xyz"):
        cols[f"sensor_axis_{ax}"] = s5a[:, j]
    for j, ax in enumerate("xyz"):
        cols[f"target_{ax}"] = np.full(n, tgt[j])
    cols["sensor_valid"] = np.array([o.sensor5.valid for o in observations], dtype=bool)
    for j, ax in enumerate("xyz"):
        cols[f"sensor6_pos_{ax}"] = s6p[:, j]
    for j, ax in enumerate("wxyz"):
        cols[f"sensor6_quat_{ax}"] = s6q[:, j]
    cols["tip_link_roll"] = np.array([o.tip_link_roll_rad for o in observations])
    if u_roll_command is not None:
        cmd = np.asarray(u_roll_command, dtype=float)
        if cmd.shape != (n,):
            raise ValueError(f"u_roll_command needs one value per observation ({n}), got shape {cmd.shape}")
        cols["u_roll_command"] = cmd.copy()
    return cols


@functools.cache
def _umask() -> int:
    # read once: os.umask can only be queried by setting it, which is process-wide
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _readable_like_a_normal_file(tmp: Path) -> None:
    """Give a temporary file the mode a plain open() would (0666 less the umask): mkstemp
    makes it 0600, and the rename would carry that onto a dataset meant to be shared."""
    os.chmod(tmp, 0o666 & ~_umask())


def write_shard(path: str | Path, columns: Mapping[str, np.ndarray]) -> None:
    """Write one Parquet shard atomically (temporary file, then rename)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table({k: pa.array(np.asarray(v)) for k, v in columns.items()})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")
        _readable_like_a_normal_file(tmp)


def write_manifest(directory: str | Path, manifest: Mapping[str, Any]) -> None:
    """Write DIR/manifest.json atomically."""
    missing = [k for k in REQUIRED_MANIFEST_KEYS if k not in manifest]
    if missing:
        raise DatasetError(f"manifest lacks {', '.join(missing)}")
    with atomic_path(Path(directory) / "manifest.json") as tmp:
        tmp.write_text(json.dumps(dict(manifest), indent=2, sort_keys=False) + "\n")
        _readable_like_a_normal_file(tmp)


def make_manifest(
    *, tissue: str, seed: int, n_insertions: int, params: Mapping[str, Any], generator_version: str,
    rate_hz: float = C.CONTROL_RATE_HZ, extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    return {
        "schema_version": SCHEMA_VERSION,
        "tissue": tissue,
        "seed": seed,
        "n_insertions": n_insertions,
        "rate_hz": rate_hz,
        "generator": {"name": "needle-mj", "version": generator_version},
        "params": dict(params),
        "units": {**COLUMN_UNITS, **EXTRA_COLUMN_UNITS},
        **(dict(extra) if extra else {}),
    }


# ------------------------------------------------------------------------------ reading
@dataclass(frozen=True)
class Dataset:
    """A validated dataset: its manifest and its rows (all shards, sorted by insertion, step)."""

    path: Path
    manifest: dict[str, Any]
    columns: dict[str, np.ndarray]

    @property
    def insertion_ids(self) -> np.ndarray:
        return np.unique(self.columns["insertion"])

    @property
    def n_insertions(self) -> int:
        return len(self.insertion_ids)

    def insertions(self) -> Iterator[dict[str, np.ndarray]]:
        """Per-insertion column dicts, in insertion order."""
        ins = self.columns["insertion"]
        bounds = np.flatnonzero(np.diff(ins)) + 1
        starts = np.concatenate([[0], bounds])
        ends = np.concatenate([bounds, [len(ins)]])
        for a, b in zip(starts, ends):
            yield {k: v[a:b] for k, v in self.columns.items()}


def read_manifest(directory: str | Path) -> dict[str, Any]:
    d = Path(directory)
    if not d.exists():
        raise DatasetError(f"dataset not found: {d}")
    if not d.is_dir():
        raise DatasetError(f"not a dataset directory: {d}")
    mf = d / "manifest.json"
    if not mf.is_file():
        raise DatasetError(f"not a dataset: {mf} is missing")
    try:
        manifest = json.loads(mf.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DatasetError(f"corrupt manifest {mf}: {err}") from None
    if not isinstance(manifest, dict):
        raise DatasetError(f"corrupt manifest {mf}: not a JSON object")
    missing = [k for k in REQUIRED_MANIFEST_KEYS if k not in manifest]
    if missing:
        raise DatasetError(f"manifest {mf} lacks key(s): {', '.join(missing)}")
    if manifest["schema_version"] != SCHEMA_VERSION:
        raise DatasetError(f"{mf}: schema_version {_short(manifest['schema_version'])} is not {SCHEMA_VERSION!r}")
    try:
        ManifestModel.model_validate(manifest)
    except ValidationError as err:
        first = err.errors()[0]
        key = _data_path(manifest, first["loc"]) or "manifest"
        got = _short(first["input"], 40) if "input" in first else "?"
        raise DatasetError(f"manifest {mf}: key {key!r} is {got}: {first['msg'].lower()}") from None
    try:  # the parameter sets by the presets' own models, so no reader uses an impossible value
        params_sections(manifest["params"], f"manifest {mf}")
    except ConfigError as err:
        raise DatasetError(str(err)) from None
    return manifest


def _names(names: list[str], limit: int = 6) -> str:
    """Column names for a one-line message: plain names as they are, others quoted (escaped)."""
    shown = [n if n.isidentifier() else repr(n) for n in names[:limit]]
    return ", ".join(shown) + (f" (+{len(names) - limit} more)" if len(names) > limit else "")


def _data_path(data: Any, loc: tuple) -> str:
    """The part of a pydantic error location that indexes into `data` ("units.roll"),
    without the union-branch tags pydantic appends ("seed.int")."""
    parts = []
    for p in loc:
        if isinstance(data, dict) and p in data:
            data = data[p]
        elif isinstance(data, list) and isinstance(p, int) and 0 <= p < len(data):
            data = data[p]
        else:
            break
        parts.append(str(p))
    return ".".join(parts)


def read_dataset(directory: str | Path, require_complete: bool = True) -> Dataset:
    """Read and validate a dataset directory. Raises `DatasetError` naming the problem."""
    d = Path(directory)
    manifest = read_manifest(d)
    shards = sorted((d / "data").glob("*.parquet"))
    if not shards:
        raise DatasetError(f"dataset {d} has no data/*.parquet shards")
    parts = [read_shard(shard) for shard in shards]
    names = list(parts[0])
    for shard, part in zip(shards, parts):
        # columns are named, so their order within a shard does not matter
        if set(part) != set(names):
            only_here = sorted(set(part) - set(names))
            only_first = sorted(set(names) - set(part))
            what = "; ".join(
                s for s in (
                    f"only it has {_names(only_here)}" if only_here else "",
                    f"it lacks {_names(only_first)}" if only_first else "",
                ) if s
            )
            raise DatasetError(f"shard {shard} has different columns from {shards[0].name}: {what}")
    columns = {k: np.concatenate([p[k] for p in parts]) for k in names}
    order = np.lexsort((columns["step"], columns["insertion"]))
    columns = {k: v[order] for k, v in columns.items()}
    ins, step = columns["insertion"], columns["step"]
    dup = (np.diff(ins) == 0) & (np.diff(step) == 0)
    if np.any(dup):
        k = int(np.flatnonzero(dup)[0])
        raise DatasetError(f"dataset {d}: duplicate row for insertion {ins[k]} step {step[k]}")
    n_found = len(np.unique(ins))
    if require_complete and n_found != int(manifest["n_insertions"]):
        raise DatasetError(f"dataset {d}: manifest says {manifest['n_insertions']} insertions, shards hold {n_found}")
    return Dataset(path=d, manifest=manifest, columns=columns)


def read_shard(path: str | Path) -> dict[str, np.ndarray]:
    """Read and validate one shard: its columns as arrays. Raises `DatasetError` naming the
    file and the problem (unreadable file, missing or non-numeric column, bad values, or an
    `insertion` column that disagrees with a `shard_name`-style file name)."""
    import pyarrow.parquet as pq

    shard = Path(path)
    if shard.is_dir():  # pyarrow would read a directory as an (empty) partitioned dataset
        raise DatasetError(f"shard {shard} is a directory, not a Parquet file")
    try:
        table = pq.read_table(shard)
        _ = table.column_names  # decoded lazily: a damaged footer's non-UTF-8 name fails here
    except Exception as err:  # pyarrow raises several types for damaged files
        msg = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise DatasetError(f"corrupt shard {shard}: {msg}") from None
    if table.num_rows == 0:
        raise DatasetError(f"shard {shard} has no rows")
    cols = _validate_table(table, shard)
    index = shard_index(shard.name)
    if index is not None and len(cols["insertion"]) and np.any(cols["insertion"] != index):
        found = int(cols["insertion"][cols["insertion"] != index][0])
        raise DatasetError(f"shard {shard} holds insertion {found}, but its name says {index}")
    return cols


def _validate_table(table: pa.Table, shard: Path) -> dict[str, np.ndarray]:
    import pyarrow as pa

    present = set(table.column_names)
    if len(present) != len(table.column_names):
        dup = sorted({c for c in table.column_names if table.column_names.count(c) > 1})
        raise DatasetError(f"shard {shard} has duplicate column(s): {_names(dup)}")
    for name in COLUMN_UNITS:
        if name not in present:
            raise DatasetError(f"shard {shard} lacks required column {name!r}")
    out: dict[str, np.ndarray] = {}
    for name in table.column_names:
        col = table.column(name)
        if name == "sensor_valid":
            if not (pa.types.is_boolean(col.type) or pa.types.is_integer(col.type)):
                raise DatasetError(f"shard {shard}: column {name!r} has type {col.type}, expected a boolean")
            if col.null_count:
                raise DatasetError(f"shard {shard}: column {name!r} has {col.null_count} missing values")
            arr = col.to_numpy(zero_copy_only=False)
            if not pa.types.is_boolean(col.type) and not np.all((arr == 0) | (arr == 1)):
                raise DatasetError(f"shard {shard}: column {name!r} must hold 0/1 or true/false")
            out[name] = arr
        elif name in COLUMN_UNITS or name in ESTIMATOR_EXTRA_COLUMNS:
            if not (pa.types.is_integer(col.type) or pa.types.is_floating(col.type)):
                raise DatasetError(f"shard {shard}: column {name!r} has type {col.type}, expected a number")
            if col.null_count:
                raise DatasetError(f"shard {shard}: column {name!r} has {col.null_count} missing values")
            arr = col.to_numpy()
            if name in _INT_COLUMNS:
                # inf equals its own rounding: refuse it here, before a cast would turn it into garbage
                if pa.types.is_floating(col.type) and not np.all(np.isfinite(arr) & (arr == np.round(arr))):
                    raise DatasetError(f"shard {shard}: column {name!r} must hold whole numbers")
                arr = arr.astype(np.int64)
            else:
                arr = arr.astype(np.float64)
                if not np.all(np.isfinite(arr)):
                    raise DatasetError(f"shard {shard}: column {name!r} has non-finite values")
            out[name] = arr
        else:
            try:
                out[name] = col.to_numpy(zero_copy_only=False)
            except (pa.ArrowException, ValueError, TypeError) as err:
                raise DatasetError(f"shard {shard}: extra column {name!r} of type {col.type} cannot be read: {err}") from None
    with np.errstate(over="ignore"):  # a huge component squares to inf: still "not a unit vector"
        n = np.sqrt(out["sensor_axis_x"] ** 2 + out["sensor_axis_y"] ** 2 + out["sensor_axis_z"] ** 2)
    if np.any(np.abs(n - 1.0) > 1e-3):
        raise DatasetError(f"shard {shard}: sensor_axis_* is not a unit vector (norm {n.min():.3g}–{n.max():.3g})")
    for prefix in ("tip_quat", "sensor6_quat"):
        if all(f"{prefix}_{a}" in out for a in "wxyz"):
            with np.errstate(over="ignore"):
                q = np.sqrt(sum(out[f"{prefix}_{a}"] ** 2 for a in "wxyz"))
            if np.any(np.abs(q - 1.0) > 1e-3):
                k = int(np.argmax(np.abs(q - 1.0)))
                raise DatasetError(f"shard {shard}: {prefix}_* is not a unit quaternion (norm {q[k]:.3g} in row {k})")
    return out


# ------------------------------------------------------------------------------ fingerprints
def file_sha256(path: str | Path) -> str:
    """SHA-256 (hex) of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def dataset_fingerprint(directory: str | Path) -> str:
    """SHA-256 over a dataset's manifest.json and its shards (names and bytes), in name order:
    the same content gives the same fingerprint wherever the directory lies."""
    d = Path(directory)
    h = hashlib.sha256()
    h.update(b"manifest.json\0" + (d / "manifest.json").read_bytes())
    for shard in sorted((d / "data").glob("*.parquet")):
        h.update(shard.name.encode() + b"\0" + bytes.fromhex(file_sha256(shard)))
    return h.hexdigest()


# ------------------------------------------------------------------------------ resumable writing
_STALE_TEMPORARY = re.compile(r"\.(insertion_\d+\.parquet|manifest\.json)\.[A-Za-z0-9_]+\.tmp")


def _is_our_temporary(p: Path) -> bool:
    return is_stale_temporary(p.name) and p.is_file() and not p.is_symlink()


def _remove_temporaries(directory: Path) -> None:
    for p in directory.iterdir():
        if _is_our_temporary(p):
            p.unlink(missing_ok=True)


def _only_temporaries(directory: Path) -> bool:
    """Whether `directory` holds nothing but a manifest's temporary file (a writer that has not
    yet renamed its manifest into place)."""
    entries = list(directory.iterdir())
    return bool(entries) and all(_is_our_temporary(p) for p in entries)


def is_stale_temporary(name: str) -> bool:
    """Whether `name` is a temporary file that `atomic_path` made for a shard or a manifest
    (.insertion_000042.parquet.XXXX.tmp): a killed writer's, never renamed into place."""
    return _STALE_TEMPORARY.fullmatch(name) is not None


@dataclass(frozen=True)
class ResumePlan:
    """What a resumable dataset write will do at its output directory.

    done: the insertion ids whose shards already exist there and passed the checks.
    resumed: `out` already holds this dataset's manifest (nothing is rewritten).
    """

    out: Path
    done: frozenset[int]
    resumed: bool


ShardCheck = Callable[[Path, int, dict[str, np.ndarray]], None]
"""A writer's own test that an existing shard belongs to its request (path, id, columns);
it raises with one line to refuse the resume."""


def plan_resume(out: str | Path, requested: Mapping[str, Any], ids: Iterable[int], *, what: str,
                check_shard: ShardCheck | None = None) -> ResumePlan:
    """Check `out` against a requested dataset without touching it.

    `out` may be absent or empty (a fresh write), or hold the same dataset (the same
    manifest, `manifest_difference`) with a readable shard for some of `ids` (a resume).
    Anything else raises DatasetError with one line that names `what` was requested: a
    file, a non-empty directory with no manifest, a damaged manifest, another dataset, a
    shard that is not one of `ids` or cannot be read, or one `check_shard` refuses.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DatasetError(f"--out {out} exists and is not a directory")
    if not out.exists() or not any(out.iterdir()) or _only_temporaries(out):
        return ResumePlan(out, frozenset(), False)
    if not (out / "manifest.json").is_file():
        raise DatasetError(f"--out {out} is not empty and holds no dataset manifest; refusing to write into it")
    try:
        existing = read_manifest(out)
    except DatasetError as err:
        raise DatasetError(f"--out {out} holds a dataset whose manifest cannot be used ({err}); refusing to touch it") from None
    diff = manifest_difference(existing, requested)
    if diff:
        raise DatasetError(f"--out {out} holds a different dataset ({diff}); it is not {what}; nothing was changed: "
                           "rerun with its parameters to resume it, or choose another --out")
    wanted = set(ids)
    done: set[int] = set()
    data = out / "data"
    for shard in sorted(data.glob("*.parquet")) if data.is_dir() else []:
        index = shard_index(shard.name)
        if index is None or index not in wanted:
            raise DatasetError(f"{shard} does not belong to {what}; refusing to resume")
        try:
            cols = read_shard(shard)
        except DatasetError as err:
            raise DatasetError(f"{err}; delete it and rerun to write that insertion again") from None
        if check_shard is not None:
            check_shard(shard, index, cols)
        done.add(index)
    return ResumePlan(out, frozenset(done), True)


def prepare_dataset_dir(plan: ResumePlan, manifest: Mapping[str, Any]) -> None:
    """Make `plan.out` ready for its shards: the directory, then (fresh) the manifest, then
    data/, and remove a killed writer's temporaries. The manifest goes first so that a run
    killed before data/ leaves a directory that resumes. On any failure (an OSError, a
    manifest without the contract's keys, an interrupt), the empty directories this call
    created are removed and the error is raised again. The caller holds `output_lock`."""
    out = plan.out
    created: list[Path] = []
    try:
        if not out.exists():
            out.mkdir(parents=True)
            created.append(out)
        if not plan.resumed:
            _remove_temporaries(out)  # a killed writer's manifest temporary (plan_resume allowed only those)
            write_manifest(out, manifest)
        data = out / "data"
        if not data.exists():
            data.mkdir()
            created.append(data)
        _remove_temporaries(data)
    except BaseException:
        for d in reversed(created):
            with contextlib.suppress(OSError):
                d.rmdir()
        raise


def is_simulated(manifest: Mapping[str, Any]) -> bool:
    """True for a dataset `needle-mj generate` wrote (its manifest has the seeding rule, a
    seed and the full parameters); recordings (`needle-mj import`) are not."""
    gen = manifest.get("generator")
    seed = manifest.get("seed")
    return (
        isinstance(gen, Mapping) and gen.get("name") == "needle-mj" and "seeding" in manifest
        and isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0
        and isinstance(manifest.get("params"), Mapping) and "tissue" in manifest["params"]
    )
