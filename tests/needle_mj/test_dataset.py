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
from needle_mj.experiments.pipeline.demo import run_open_loop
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
    # every extra but the commanded roll rate, which only the closed loop knows (the runner's record)
    assert set(cols) == set(COLUMN_UNITS) | set(EXTRA_COLUMN_UNITS) - {"u_roll_command"}
    n = len(observations)
    assert all(len(v) == n for v in cols.values()) and np.all(cols["insertion"] == 7)
    quat = np.stack([cols[f"tip_quat_{a}"] for a in "wxyz"], -1)
    np.testing.assert_array_equal(quat, [o.tip_quat for o in observations])  # batched = one by one
    np.testing.assert_array_equal(cols["roll"], [o.roll_rad for o in observations])
    np.testing.assert_array_equal(cols["sensor_axis_y"], [o.sensor5.axis[1] for o in observations])


def test_the_commanded_roll_rate_is_an_optional_typed_column(observations, tmp_path):
    n = len(observations)
    cmd = np.linspace(-1.0, 1.0, n)
    cols = observations_to_columns(0, observations, np.zeros(3), u_roll_command=cmd)
    np.testing.assert_array_equal(cols["u_roll_command"], cmd)
    assert "u_roll_command" not in observations_to_columns(0, observations, np.zeros(3))
    with pytest.raises(ValueError, match="one value per observation"):
        observations_to_columns(0, observations, np.zeros(3), u_roll_command=cmd[:-1])
    write_shard(tmp_path / shard_name(0), {**cols, "u_roll_command": np.where(np.arange(n) == 2, np.nan, cmd)})
    with pytest.raises(DatasetError, match="u_roll_command"):  # an estimator reads it: checked like a contract column
        read_shard(tmp_path / shard_name(0))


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


# ------------------------------------------------------------ issue 14: regressions
def _set(t, name, values):
    return t.set_column(t.schema.get_field_index(name), name, pa.array(values))


@pytest.mark.parametrize("column", ["sensor6_quat_w", "sensor6_pos_y"])
def test_nan_in_an_extra_column_an_estimator_reads_names_file_and_column(dataset, column):
    """Issue 14 case 7: NaN in sensor6_* used to reach `score oracle` as rmse nan."""
    s0 = dataset / "data" / shard_name(0)
    _rewrite(s0, lambda t: _set(t, column, np.where(np.arange(len(t)) == 3, np.nan, t.column(column).to_numpy())))
    with pytest.raises(DatasetError, match=rf"insertion_000000.parquet: column '{column}' has non-finite values"):
        read_dataset(dataset)


def test_extra_columns_the_estimators_read_are_typed_and_the_rest_pass(dataset):
    s0 = dataset / "data" / shard_name(0)
    good = s0.read_bytes()
    _rewrite(s0, lambda t: _set(t, "sensor_valid", ["yes"] * len(t)))
    with pytest.raises(DatasetError, match="column 'sensor_valid' has type string, expected a boolean"):
        read_shard(s0)
    s0.write_bytes(good)
    _rewrite(s0, lambda t: _set(t, "sensor6_quat_x", np.full(len(t), 0.5)))  # |q| != 1
    with pytest.raises(DatasetError, match=r"sensor6_quat_\* is not a unit quaternion"):
        read_shard(s0)
    s0.write_bytes(good)
    # a NaN in a column no estimator reads is the writer's business (extra columns are allowed)
    _rewrite(s0, lambda t: _set(t, "tip_link_roll", np.full(len(t), np.nan)))
    assert np.all(np.isnan(read_shard(s0)["tip_link_roll"]))


@pytest.mark.parametrize(
    "value,fragment",
    [(None, "key 'n_insertions' is null"), ("ten", "key 'n_insertions' is \"ten\""), (True, "'n_insertions' is true"),
     (0, "greater than or equal to 1"), (2.5, "'n_insertions' is 2.5")],
)
def test_manifest_types_are_checked_naming_file_and_key(dataset, value, fragment):
    """Issue 14 case 8: n_insertions null gave a traceback, "ten" a message without file or key."""
    mf = dataset / "manifest.json"
    m = json.loads(mf.read_text())
    m["n_insertions"] = value
    mf.write_text(json.dumps(m))
    with pytest.raises(DatasetError) as err:
        read_dataset(dataset)
    msg = str(err.value)
    assert str(mf) in msg and fragment in msg and "\n" not in msg, msg


def test_manifest_schema_allows_extra_keys_and_names_nested_keys(dataset):
    mf = dataset / "manifest.json"
    m = json.loads(mf.read_text())
    m["made_by"] = {"anything": [1, 2]}
    m["seed"] = None  # an imported recording has no seed
    mf.write_text(json.dumps(m))
    assert read_dataset(dataset).manifest["made_by"] == {"anything": [1, 2]}
    m["units"]["roll"] = 3
    mf.write_text(json.dumps(m))
    with pytest.raises(DatasetError, match=r"key 'units.roll' is 3"):
        read_dataset(dataset)
    m["units"]["roll"], m["rate_hz"] = "rad", "40"
    mf.write_text(json.dumps(m))
    with pytest.raises(DatasetError, match=r"key 'rate_hz' is \"40\""):
        read_dataset(dataset)


def test_reordered_shard_columns_are_read_by_name(dataset):
    """Issue 14 case 11: reordered columns gave 'different columns from …:' with an empty list."""
    s1 = dataset / "data" / shard_name(1)
    before = read_dataset(dataset).columns
    _rewrite(s1, lambda t: t.select(list(reversed(t.column_names))))
    after = read_dataset(dataset).columns
    assert list(after) == list(before)
    for k in before:
        np.testing.assert_array_equal(after[k], before[k], err_msg=k)
    _rewrite(s1, lambda t: t.drop_columns(["tip_link_roll"]).append_column("other", pa.array(np.zeros(len(t)))))
    with pytest.raises(DatasetError, match="only it has other; it lacks tip_link_roll"):
        read_dataset(dataset)


def test_a_directory_named_like_a_shard_is_named_as_a_directory(dataset):
    """Issue 14 case 11: it used to say 'has no rows'."""
    (dataset / "data" / shard_name(2)).mkdir()
    with pytest.raises(DatasetError, match=r"insertion_000002.parquet is a directory, not a Parquet file"):
        read_dataset(dataset)


def test_an_infinite_step_is_refused_not_cast_to_garbage(dataset):
    """A float `step` column holding inf passed the whole-number check (inf == round(inf)) and was
    cast to int64 (a RuntimeWarning and an arbitrary integer)."""
    s0 = dataset / "data" / shard_name(0)
    _rewrite(s0, lambda t: _set(t, "step", np.where(np.arange(len(t)) == 2, np.inf, t.column("step").to_numpy().astype(float))))
    with pytest.raises(DatasetError, match="column 'step' must hold whole numbers"):
        read_shard(s0)


def test_a_shard_whose_column_name_is_not_utf8_is_refused_in_one_line(tmp_path):
    # found by the damaged-file property test: pyarrow decodes a footer's names lazily, so a name
    # that is not UTF-8 raised UnicodeDecodeError past the reader's check
    shard = tmp_path / shard_name(0)
    pq.write_table(pa.table({"abcd": np.zeros(3)}), shard)
    shard.write_bytes(shard.read_bytes().replace(b"abcd", b"\x80bcd"))
    with pytest.raises(DatasetError, match="corrupt shard") as err:
        read_shard(shard)
    assert "\n" not in str(err.value)


# ------------------------------------------------------------------------------ resumable writing
def test_plan_resume_finds_what_is_done_and_refuses_anything_else(dataset):
    """The one rule every dataset writer shares (generate, import, subset): a fresh or empty
    directory is a fresh write; the same manifest with some shards is a resume of exactly
    those ids; anything else is refused in one line that names what was requested, and the
    directory is not touched."""
    from needle_mj.dataset import plan_resume, read_manifest

    requested = read_manifest(dataset)
    fresh = plan_resume(dataset.parent / "new", requested, [0, 1, 2], what="this request")
    assert (fresh.done, fresh.resumed) == (frozenset(), False)
    (dataset.parent / "empty").mkdir()
    assert plan_resume(dataset.parent / "empty", requested, [0], what="this request").resumed is False
    plan = plan_resume(dataset, requested, [0, 1, 2], what="this request")
    assert (plan.done, plan.resumed) == (frozenset({0, 1}), True)
    snapshot = {p: p.read_bytes() for p in dataset.rglob("*") if p.is_file()}

    other = {**requested, "seed": requested["seed"] + 1}
    with pytest.raises(DatasetError, match=r"holds a different dataset \(seed: .*\); it is not this request; nothing was changed"):
        plan_resume(dataset, other, [0, 1, 2], what="this request")
    with pytest.raises(DatasetError, match=rf"{shard_name(1)} does not belong to this request; refusing to resume"):
        plan_resume(dataset, requested, [0], what="this request")
    seen = []
    plan_resume(dataset, requested, [0, 1], what="x", check_shard=lambda p, i, cols: seen.append((p.name, i, len(cols["step"]))))
    assert [(n, i) for n, i, _ in seen] == [(shard_name(0), 0), (shard_name(1), 1)] and all(k > 0 for *_, k in seen)

    def refuse(p, i, cols):
        raise DatasetError(f"{p.name} is not mine")
    with pytest.raises(DatasetError, match=f"{shard_name(0)} is not mine"):
        plan_resume(dataset, requested, [0, 1], what="x", check_shard=refuse)
    (dataset / "data" / shard_name(1)).write_bytes(b"not parquet")
    with pytest.raises(DatasetError, match=f"{shard_name(1)}.*; delete it and rerun to write that insertion again"):
        plan_resume(dataset, requested, [0, 1], what="x")
    (dataset / "data" / shard_name(1)).write_bytes(snapshot[dataset / "data" / shard_name(1)])
    (dataset / "manifest.json").unlink()
    with pytest.raises(DatasetError, match="is not empty and holds no dataset manifest"):
        plan_resume(dataset, requested, [0, 1], what="x")
    (dataset / "manifest.json").write_bytes(snapshot[dataset / "manifest.json"])
    assert {p: p.read_bytes() for p in dataset.rglob("*") if p.is_file()} == snapshot
    with pytest.raises(DatasetError, match="exists and is not a directory"):
        plan_resume(dataset / "manifest.json", requested, [0], what="x")


def test_prepare_dataset_dir_writes_the_manifest_first_and_clears_only_stale_temporaries(dataset, tmp_path):
    from needle_mj.dataset import ResumePlan, is_stale_temporary, plan_resume, prepare_dataset_dir, read_manifest

    manifest = read_manifest(dataset)
    out = tmp_path / "a" / "b"
    prepare_dataset_dir(plan_resume(out, manifest, [0], what="x"), manifest)
    assert read_manifest(out) == manifest and (out / "data").is_dir() and not any((out / "data").iterdir())
    # a resume keeps the manifest's bytes and the shards, and removes a killed writer's temporaries only
    stale, keep = f".{shard_name(3)}.ab12_x.tmp", "notes.txt"
    assert is_stale_temporary(stale) and not is_stale_temporary(keep) and not is_stale_temporary(shard_name(3))
    (dataset / "data" / stale).write_bytes(b"half")
    (dataset / "data" / keep).write_bytes(b"mine")
    before = (dataset / "manifest.json").read_bytes()
    plan = plan_resume(dataset, manifest, [0, 1], what="x")
    (dataset / "manifest.json").write_bytes(before + b" ")  # would be rewritten by a fresh plan only
    prepare_dataset_dir(plan, manifest)
    assert (dataset / "manifest.json").read_bytes() == before + b" "
    assert sorted(p.name for p in (dataset / "data").iterdir()) == sorted([shard_name(0), shard_name(1), keep])
    # a failure removes what the call created, and nothing else
    with pytest.raises(DatasetError):
        prepare_dataset_dir(ResumePlan(tmp_path / "c", frozenset(), False), {"seed": 1})  # no contract keys
    assert not (tmp_path / "c").exists()


def test_a_directory_holding_only_a_manifest_temporary_is_a_fresh_start(dataset, tmp_path):
    """A writer between its mkdir and its manifest's rename leaves only `.manifest.json.X.tmp`:
    a second writer must neither call that foreign (it waits on the lock, or resumes a killed
    one's directory) nor keep the temporary."""
    from needle_mj.dataset import not_a_dataset, plan_resume, prepare_dataset_dir, read_manifest

    manifest = read_manifest(dataset)
    out = tmp_path / "half"
    out.mkdir()
    (out / ".manifest.json.k3_a.tmp").write_text("{")
    assert not_a_dataset(out) is None
    plan = plan_resume(out, manifest, [0], what="x")
    assert (plan.done, plan.resumed) == (frozenset(), False)
    prepare_dataset_dir(plan, manifest)
    assert sorted(p.name for p in out.iterdir()) == ["data", "manifest.json"]
    (out / "notes.txt").write_text("mine")
    (out / "manifest.json").unlink()
    assert not_a_dataset(out) == "is not empty and holds no dataset manifest"  # anything else is still refused
