"""`needle_mj.world.World`: the one object a run's simulation and its estimators read, and the
one place a calibration record is applied."""

import dataclasses

import pytest

from estimation import registry
from estimation.torsion_aware import recording_options
from needle_mj.config import NeedleParams, SetupParams, load_tissue
from needle_mj.world import Calibration, World

RECORD = Calibration({"coulomb_nm_per_m": 9e-4, "coulomb_curvature_nm": 2e-5, "viscous_nms_per_m": 1e-5}, -0.3)


def test_of_tissue_resolves_the_defaults_as_the_simulator_does():
    brain = load_tissue("brain")
    w = World.of_tissue(brain, needle=NeedleParams(n_links=12))
    assert (w.needle.n_links, w.setup, w.sensor) == (12, brain.setup_params(), brain.sensor_params())
    sim = w.simulator()
    assert World.of_simulator(sim) == w
    assert World.of_simulator(World.of_tissue("brain").simulator()).needle == NeedleParams()
    with pytest.raises(ValueError, match="without a tissue preset"):
        World().simulator()


def test_a_calibration_record_sets_the_channel_friction_over_the_worlds_or_the_presets_setup():
    gel = load_tissue("gelatin")
    own = SetupParams(coulomb_nm_per_m=1e-3, actuator_latency_steps=2)
    w = World(tissue=gel, setup=own).calibrated(RECORD)
    assert w.calibration is RECORD
    assert w.setup == own.model_copy(update=dict(RECORD.setup)) and w.setup.actuator_latency_steps == 2
    assert w.setup.coulomb_nm_per_m == 9e-4 != own.coulomb_nm_per_m
    # no set-up in the world (a manifest without one): the preset's, and gelatin's where none is named
    assert World(tissue=gel).calibrated(RECORD).setup == RECORD.setup_for(gel.setup_params())
    assert World().calibrated(RECORD).setup == RECORD.setup_for(load_tissue("gelatin").setup_params())


def test_the_torsion_filter_under_a_record_reports_as_on_a_recording_from_the_records_prewind():
    """`score torsion --calibration`: the record's set-up and pre-wind, the preset's coil frame and
    latency (what `recording_options` gives a recording); a recording's own expected pre-wind
    gives way to the record's. No other estimator is told the record's pre-wind."""
    gel = load_tissue("gelatin")
    for recording in (False, True):
        w = World(tissue=gel, recording=recording).calibrated(RECORD)
        opts = registry.estimator_options("torsion", w)
        assert opts["setup"] == w.setup and opts["prewind_rad"] == RECORD.prewind_rad
        assert {k: opts[k] for k in ("coil_roll_offset_rad", "output_latency_steps")} == {
            k: recording_options(gel)[k] for k in ("coil_roll_offset_rad", "output_latency_steps")}
        assert "prewind_rad" not in registry.estimator_options("ekf", w)
    assert recording_options(gel)["prewind_rad"] != RECORD.prewind_rad  # (so the record's visibly won)


def test_replay_applies_a_record_through_the_world():
    from needle_mj.experiments.realdata.replay import ReplayModel

    base = ReplayModel.from_tissue("gelatin", needle=NeedleParams(n_links=8))
    m = base.calibrated(RECORD)
    assert m.world == base.world.calibrated(RECORD) and (m.numerics, m.label) == (base.numerics, base.label)
    assert m.world.setup == RECORD.setup_for(base.world.setup) and m.world.tissue == base.world.tissue
    assert dataclasses.replace(m.world, setup=m.world.setup.replaying_executed_rates()).simulator().setup == m.simulator().setup
