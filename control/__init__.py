"""Steering: the sliding-mode controller of Rucker et al. (2013) and target sampling in the
reachable workspace. The closed loop that couples a simulator, an estimator and this
controller is an experiment (`needle_mj.experiments.pipeline.runner`); `control` imports only the
simulation core.

Note: python-control also installs a top-level package named `control`; this project's
`control` is the one in its own virtual environment.
"""

from control.sliding_mode import (
    Command,
    SlidingModeConfig,
    SlidingModeController,
    outside_torus,
    required_curvature_per_m,
    roll_rate_command,
    rucker_error_bound_m,
    sliding_variable,
    tip_frame_error,
)
from control.targets import Reachability, Workspace, needle_curvature_floor_per_m, reachable, reachable_mask

__all__ = [
    "Command", "Reachability", "SlidingModeConfig", "SlidingModeController", "Workspace",
    "needle_curvature_floor_per_m", "outside_torus", "reachable", "reachable_mask", "required_curvature_per_m",
    "roll_rate_command", "rucker_error_bound_m", "sliding_variable", "tip_frame_error",
]
