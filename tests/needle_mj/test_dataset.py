"""Dataset shards and manifests: writing, reading back exactly, and refusing what is not in
the schema with a message that names the file and the column."""

import json
import os
import shutil
import stat

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from needle_mj.dataset import (
    COLUMN_UNITS,
    EXTRA_COLUMN_UNITS,
    DatasetError,
    make_manifest,
    manifest_difference,
    observations_to_columns,
    read_dataset,
    read_shard,
    shard_index,
    shard_name,
    write_manifest,
    write_shard,
)
from needle_mj.demo import run_open_loop
from needle_mj.simulator import Simulator


@pytest.fixture(scope="module")
def observations():
    return run_open_loop(Simulator("gelatin"), seed=4, depth_m=0.01)


@pytest.fixture()
def dataset(tmp_path, observations):
    """Two shards of the same short insertion (ids 0 and 1) and a manifest."""
    d = tmp_path / "ds"
    for i in range(2):
        write_shard(d / "data" / shard_name(i), observations_to_columns(i, observations, np.array([0.0, 0.0, 0.05])))
    write_manifest(d, make_manifest(tissue="gelatin", seed=4, n_insertions=2, params={}, generator_version="test"))
    return d


def _rewrite(shard, fn):
    pq.write_table(fn(pq.read_table(shard)), shard)


def test_columns_are_the_observations(observations):
    cols = observations_to_columns(7, observations, np.array([0.001, 0.0, 0.05]))
    assert list(cols)[: len(COLUMN_UNITS)] == list(COLUMN_UNITS)
    assert set(cols) == set(COLUMN_UNITS) | set(EXTRA_COLUMN_UNITS)
    n = len(observations)
    assert all(len(v) == n for v in cols.values()) and np.all(cols["insertion"] == 7)
    quat = np.stack([cols[f"tip_quat_{a}"] for a in "wxyz"], -1)
    np.testing.assert_array_equal(quat, [o.tip_quat for o in observations])  # batched = one by one
    np.testing.assert_array_equal(cols["roll"], [o.roll for o in observations])
    np.testing.assert_array_equal(cols["sensor_axis_y"], [o.sensor5.axis[1] for o in observations])


def test_a_shard_reads_back_exactly(dataset, observations):
    cols = observations_to_columns(0, observations, np.array([0.0, 0.0, 0.05]))
    back = read_shard(dataset / "data" / shard_name(0))
    assert list(back) == list(cols)
    for k in cols:
        np.testing.assert_array_equal(back[k], cols[k], err_msg=k)


def test_written_files_get_the_mode_of_a_plain_open(dataset):
    mask = os.umask(0o022)
    os.umask(mask)
    for p in (dataset / "manifest.json", dataset / "data" / shard_name(0)):
        assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~mask
    assert not [p for p in dataset.rglob(".*")]  # no temporaries left


def test_shard_names_round_trip():
    assert shard_index(shard_name(42)) == 42 and shard_name(42) == "insertion_000042.parquet"
    assert shard_index("insertion_1234567.parquet") == 1234567
    assert shard_index("notes.parquet") is None and shard_index(".insertion_000001.parquet.x.tmp") is None


def test_reader_refuses_wrong_columns_and_misnamed_shards(dataset):
    s1 = dataset / "data" / shard_name(1)
    good = s1.read_bytes()
    _rewrite(s1, lambda t: t.drop_columns(["roll"]))
    with pytest.raises(DatasetError, match=r"insertion_000001.parquet lacks required column 'roll'"):
        read_dataset(dataset)
    s1.write_bytes(good)
    _rewrite(s1, lambda t: t.set_column(t.schema.get_field_index("alpha"), "alpha", pa.array(["x"] * len(t))))
    with pytest.raises(DatasetError, match=r"column 'alpha' has type string"):
        read_shard(s1)
    s1.write_bytes(good)
    _rewrite(s1, lambda t: t.set_column(t.schema.get_field_index("t"), "t", pa.array([np.nan] * len(t))))
    with pytest.raises(DatasetError, match=r"column 't' has non-finite values"):
        read_shard(s1)
    shutil.copy(dataset / "data" / shard_name(0), s1)  # insertion 0's rows under 1's name
    with pytest.raises(DatasetError, match="holds insertion 0, but its name says 1"):
        read_dataset(dataset)
    _rewrite(s1, lambda t: t.slice(0, 0))
    with pytest.raises(DatasetError, match="has no rows"):
        read_shard(s1)


def test_reader_refuses_corrupt_and_incomplete_datasets(dataset):
    s0 = dataset / "data" / shard_name(0)
    s0.write_bytes(s0.read_bytes()[:200])
    with pytest.raises(DatasetError, match="corrupt shard .*insertion_000000.parquet"):
        read_dataset(dataset)
    s0.unlink()
    with pytest.raises(DatasetError, match="manifest says 2 insertions, shards hold 1"):
        read_dataset(dataset)
    assert read_dataset(dataset, require_complete=False).n_insertions == 1
    (dataset / "manifest.json").write_text("{not json")
    with pytest.raises(DatasetError, match="corrupt manifest"):
        read_dataset(dataset)


def test_manifest_difference_compares_json_values():
    a = {"x": (1, 2.0), "y": {"z": True}}
    assert manifest_difference(a, json.loads(json.dumps(a))) is None
    assert manifest_difference({"x": [1, 2]}, {"x": [1.0, 2.0]}) is None
    assert manifest_difference({"y": {"z": True}}, {"y": {"z": 1}}) == "y.z: true in the dataset, 1 requested"
    assert manifest_difference({"x": [1]}, {"x": [1, 2]}) == "x: 1 entries in the dataset, 2 requested"
    assert manifest_difference({"a": 1, "b": 2}, {"a": 1}) == "b: 2 in the dataset, absent from the request"
    assert manifest_difference({"a": 1}, {"a": 1, "c": "v"}) == 'c: absent from the dataset, "v" requested'
