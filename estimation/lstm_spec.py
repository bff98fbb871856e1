"""The paper network's definition: its features, targets, layer sizes and weight layout.

It is what a model directory must match (`estimation.modeldir`) and what the network code
computes (`estimation.lstm`, which re-exports every name here). Kept apart from both so that
the model-directory reader and the network import it without importing each other.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from needle_mj import constants as C

Z_MAX_M = C.Z_MAX_M

FEATURE_SPEC: dict[str, Any] = {
    "version": 1,
    "definition": "X = [p/z_max, eta, sin(alpha), cos(alpha)]",
    "names": ["p_x/z_max", "p_y/z_max", "p_z/z_max", "eta_x", "eta_y", "eta_z", "sin_alpha", "cos_alpha"],
    "columns": {
        "position": ["sensor_pos_x", "sensor_pos_y", "sensor_pos_z"],
        "axis": ["sensor_axis_x", "sensor_axis_y", "sensor_axis_z"],
        "alpha": "alpha",
    },
    "z_max_m": Z_MAX_M,
}
"""The feature definition this code computes. A model directory must carry exactly this."""

TARGET_SPEC: dict[str, Any] = {
    "definition": "Y = [sin(theta), cos(theta)]",
    "names": ["sin_theta", "cos_theta"],
    "column": "roll",
}

TRAINING_TARGETS: dict[str, str] = {
    "roll": "the dataset's roll column (a simulation's exact θ; a recording's tracker roll)",
    "tracker": (
        "needle_mj.geometry.relative_roll of the sensor6_quat_* columns: the 6-DOF tracker's roll "
        "relative to its first reading, unwrapped, as the importer makes a recording's roll"
    ),
}
"""Where θ of Y comes from in training (config.json training.target; `train --target`). Scoring
always uses the roll column. A real recording's roll is the tracker's reading, so "tracker"
trains a simulated dataset on the label a real recording carries (latency and noise included)."""

DEFAULT_TRAINING_TARGET = "roll"
"""The target of a model whose config.json has no training.target (written before the key)."""

N_FEATURES = 8
N_OUTPUTS = 2


class Architecture(BaseModel):
    """Layer sizes and regularisation. Defaults: the paper's network."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    input_size: Literal[8] = 8
    hidden_size: int = Field(default=30, ge=1, le=1024)
    fc_size: int = Field(default=30, ge=1, le=1024)
    output_size: Literal[2] = 2
    dropout: float = Field(default=0.2, ge=0.0, lt=1.0)
    fc_activation: Literal["none", "tanh", "relu"] = "none"
    n_members: int = Field(default=1, ge=1, le=64)


def weight_shapes(arch: Architecture) -> dict[str, tuple[int, ...]]:
    """Tensor names and shapes of one member (PyTorch layout; LSTM gates in order i, f, g, o)."""
    H, F = arch.hidden_size, arch.fc_size
    return {
        "lstm.weight_ih": (4 * H, N_FEATURES),
        "lstm.weight_hh": (4 * H, H),
        "lstm.bias_ih": (4 * H,),
        "lstm.bias_hh": (4 * H,),
        "fc.weight": (F, H),
        "fc.bias": (F,),
        "out.weight": (N_OUTPUTS, F),
        "out.bias": (N_OUTPUTS,),
    }
