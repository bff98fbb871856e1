import os

# dm_control and MuJoCo rendering must not try to open a display in CI.
os.environ.setdefault("MUJOCO_GL", "egl")

# Under pytest-xdist (the README's `-n auto`) every core already runs a worker: BLAS and torch
# thread pools in them (torch defaults to one thread per core) would only oversubscribe the
# cores. The variables are read when numpy, torch or a child process starts. No test result
# depends on them: training sets its own torch thread count (TrainSettings.threads) and
# generate's pool workers set the same variables for themselves.
if os.environ.get("PYTEST_XDIST_WORKER") is not None:
    for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")


# ------------------------------------------------------------------------------ shared data
# Made once per run through the public API; under xdist one worker builds each and the others
# reuse it (tests.shared.build_once). Tests only read them (those that change one copy it).
# The estimator, evaluation, reproduce and command-line tests all use them, so they live here.
import pytest  # noqa: E402

from tests.estimation.helpers import open_loop_dataset, synthetic_dataset  # noqa: E402
from tests.shared import build_once  # noqa: E402


@pytest.fixture(scope="session")
def gel24(tmp_path_factory):
    """24 open-loop gelatin insertions (seed 0): the tiny training set."""
    return build_once(tmp_path_factory, "gel24", lambda d: open_loop_dataset(d, 24, seed=0))


@pytest.fixture(scope="session")
def gel_test(tmp_path_factory):
    """8 unseen open-loop gelatin insertions (seed 99)."""
    return build_once(tmp_path_factory, "gel_test", lambda d: open_loop_dataset(d, 8, seed=99))


@pytest.fixture(scope="session")
def gel6(tmp_path_factory):
    """6 short insertions, for CLI plumbing."""
    return build_once(tmp_path_factory, "gel6", lambda d: open_loop_dataset(d, 6, seed=5, depth_range_m=(0.02, 0.03)))


@pytest.fixture(scope="session")
def synthetic(tmp_path_factory):
    """Hand-made: true roll = α, orientation exactly S(η)·Rz(α)."""
    return build_once(tmp_path_factory, "syn", lambda d: synthetic_dataset(d, n_insertions=3, n_steps=200))


# A tiny trained model for the evaluation, reproduce and command-line tests: 5 closed-loop
# gelatin insertions, a small LSTM, two epochs. It is not a good estimator; these tests check
# plumbing and contracts.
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
