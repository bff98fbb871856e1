"""Datasets shared by the estimator tests (made once per session through the simulator API)."""

from __future__ import annotations

import pytest

from .helpers import open_loop_dataset, synthetic_dataset


@pytest.fixture(scope="session")
def gel24(tmp_path_factory):
    """24 open-loop gelatin insertions (seed 0): the tiny training set."""
    return open_loop_dataset(tmp_path_factory.mktemp("gel24"), 24, seed=0)


@pytest.fixture(scope="session")
def gel_test(tmp_path_factory):
    """8 unseen open-loop gelatin insertions (seed 99)."""
    return open_loop_dataset(tmp_path_factory.mktemp("gel_test"), 8, seed=99)


@pytest.fixture(scope="session")
def gel6(tmp_path_factory):
    """6 short insertions, for CLI plumbing."""
    return open_loop_dataset(tmp_path_factory.mktemp("gel6"), 6, seed=5, depth_range_m=(0.02, 0.03))


@pytest.fixture(scope="session")
def synthetic(tmp_path_factory):
    """Hand-made: true roll = α, orientation exactly S(η)·Rz(α)."""
    return synthetic_dataset(tmp_path_factory.mktemp("syn"), n_insertions=3, n_steps=200)
