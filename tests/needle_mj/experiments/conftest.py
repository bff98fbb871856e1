"""A tiny trained model shared by the evaluation and reproduce tests (made once per session
through the public generate/train API: 5 closed-loop gelatin insertions, a small LSTM,
two epochs). It is not a good estimator; these tests check plumbing and contracts. Under xdist
one worker builds it and the others reuse it (tests.shared.build_once); tests copy it before
changing it."""

from __future__ import annotations

import pytest

from tests.shared import build_once


def _build_tiny_model(root):
    from estimation.lstm import Architecture
    from estimation.training import TrainSettings, load, train, write_model
    from needle_mj.experiments.pipeline.generate import GenerateSpec, generate

    generate(GenerateSpec.create("gelatin", seed=7, n_insertions=5), root / "data")
    ds, insertions = load(root / "data")
    result = train(
        ds, insertions, Architecture(hidden_size=8, fc_size=8),
        TrainSettings(seed=0, max_epochs=2, patience=2, tune_ekf=False, threads=1),
    )
    return write_model(root / "model", result)


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory):
    return build_once(tmp_path_factory, "tiny_model", _build_tiny_model)
