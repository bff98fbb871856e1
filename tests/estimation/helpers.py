"""Small datasets for the estimator tests, made through the public simulator API.

`generate`'s closed-loop datasets come from another package; these tests only need data in
the contract schema, so they steer open loop with `needle_mj.experiments.pipeline.demo.run_open_loop` (insert at
5 mm/s while rolling ±2π rad/s with random reversals) to a seeded depth in 40–75 mm.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from needle_mj import constants as C
from needle_mj.config import SensorParams
from needle_mj.dataset import (
    COLUMN_UNITS,
    make_manifest,
    observations_to_columns,
    shard_name,
    write_manifest,
    write_shard,
)
from needle_mj.experiments.pipeline.demo import run_open_loop
from needle_mj.geometry import from_swing_twist, mat_to_quat
from needle_mj.seeding import child, stream
from needle_mj.simulator import Simulator

NOISE_FREE = SensorParams(position_rms_5dof_m=0.0, angle_rms_5dof_rad=0.0, position_rms_6dof_m=0.0, angle_rms_6dof_rad=0.0)


def open_loop_dataset(
    out: str | Path,
    n_insertions: int,
    seed: int = 0,
    tissue="gelatin",
    setup=None,
    sensor=None,
    depth_range_m: tuple[float, float] = C.TARGET_DEPTH_RANGE_M,
) -> Path:
    """Write an open-loop dataset of `n_insertions` insertions (ids 0..n−1) to `out`."""
    out = Path(out)
    sim = Simulator(tissue, setup=setup, sensor=sensor)
    for i in range(n_insertions):
        ss = child(seed, i)
        depth = float(stream(ss, "targets").uniform(*depth_range_m))
        obs = run_open_loop(sim, ss, depth)
        cols = observations_to_columns(i, obs, obs[-1].tip_position_m)
        write_shard(out / "data" / shard_name(i), cols)
    params = {
        "tissue": sim.preset.model_dump(mode="json", by_alias=True),
        "sensor": sim.sensor_params.model_dump(mode="json"),
        "setup": sim.setup.model_dump(mode="json"),
        "needle": sim.needle.model_dump(mode="json"),
    }
    write_manifest(out, make_manifest(tissue=sim.preset.name, seed=seed, n_insertions=n_insertions,
                                      params=params, generator_version="tests-open-loop"))
    return out


def synthetic_dataset(out: str | Path, n_insertions: int = 3, n_steps: int = 200, roll_offset_rad: float = 0.0,
                      seed: int = 0, drop_column: str | None = None) -> Path:
    """A hand-made dataset with a known answer: the true roll is α + offset, the sensor axis is
    the true axis, and the true orientation is exactly S(η)·Rz(roll)."""
    out = Path(out)
    rng = np.random.default_rng(seed)
    dt = C.CONTROL_PERIOD_S
    for i in range(n_insertions):
        t = np.arange(n_steps) * dt
        u_roll = np.where(np.sin(2 * np.pi * t / rng.uniform(0.6, 1.8)) >= 0, 1.0, -1.0) * C.ROLL_SPEED_RAD_PER_S
        u_roll[0] = 0.0
        alpha = np.cumsum(u_roll) * dt
        tilt = 0.3 * np.sin(t * rng.uniform(0.5, 1.5))
        az = rng.uniform(0, 2 * np.pi) + 0.5 * t
        eta = np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], -1)
        roll = alpha + roll_offset_rad
        R = from_swing_twist(eta, roll)
        q = mat_to_quat(R)
        pos = np.cumsum(eta * C.INSERTION_SPEED_M_PER_S * dt, axis=0)
        cols = {
            "insertion": np.full(n_steps, i, dtype=np.int64), "step": np.arange(n_steps, dtype=np.int64),
            "t": t, "alpha": alpha, "insert_len": t * C.INSERTION_SPEED_M_PER_S,
            "u_insert": np.full(n_steps, C.INSERTION_SPEED_M_PER_S), "u_roll": u_roll,
        }
        for j, a in enumerate("xyz"):
            cols[f"tip_pos_{a}"] = pos[:, j]
        for j, a in enumerate("wxyz"):
            cols[f"tip_quat_{a}"] = q[:, j]
        cols["roll"] = roll
        for j, a in enumerate("xyz"):
            cols[f"sensor_pos_{a}"] = pos[:, j]
        for j, a in enumerate("xyz"):
            cols[f"sensor_axis_{a}"] = eta[:, j]
        for j, a in enumerate("xyz"):
            cols[f"target_{a}"] = np.full(n_steps, pos[-1, j])
        cols["an_extra_column"] = rng.normal(size=n_steps)  # extra columns are allowed
        assert set(COLUMN_UNITS) <= set(cols)
        if drop_column:
            cols.pop(drop_column)
        write_shard(out / "data" / shard_name(i), cols)
    write_manifest(out, make_manifest(tissue="synthetic", seed=seed, n_insertions=n_insertions, params={},
                                      generator_version="tests-synthetic"))
    return out
