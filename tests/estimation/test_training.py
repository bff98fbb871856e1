"""`train --target`: what θ the LSTM is fitted to. "tracker" is the 6-DOF tracker's roll made
exactly as the importer makes a real recording's roll; "roll" (the default) is the roll column,
and a model written before training.target existed reads back as "roll"."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from estimation import training as T
from estimation.finetune import prepare_warm_start
from estimation.lstm import Architecture, targets_from_columns
from estimation.lstm_spec import TRAINING_TARGETS
from estimation.modeldir import load_model_dir, training_target
from needle_mj.geometry import mat_to_quat, quat_to_mat, rot_z, so3_exp

from .helpers import synthetic_dataset

LATENCY_STEPS = 2
COIL_ROLL_RAD = 0.7
ROLL_OFFSET_RAD = 0.5
TRACKER_FRAME = so3_exp(np.array([0.4, -1.1, 2.3]))


def with_late_tracker(path):
    """Give a synthetic dataset (roll = α + 0.5 rad, η_0 = e_z) a 6-DOF tracker that reads the
    true pose LATENCY_STEPS periods late (the first reading held), in its own frame G and through
    a coil rolled by δ: sensor6 R_k = G·R_true[k − 2]·Rz(δ). Its relative roll is then known in
    closed form: roll[k − 2] − roll[0] (G cancels; Rz(δ) conjugation keeps the twist)."""
    for shard in sorted((path / "data").glob("*.parquet")):
        t = pq.read_table(shard)
        q = np.stack([t.column(f"tip_quat_{a}").to_numpy() for a in "wxyz"], -1)
        late = np.concatenate([np.repeat(q[:1], LATENCY_STEPS, 0), q[:-LATENCY_STEPS]])
        q6 = mat_to_quat(TRACKER_FRAME @ quat_to_mat(late) @ rot_z(COIL_ROLL_RAD))
        for j, a in enumerate("wxyz"):
            t = t.append_column(f"sensor6_quat_{a}", pa.array(q6[:, j]))
        pos = np.stack([t.column(f"tip_pos_{a}").to_numpy() for a in "xyz"], -1)
        for j, a in enumerate("xyz"):
            t = t.append_column(f"sensor6_pos_{a}", pa.array(pos[:, j]))
        pq.write_table(t, shard)
    return path


@pytest.fixture(scope="module")
def late(tmp_path_factory):
    d = synthetic_dataset(tmp_path_factory.mktemp("late") / "ds", n_insertions=4, n_steps=120,
                          roll_offset_rad=ROLL_OFFSET_RAD, seed=4)
    return with_late_tracker(d)


def test_tracker_target_is_the_late_relative_roll_and_roll_is_unchanged(late):
    _, ins = T.load(late)
    for c in ins:
        roll = np.asarray(c["roll"], float)
        assert roll[0] == pytest.approx(ROLL_OFFSET_RAD)  # the two labels really differ: offset and delay
        want = roll[np.maximum(np.arange(len(roll)) - LATENCY_STEPS, 0)] - roll[0]
        np.testing.assert_allclose(T.training_roll(c, "tracker"), want, atol=1e-9)
        np.testing.assert_array_equal(T.training_roll(c, "roll"), roll)
    Y = T.training_targets(ins, "tracker")
    for c, y in zip(ins, Y, strict=True):
        th = T.training_roll(c, "tracker")
        assert y.dtype == np.float32 and y.shape == (len(th), 2)
        np.testing.assert_array_equal(y, np.stack([np.sin(th), np.cos(th)], -1).astype(np.float32))
    for c, y in zip(ins, T.training_targets(ins, "roll"), strict=True):  # the default: exactly as before
        np.testing.assert_array_equal(y, targets_from_columns(c))


def test_train_fits_the_chosen_target(late, monkeypatch):
    """train() hands train_member the target arrays of settings.target (captured, not optimised)."""
    ds, ins = T.load(late)
    seen = {}

    class Stop(Exception):
        pass

    def capture(arch, settings, X, Y, *args, **kwargs):
        seen[settings.target] = Y
        raise Stop

    monkeypatch.setattr(T, "train_member", capture)
    for target in TRAINING_TARGETS:
        with pytest.raises(Stop):
            T.train(ds, ins, Architecture(hidden_size=4, fc_size=4), T.TrainSettings(max_epochs=1, threads=1,
                                                                                     tune_ekf=False, target=target))
        for y, want in zip(seen[target], T.training_targets(ins, target), strict=True):
            np.testing.assert_array_equal(y, want)
    assert not np.allclose(seen["tracker"][0], seen["roll"][0], atol=1e-2)


def test_tracker_target_needs_the_6dof_columns(tmp_path):
    ds, ins = T.load(synthetic_dataset(tmp_path / "no6", n_insertions=2, n_steps=20))
    with pytest.raises(ValueError, match="needs the 6-DOF tracker columns; the dataset lacks sensor6_quat_w"):
        T.training_targets(ins, "tracker")
    with pytest.raises(ValueError, match="unknown training target 'truth'"):
        T.training_roll(ins[0], "truth")


def test_settings_targets_are_the_spec_targets():
    from typing import get_args

    assert get_args(T.TrainSettings.model_fields["target"].annotation) == tuple(TRAINING_TARGETS)
    assert T.TrainSettings().target == "roll"
    for t in TRAINING_TARGETS:
        assert T.TrainSettings(target=t).target == t
    with pytest.raises(ValueError):
        T.TrainSettings(target="truth")


def test_config_records_the_target_and_a_model_without_it_reads_as_roll(late, tmp_path):
    ds, ins = T.load(late)
    res = T.train(ds, ins, Architecture(hidden_size=4, fc_size=4),
                  T.TrainSettings(max_epochs=1, threads=1, tune_ekf=False, batch_size=2, target="tracker"))
    out = T.write_model(tmp_path / "m", res)
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["training"]["target"] == "tracker" and training_target(load_model_dir(out).config) == "tracker"
    del cfg["training"]["target"]  # a model written before the key existed
    (out / "config.json").write_text(json.dumps(cfg))
    base = load_model_dir(out)
    assert training_target(base.config) == "roll"
    warm = prepare_warm_start(out, Architecture(hidden_size=4, fc_size=4))
    lin = warm.lineage(late, T.TrainSettings(target="tracker").model_dump())
    assert lin["base_model"]["target"] == "roll" and lin["settings"]["target"] == "tracker"


def test_tune_ekf_ranks_the_papers_q_on_the_commanded_rates_a_dataset_records(tmp_path):
    """A generated dataset records the controller's commands (u_roll_command, rad/s); with
    them, `train`'s Q search tunes the likelihood-ranked Q (the paper's EKF, fed the commands)
    on those commands, the RMSE-ranked one on the executed rates, and keeps the
    executed-rate likelihood optimum beside it. Without the column both rank the executed
    rates, as before."""
    from estimation.registry import make_estimator
    from estimation.training import load, tune_ekf
    from needle_mj.experiments.pipeline.generate import GenerateSpec, generate

    generate(GenerateSpec.create("gelatin", seed=5, n_insertions=2), tmp_path / "ds")
    ds, insertions = load(tmp_path / "ds")
    for c in insertions:
        executed, cmd = c["u_roll"], c["u_roll_command"]
        assert cmd[0] == 0.0 and not np.array_equal(executed, cmd)  # the gelatin drive is 3 periods late
    rec = tune_ekf(insertions, ds.manifest)
    assert rec["likelihood_roll_input"] == "commanded" and rec["params_likelihood"]["roll_input"] == "commanded"
    assert rec["params"]["roll_input"] == "executed" and "likelihood_executed" in rec
    assert len(rec["results_commanded"]) == len(rec["results"])
    plain = tune_ekf([{k: v for k, v in c.items() if k != "u_roll_command"} for c in insertions], ds.manifest)
    assert "likelihood_roll_input" not in plain and plain["params_likelihood"]["roll_input"] == "executed"
    assert plain["params_likelihood"] == rec["likelihood_executed"]["params"]
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "ekf.json").write_text(json.dumps(rec))
    assert make_estimator("ekf", model_dir=tmp_path / "m").params.roll_input == "commanded"
    assert make_estimator("ekf-informed", model_dir=tmp_path / "m").params.roll_input == "executed"


# ------------------------------------------------------------ issue 22: the train command's speed
def _ekf_training_insertions(gel6):
    ds, ins = T.load(gel6)
    fold = T.split_folds([int(c["insertion"][0]) for c in ins], 0)[0]
    return ds, [c for c in ins if int(c["insertion"][0]) in set(fold["train"])]


def test_ekf_search_on_other_processes_has_the_in_process_bits(gel6):
    """The Q grid's jobs run on two spawned workers (BackgroundTune) give the record `tune_ekf`
    computes in this process, bit for bit, and both are `estimation.ekf.tune`'s search."""
    from estimation.ekf import tune

    ds, train_ins = _ekf_training_insertions(gel6)
    here = T.tune_ekf(train_ins, ds.manifest)
    seen = []
    there, wall = T.BackgroundTune(train_ins, ds.manifest, "roll", lambda d, n: seen.append((d, n)), workers=2).wait()
    assert json.dumps(there, sort_keys=True) == json.dumps(here, sort_keys=True)
    searches, roll, *_ = T._tune_setup(train_ins, ds.manifest, "roll")
    total = 150 * len(searches)  # TUNING_GRID's 10 × 5 × 3 points, per search (executed[, commanded] rates)
    assert wall > 0 and seen[-1] == (total, total) and [d for d, _ in seen] == sorted(d for d, _ in seen)
    # the same search as ekf.tune in one chunk (the job split changes no grid point's figures)
    inputs, base = searches[0]
    _, ref = tune(inputs, roll, base)
    assert ref["params"] == here["params"]
    for a, b in zip(ref["results"], here["results"], strict=True):
        assert a["rmse"] == pytest.approx(b["rmse"], rel=1e-12) and a["nll_per_sample"] == pytest.approx(b["nll_per_sample"], rel=1e-12)


def test_torch_determinism_restores_the_uninitialised_memory_fill():
    import torch.utils.deterministic as tud

    before = tud.fill_uninitialized_memory
    with T.torch_determinism(1):
        assert tud.fill_uninitialized_memory is False
    assert tud.fill_uninitialized_memory == before
