"""The world of a run, in one object: what is simulated, and what its estimators are told.

A `World` holds the tissue preset, the needle, the set-up (channel route and friction) and the
tracker's sensor table of a run; what an estimator may also be told: the curvature the lab
calibrated in its training medium, and whether the run is a real recording (whose coil frame,
latency and pre-wind belong to the recording) or a trial that starts pre-wound by an amount no
estimator can read; and the calibration record applied to it (`Calibration`, `World.calibrated`:
the one place a record is applied).

Who reads it: `generate` and `evaluate` simulate insertion k in `RunSpec.world(k)` (the spec's
world with that insertion's `[randomize]` draws; `World.simulator`); `replay` simulates a
recording in the world its `--tissue` (or the dataset's own parameters) and `--calibration`
give (`ReplayModel.world`); `evaluate`, the RL environment, `score` and `benchmark` hand a world
to `estimation.registry.estimator_options`, the one function that turns it into each estimator's
factory options. A trial's target stays with the run's spec (`RunSpec.target`).

Units SI; see docs/conventions.md.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from needle_mj.config import (NeedleParams, NumericsParams, SensorParams, SetupParams, TissuePreset, load_tissue,
                              params_sections)
from needle_mj.dataset import is_simulated

if TYPE_CHECKING:  # (for annotations only: the simulator loads MuJoCo, which an estimator's world does not need)
    from needle_mj.simulator import Simulator

CALIBRATION_TISSUE = "gelatin"
"""The lab's training medium, where the paper's EKF had its curvature calibrated
(docs/closed-loop.md, "What the paper's EKF knew"), and the preset a world that names none
stands in (`World.preset`)."""


@dataclass(frozen=True)
class Calibration:
    """What a calibration record sets (the record `needle-mj calibrate` writes beside its preset,
    read by `needle_mj.experiments.realdata.calibrate.read_calibration`): the set-up's channel
    friction, `setup` (`SetupParams` field → value), and `prewind_rad`, the twist the calibrated
    recordings carry in (rad). Applied to a run by `World.calibrated`."""

    setup: Mapping[str, float]
    prewind_rad: float

    def setup_for(self, setup: SetupParams) -> SetupParams:
        """`setup` with the record's channel friction."""
        return setup.model_copy(update=dict(self.setup))


@dataclass(frozen=True)
class World:
    """A run's world: what is simulated (`simulator`), and what an estimator may be told about it.

    tissue, needle, setup, sensor: the run's configuration (None where unknown, e.g. a
        dataset whose manifest lacks that section). sensor carries the tracker's 5-DOF RMS,
        each EKF's R.
    kappa_calibrated_per_m: the lab's gelatin-calibrated κ (1/m), which the paper's EKF assumes
        in every tissue (`estimation.registry.calibrated_kappa_per_m`); None: the tissue's own.
    recording: a real recording, whose coil frame, latency and pre-wind are its own.
    prewind_unknown: a trial that starts pre-wound (`[randomize] prewind_rad`): a filter that
        models the shaft starts from the set-up's expected twist.
    calibration: the calibration record applied (`calibrated`): `setup` already holds its
        channel friction; a filter that models the shaft starts from its pre-wind and reports
        in the recording's coil frame and latency.
    """

    tissue: TissuePreset | None = None
    needle: NeedleParams | None = None
    setup: SetupParams | None = None
    sensor: SensorParams | None = None
    kappa_calibrated_per_m: float | None = None
    recording: bool = False
    prewind_unknown: bool = False
    calibration: Calibration | None = None

    @property
    def kappa_nominal_per_m(self) -> float | None:
        """The tissue's mean curvature (1/m): the κ a better-informed EKF assumes."""
        return None if self.tissue is None else self.tissue.curvature.mean_per_m

    @classmethod
    def of_tissue(cls, tissue: str | Path | TissuePreset, needle: NeedleParams | None = None,
                  setup: SetupParams | None = None, sensor: SensorParams | None = None) -> "World":
        """A preset (name, .toml path or object) with the defaults resolved as `Simulator` resolves
        them: the paper's needle, the preset's set-up and sensing conditions."""
        preset = tissue if isinstance(tissue, TissuePreset) else load_tissue(tissue)
        return cls(tissue=preset, needle=needle or NeedleParams(), setup=setup or preset.setup_params(),
                   sensor=sensor or preset.sensor_params())

    @classmethod
    def of_simulator(cls, sim: "Simulator") -> "World":
        """The world a `Simulator` simulates (its preset, needle, set-up and sensor)."""
        return cls(tissue=sim.preset, needle=sim.needle, setup=sim.setup, sensor=sim.sensor_params)

    @classmethod
    def from_manifest(cls, manifest: Mapping[str, Any]) -> "World":
        """The world a dataset's manifest records (`params`: those sections present, each
        validated by the presets' models, an invalid one refused with `ConfigError`); a dataset
        `generate` did not write is a recording."""
        params = manifest.get("params") if isinstance(manifest, Mapping) else None
        sections = params_sections(params, "dataset manifest") if params is not None else {}
        return cls(tissue=sections.get("tissue"), needle=sections.get("needle"), setup=sections.get("setup"),
                   sensor=sections.get("sensor"), recording=not is_simulated(manifest))

    def preset(self) -> TissuePreset:
        """The tissue preset; where the world names none (a dataset whose manifest lacks it), the
        lab's training medium (`CALIBRATION_TISSUE`), whose set-up and sensor stand in."""
        return self.tissue if self.tissue is not None else load_tissue(CALIBRATION_TISSUE)

    def calibrated(self, calibration: Calibration) -> "World":
        """This world with a calibration record applied, the one place one is: the set-up
        (this world's, else its preset's) takes the record's channel friction, and the record
        is kept for what it tells an estimator (`estimation.registry.estimator_options`) and a
        replay (its pre-wind)."""
        return replace(self, setup=calibration.setup_for(self.setup or self.preset().setup_params()),
                       calibration=calibration)

    def simulator(self, numerics: NumericsParams | None = None) -> "Simulator":
        """A `Simulator` of this world (its needle, set-up and sensor; None: the preset's)."""
        from needle_mj.simulator import Simulator  # (MuJoCo: only a world that is simulated loads it)

        if self.tissue is None:
            raise ValueError("a world without a tissue preset cannot be simulated")
        return Simulator(self.tissue, needle=self.needle, setup=self.setup, sensor=self.sensor, numerics=numerics)


__all__ = ["CALIBRATION_TISSUE", "Calibration", "World"]
