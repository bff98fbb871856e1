"""Datasets shared by the estimator tests (made once per run through the simulator API; under
xdist one worker builds each and the others reuse it: tests.shared.build_once)."""

from __future__ import annotations

import pytest

from tests.shared import build_once

from .helpers import open_loop_dataset, synthetic_dataset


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
