"""Roll estimators behind one interface (see `estimation.base`).

oracle and rigid live in `estimation.base`; the EKF in `estimation.ekf` and the LSTM in
`estimation.lstm` are imported on first use (filterpy and torch are slow to import), so
`from estimation import EKFEstimator` works without making `import estimation` slow.
"""

from estimation.base import (
    BatchEstimator,
    Estimate,
    Estimator,
    LoopBatch,
    Measurement,
    OracleEstimator,
    RigidEstimator,
)
from estimation.registry import available, make_estimator, register

_LAZY = {
    "EKFEstimator": "estimation.ekf",
    "EKFParams": "estimation.ekf",
    "LSTMEstimator": "estimation.lstm",
    "Architecture": "estimation.lstm",
    "load_model_dir": "estimation.modeldir",
    "ModelDirError": "estimation.modeldir",
    "TorsionEstimator": "estimation.torsion_aware",
    "TorsionParams": "estimation.torsion_aware",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'estimation' has no attribute {name!r}")


__all__ = [
    "Architecture", "BatchEstimator", "EKFEstimator", "EKFParams", "Estimate", "Estimator", "LSTMEstimator",
    "LoopBatch", "Measurement", "ModelDirError", "OracleEstimator", "RigidEstimator", "TorsionEstimator", "TorsionParams", "available", "load_model_dir",
    "make_estimator", "register",
]
