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
"""

__version__ = "0.1.0"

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
from needle_mj.batch import BatchSimulator

__all__ = [
    "__version__",
    "BatchSimulator", "ChannelSegment", "ConfigError", "Dataset", "DatasetError", "NeedleParams", "NumericsParams",
    "Observation", "SensorParams", "SetupParams", "Simulator", "TissuePreset",
    "load_tissue", "preset_names", "read_dataset",
    "make_manifest", "observations_to_columns", "read_manifest", "read_shard", "write_manifest", "write_shard",
]
