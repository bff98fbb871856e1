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
with them, load on the first `gymnasium.make`. gymnasium itself is not imported for it: the id
is registered when gymnasium is (at once if it already was).
"""

__version__ = "0.2.0"

import contextlib
import importlib
import importlib.abc
import importlib.util
import sys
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


_GYM_REGISTRATION = "gymnasium.envs.registration"


def _register_gymnasium_envs(registration) -> None:
    # Gymnasium 1.x loads no entry-point group of plugins (`gymnasium.envs` was gymnasium
    # 0.x's; 1.4's registration.py has no loader), so needle_mj registers the id itself.
    # Entry points are strings: registering loads neither the environment nor dm_control.
    if GYM_ENV_ID not in registration.registry:
        registration.register(id=GYM_ENV_ID, entry_point="needle_mj.experiments.rl.env_gym:SteerEnv",
                              vector_entry_point="needle_mj.experiments.rl.env_gym:SteerVectorEnv")


class _RegisterWhenGymnasiumLoads(importlib.abc.MetaPathFinder):
    """Registers `needle_mj/Steer-v0` right after `gymnasium.envs.registration` is executed,
    which every `import gymnasium` does first. Importing gymnasium here instead cost every
    process that imports needle_mj and never makes an environment its import (about 0.05 s
    idle, 0.1 s at load 7): the worker pools' fork server (`needle_mj.workers`) and
    every command line
    (benchmarks/RESULTS.md 2026-12-22 session 3). The finder only wraps the spec that the
    other finders return, and removes itself on use."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname != _GYM_REGISTRATION:
            return None
        with contextlib.suppress(ValueError):
            sys.meta_path.remove(self)
        spec = importlib.util.find_spec(fullname)  # the real finders (the parent package is loading)
        loader = getattr(spec, "loader", None)
        if loader is None or not hasattr(loader, "exec_module"):
            return spec

        def exec_module(module):
            del loader.exec_module  # the loader's own method again
            loader.exec_module(module)
            _register_gymnasium_envs(module)

        loader.exec_module = exec_module
        return spec


# The contract (docs/design.md): after `import needle_mj`, `gymnasium.make(GYM_ENV_ID)` works,
# whether gymnasium was imported before needle_mj or after it.
if _GYM_REGISTRATION in sys.modules:
    _register_gymnasium_envs(sys.modules[_GYM_REGISTRATION])
else:
    sys.meta_path.insert(0, _RegisterWhenGymnasiumLoads())

__all__ = [
    "__version__", "GYM_ENV_ID",
    "BatchSimulator", "ChannelSegment", "ConfigError", "Dataset", "DatasetError", "NeedleParams", "NumericsParams",
    "Observation", "SensorParams", "SetupParams", "Simulator", "TissuePreset",
    "load_tissue", "preset_names", "read_dataset",
    "make_manifest", "observations_to_columns", "read_manifest", "read_shard", "write_manifest", "write_shard",
]
