"""Estimators by name, for the CLI and the closed-loop runner."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from estimation.base import Estimator, OracleEstimator, RigidEstimator

_FACTORIES: dict[str, Callable[..., Estimator]] = {
    "oracle": lambda model_dir=None: OracleEstimator(),
    "rigid": lambda model_dir=None: RigidEstimator(),
}


def register(name: str, factory: Callable[..., Estimator]) -> None:
    """Add an estimator factory `factory(model_dir=None) -> Estimator` under `name`."""
    _FACTORIES[name] = factory


def available() -> list[str]:
    return sorted(_FACTORIES)


def make_estimator(name: str, model_dir: str | Path | None = None) -> Estimator:
    if name not in _FACTORIES:
        raise ValueError(f"unknown estimator {name!r}: choose from {', '.join(available())}")
    return _FACTORIES[name](model_dir=model_dir)
