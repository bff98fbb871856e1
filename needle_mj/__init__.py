"""needle-mj: a MuJoCo testbed for steering torsionally compliant bevel-tip needles.

Public API (kept stable; see README):
    Simulator, Observation           one insertion stepped at 40 Hz
    BatchSimulator                   many insertions stepped together (bit-identical)
    NeedleParams, SetupParams, SensorParams, NumericsParams, TissuePreset, load_tissue
    read_dataset, Dataset            dataset directories in the contract schema
    read_manifest, read_shard        (validating) parts of a dataset
    write_shard, write_manifest, make_manifest, observations_to_columns   dataset writing
The controller is in `control`, the estimators in `estimation`; the experiments that join
them (closed-loop runner, dataset generation `GenerateSpec`/`generate`, evaluation, ...) in
`needle_mj.experiments`.

Importing needle_mj registers the Gymnasium environment `needle_mj/Steer-v0` (and its native
vector form for `gymnasium.make_vec`) by name only: the environment modules, and dm_control
with them, load on the first `gymnasium.make`.
"""

__version__ = "0.2.0"

import importlib
from typing import TYPE_CHECKING

# The public names load on first use (PEP 562 `__getattr__` below), not on `import needle_mj`:
# the simulator pulls in MuJoCo and numba and the datasets pyarrow and pydantic (about 0.6 s of
# the 0.8 s an `import needle_mj` took, benchmarks/RESULTS.md 2026-12-22 session 2), which
# `needle-mj --help`, a refused argument and every module that only needs `__version__` do not
# use (docs/conventions.md "Code layout"). `from needle_mj import Simulator` is unchanged.
_PUBLIC = {
    "needle_mj.config": ("ChannelSegment", "ConfigError", "NeedleParams", "NumericsParams", "SensorParams",
                         "SetupParams", "TissuePreset", "load_tissue", "preset_names"),
    "needle_mj.dataset": ("Dataset", "DatasetError", "make_manifest", "observations_to_columns", "read_dataset",
                          "read_manifest", "read_shard", "write_manifest", "write_shard"),
    "needle_mj.simulator": ("Observation", "Simulator"),
    "needle_mj.batch": ("BatchSimulator",),
}
_MODULE_OF = {name: module for module, names in _PUBLIC.items() for name in names}

if TYPE_CHECKING:  # what type checkers and the API reference (griffe) read as this package's names
    from needle_mj.batch import BatchSimulator
    from needle_mj.config import (
        ChannelSegment,
        ConfigError,
        NeedleParams,
        NumericsParams,
        SensorParams,
        SetupParams,
        TissuePreset,
        load_tissue,
        preset_names,
    )
    from needle_mj.dataset import (
        Dataset,
        DatasetError,
        make_manifest,
        observations_to_columns,
        read_dataset,
        read_manifest,
        read_shard,
        write_manifest,
        write_shard,
    )
    from needle_mj.simulator import Observation, Simulator


def __getattr__(name: str):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'needle_mj' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # once loaded, a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_MODULE_OF))


GYM_ENV_ID = "needle_mj/Steer-v0"
"""The Gymnasium id of the steering environment (the contract, docs/design.md)."""


def _register_gymnasium_envs() -> None:
    # Gymnasium 1.x loads no entry-point group of plugins (`gymnasium.envs` was gymnasium
    # 0.x's; 1.4's registration.py has no loader), so the id is registered here, on
    # `import needle_mj`, which `gym.make("needle_mj:needle_mj/Steer-v0")` also triggers.
    # Entry points are strings, so this costs only gymnasium's own import (~40 ms on top of
    # needle_mj's), not dm_control's.
    from gymnasium.envs.registration import register, registry

    if GYM_ENV_ID not in registry:
        register(id=GYM_ENV_ID, entry_point="needle_mj.experiments.rl.env_gym:SteerEnv",
                 vector_entry_point="needle_mj.experiments.rl.env_gym:SteerVectorEnv")


_register_gymnasium_envs()

__all__ = [
    "__version__", "GYM_ENV_ID",
    "BatchSimulator", "ChannelSegment", "ConfigError", "Dataset", "DatasetError", "NeedleParams", "NumericsParams",
    "Observation", "SensorParams", "SetupParams", "Simulator", "TissuePreset",
    "load_tissue", "preset_names", "read_dataset",
    "make_manifest", "observations_to_columns", "read_manifest", "read_shard", "write_manifest", "write_shard",
]
