"""needle-mj: a MuJoCo testbed for steering torsionally compliant bevel-tip needles.

Public API (kept stable; see README):
    Simulator, Observation           one insertion stepped at 40 Hz
    NeedleParams, SetupParams, SensorParams, NumericsParams, TissuePreset, load_tissue
    read_dataset, Dataset            dataset directories in the contract schema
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
from needle_mj.dataset import Dataset, DatasetError, read_dataset
from needle_mj.simulator import Observation, Simulator

__all__ = [
    "__version__",
    "ChannelSegment", "ConfigError", "Dataset", "DatasetError", "NeedleParams", "NumericsParams",
    "Observation", "SensorParams", "SetupParams", "Simulator", "TissuePreset",
    "load_tissue", "preset_names", "read_dataset",
]
