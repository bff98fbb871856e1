"""Estimators by name, for the CLI and the closed-loop runner.

    make_estimator("rigid")
    make_estimator("ekf", kappa_per_m=5.0)                 # the paper's EKF, module-default Q (estimation.ekf)
    make_estimator("ekf", model_dir="runs/lstm270")        # Q tuned on that model's training split
    make_estimator("ekf-informed", model_dir="runs/lstm270", kappa_per_m=4.5)  # better informed
    make_estimator("lstm", model_dir="runs/lstm270")       # the trained network

A factory is called as `factory(model_dir=None, **options)`; options a factory does not use
are ignored, so a runner can pass the same options (e.g. the tissue's `kappa_per_m`) to all.

Installed packages add estimators through the `needle_mj.estimators` entry-point group
(`ENTRY_POINT_GROUP`); they appear in `available()` and so in `score`, `evaluate` and
`benchmark` without this package knowing them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from estimation.base import Estimator, OracleEstimator, RigidEstimator
from needle_mj.config import load_tissue
from needle_mj.world import CALIBRATION_TISSUE, World


def _ekf_base(model_dir: str | Path | None, objective: str):
    """The Q (and the rest) recorded in MODEL/ekf.json for `objective`, or None (module defaults)."""
    from estimation.ekf import load_params

    if model_dir is None:
        return None
    f = Path(model_dir) / "ekf.json"
    if f.is_file():
        return load_params(f, objective=objective)[0]
    if not Path(model_dir).is_dir():
        raise ValueError(f"model directory not found: {model_dir}")
    return None


def _sensor_rms(sensor: Any) -> dict[str, float]:
    if sensor is None:
        return {}
    return {"position_rms_m": sensor.position_rms_5dof_m, "angle_rms_rad": sensor.angle_rms_5dof_rad}


def _make_ekf(model_dir: str | Path | None = None, kappa_per_m: float | None = None, sensor: Any = None,
              calibrated_kappa_per_m: float | None = None, **_: Any) -> Estimator:
    """The paper's EKF, knowing only what its lab could (docs/closed-loop.md): Q ranked by the
    innovations' likelihood on the model's training insertions (MODEL/ekf.json; the module
    defaults without one); κ `calibrated_kappa_per_m` (calibrated in gelatin, used in every
    tissue) when given, else `kappa_per_m`, else the tuned/default value; its roll starts at
    the first tracker reading's (the lab's frame); it integrates the controller's commanded
    roll rates (the paper: "the control input velocities applied at the actuators"), on which
    `train` tunes this Q when its dataset records them; R from `sensor` (a `SensorParams`)."""
    from estimation.ekf import EKFEstimator
    from estimation.training import ekf_params

    base = _ekf_base(model_dir, "likelihood")
    kappa = calibrated_kappa_per_m if calibrated_kappa_per_m is not None else kappa_per_m
    p = ekf_params(base, kappa_per_m=kappa, **_sensor_rms(sensor))
    return EKFEstimator(p.model_copy(update={"start_roll": "tracker", "roll_input": "commanded"}))


def _make_ekf_informed(model_dir: str | Path | None = None, kappa_per_m: float | None = None, sensor: Any = None,
                       **_: Any) -> Estimator:
    """A better-informed EKF than the paper's: Q ranked by the roll error against the 6-DOF
    truth of the model's training insertions, κ the tissue's own nominal curvature
    (`kappa_per_m`), a start at the bevel's true roll (θ̃0 = α0 in the simulator's frame), and
    the roll rates the drive executed."""
    from estimation.ekf import EKFEstimator
    from estimation.training import ekf_params

    p = ekf_params(_ekf_base(model_dir, "rmse"), kappa_per_m=kappa_per_m, **_sensor_rms(sensor))
    est = EKFEstimator(p.model_copy(update={"roll_input": "executed"}))
    est.name = "ekf-informed"
    return est


def _make_lstm(model_dir: str | Path | None = None, **_: Any) -> Estimator:
    if model_dir is None:
        raise ValueError("the lstm estimator needs a trained model directory (model_dir=...; train one with `needle-mj train`)")
    from estimation.lstm import LSTMEstimator

    return LSTMEstimator.from_model_dir(model_dir)


def _make_torsion(model_dir: str | Path | None = None, **options: Any) -> Estimator:
    """Torsion-aware filter: its chain and friction from `preset`/`tissue`, `needle`, `setup`,
    `sensor` (estimation.torsion_aware.make_torsion); model_dir is not used."""
    from estimation.torsion_aware import make_torsion

    return make_torsion(model_dir=model_dir, **options)


def calibrated_kappa_per_m(model_dir: str | Path | None = None) -> float:
    """The κ (1/m) the paper's EKF assumes in every tissue, calibrated in the lab's training
    medium: the model directory's ekf.json κ (its gelatin training set's) when it has one, else
    the shipped gelatin preset's mean curvature (`needle_mj.world.CALIBRATION_TISSUE`)."""
    if model_dir is not None and (Path(model_dir) / "ekf.json").is_file():
        from estimation.ekf import load_params

        return load_params(Path(model_dir) / "ekf.json")[0].kappa_per_m
    return load_tissue(CALIBRATION_TISSUE).curvature.mean_per_m


def estimator_options(name: str, world: World) -> dict[str, Any]:
    """The factory options of estimator `name` in `world`: the one place that decides what an
    estimator is told (`evaluate`, the RL environment, `score` and `benchmark` all call it).

    Every estimator is offered the tissue, needle, set-up and sensor (its factory takes what it
    uses: `make_estimator` drops the rest), the tissue's nominal κ as `kappa_per_m`, and the
    lab's gelatin-calibrated κ as `calibrated_kappa_per_m` (the paper's EKF takes that one;
    `ekf-informed` the nominal). The torsion filter, which models the shaft's twist, also gets
    what it cannot read from the first reading: on a recording, the recording's coil frame,
    tracker latency and expected pre-wind (`estimation.torsion_aware.recording_options`), and
    under a calibration record (`World.calibrated`) the same with the record's pre-wind (its
    channel friction is already the world's set-up); in a trial that starts pre-wound by a
    draw, the set-up's expected pre-wind."""
    opts: dict[str, Any] = {k: v for k, v in (("tissue", world.tissue), ("needle", world.needle), ("setup", world.setup),
                                               ("sensor", world.sensor)) if v is not None}
    if world.kappa_nominal_per_m is not None:
        opts["kappa_per_m"] = world.kappa_nominal_per_m
    if world.kappa_calibrated_per_m is not None:
        opts["calibrated_kappa_per_m"] = world.kappa_calibrated_per_m
    if name == "torsion" and (world.recording or world.calibration is not None or world.prewind_unknown):
        from estimation.torsion_aware import expected_prewind_rad, recording_options

        preset = world.preset()
        if world.recording or world.calibration is not None:
            opts.update(recording_options(preset))
            if world.calibration is not None:
                opts["prewind_rad"] = world.calibration.prewind_rad
        else:
            opts["prewind_rad"] = expected_prewind_rad(preset)
    return opts


_FACTORIES: dict[str, Callable[..., Estimator]] = {
    "oracle": lambda model_dir=None, **_: OracleEstimator(),
    "rigid": lambda model_dir=None, **_: RigidEstimator(),
    "ekf": _make_ekf,
    "ekf-informed": _make_ekf_informed,
    "lstm": _make_lstm,
    "torsion": _make_torsion,
}


def register(name: str, factory: Callable[..., Estimator]) -> None:
    """Add an estimator factory `factory(model_dir=None, **options) -> Estimator` under `name`."""
    _FACTORIES[name] = factory


# ---------------------------------------------------------------------------- plugins
ENTRY_POINT_GROUP = "needle_mj.estimators"
"""Installed packages add estimators by declaring entry points in this group, e.g. in their
pyproject.toml:

    [project.entry-points."needle_mj.estimators"]
    mine = "my_package.module:factory"

The entry point's object is a factory `factory(model_dir=None, **options) -> Estimator` (an
`Estimator` subclass whose constructor takes no required arguments also works). Plugins
are discovered lazily: `available()` reads only the installed metadata (names), and the
plugin's module is imported on the first `make_estimator(name)`. Names registered here
(built-ins and `register`) take precedence over a plugin of the same name."""


class PluginError(ValueError):
    """An estimator plugin that cannot be loaded or built; the message is one line naming
    the plugin, the object its entry point points to and its distribution."""


def _plugin_entry_points() -> dict[str, Any]:
    """name → EntryPoint of the `needle_mj.estimators` group, read from the installed
    metadata now (so a plugin installed after import is seen), without importing anything.
    The first distribution on sys.path wins when two declare the same name."""
    from importlib.metadata import entry_points

    found: dict[str, Any] = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        found.setdefault(ep.name, ep)
    return found


def plugins() -> dict[str, str]:
    """Installed estimator plugins: name → "module:object (distribution)"; not loaded."""
    return {n: _describe(ep) for n, ep in sorted(_plugin_entry_points().items())}


def _describe(ep: Any) -> str:
    dist = getattr(ep, "dist", None)
    return f"{ep.value} ({dist.name} {dist.version})" if dist is not None else ep.value


def _load_plugin(name: str, ep: Any) -> Callable[..., Estimator]:
    try:
        obj = ep.load()
    except Exception as err:  # any failure inside a third-party import is the plugin's
        raise PluginError(
            f"estimator plugin {name!r} ({_describe(ep)}) failed to load: {type(err).__name__}: {_first_line(err)}"
        ) from None
    if not callable(obj):
        raise PluginError(f"estimator plugin {name!r} ({_describe(ep)}) is not callable (a factory or Estimator class)")
    return obj


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else "(no message)"


def available() -> list[str]:
    """Registered estimator names and installed plugin names, sorted."""
    return sorted(set(_FACTORIES) | set(_plugin_entry_points()))


def check_names(names: Sequence[str], error: type[ValueError], empty: str) -> None:
    """Refuse, as `error` (one line), a list of estimator names that is empty or holds an empty
    name (the message `empty`, which says what to give) or a name `available()` does not know
    (`evaluate` and `benchmark` check their estimators with it before any work)."""
    if not names or any(not n for n in names):
        raise error(empty)
    known = available()
    for n in names:
        if n not in known:
            raise error(f"unknown estimator {n!r}: choose from {', '.join(known)}")


def make_estimator(name: str, model_dir: str | Path | None = None, **options: Any) -> Estimator:
    """Build the estimator registered as `name` (or the installed plugin of that name);
    `options` go to its factory. A broken plugin raises `PluginError` (one line naming it)."""
    if name in _FACTORIES:
        factory = _FACTORIES[name]
        return factory(model_dir=model_dir, **_accepted(factory, options))
    eps = _plugin_entry_points()
    if name not in eps:
        raise ValueError(f"unknown estimator {name!r}: choose from {', '.join(available())}")
    factory = _load_plugin(name, eps[name])
    try:
        # model_dir too only if the factory takes it (an Estimator class may take nothing)
        est = factory(**_accepted(factory, {"model_dir": model_dir, **options}))
    except Exception as err:
        raise PluginError(
            f"estimator plugin {name!r} ({_describe(eps[name])}) failed to build: {type(err).__name__}: {_first_line(err)}"
        ) from None
    if not isinstance(est, Estimator):
        raise PluginError(
            f"estimator plugin {name!r} ({_describe(eps[name])}) returned {type(est).__name__}, not an estimation.Estimator"
        )
    return est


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
