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
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from control.sliding_mode import SlidingModeConfig
from control.targets import Workspace, draw_target, needle_curvature_floor_per_m
from needle_mj.config import (
    ConfigError,
    NeedleParams,
    NumericsParams,
    RandomizeRanges,
    SensorParams,
    SetupParams,
    TissuePreset,
    load_tissue,
    validation_error_line,
)
from needle_mj.seeding import child, stream
from needle_mj.simulator import Simulator
from needle_mj.world import World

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
    randomize: RandomizeRanges | None = None
    """Per-insertion (per-trial) draws of the physical parameters that differ between real
    insertions (`draws`; the preset's `[randomize]` table: `generate --randomize`, and every
    `evaluate` trial unless `--no-randomize`); None: every insertion has the spec's parameters."""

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
        # the preset's own κ, randomized or not (a `[randomize] curvature_scale` draw is a cast
        # the targets were not chosen for: a low one may not reach them, as in a new batch of gel)
        return needle_curvature_floor_per_m(self.tissue, self.curvature_margin_sigmas)

    @property
    def alignment_lead_m(self) -> float:
        return self.controller.alignment_lead_m

    def checked_ranges(self):
        # both ends of every range must give valid, plausible parameters: refuse now, in one
        # line, rather than in a worker halfway through the run
        if self.randomize is not None:
            for end in (0, 1):
                self._randomized({k: v[end] for k, v in self.randomize.declared().items()})
        return self

    def world(self, index: int | None = None) -> World:
        """The world the run simulates (`needle_mj.world.World`): the spec's tissue, needle,
        set-up and sensor, or (randomized) with insertion `index`'s draws applied."""
        if index is None or self.randomize is None:
            return World(tissue=self.tissue, needle=self.needle, setup=self.setup, sensor=self.sensor)
        tissue, setup, sensor = self._randomized(self.draws(index))
        return World(tissue=tissue, needle=self.needle, setup=setup, sensor=sensor)

    def simulator(self, index: int | None = None) -> Simulator:
        """A Simulator of `world(index)`, with the spec's numerics."""
        return self.world(index).simulator(self.numerics)

    def draws(self, index: int) -> dict[str, float | int]:
        """Insertion `index`'s randomized parameters ({} when off), from the "randomize"
        stream of `child(seed, index)`: scales (friction, noise, curvature, stiffness) log-uniform, the
        setback, pre-wind and roll offset uniform, the latency
        a uniform integer in [low, high]; drawn in the order the ranges are declared."""
        if self.randomize is None:
            return {}
        rng = stream(self.insertion_seed(index), "randomize")
        out: dict[str, float | int] = {}
        for name, (lo, hi) in self.randomize.declared().items():
            if name.endswith("_scale"):
                out[name] = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
            elif name == "actuator_latency_steps":
                out[name] = int(rng.integers(lo, hi + 1))
            else:
                out[name] = float(rng.uniform(lo, hi))
        return out

    def _randomized(self, values: dict[str, float | int]) -> tuple[TissuePreset, SetupParams, SensorParams]:
        """(tissue, setup, sensor) with `values` (`draws`' keys) applied to the spec's."""
        fr, st, se = self.tissue.friction.model_dump(), self.setup.model_dump(), self.sensor.model_dump()
        if "friction_scale" in values:
            k = values["friction_scale"]
            fr["coulomb_nm_per_m"] *= k
            st["coulomb_nm_per_m"] *= k
            st["coulomb_curvature_nm"] *= k
        if "sensor_noise_scale" in values:
            k = values["sensor_noise_scale"]
            for key in ("position_rms_5dof_m", "angle_rms_5dof_rad", "position_rms_6dof_m", "angle_rms_6dof_rad"):
                se[key] *= k
            if self.sensor.roll_rms_6dof_rad is not None:
                se["roll_rms_6dof_rad"] = self.sensor.roll_rms_6dof_rad * k
        if "coil_setback_m" in values:
            se["coil_setback_m"] = values["coil_setback_m"]
        if "actuator_latency_steps" in values:
            st["actuator_latency_steps"] = values["actuator_latency_steps"]
        if "prewind_rad" in values:
            st["prewind_rad"] = values["prewind_rad"]
        if "roll_offset_rad" in values:
            se["roll_offset_rad"] = values["roll_offset_rad"]
        cu = self.tissue.curvature.model_dump()
        if "curvature_scale" in values:
            cu["mean_per_m"] *= values["curvature_scale"]
        if "tissue_stiffness_scale" in values:  # φ_p = m/(4π·G_t·r²): a stiffer gel grips over a smaller angle
            fr["presliding_rad"] /= values["tissue_stiffness_scale"]
        st["route"] = self.setup.route
        try:
            tissue = TissuePreset.model_validate({**self.tissue.model_dump(by_alias=True), "friction": fr, "curvature": cu})
            return tissue, SetupParams(**st), SensorParams(**{**se, "roll_rms_6dof_rad": se.get("roll_rms_6dof_rad")})
        except ValidationError as err:
            raise self.Error("--randomize: " + validation_error_line(err, "", prefix="randomize")) from None
        except ConfigError as err:
            raise self.Error(f"--randomize: {err}") from None

    def insertion_seed(self, index: int) -> np.random.SeedSequence:
        """The SeedSequence of insertion (or trial) `index`: child(seed, index)."""
        return child(self.seed, index)

    def target(self, index: int) -> np.ndarray:
        """Insertion `index`'s target (3,) m: uniform in the workspace, reachable by the
        preset's needle; drawn from the "targets" stream of `child(seed, index)`."""
        return draw_target(stream(self.insertion_seed(index), "targets"), self.curvature_floor_per_m,
                           self.alignment_lead_m, self.workspace)

    def workspace_record(self) -> dict[str, float]:
        """The workspace as outputs record it (SI units)."""
        return {
            "arc_radius_m": self.workspace.arc_radius_m,
            "depth_min_m": self.workspace.depth_min_m,
            "depth_max_m": self.workspace.depth_max_m,
        }


__all__ = ["DEFAULT_CURVATURE_MARGIN_SIGMAS", "RunSpec"]
