"""The world a trial or a scored dataset shows its estimators, in one object.

An estimator may be told what its lab could know about the run it estimates: the tissue preset,
the needle, the set-up (channel route and friction), the tracker's sensor table, the curvature
the lab calibrated in its training medium, and whether the run is a real recording (whose coil
frame, latency and pre-wind belong to the recording) or a trial that starts pre-wound by an
amount no estimator can read. `evaluate`, the RL environment, `score` and `benchmark` build a
`World` and hand it to `estimation.registry.estimator_options`, the one function that turns it
into each estimator's factory options. A trial's own draws (its target and start state) stay
with the run's spec (`needle_mj.experiments.pipeline.runspec.RunSpec`).

Units SI; see docs/conventions.md.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from needle_mj.config import NeedleParams, SensorParams, SetupParams, TissuePreset, params_sections
from needle_mj.dataset import is_simulated

CALIBRATION_TISSUE = "gelatin"
"""The lab's training medium, where the paper's EKF had its curvature calibrated
(docs/closed-loop.md, "What the paper's EKF knew")."""


@dataclass(frozen=True)
class World:
    """What an estimator may be told about its run.

    tissue, needle, setup, sensor: the run's configuration (None where unknown, e.g. a
        dataset whose manifest lacks that section). sensor carries the tracker's 5-DOF RMS,
        each EKF's R.
    kappa_calibrated_per_m: the lab's gelatin-calibrated κ (1/m), which the paper's EKF assumes
        in every tissue (`estimation.registry.calibrated_kappa_per_m`); None: the tissue's own.
    recording: a real recording, whose coil frame, latency and pre-wind are its own.
    prewind_unknown: a trial that starts pre-wound (`[randomize] prewind_rad`): a filter that
        models the shaft starts from the set-up's expected twist.
    """

    tissue: TissuePreset | None = None
    needle: NeedleParams | None = None
    setup: SetupParams | None = None
    sensor: SensorParams | None = None
    kappa_calibrated_per_m: float | None = None
    recording: bool = False
    prewind_unknown: bool = False

    @property
    def kappa_nominal_per_m(self) -> float | None:
        """The tissue's mean curvature (1/m): the κ a better-informed EKF assumes."""
        return None if self.tissue is None else self.tissue.curvature.mean_per_m

    @classmethod
    def from_manifest(cls, manifest: Mapping[str, Any]) -> "World":
        """The world a dataset's manifest records (`params`: those sections present, each
        validated by the presets' models, an invalid one refused with `ConfigError`); a dataset
        `generate` did not write is a recording."""
        params = manifest.get("params") if isinstance(manifest, Mapping) else None
        sections = params_sections(params, "dataset manifest") if params is not None else {}
        return cls(tissue=sections.get("tissue"), needle=sections.get("needle"), setup=sections.get("setup"),
                   sensor=sections.get("sensor"), recording=not is_simulated(manifest))


__all__ = ["CALIBRATION_TISSUE", "World"]
