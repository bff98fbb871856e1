"""Estimators by name, for the CLI and the closed-loop runner.

    make_estimator("rigid")
    make_estimator("ekf", kappa_per_m=5.0)                 # module-default Q (see estimation.ekf)
    make_estimator("ekf", model_dir="runs/lstm270")        # Q tuned on that model's training split
    make_estimator("lstm", model_dir="runs/lstm270")       # the trained network

A factory is called as `factory(model_dir=None, **options)`; options a factory does not use
are ignored, so a runner can pass the same options (e.g. the tissue's `kappa_per_m`) to all.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from estimation.base import Estimator, OracleEstimator, RigidEstimator


def _make_ekf(model_dir: str | Path | None = None, kappa_per_m: float | None = None, sensor: Any = None,
              **_: Any) -> Estimator:
    """EKF: Q from MODEL/ekf.json when model_dir has one (tuned on its training split), else
    the module defaults; κ from `kappa_per_m` (the tissue's nominal curvature) when given,
    else the tuned/default value; R from `sensor` (a `SensorParams`) when given."""
    from estimation.ekf import EKFEstimator, load_params
    from estimation.training import ekf_params

    base = None
    if model_dir is not None:
        f = Path(model_dir) / "ekf.json"
        if f.is_file():
            base, _rec = load_params(f)
        elif not Path(model_dir).is_dir():
            raise ValueError(f"model directory not found: {model_dir}")
    rms = {}
    if sensor is not None:
        rms = {"position_rms_m": sensor.position_rms_5dof_m, "angle_rms_rad": sensor.angle_rms_5dof_rad}
    return EKFEstimator(ekf_params(base, kappa_per_m=kappa_per_m, **rms))


def _make_lstm(model_dir: str | Path | None = None, **_: Any) -> Estimator:
    if model_dir is None:
        raise ValueError("the lstm estimator needs a trained model directory (model_dir=...; train one with `needle-mj train`)")
    from estimation.lstm import LSTMEstimator

    return LSTMEstimator.from_model_dir(model_dir)


_FACTORIES: dict[str, Callable[..., Estimator]] = {
    "oracle": lambda model_dir=None, **_: OracleEstimator(),
    "rigid": lambda model_dir=None, **_: RigidEstimator(),
    "ekf": _make_ekf,
    "lstm": _make_lstm,
}


def register(name: str, factory: Callable[..., Estimator]) -> None:
    """Add an estimator factory `factory(model_dir=None, **options) -> Estimator` under `name`."""
    _FACTORIES[name] = factory


def available() -> list[str]:
    return sorted(_FACTORIES)


def make_estimator(name: str, model_dir: str | Path | None = None, **options: Any) -> Estimator:
    """Build the estimator registered as `name`; `options` go to its factory."""
    if name not in _FACTORIES:
        raise ValueError(f"unknown estimator {name!r}: choose from {', '.join(available())}")
    factory = _FACTORIES[name]
    return factory(model_dir=model_dir, **_accepted(factory, options))


def _accepted(factory: Callable[..., Estimator], options: dict[str, Any]) -> dict[str, Any]:
    """The options `factory` takes: all of them if it has **kwargs, else those it names
    (factories written for the original `factory(model_dir=None)` contract keep working)."""
    import inspect

    try:
        params = inspect.signature(factory).parameters.values()
    except (TypeError, ValueError):
        return options
    if any(p.kind is p.VAR_KEYWORD for p in params):
        return options
    names = {p.name for p in params}
    return {k: v for k, v in options.items() if k in names}
