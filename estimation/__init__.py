"""Roll estimators behind one interface (see `estimation.base`)."""

from estimation.base import (
    BatchEstimator,
    Estimate,
    Estimator,
    LoopBatch,
    Measurement,
    OracleEstimator,
    RigidEstimator,
)
from estimation.registry import available, make_estimator

__all__ = [
    "BatchEstimator", "Estimate", "Estimator", "LoopBatch", "Measurement",
    "OracleEstimator", "RigidEstimator", "available", "make_estimator",
]
