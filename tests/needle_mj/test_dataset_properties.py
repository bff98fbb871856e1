"""Property tests (hypothesis) of the dataset reader on generated and damaged datasets: a
manifest with any key replaced, dropped or added; a shard with a column replaced by NaN,
nulls, strings or the wrong length, dropped, renamed or reordered; files truncated or
flipped; directories where files belong. Each either reads (and then holds finite contract
columns) or is refused with one DatasetError line; no other exception escapes."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from needle_mj.dataset import (
    COLUMN_UNITS,
    ESTIMATOR_EXTRA_COLUMNS,
    Dataset,
    DatasetError,
    make_manifest,
    read_dataset,
    shard_name,
    write_manifest,
    write_shard,
)
from needle_mj.geometry import from_swing_twist, mat_to_quat
from tests.mutations import mutated_bytes, mutated_tree

SETTINGS = settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
N_STEPS = 12


def _columns(i: int) -> dict[str, np.ndarray]:
    """A small valid insertion in the contract (plus the extras the estimators read)."""
    t = np.arange(N_STEPS) * 0.025
    eta = np.stack([0.1 * np.sin(t), 0.05 * t, np.ones_like(t)], -1)
    eta /= np.linalg.norm(eta, axis=1, keepdims=True)
    q = mat_to_quat(from_swing_twist(eta, t))
    pos = np.cumsum(eta * 1.25e-4, axis=0)
    cols = {"insertion": np.full(N_STEPS, i), "step": np.arange(N_STEPS), "t": t, "alpha": t, "insert_len": 0.005 * t,
            "u_insert": np.full(N_STEPS, 0.005), "u_roll": np.ones(N_STEPS), "roll": t}
    for j, a in enumerate("xyz"):
        cols[f"tip_pos_{a}"] = cols[f"sensor_pos_{a}"] = cols[f"sensor6_pos_{a}"] = pos[:, j]
        cols[f"sensor_axis_{a}"] = eta[:, j]
        cols[f"target_{a}"] = np.full(N_STEPS, pos[-1, j])
    for j, a in enumerate("wxyz"):
        cols[f"tip_quat_{a}"] = cols[f"sensor6_quat_{a}"] = q[:, j]
    cols["sensor_valid"] = np.ones(N_STEPS, bool)
    cols["u_roll_command"] = np.ones(N_STEPS)
    cols["note"] = np.array(["x"] * N_STEPS)  # an extra column no estimator reads
    return cols


MANIFEST = make_manifest(tissue="gelatin", seed=1, n_insertions=2, params={"needle": {"n_links": 16}},
                         generator_version="test")
READ = sorted(COLUMN_UNITS) + list(ESTIMATOR_EXTRA_COLUMNS)

column_damage = st.sampled_from([
    lambda n: pa.array(np.full(n, np.nan)),
    lambda n: pa.array(np.full(n, np.inf)),
    lambda n: pa.array([None] * n, pa.float64()),
    lambda n: pa.array([1.0] + [None] * (n - 1)),
    lambda n: pa.array(["a"] * n),
    lambda n: pa.array(np.full(n, 7, np.int8)),
    lambda n: pa.array(np.linspace(-1e300, 1e300, n)),
    lambda n: pa.array([True] * n),
    lambda n: pa.array([[1.0]] * n),
    lambda n: pa.array(np.zeros(n, "datetime64[s]")),
])


def _write(d: Path) -> None:
    for i in range(2):
        write_shard(d / "data" / shard_name(i), _columns(i))
    write_manifest(d, MANIFEST)


def _read(d: Path) -> Dataset | DatasetError:
    try:
        ds = read_dataset(d)
    except DatasetError as err:
        msg = str(err)
        assert msg and "\n" not in msg, msg
        return err
    for name in READ:  # what reads is what the estimators may trust
        if name in ds.columns and name != "sensor_valid":
            assert np.all(np.isfinite(ds.columns[name].astype(float))), name
    return ds


def test_the_clean_dataset_reads():
    with tempfile.TemporaryDirectory() as tmp:
        _write(Path(tmp))
        ds = _read(Path(tmp))
        assert isinstance(ds, Dataset) and ds.n_insertions == 2


@SETTINGS
@given(mutated_tree(MANIFEST))
def test_mutated_manifests_read_or_give_one_line(manifest):
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        _write(d)
        (d / "manifest.json").write_text(json.dumps(manifest, allow_nan=True))
        got = _read(d)
        if isinstance(got, Dataset):
            assert got.manifest["n_insertions"] == 2 and isinstance(got.manifest["units"], dict)


@SETTINGS
@given(st.sampled_from(READ + ["note"]), column_damage, st.sampled_from(["replace", "drop", "rename", "reorder", "short"]))
def test_damaged_shard_columns_read_or_give_one_line(column, damage, how):
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        _write(d)
        shard = d / "data" / shard_name(1)
        t = pq.read_table(shard)
        k = t.schema.get_field_index(column)
        if how == "replace":
            t = t.set_column(k, column, damage(len(t)))
        elif how == "drop":
            t = t.remove_column(k)
        elif how == "rename":
            t = t.rename_columns([c if c != column else column + "\nx" for c in t.column_names])  # a newline too
        elif how == "reorder":
            t = t.select([column] + [c for c in t.column_names if c != column])
        else:
            t = t.slice(0, 3)
        pq.write_table(t, shard)
        got = _read(d)
        if how == "reorder":
            assert isinstance(got, Dataset)  # columns are named; order never matters
        if how == "replace" and column in READ and isinstance(got, Dataset):
            assert column == "sensor_valid" or np.all(np.isfinite(got.columns[column]))


@SETTINGS
@given(st.sampled_from(["manifest.json", f"data/{shard_name(0)}"]), st.data())
def test_damaged_files_read_or_give_one_line(name, data):
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        _write(d)
        f = d / name
        f.write_bytes(data.draw(mutated_bytes(f.read_bytes())))
        _read(d)


@SETTINGS
@given(st.sampled_from(["shard_dir", "manifest_dir", "no_data", "empty_data", "stray_file", "extra_shard"]))
def test_wrong_directory_layouts_give_one_line(layout):
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        _write(d)
        if layout == "shard_dir":
            (d / "data" / shard_name(5)).mkdir()
        elif layout == "manifest_dir":
            (d / "manifest.json").unlink()
            (d / "manifest.json").mkdir()
        elif layout == "no_data":
            for p in (d / "data").iterdir():
                p.unlink()
            (d / "data").rmdir()
        elif layout == "empty_data":
            for p in (d / "data").iterdir():
                p.unlink()
        elif layout == "stray_file":
            (d / "data" / "notes.txt").write_text("ignored: not a shard")
        else:
            write_shard(d / "data" / shard_name(2), _columns(2))  # more than the manifest says
        got = _read(d)
        assert isinstance(got, Dataset) == (layout == "stray_file")


@pytest.mark.parametrize("key,value", [("rate_hz", 10**400), ("rate_hz", "40"), ("n_insertions", 2.0),
                                       ("seed", -1), ("units", []), ("tissue", "")])
def test_manifest_values_json_allows_but_the_schema_does_not_give_one_line(key, value):
    """rate_hz = 10**400 (valid JSON) raised OverflowError inside the schema check."""
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        _write(d)
        (d / "manifest.json").write_text(json.dumps({**MANIFEST, key: value}))
        got = _read(d)
        assert isinstance(got, DatasetError) and f"'{key}'" in str(got) and "manifest.json" in str(got)
