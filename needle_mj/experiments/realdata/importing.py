"""Real recordings into the dataset schema (docs/design.md "Contract"), and
held-out subsets of any dataset.

    recs = read_emerson_mat("pts1to60_v2.mat")                  # or read_ndi_pair(tracker, log)
    report = import_recordings("emerson-mat", ["pts1to60_v2.mat"], "data/pts1to60")
    write_subset("data/pts1to60", "data/pts1to60_heldout", part="heldout", seed=0, fraction=0.3)

Truth. The recorded 6-DOF tip pose, re-expressed relative to the first tip pose (the insertion
frame: p ← R0ᵀ(p − p0), R ← R0ᵀR). Roll θ is its swing–twist angle (geometry.relative_roll),
unwrapped from the first sample, so θ0 = 0 like α0 = 0. The 5-DOF columns (sensor_pos_*,
sensor_axis_* = R·e_z) and the oracle's 6-DOF extras (sensor6_*) are that same pose with no
added noise: the recording already carries the tracker's noise. sensor_valid marks tracker
dropouts (always true for emerson-mat, which has none).

Inputs. α and the insertion length come from the actuator encoders; u_insert and u_roll are
not recorded, so they are the forward differences of those encoder signals over the 25 ms
control period (u[k] = (x[k+1] − x[k])/Δt; 0 at the last sample), which is what an
open-loop replay needs to reproduce α(t) and insert_len(t) exactly.

Format "emerson-mat" (the authors' public recordings, MATLAB v7.3 = HDF5), as verified on
pts1to60_v2.mat with h5py:
- a root struct array (pts1to60: 60×1) whose fields act, des_n, pose, pose_n hold object
  references, one per element, into /#refs#;
- HDF5 stores MATLAB arrays transposed: MATLAB act (2×N) reads as (N, 2), pose_n (7×N) as
  (N, 7), des_n (3×1) as (1, 3); an empty element is a (2,) uint64 dataset with the
  attribute MATLAB_empty = 1 (two of the 60 in pts1to60: elements 26 and 47, 1-based), and
  is skipped, as the authors' scripts skip an empty pose_n;
- act columns: insertion length (mm, 0 at the start, about 0.13 mm per sample: 5 mm/s at
  40 Hz) and actuator roll (rad; it starts at π, so α = act(2,:) − act(2,1) as in the
  authors' prepare300ptDataset.m);
- pose and pose_n columns: position (mm) then a unit quaternion (w, x, y, z); pose is in the
  tracker frame, and pose_n equals it re-expressed relative to the first tip pose exactly
  (p_n = R0ᵀ(p − p0), q_n = q0⁻¹·q, to 1e-13), so pose_n starts at (0, 0, 0, 1, 0, 0, 0) and its
  +z is the initial insertion direction (the final z is close to the inserted length);
- des_n: the target (mm) in the same relative frame as pose_n;
- no timestamps: samples are at the 40 Hz control clock, t = k/40 s.

Format "needle-mj": one simulated dataset directory, seen as recordings of its insertions would be
(`read_needle_mj`): the 6-DOF tracker's reading is the recorded pose, α and the insertion length
the encoders, the target the dataset's. The result follows every convention above (poses relative
to the first reading, θ its relative roll, the 5-DOF columns the 6-DOF pose), so a simulated and a
real dataset are scored and trained on in the same frame with the same label: with a coil mounted
off the bevel (`SensorParams.roll_offset_rad`, `axis_tilt_rad`) the two differ by that mount.

Format "ndi-csv": one insertion per (tracker CSV, actuator CSV) pair, given on the command
line as TRACKER.csv ACTUATOR.csv TRACKER.csv ACTUATOR.csv ...
- tracker CSV: an NDI tool-tracking export, one row per frame with the first tool's block Q0,
  Qx, Qy, Qz (unit quaternion, w first), Tx, Ty, Tz (mm, the NDI convention; x, y, z where the
  tool has no Tx) and optionally State or TransformStatus ("Missing", "Disabled" rows are
  dropouts and are left out of the interpolation) and Error. The header is the first row with a
  Q0 column; rows in messages count the non-blank lines, the header's included. Time from the
  first column present of: time_s / Time / Timestamp (s), or timespec_s + timespec_ns, or
  Frame / Frame# divided by `frame_rate_hz` when given (NDI's frame counter runs at the
  tracker's fixed rate; the CAPI sample writes no time).
  Two public layouts are read exactly as published (tests/needle_mj/experiments/realdata/test_importing.py
  writes a synthetic file in each):
  * NDI's Combined API sample application (CAPIsample `main.cpp`, `writeCSV` and
    `toolDataToCSV`, Copyright 2017 Northern Digital Inc., shipped with NDI's Combined API;
    a copy is in GitHub zhongnan00/IM-Navigation, app/CombinedAPI/sample/src/main.cpp,
    commit 422704e): a header `#Tools` then, per tool,
    `ToolInfo,Frame#,PortHandle,Face#,TransformStatus,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error,#Markers`
    and `Marker<m>.Status,Tx,Ty,Tz` per marker; each row starts with the tool count, then per
    tool "<tool id> s/n:<serial>", the frame number, "Port:<handle>", the face, the
    TransformStatus name (Enabled, PartiallyOutOfVolume, ...) and the pose at 6 significant
    digits, or "Missing" with the 8 pose and error fields blank; then the marker count and
    markers. No time column: give `frame_rate_hz`.
  * The NDI Aurora per-port ASCII export as HAS-Motion's Visual3D documentation shows it
    ("Importing Aurora Files", wiki.has-motion.com/Importing_Aurora_Files): a first line
    "Collection Data : Port 01 ( <tool> S/N: <serial> Type: ... Rev: ... ) [<date>]", then the
    header `Frame, Q0, Qx, Qy, Qz, x, y, z,` and rows such as
    `1369560, 0.2980, -0.6755, 0.2496, -0.6264, 97.82, 56.54, -102.57,` (positions in mm; no
    frame rate in the file).
  No NDI Track or NDI ToolBox CSV export was found in public documentation, so their own
  layouts are not verified here; a file with the columns above is read whatever wrote it.
- actuator CSV: columns time_s (s, the same clock as the tracker), insertion_mm or
  insertion_m, and roll_rad or roll_deg (the header's suffix gives the unit).
- both are resampled onto the 40 Hz control clock over the overlap of the two time ranges:
  positions and encoder signals linearly, quaternions by slerp (scipy Slerp). A control
  sample more than one control period from the nearest valid tracker frame gets
  sensor_valid = false. The target, not recorded, is the final tip position (noted in the
  manifest).

Bad input raises `ImportFormatError` (a ValueError; one line naming the file and the field or
row) before anything is written: a missing field, implausible units, non-monotonic time, a
NaN row, a quaternion whose norm differs from 1 by more than `QUAT_NORM_TOL`.

Output. One shard per insertion (atomic), the manifest first, written by the resumable
writer every dataset command shares (`needle_mj.dataset.plan_resume`,
`prepare_dataset_dir`); --out is locked by `needle_mj.io.output_lock` (`.NAME.needle-mj.lock`
beside it) while written. A non-empty --out that is not an import of the same sources
(same fingerprint: the format, the files' SHA-256 in order, the importer version) is refused;
the same request resumes (writes the missing shards) or does nothing.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import math
import shutil
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from needle_mj import __version__
from needle_mj import constants as C
from needle_mj.dataset import (  # dataset_fingerprint is re-exported: the subset's parent record
    COLUMN_UNITS,
    DatasetError,
    dataset_fingerprint,
    file_sha256,
    ResumePlan,
    make_manifest,
    plan_resume,
    prepare_dataset_dir,
    read_dataset,
    shard_index,
    shard_name,
    write_shard,
)
from needle_mj.experiments.realdata.split import holdout_split
from needle_mj.geometry import mat_to_quat, quat_to_mat, relative_roll
from needle_mj.io import OutputError, atomic_path, check_output_path, os_error_line, output_lock

FORMATS = ("emerson-mat", "ndi-csv", "needle-mj")
IMPORTER_VERSION = "needle-mj/import/1"
RATE_HZ = C.CONTROL_RATE_HZ
"""The control clock of imported datasets (the paper's 40 Hz)."""
QUAT_NORM_TOL = 1e-3
"""A recorded quaternion must have |‖q‖ − 1| ≤ this (the dataset reader's own tolerance)."""
MAX_INSERTION_M = 1.0
"""Insertion lengths above this are taken for a unit error (mm read as m): the needle is 1.3 m
long and in-tissue depths are centimetres."""

MAX_RECORDING_S = 3600.0
"""Longest overlap of a tracker and an actuator log that is taken for one insertion: 75 mm at
5 mm/s take 15 s, and an hour at 40 Hz is already 144 000 samples (about 40 MB of columns).
It sizes the resampled arrays, so a clock in ns read as s cannot ask for terabytes."""

IMPORT_EXTRA_UNITS: dict[str, str] = {
    "sensor_valid": "-",
    "sensor6_pos_x": "m", "sensor6_pos_y": "m", "sensor6_pos_z": "m",
    "sensor6_quat_w": "-", "sensor6_quat_x": "-", "sensor6_quat_y": "-", "sensor6_quat_z": "-",
}
"""Extras an import writes: the dropout flag and the oracle's 6-DOF reading (the recorded pose)."""

COLUMN_NOTES = {
    "u_insert": "not recorded: forward difference of insert_len over the 25 ms period (0 at the last sample)",
    "u_roll": "not recorded: forward difference of alpha over the 25 ms period (0 at the last sample)",
    "alpha": "actuator roll relative to its first sample",
    "roll": "swing-twist roll of the recorded tip pose relative to the first tip pose, unwrapped",
    "sensor_pos_*": "the recorded tip position (the recording carries the tracker noise; none added)",
    "sensor_axis_*": "R·e_z of the recorded tip pose (no noise added)",
    "sensor6_*": "the recorded tip pose (the oracle's input)",
}
"""Per-column provenance, written to the manifest's source.column_notes."""


class ImportFormatError(ValueError):
    """A source file that cannot be imported; the message is one line naming file and field/row."""


@dataclass
class Recording:
    """One insertion at the 40 Hz control clock, in SI units and the tracker's own frame (the
    importer re-expresses it relative to the first pose).

    position_m (n, 3), quat_wxyz (n, 4) unit; insert_len_m (n,); alpha_rad (n,) raw encoder
    roll (made relative by the importer); target_m (3,) in the same frame as position_m, or
    None for "the final tip position"; valid (n,) bool; label: where it came from."""

    label: str
    position_m: np.ndarray
    quat_wxyz: np.ndarray
    insert_len_m: np.ndarray
    alpha_rad: np.ndarray
    target_m: np.ndarray | None
    valid: np.ndarray
    target_relative: bool = False
    """True when target_m is already in the relative (insertion) frame (emerson des_n)."""


@dataclass
class SourceRead:
    """What one source gave: its recordings, with the insertion ids they get, and the element
    ids it skipped (empty recordings)."""

    recordings: list[tuple[int, Recording]]
    skipped: list[dict[str, Any]] = field(default_factory=list)


# ------------------------------------------------------------------------------ checks
def _check_finite(name: str, arr: np.ndarray, where: str, unit: str = "row") -> None:
    """unit: what an index names ("row" of a CSV, "sample" = MATLAB column of a 7×N array)."""
    bad = ~np.isfinite(arr)
    if bad.any():
        row = int(np.flatnonzero(bad.reshape(len(arr), -1).any(1))[0]) if arr.ndim > 1 else int(np.flatnonzero(bad)[0])
        raise ImportFormatError(f"{where}: {name} has a NaN or infinite value at {unit} {row + 1}")


def _check_quat(q: np.ndarray, where: str, rows: np.ndarray | None = None, unit: str = "row") -> np.ndarray:
    """The unit quaternions q (n, 4), renormalised; rows: the file row of each (default k + 1)."""
    n = np.linalg.norm(q, axis=1)
    bad = np.abs(n - 1.0) > QUAT_NORM_TOL
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        row = int(rows[k]) if rows is not None else k + 1
        raise ImportFormatError(
            f"{where}: quaternion at {unit} {row} has norm {n[k]:.6f}, not unit (tolerance {QUAT_NORM_TOL:g})")
    return q / n[:, None]


def _check_insertion_units(insert_len_m: np.ndarray, where: str, unit_hint: str) -> None:
    top = float(np.max(np.abs(insert_len_m))) if len(insert_len_m) else 0.0
    if top > MAX_INSERTION_M:
        raise ImportFormatError(
            f"{where}: insertion length reaches {top:.3g} m; {unit_hint}")


UNIT_RATIO_BOUNDS = (0.1, 10.0)
"""The tip's straight-line travel over the insertion-length span must lie within these
factors: a needle advanced 50 mm moves its tip by about that much, so a ratio near 1000 or
1/1000 is mm read as m (or back)."""


def check_units_consistent(rec: "Recording", where: str) -> None:
    """Insertion length and tip travel must agree to within `UNIT_RATIO_BOUNDS`, once either
    exceeds 5 mm (a recording that barely moves cannot tell)."""
    span = float(np.ptp(rec.insert_len_m))
    travel = float(np.linalg.norm(rec.position_m[-1] - rec.position_m[0]))
    if max(span, travel) < 5e-3:
        return
    lo, hi = UNIT_RATIO_BOUNDS
    if span <= 0 or not (lo <= travel / span <= hi):
        raise ImportFormatError(
            f"{where}: the tip moved {travel * 1e3:.3g} mm while the insertion length spans {span * 1e3:.3g} mm; "
            "check the units of the insertion and position columns")


# ------------------------------------------------------------------------------ emerson-mat
EMERSON_FIELDS = ("act", "pose_n", "des_n")


def read_emerson_mat(path: str | Path, first_id: int = 0) -> SourceRead:
    """The insertions of one of the authors' MATLAB v7.3 files (layout in the module docstring).

    Insertion ids are first_id + the element's 0-based index, empty elements included, so an
    id names the same element whatever is skipped. Raises ImportFormatError."""
    import h5py

    path = Path(path)
    where = str(path)
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise ImportFormatError(f"{where}: not a MATLAB v7.3 (HDF5) file ({str(err).splitlines()[0]})") from None
    with f:
        root = [k for k in f.keys() if not k.startswith("#")]
        structs = [k for k in root if isinstance(_member(f, k, where, f"root entry {k!r}"), h5py.Group)]
        if len(structs) != 1:
            raise ImportFormatError(f"{where}: expected one struct array at the root, found {len(structs)} ({', '.join(structs) or 'none'})")
        g = f[structs[0]]
        for name in EMERSON_FIELDS:
            if name not in g:
                raise ImportFormatError(f"{where}: struct {structs[0]} lacks field {name!r}")
        fields = {name: _member(g, name, where, f"field {name!r}") for name in EMERSON_FIELDS}
        for name, fd in fields.items():
            if not isinstance(fd, h5py.Dataset):
                raise ImportFormatError(f"{where}: field {name!r} is a group, not a struct-array field of references")
        n = fields["act"].shape[0] * (fields["act"].shape[1] if fields["act"].ndim > 1 else 1)
        for name in EMERSON_FIELDS:
            if fields[name].size != n or fields[name].dtype != h5py.ref_dtype:
                raise ImportFormatError(f"{where}: field {name!r} is not a struct-array field of {n} references")
        refs = {name: fields[name][()].reshape(-1) for name in EMERSON_FIELDS}
        out = SourceRead([])
        for e in range(n):
            elem = f"{where} element {e + 1} of {structs[0]}"
            arrays: dict[str, np.ndarray | None] = {}
            for name in EMERSON_FIELDS:
                arrays[name] = _referenced_array(f, refs[name][e], f"{elem}: field {name!r}")
            if arrays["pose_n"] is None:
                out.skipped.append({"insertion": first_id + e, "file": path.name, "element": e + 1, "reason": "empty pose_n"})
                continue
            for name in ("act", "des_n"):
                if arrays[name] is None:
                    raise ImportFormatError(f"{elem}: field {name!r} is empty but pose_n is not")
            act, pose, des = arrays["act"], arrays["pose_n"], arrays["des_n"]
            if act.ndim != 2 or act.shape[1] != 2:
                raise ImportFormatError(f"{elem}: act has shape {_ml_shape(act)} in MATLAB, expected 2×N")
            if pose.ndim != 2 or pose.shape[1] != 7:
                raise ImportFormatError(f"{elem}: pose_n has shape {_ml_shape(pose)} in MATLAB, expected 7×N")
            if des.size != 3:
                raise ImportFormatError(f"{elem}: des_n has {des.size} values, expected 3")
            if len(act) != len(pose):
                raise ImportFormatError(f"{elem}: act has {len(act)} samples but pose_n has {len(pose)}")
            if len(act) < 2:
                raise ImportFormatError(f"{elem}: fewer than two samples")
            _check_finite("act", act, elem, "sample")
            _check_finite("pose_n", pose, elem, "sample")
            _check_finite("des_n", des, elem, "sample")
            q = _check_quat(pose[:, 3:7], f"{elem} pose_n", unit="sample")
            insert_len = act[:, 0] / 1e3
            _check_insertion_units(insert_len, f"{elem} act(1,:)", "act(1,:) must be in mm")
            if np.max(np.abs(pose[:, :3])) > 1e3 * MAX_INSERTION_M:
                raise ImportFormatError(f"{elem}: pose_n positions exceed 1 m; pose_n(1:3,:) must be in mm")
            rec = Recording(
                label=f"{path.name}#{e + 1}", position_m=pose[:, :3] / 1e3, quat_wxyz=q,
                insert_len_m=insert_len, alpha_rad=act[:, 1].copy(), target_m=des.reshape(3) / 1e3,
                valid=np.ones(len(act), bool), target_relative=True,
            )
            check_units_consistent(rec, elem)
            out.recordings.append((first_id + e, rec))
        return out


def _member(g, name: str, where: str, what: str):
    """g[name] (h5py), refusing what a MATLAB file never holds and h5py cannot open as one line
    naming the file: an external link (its data in another file), a dangling link."""
    import h5py

    link = g.get(name, getlink=True)
    if isinstance(link, h5py.ExternalLink):
        raise ImportFormatError(f"{where}: {what} is an external link (to {link.filename}:{link.path}); "
                                "a MATLAB v7.3 file holds its own data")
    try:
        return g[name]
    except (KeyError, ValueError, OSError) as err:
        raise ImportFormatError(f"{where}: {what} cannot be opened ({str(err).splitlines()[0]})") from None


def _referenced_array(f, ref, what: str) -> np.ndarray | None:
    """The numeric array an element's object reference points to, None for a MATLAB empty; one
    line naming file and field (`what`) for a null reference, a group, or non-numeric data
    (strings, compound types): what a struct field of the recordings never holds."""
    import h5py

    if not ref:
        raise ImportFormatError(f"{what} holds a null reference")
    try:
        obj = f[ref]
    except (KeyError, ValueError, OSError) as err:
        raise ImportFormatError(f"{what}: its reference cannot be followed ({str(err).splitlines()[0]})") from None
    if not isinstance(obj, h5py.Dataset):
        raise ImportFormatError(f"{what} references a group, not an array")
    if obj.attrs.get("MATLAB_empty", 0):
        return None
    if obj.dtype.names is not None:
        raise ImportFormatError(f"{what} holds compound data (fields {', '.join(obj.dtype.names)}), not numbers")
    if obj.dtype.kind not in "biuf":
        kind = "string" if obj.dtype.kind in "SUO" else str(obj.dtype)
        raise ImportFormatError(f"{what} holds {kind} data, not numbers")
    try:
        return np.asarray(obj[()], dtype=float)
    except OSError as err:  # a damaged chunk
        raise ImportFormatError(f"{what} cannot be read ({str(err).splitlines()[0]})") from None


def _ml_shape(a: np.ndarray) -> str:
    return "×".join(str(s) for s in reversed(a.shape))


# ------------------------------------------------------------------------------ ndi-csv
_TIME_COLUMNS = ("time_s", "time", "timestamp")
_MISSING_STATES = {"missing", "disabled", "invalid"}


def _read_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            reader = csv.reader(f)
            try:
                rows = [r for r in reader if any(c.strip() for c in r)]
            except csv.Error as err:  # a field over csv.field_size_limit() (128 KiB), a NUL byte, ...
                raise ImportFormatError(f"{path}: line {reader.line_num}: not a readable CSV row ({err})") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ImportFormatError(f"{path}: cannot read ({err})") from None
    if not rows:
        raise ImportFormatError(f"{path}: empty file")
    header = [h.strip() for h in rows[0]]
    return header, rows[1:]


def _col(header: list[str], name: str, start: int = 0) -> int | None:
    """Index of the first column at or after `start` named `name` (case-insensitive)."""
    low = [h.lower() for h in header]
    try:
        return low.index(name.lower(), start)
    except ValueError:
        return None


def _float(rows: list[list[str]], j: int, path: Path, name: str, allow_blank: bool = False, first: int = 2) -> np.ndarray:
    """Column j as floats; `first` is the row number of rows[0] in messages."""
    out = np.empty(len(rows))
    for i, r in enumerate(rows):
        cell = r[j].strip() if j < len(r) else ""
        if cell == "" and allow_blank:
            out[i] = np.nan
            continue
        try:
            out[i] = float(cell)
        except ValueError:
            raise ImportFormatError(f"{path}: row {i + first}, column {name}: {cell!r} is not a number") from None
    return out


def _monotonic(t: np.ndarray, path: Path, name: str, first: int = 2) -> None:
    _check_finite(name, t, str(path))
    d = np.diff(t)
    if np.any(d <= 0):
        k = int(np.flatnonzero(d <= 0)[0])
        raise ImportFormatError(f"{path}: time is not increasing at row {k + first + 1} ({name} {t[k + 1]:g} after {t[k]:g})")


def _tracker_header(header: list[str], rows: list[list[str]]) -> tuple[list[str], list[list[str]], int]:
    """The header row (the first row with a Q0 column), the rows after it, and how many rows
    came before it: the Aurora per-port export starts with a "Collection Data : Port 01 (...)"
    line above its header."""
    if _col(header, "Q0") is not None:
        return header, rows, 0
    for k, r in enumerate(rows):
        cells = [c.strip() for c in r]
        if _col(cells, "Q0") is not None:
            return cells, rows[k + 1:], k + 1
    return header, rows, 0


def read_ndi_tracker(path: str | Path, frame_rate_hz: float | None = None) -> dict[str, np.ndarray]:
    """An NDI tool-tracking CSV: {"t": (m,) s, "pos": (m, 3) m, "quat": (m, 4), "row": (m,)} of
    its valid frames (the first tool's block). Raises ImportFormatError."""
    path = Path(path)
    header, rows, above = _tracker_header(*_read_csv(path))
    first = above + 2  # the row number of rows[0] in messages (blank lines are not counted)
    j_q0 = _col(header, "Q0")
    if j_q0 is None:
        raise ImportFormatError(f"{path}: no Q0 column: not an NDI tool-tracking export (expected Q0,Qx,Qy,Qz,Tx,Ty,Tz)")
    # the position columns: Tx,Ty,Tz (CAPI sample), or x,y,z (Aurora per-port export) when the
    # first tool has no Tx; the first after Q0 is the tool's own (the CAPI's markers follow it)
    pos = ("Tx", "Ty", "Tz") if _col(header, "Tx", j_q0) is not None or _col(header, "x", j_q0) is None else ("x", "y", "z")
    idx = {}
    for name in ("Qx", "Qy", "Qz", *pos):
        j = _col(header, name, j_q0)
        if j is None:
            raise ImportFormatError(f"{path}: missing column {name} after Q0")
        idx[name] = j
    if not rows:
        raise ImportFormatError(f"{path}: no data rows")
    # the state column of the first tool's block: the last State/TransformStatus before Q0
    j_state = None
    for name in ("State", "TransformStatus"):
        j = _col(header, name)
        if j is not None and j < j_q0:
            j_state = j if j_state is None else max(j_state, j)
    state = [r[j_state].strip().lower() if j_state is not None and j_state < len(r) else "" for r in rows]
    keep = np.array([s not in _MISSING_STATES for s in state])
    # time
    low = [h.lower() for h in header]
    t = None
    for name in _TIME_COLUMNS:
        if name in low:
            t = _float(rows, low.index(name), path, header[low.index(name)], first=first)
            break
    if t is None and "timespec_s" in low and "timespec_ns" in low:
        t = (_float(rows, low.index("timespec_s"), path, "timespec_s", first=first)
             + 1e-9 * _float(rows, low.index("timespec_ns"), path, "timespec_ns", first=first))
    if t is None:
        jf = next((low.index(n) for n in ("frame", "frame#") if n in low), None)
        if jf is None or frame_rate_hz is None:
            raise ImportFormatError(
                f"{path}: no time column (time_s, Time, Timestamp or timespec_s+timespec_ns)"
                + ("; give --frame-rate-hz to time it by its Frame column" if jf is not None else ""))
        t = _float(rows, jf, path, header[jf], first=first) / float(frame_rate_hz)
    _monotonic(t, path, "time", first=first)
    vals = {n: _float(rows, j, path, n, allow_blank=True, first=first) for n, j in {"Q0": j_q0, **idx}.items()}
    data = np.stack([vals[n] for n in ("Q0", "Qx", "Qy", "Qz", *pos)], 1)
    bad = keep & ~np.isfinite(data).all(1)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise ImportFormatError(f"{path}: row {k + first} has a blank or NaN pose but is not marked Missing")
    rows_no = np.arange(len(rows)) + first
    data, t, rows_no = data[keep], t[keep], rows_no[keep]
    if len(t) < 2:
        raise ImportFormatError(f"{path}: fewer than two valid tracker frames")
    q = _check_quat(data[:, :4], str(path), rows_no)
    if np.max(np.abs(data[:, 4:])) < 1.0 and np.ptp(data[:, 4:], axis=0).max() < 0.5:
        raise ImportFormatError(f"{path}: {','.join(pos)} span under 0.5 over the recording: NDI positions must be in mm")
    return {"t": t, "pos": data[:, 4:] / 1e3, "quat": q, "row": rows_no}


def read_actuator_log(path: str | Path) -> dict[str, np.ndarray]:
    """An actuator log CSV: {"t": s, "insert_len": m, "roll": rad}. Raises ImportFormatError."""
    path = Path(path)
    header, rows = _read_csv(path)
    low = [h.lower() for h in header]
    if "time_s" not in low:
        raise ImportFormatError(f"{path}: missing column time_s (columns: time_s, insertion_mm or insertion_m, roll_rad or roll_deg)")
    ins = [(n, s) for n, s in (("insertion_mm", 1e-3), ("insertion_m", 1.0)) if n in low]
    rol = [(n, s) for n, s in (("roll_rad", 1.0), ("roll_deg", math.pi / 180.0)) if n in low]
    if len(ins) != 1:
        other = [h for h in header if h.lower().startswith("insertion")]
        raise ImportFormatError(
            f"{path}: need exactly one of insertion_mm, insertion_m" + (f" (found {', '.join(other)})" if other else ""))
    if len(rol) != 1:
        other = [h for h in header if h.lower().startswith("roll")]
        raise ImportFormatError(f"{path}: need exactly one of roll_rad, roll_deg" + (f" (found {', '.join(other)})" if other else ""))
    if not rows:
        raise ImportFormatError(f"{path}: no data rows")
    t = _float(rows, low.index("time_s"), path, "time_s")
    L = _float(rows, low.index(ins[0][0]), path, ins[0][0]) * ins[0][1]
    r = _float(rows, low.index(rol[0][0]), path, rol[0][0]) * rol[0][1]
    _monotonic(t, path, "time_s")
    for name, a in ((ins[0][0], L), (rol[0][0], r)):
        _check_finite(name, a, str(path))
    _check_insertion_units(L, str(path), f"is {ins[0][0]} in the unit its name says?")
    return {"t": t, "insert_len": L, "roll": r}


def resample_pair(tracker: Mapping[str, np.ndarray], actuator: Mapping[str, np.ndarray], label: str,
                  rate_hz: float = RATE_HZ) -> Recording:
    """Both streams on the control clock t_k = t0 + k/rate_hz over their overlap: encoders and
    positions by linear interpolation, quaternions by slerp. sensor_valid is false where the
    nearest valid tracker frame is more than one period away (a dropout)."""
    from scipy.spatial.transform import Rotation, Slerp

    t0 = max(tracker["t"][0], actuator["t"][0])
    t1 = min(tracker["t"][-1], actuator["t"][-1])
    period = 1.0 / rate_hz
    if t1 - t0 < period:
        raise ImportFormatError(f"{label}: the tracker and actuator logs overlap for less than one control period "
                                f"({max(0.0, t1 - t0):.3g} s); are they on the same clock?")
    if t1 - t0 > MAX_RECORDING_S:
        raise ImportFormatError(f"{label}: the tracker and actuator logs overlap for {t1 - t0:.3g} s, more than one "
                                f"insertion lasts ({MAX_RECORDING_S:g} s at most); is the time column in seconds?")
    n = int(math.floor((t1 - t0) / period + 1e-9)) + 1
    tk = t0 + period * np.arange(n)
    tk[-1] = min(tk[-1], t1)  # guard the last sample against rounding past the overlap
    pos = np.stack([np.interp(tk, tracker["t"], tracker["pos"][:, j]) for j in range(3)], 1)
    q = tracker["quat"]
    rot = Rotation.from_quat(np.concatenate([q[:, 1:], q[:, :1]], 1))  # scipy is scalar-last
    qk = Slerp(tracker["t"], rot)(tk).as_quat()
    qk = np.concatenate([qk[:, 3:], qk[:, :3]], 1)
    nearest = np.minimum(
        np.abs(tk - tracker["t"][np.clip(np.searchsorted(tracker["t"], tk), 0, len(tracker["t"]) - 1)]),
        np.abs(tk - tracker["t"][np.clip(np.searchsorted(tracker["t"], tk) - 1, 0, len(tracker["t"]) - 1)]),
    )
    return Recording(
        label=label, position_m=pos, quat_wxyz=qk,
        insert_len_m=np.interp(tk, actuator["t"], actuator["insert_len"]),
        alpha_rad=np.interp(tk, actuator["t"], actuator["roll"]),
        target_m=None, valid=nearest <= period + 1e-9,
    )


def read_ndi_pair(tracker_csv: str | Path, actuator_csv: str | Path, frame_rate_hz: float | None = None) -> Recording:
    tr = read_ndi_tracker(tracker_csv, frame_rate_hz)
    act = read_actuator_log(actuator_csv)
    rec = resample_pair(tr, act, f"{Path(tracker_csv).name}+{Path(actuator_csv).name}")
    check_units_consistent(rec, f"{tracker_csv} with {actuator_csv}")
    return rec


# ------------------------------------------------------------------------------ needle-mj
SIM_RECORDED_COLUMNS = ("alpha", "insert_len", *(f"sensor6_pos_{a}" for a in "xyz"),
                        *(f"sensor6_quat_{a}" for a in "wxyz"), *(f"target_{a}" for a in "xyz"))
"""What a recording of a simulated insertion would carry: the encoders, the 6-DOF reading, the target."""


def read_needle_mj(path: str | Path) -> SourceRead:
    """A simulated needle-mj dataset seen as recordings of its insertions: the 6-DOF tracker's
    reading (sensor6_*: its noise, latency, mount and dropouts included) is the recorded pose,
    α and the insertion length the encoders, the target the dataset's (in the insertion frame).
    Everything else the simulator knew (the bevel's pose and roll, the 5-DOF sensor's own
    readings) is left out, as a real recording does not have it. Insertion ids are kept.
    Raises ImportFormatError."""
    path = Path(path)
    try:
        ds = read_dataset(path)
    except DatasetError as err:
        raise ImportFormatError(str(err)) from None
    missing = [c for c in SIM_RECORDED_COLUMNS if c not in ds.columns]
    if missing:
        raise ImportFormatError(f"{path}: a needle-mj dataset with the 6-DOF tracker columns is needed; it lacks {', '.join(missing)}")
    if not ds.manifest.get("params"):
        raise ImportFormatError(f"{path} is not a simulated dataset (its manifest has no simulation parameters)")
    out = SourceRead([])
    for cols in ds.insertions():
        i = int(cols["insertion"][0])
        where = f"{path} insertion {i}"
        q = _check_quat(np.stack([np.asarray(cols[f"sensor6_quat_{a}"], float) for a in "wxyz"], -1), where, unit="step")
        valid = np.asarray(cols["sensor_valid"], bool) if "sensor_valid" in cols else np.ones(len(q), bool)
        rec = Recording(
            label=f"{path.name}#{i}", position_m=np.stack([np.asarray(cols[f"sensor6_pos_{a}"], float) for a in "xyz"], -1),
            quat_wxyz=q, insert_len_m=np.asarray(cols["insert_len"], float), alpha_rad=np.asarray(cols["alpha"], float),
            target_m=np.array([float(cols[f"target_{a}"][0]) for a in "xyz"]), valid=valid,
        )
        out.recordings.append((i, rec))
    return out


# ------------------------------------------------------------------------------ columns
def recording_columns(insertion: int, rec: Recording, rate_hz: float = RATE_HZ) -> dict[str, np.ndarray]:
    """Shard columns (contract + import extras) of one recording; see the module docstring."""
    n = len(rec.insert_len_m)
    dt = 1.0 / rate_hz
    R = quat_to_mat(rec.quat_wxyz)
    R0, p0 = R[0], rec.position_m[0]
    R_rel = R0.T @ R
    p_rel = (rec.position_m - p0) @ R0  # rows of R0ᵀ(p − p0)
    quat = mat_to_quat(R_rel)
    roll = relative_roll(rec.quat_wxyz)  # the one definition of a tracker's roll (also `train --target tracker`)
    eta = R_rel[:, :, 2]
    if rec.target_m is None:
        target = p_rel[-1]
    elif rec.target_relative:
        target = np.asarray(rec.target_m, float)
    else:
        target = R0.T @ (np.asarray(rec.target_m, float) - p0)
    alpha = rec.alpha_rad - rec.alpha_rad[0]
    fwd = lambda x: np.append(np.diff(x) / dt, 0.0)  # noqa: E731
    cols: dict[str, np.ndarray] = {
        "insertion": np.full(n, insertion, dtype=np.int64),
        "step": np.arange(n, dtype=np.int64),
        "t": np.arange(n) * dt,
        "alpha": alpha,
        "insert_len": np.asarray(rec.insert_len_m, float),
        "u_insert": fwd(rec.insert_len_m),
        "u_roll": fwd(alpha),
    }
    for j, a in enumerate("xyz"):
        cols[f"tip_pos_{a}"] = p_rel[:, j]
    for j, a in enumerate("wxyz"):
        cols[f"tip_quat_{a}"] = quat[:, j]
    cols["roll"] = roll
    for j, a in enumerate("xyz"):
        cols[f"sensor_pos_{a}"] = p_rel[:, j].copy()
    for j, a in enumerate("xyz"):
        cols[f"sensor_axis_{a}"] = eta[:, j].copy()
    for j, a in enumerate("xyz"):
        cols[f"target_{a}"] = np.full(n, target[j])
    cols["sensor_valid"] = np.asarray(rec.valid, bool)
    for j, a in enumerate("xyz"):
        cols[f"sensor6_pos_{a}"] = p_rel[:, j].copy()
    for j, a in enumerate("wxyz"):
        cols[f"sensor6_quat_{a}"] = quat[:, j].copy()
    return cols


# ------------------------------------------------------------------------------ import
@dataclass(frozen=True)
class ImportReport:
    """What `import_recordings` did: insertions in the dataset, shards written by this call,
    shards found already written (a resumed import), and the empty recordings skipped."""

    out: Path
    n_insertions: int
    n_written: int
    n_skipped_existing: int
    skipped_sources: list[dict[str, Any]]


def read_sources(fmt: str, sources: Sequence[str | Path], frame_rate_hz: float | None = None) -> SourceRead:
    """All recordings of `sources` in format `fmt`, with their insertion ids (in source order)."""
    if fmt not in FORMATS:
        raise ImportFormatError(f"unknown format {fmt!r}: choose {' or '.join(FORMATS)}")
    if not sources:
        raise ImportFormatError("no source files given")
    if fmt == "needle-mj":
        if frame_rate_hz is not None:
            raise ImportFormatError("--frame-rate-hz applies to ndi-csv only")
        if len(sources) != 1 or not Path(sources[0]).is_dir():
            raise ImportFormatError("needle-mj takes one simulated dataset directory")
        return read_needle_mj(sources[0])
    for s in sources:
        p = Path(s)
        if p.is_dir():
            raise ImportFormatError(f"source {p} is a directory, not a file")
        if not p.is_file():
            raise ImportFormatError(f"source file not found: {p}")
    if fmt == "emerson-mat":
        if frame_rate_hz is not None:
            raise ImportFormatError("--frame-rate-hz applies to ndi-csv only")
        out = SourceRead([])
        first = 0
        for s in sources:
            part = read_emerson_mat(s, first)
            out.recordings += part.recordings
            out.skipped += part.skipped
            ids = [i for i, _ in part.recordings] + [d["insertion"] for d in part.skipped]
            first = max(ids) + 1 if ids else first
        return out
    if len(sources) % 2:
        raise ImportFormatError(f"ndi-csv takes pairs TRACKER.csv ACTUATOR.csv; got {len(sources)} files")
    return SourceRead([(k, read_ndi_pair(sources[2 * k], sources[2 * k + 1], frame_rate_hz)) for k in range(len(sources) // 2)])


def source_record(fmt: str, sources: Sequence[str | Path], frame_rate_hz: float | None, read: SourceRead) -> dict[str, Any]:
    """The manifest's `source`: format, files (name, SHA-256, bytes), the fingerprint (format,
    importer version, frame rate and the files' hashes, in order), notes, per-insertion labels."""
    if fmt == "needle-mj":  # one dataset directory: its content fingerprint
        files = [{"name": Path(s).name, "sha256": dataset_fingerprint(s), "bytes": sum(
            f.stat().st_size for f in [Path(s) / "manifest.json", *sorted((Path(s) / "data").glob("*.parquet"))])}
            for s in sources]
    else:
        files = [{"name": Path(s).name, "sha256": file_sha256(s), "bytes": Path(s).stat().st_size} for s in sources]
    h = hashlib.sha256()
    for part in (fmt, IMPORTER_VERSION, repr(frame_rate_hz), *(f["sha256"] for f in files)):
        h.update(part.encode() + b"\0")
    notes = {
        "emerson-mat": "MATLAB v7.3 struct array (act, pose_n, des_n); poses relative to the first tip pose; "
                       "samples at the 40 Hz control clock; empty elements skipped",
        "ndi-csv": "NDI tool-tracking CSV joined by time to an actuator log, resampled onto the 40 Hz clock over "
                   "their overlap (linear, slerp); target = final tip position (not recorded)",
        "needle-mj": "a simulated dataset seen as recordings: its 6-DOF tracker reading as the recorded pose, "
                     "alpha and insert_len as the encoders, its target; poses relative to the first reading",
    }[fmt]
    rec: dict[str, Any] = {
        "format": fmt, "importer": IMPORTER_VERSION, "files": files, "fingerprint": h.hexdigest(),
        "rate_hz": RATE_HZ, "notes": notes, "column_notes": COLUMN_NOTES,
        "insertions": [{"insertion": i, "label": r.label, "samples": len(r.insert_len_m)} for i, r in read.recordings],
        "skipped": read.skipped,
    }
    if frame_rate_hz is not None:
        rec["frame_rate_hz"] = frame_rate_hz
    return rec


def import_manifest(source: Mapping[str, Any], n_insertions: int, tissue: str = "recorded") -> dict[str, Any]:
    m = make_manifest(
        tissue=tissue, seed=None, n_insertions=n_insertions,  # type: ignore[arg-type]  # no randomness: seed null
        params={}, generator_version=__version__, rate_hz=RATE_HZ, extra={"source": dict(source)},
    )
    m["units"] = {**COLUMN_UNITS, **IMPORT_EXTRA_UNITS}
    return m


@contextlib.contextmanager
def _locked(out: Path) -> Iterator[None]:
    """`needle_mj.io.output_lock(out)`, the lock every writer holds, with its refusal as an
    ImportFormatError."""
    try:
        with output_lock(out):
            yield
    except OutputError as err:
        raise ImportFormatError(str(err)) from None


def _check_out(out: Path) -> None:
    """needle_mj.io's rule for an output, before any source is read: a dataset directory
    (resumed) or nothing; never a symbolic link."""
    from needle_mj.dataset import not_a_dataset

    try:
        check_output_path(out, ours=not_a_dataset)
    except OutputError as err:
        raise ImportFormatError(str(err)) from None


def _write_error_line(err: OSError, out: Path) -> str:
    return os_error_line(err) if err.filename else f"cannot write to --out {out}: {err.strerror or err}"


def _plan(out: Path, requested: Mapping[str, Any], ids: Sequence[int], what: str) -> ResumePlan:
    """`needle_mj.dataset.plan_resume`, with its refusal as an ImportFormatError."""
    try:
        return plan_resume(out, requested, ids, what=what)
    except DatasetError as err:
        raise ImportFormatError(str(err)) from None


def _write_all(plan: ResumePlan, manifest: Mapping[str, Any], shards: Sequence[tuple[int, Callable[[Path], None]]],
               on_progress: Callable[[int, int], None] | None) -> int:
    prepare_dataset_dir(plan, manifest)
    written = 0
    for k, (i, write) in enumerate(shards):
        if i not in plan.done:
            write(plan.out / "data" / shard_name(i))
            written += 1
        if on_progress:
            on_progress(k + 1, len(shards))
    return written


def import_recordings(fmt: str, sources: Sequence[str | Path], out: str | Path, *, frame_rate_hz: float | None = None,
                      tissue: str = "recorded", on_progress: Callable[[int, int], None] | None = None) -> ImportReport:
    """Import `sources` (format `fmt`) into the dataset directory `out`: everything is read and
    checked before anything is written. Raises ImportFormatError (one line)."""
    out = Path(out)
    if not tissue.strip():
        raise ImportFormatError("--tissue must be a non-empty label")
    _check_out(out)
    read = read_sources(fmt, sources, frame_rate_hz)
    if not read.recordings:
        raise ImportFormatError(f"no non-empty recordings in {', '.join(str(s) for s in sources)}")
    columns = [(i, recording_columns(i, r)) for i, r in read.recordings]
    manifest = import_manifest(source_record(fmt, sources, frame_rate_hz, read), len(columns), tissue)
    ids = [i for i, _ in columns]
    _plan(out, manifest, ids, "an import of these sources")
    with _locked(out):
        plan = _plan(out, manifest, ids, "an import of these sources")  # again, under the lock
        try:
            written = _write_all(plan, manifest, [(i, lambda p, c=c: write_shard(p, c)) for i, c in columns], on_progress)
        except OSError as err:  # a full disk: the line names the file
            raise ImportFormatError(_write_error_line(err, out)) from None
    return ImportReport(out, len(columns), written, len(plan.done), read.skipped)


# ------------------------------------------------------------------------------ subsets
PARTS = ("fit", "heldout")


def subset_manifest(parent: Mapping[str, Any], parent_fp: str, part: str, seed: int, fraction: float,
                    ids: Sequence[int], n_parent: int) -> dict[str, Any]:
    m = {k: v for k, v in parent.items() if k != "subset"}
    m["n_insertions"] = len(ids)
    m["subset"] = {
        "part": part, "split": "needle_mj.experiments.realdata.split.holdout_split", "seed": seed, "fraction": fraction,
        "parent_fingerprint": parent_fp, "parent_n_insertions": n_parent, "insertions": list(ids),
        **({"parent_subset": parent["subset"]} if "subset" in parent else {}),
    }
    return m


def write_subset(dataset: str | Path, out: str | Path, *, part: str, seed: int = 0, fraction: float = 0.3,
                 on_progress: Callable[[int, int], None] | None = None) -> tuple[list[int], int]:
    """Write the `part` ("fit" or "heldout") of `dataset`'s holdout_split(ids, seed, fraction)
    to `out` as a dataset: shards copied byte for byte, the manifest with a `subset` record
    (parent fingerprint, split, ids). Returns (ids, shards written). Raises ImportFormatError."""
    if part not in PARTS:
        raise ImportFormatError(f"--part must be fit or heldout, got {part!r}")
    src, out = Path(dataset), Path(out)
    _check_out(out)
    try:
        ds = read_dataset(src)
    except DatasetError as err:
        raise ImportFormatError(str(err)) from None
    if src.resolve() == out.resolve():
        raise ImportFormatError("--out must differ from DATASET")
    all_ids = [int(i) for i in ds.insertion_ids]
    fit, held = holdout_split(all_ids, seed=seed, fraction=fraction)
    ids = fit if part == "fit" else held
    shard_of = {}
    for shard in sorted((src / "data").glob("*.parquet")):
        idx = shard_index(shard.name)
        if idx is None:
            raise ImportFormatError(f"{shard}: not named insertion_NNNNNN.parquet; subset needs one shard per insertion")
        shard_of[idx] = shard
    if set(shard_of) != set(all_ids):
        raise ImportFormatError(f"{src}: shards and insertions differ; subset needs one shard per insertion")
    manifest = subset_manifest(ds.manifest, dataset_fingerprint(src), part, seed, fraction, ids, len(all_ids))
    what = f"the {part} part of {src}"
    _plan(out, manifest, ids, what)

    def copier(i: int) -> Callable[[Path], None]:
        def write(dst: Path) -> None:
            with atomic_path(dst) as tmp:
                shutil.copyfile(shard_of[i], tmp)
        return write

    with _locked(out):
        plan = _plan(out, manifest, ids, what)
        try:
            written = _write_all(plan, manifest, [(i, copier(i)) for i in ids], on_progress)
        except OSError as err:  # a full disk: the line names the file
            raise ImportFormatError(_write_error_line(err, out)) from None
    return ids, written


__all__ = [
    "FORMATS", "IMPORTER_VERSION", "QUAT_NORM_TOL", "RATE_HZ", "ImportFormatError", "ImportReport", "Recording",
    "dataset_fingerprint", "import_recordings", "read_actuator_log", "read_emerson_mat", "read_ndi_pair",
    "read_ndi_tracker", "recording_columns", "resample_pair", "write_subset",
]
