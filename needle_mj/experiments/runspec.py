"""One run specification: what dataset generation (`GenerateSpec`) and closed-loop evaluation
(`EvaluateSpec`) share.

A run steers insertions in one tissue preset with the sliding-mode controller toward targets
drawn in the reachable workspace. Insertion (or trial) k runs with the SeedSequence
`child(seed, k)` (needle_mj.seeding): its tissue realization and sensor noise come from its
streams through `Simulator.reset`, its target from its "targets" stream, so it depends on
the spec and k only, never on how many insertions run or in which order.

Both specs extend `RunSpec` with their own fields (the count, the estimators, the outputs);
its fields come first in their models. Build them with their `create`, which resolves the
defaults here (`shared_fields`), as `Simulator` does.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from control.sliding_mode import SlidingModeConfig
from control.targets import Workspace, needle_curvature_floor_per_m, reachable_mask
from needle_mj.config import NeedleParams, NumericsParams, SensorParams, SetupParams, TissuePreset, load_tissue
from needle_mj.seeding import child, stream
from needle_mj.simulator import Simulator

DEFAULT_CURVATURE_MARGIN_SIGMAS = 2.0
"""Targets must be reachable by a needle of curvature mean − 2 spreads of the preset (README
"Targets", control/targets.py): a design choice of this project, so that a target stays
reachable in nearly every tissue draw (κ is drawn per insertion around the mean; for a
normal spread, 97.7 % of draws lie above mean − 2σ)."""


class RunSpec(BaseModel):
    """The shared part of a run's request (SI units).

    curvature_margin_sigmas: targets must be reachable by a needle of curvature
        mean − margin·spread of the preset (see `control.targets.needle_curvature_floor_per_m`),
        after the controller's worst-case alignment lead λ1·π/λ2.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    Error: ClassVar[type[ValueError]] = ValueError
    """What `create` raises for a bad request (one line); each spec names its own."""

    tissue: TissuePreset
    seed: Annotated[int, Field(ge=0)]
    needle: NeedleParams
    setup: SetupParams
    sensor: SensorParams
    numerics: NumericsParams
    controller: SlidingModeConfig
    workspace: Workspace = Workspace()
    curvature_margin_sigmas: Annotated[float, Field(ge=0, le=10, allow_inf_nan=False)] = DEFAULT_CURVATURE_MARGIN_SIGMAS

    # ---------------------------------------------------------------- building
    @staticmethod
    def load_preset(tissue: str | Path | TissuePreset) -> TissuePreset:
        return tissue if isinstance(tissue, TissuePreset) else load_tissue(tissue)

    @classmethod
    def checked_seed(cls, seed: Any) -> int:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise cls.Error(f"seed must be a non-negative integer, got {seed!r}")
        return int(seed)

    @classmethod
    def checked_count(cls, n: Any, what: str, maximum: int) -> int:
        """`n` as an int in 1–maximum; else `cls.Error` naming `what` ("insertions", "trials")."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= maximum:
            raise cls.Error(f"the number of {what} must be an integer in 1–{maximum}, got {n!r}")
        return int(n)

    @staticmethod
    def shared_fields(
        preset: TissuePreset,
        seed: int,
        *,
        needle: NeedleParams | None = None,
        setup: SetupParams | None = None,
        sensor: SensorParams | None = None,
        numerics: NumericsParams | None = None,
        controller: SlidingModeConfig | None = None,
        workspace: Workspace | None = None,
        curvature_margin_sigmas: float = DEFAULT_CURVATURE_MARGIN_SIGMAS,
    ) -> dict[str, Any]:
        """The RunSpec fields with the defaults resolved as `Simulator` does: setup and sensor
        from the tissue preset's scenario, the paper's needle and controller gains."""
        return dict(
            tissue=preset,
            seed=seed,
            needle=needle or NeedleParams(),
            setup=setup or preset.setup_params(),
            sensor=sensor or preset.sensor_params(),
            numerics=numerics or NumericsParams(),
            controller=controller or SlidingModeConfig(),
            workspace=workspace or Workspace(),
            curvature_margin_sigmas=curvature_margin_sigmas,
        )

    # ---------------------------------------------------------------- derived
    @property
    def curvature_floor_per_m(self) -> float:
        return needle_curvature_floor_per_m(self.tissue, self.curvature_margin_sigmas)

    @property
    def alignment_lead_m(self) -> float:
        return self.controller.alignment_lead_m

    def simulator(self) -> Simulator:
        """A Simulator with the spec's parameters."""
        return Simulator(self.tissue, needle=self.needle, setup=self.setup, sensor=self.sensor, numerics=self.numerics)

    def insertion_seed(self, index: int) -> np.random.SeedSequence:
        """The SeedSequence of insertion (or trial) `index`: child(seed, index)."""
        return child(self.seed, index)

    def target(self, index: int) -> np.ndarray:
        """Insertion `index`'s target (3,) m: uniform in the workspace, reachable by the
        preset's needle; drawn from the "targets" stream of `child(seed, index)`."""
        kappa, lead = self.curvature_floor_per_m, self.alignment_lead_m
        rng = stream(self.insertion_seed(index), "targets")
        return self.workspace.sample(rng, 1, accept=lambda p: reachable_mask(p, kappa, lead))[0]

    def workspace_record(self) -> dict[str, float]:
        """The workspace as outputs record it (SI units)."""
        return {
            "arc_radius_m": self.workspace.arc_radius_m,
            "depth_min_m": self.workspace.depth_min_m,
            "depth_max_m": self.workspace.depth_max_m,
        }


__all__ = ["DEFAULT_CURVATURE_MARGIN_SIGMAS", "RunSpec"]
