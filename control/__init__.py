"""Steering: the sliding-mode controller of Rucker et al. (2013), target sampling in the
reachable workspace; and, loaded on first use, the closed-loop runner (simulator + sensors +
estimator + controller, `control.runner`).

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

# The closed-loop runner couples the simulator, an estimator and this controller: it belongs to
# the experiment layer, so importing `control` (the controller) does not load it or `estimation`;
# its names are still importable from here, on first use.
_RUNNER_NAMES = (
    "STOP_ESTIMATE_NOT_FINITE", "STOP_INSERTION_LIMIT", "STOP_TARGET_PLANE", "InsertionRecord", "InsertionSummary",
    "closest_approach_m", "count_reversals", "run_batch", "run_insertion",
)


def __getattr__(name: str):
    if name in _RUNNER_NAMES:
        import importlib

        return getattr(importlib.import_module("control.runner"), name)
    raise AttributeError(f"module 'control' has no attribute {name!r}")


__all__ = [
    "Command", "InsertionRecord", "STOP_ESTIMATE_NOT_FINITE", "InsertionSummary", "Reachability", "STOP_INSERTION_LIMIT", "STOP_TARGET_PLANE",
    "SlidingModeConfig", "SlidingModeController", "Workspace", "closest_approach_m", "count_reversals",
    "needle_curvature_floor_per_m", "outside_torus", "reachable", "reachable_mask", "required_curvature_per_m",
    "roll_rate_command", "rucker_error_bound_m", "run_batch", "run_insertion", "sliding_variable", "tip_frame_error",
]
