"""`score` semantics on hand-made datasets with known answers, and dataset validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimation.base import RigidEstimator
from estimation.registry import make_estimator
from estimation.training import load, score_estimator
from needle_mj import constants as C
from needle_mj.config import SensorParams
from needle_mj.dataset import DatasetError

from .helpers import synthetic_dataset


def test_rigid_on_a_dataset_where_roll_is_alpha_scores_zero(synthetic):
    _, ins = load(synthetic)
    res = score_estimator(RigidEstimator(), ins)
    assert res.rmse == pytest.approx(0.0, abs=1e-12)
    assert res.mean_angular_error_rad == pytest.approx(0.0, abs=2e-7)  # arccos near 1: √ of rounding
    assert [r["insertion"] for r in res.per_insertion] == [0, 1, 2]


@pytest.mark.parametrize("offset", [0.1, -0.7, math.pi / 2, 3.0])
def test_a_constant_roll_offset_gives_the_known_rmse_and_angular_error(tmp_path, offset):
    """θ = α + δ: (sin, cos) differ by a chord of 2|sin(δ/2)|, so the RMSE over both
    components is √2·|sin(δ/2)|, and R̃ᵀR = Rz(δ), so Ω = |δ|."""
    _, ins = load(synthetic_dataset(tmp_path / "d", n_insertions=2, n_steps=120, roll_offset_rad=offset))
    res = score_estimator(RigidEstimator(), ins)
    assert res.rmse == pytest.approx(math.sqrt(2) * abs(math.sin(offset / 2)), rel=1e-12)
    assert res.mean_angular_error_rad == pytest.approx(abs(offset), rel=1e-9)
    for r in res.per_insertion:
        assert r["rmse"] == pytest.approx(res.rmse, rel=1e-12)


def test_overall_figures_are_pooled_over_samples(tmp_path):
    """Two insertions of different lengths and offsets: the overall RMSE is over all samples."""
    from needle_mj.dataset import read_dataset, write_shard, shard_name

    d = synthetic_dataset(tmp_path / "d", n_insertions=2, n_steps=100)
    ds = read_dataset(d)
    cols = {k: v[ds.columns["insertion"] == 1][:50] for k, v in ds.columns.items()}
    cols["roll"] = cols["alpha"] + 0.5
    from needle_mj.geometry import from_swing_twist, mat_to_quat

    eta = np.stack([cols[f"sensor_axis_{a}"] for a in "xyz"], -1)
    q = mat_to_quat(from_swing_twist(eta, cols["roll"]))
    for j, a in enumerate("wxyz"):
        cols[f"tip_quat_{a}"] = q[:, j]
    write_shard(d / "data" / shard_name(1), cols)
    _, ins = load(d)
    res = score_estimator(RigidEstimator(), ins)
    e1 = 2 * math.sin(0.25) ** 2
    assert res.rmse == pytest.approx(math.sqrt(50 * e1 / 150), rel=1e-12)
    assert res.mean_angular_error_rad == pytest.approx(0.5 * 50 / 150, abs=1e-7)  # arccos(1 − ε) ≈ √(2ε)
    assert res.per_insertion[0]["rmse"] == pytest.approx(0, abs=1e-12)
    assert res.per_insertion[1]["rmse"] == pytest.approx(math.sqrt(e1), rel=1e-12)


@pytest.mark.parametrize("column", ["alpha", "sensor_axis_y", "roll", "tip_quat_w", "u_roll", "insertion"])
def test_a_dataset_missing_a_column_is_refused_naming_it(tmp_path, column):
    d = synthetic_dataset(tmp_path / "d", n_insertions=1, n_steps=20, drop_column=column)
    with pytest.raises(DatasetError, match=f"lacks required column '{column}'"):
        load(d)


def test_the_oracle_needs_6dof_columns(synthetic, gel_test):
    _, ins = load(synthetic)
    with pytest.raises(ValueError, match="sensor6_quat_w"):
        score_estimator(make_estimator("oracle"), ins)
    ds, ins = load(gel_test)
    # the oracle is the 6-DOF reading: off the bevel by the coil's mount (its rotation angle |M|),
    # give or take what the tracker's latency lets the tip turn (at most λ2 per second) and a few
    # noise σ (the triangle inequality on rotation angles)
    from needle_mj.sensors import coil_mount_angle_rad

    sensor = SensorParams(**ds.manifest["params"]["sensor"])
    mount = coil_mount_angle_rad(sensor)
    roll_rms = sensor.roll_rms_6dof_rad if sensor.roll_rms_6dof_rad is not None else sensor.angle_rms_6dof_rad
    bound = sensor.latency_steps * C.CONTROL_PERIOD_S * C.ROLL_SPEED_RAD_PER_S + 3 * roll_rms + math.radians(1.0)
    oracle = score_estimator(make_estimator("oracle"), ins).mean_angular_error_rad
    assert mount > 0.5 and abs(oracle - mount) < bound  # the shipped gelatin's coil: rolled 0.53 rad, tilted 2.3°


def test_the_oracle_of_a_coaxial_coil_is_far_closer_than_the_rigid_guess(tmp_path):
    from needle_mj.config import load_tissue

    from .helpers import open_loop_dataset

    sensor = load_tissue("gelatin").sensor_params().model_copy(update={"roll_offset_rad": 0.0, "axis_tilt_rad": (0.0, 0.0)})
    _, ins = load(open_loop_dataset(tmp_path / "d", 4, seed=99, sensor=sensor))
    oracle = score_estimator(make_estimator("oracle"), ins).mean_angular_error_rad
    assert oracle < 0.5 * score_estimator(make_estimator("rigid"), ins).mean_angular_error_rad


def test_every_registered_model_free_estimator_scores_a_generated_set(gel_test):
    _, ins = load(gel_test)
    rigid = score_estimator(make_estimator("rigid"), ins)
    ekf = score_estimator(make_estimator("ekf", kappa_per_m=5.0), ins)
    assert 0 < rigid.rmse < 1.5 and 0 < ekf.rmse < 1.5 and len(ekf.per_insertion) == 8


def test_non_increasing_time_is_refused_naming_the_insertion(tmp_path):
    from needle_mj.dataset import read_dataset, shard_name, write_shard

    d = synthetic_dataset(tmp_path / "d", n_insertions=2, n_steps=30)
    ds = read_dataset(d)
    cols = {k: v[ds.columns["insertion"] == 1] for k, v in ds.columns.items()}
    cols["t"] = cols["t"].copy()
    cols["t"][10] = cols["t"][9]
    write_shard(d / "data" / shard_name(1), cols)
    with pytest.raises(ValueError, match="insertion 1 has non-increasing t at step 10"):
        load(d)
