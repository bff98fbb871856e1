"""A tiny trained model shared by the evaluation and reproduce tests (made once per session
through the public generate/train API: 5 closed-loop gelatin insertions, a small LSTM,
two epochs). It is not a good estimator; these tests check plumbing and contracts."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory):
    from estimation.lstm import Architecture
    from estimation.training import TrainSettings, load, train, write_model
    from needle_mj.experiments.pipeline.generate import GenerateSpec, generate

    root = tmp_path_factory.mktemp("tiny_model")
    generate(GenerateSpec.create("gelatin", seed=7, n_insertions=5), root / "data")
    ds, insertions = load(root / "data")
    result = train(
        ds, insertions, Architecture(hidden_size=8, fc_size=8),
        TrainSettings(seed=0, max_epochs=2, patience=2, tune_ekf=False, threads=1),
    )
    return write_model(root / "model", result)
