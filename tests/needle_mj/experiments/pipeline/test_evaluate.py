"""Paired closed-loop evaluation: the results contract, pairing, the lung scenario's
registration and collisions, the figures and recordings, and refusals."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from needle_mj.experiments.pipeline.evaluate import (
    EvaluateError,
    EvaluateSpec,
    build_estimators,
    evaluate,
    representative_trial,
    run_trial,
    summarise,
    trial_setup,
    trial_simulators,
)
from needle_mj import constants as C
from needle_mj.config import RegistrationParams, load_tissue
from needle_mj.io import OWNERSHIP_FILE, OutputError

ALL = ("lstm", "ekf", "rigid", "oracle")
TRIAL_KEYS = {"trial", "estimator", "targeting_error_m", "mean_angular_error_rad", "collisions"}
SUMMARY_KEYS = {"n_trials", "targeting_error_m", "mean_angular_error_rad", "collisions"}


@pytest.fixture(scope="module")
def gel_eval(tiny_model, tmp_path_factory):
    """2 paired gelatin trials of all four estimators, with figures and recordings, run on two
    worker processes (each writes its trial's recording into the directory being published)."""
    out = tmp_path_factory.mktemp("eval") / "gelatin"
    spec = EvaluateSpec.create("gelatin", seed=3, n_trials=2, estimators=ALL, model_dir=tiny_model, record_3d_hz=4.0)
    calls = []
    report = evaluate(spec, out, on_progress=lambda d, t, last: calls.append((d, t, sorted(last or {}))), workers=2)
    return out, report, calls


def _no_figures(**kw):
    return dict(recordings=False, figures=False, **kw)


# ---------------------------------------------------------------------------- the contract
def test_results_json_holds_exactly_the_contract_keys(gel_eval):
    out, report, _ = gel_eval
    res = json.loads((out / "results.json").read_text())
    assert res == report.results
    assert res["tissue"] == "gelatin" and res["seed"] == 3
    assert len(res["trials"]) == 2 * len(ALL)
    for row in res["trials"]:
        assert TRIAL_KEYS <= set(row)
        assert isinstance(row["trial"], int) and row["estimator"] in ALL
        assert row["targeting_error_m"] >= 0 and 0 <= row["mean_angular_error_rad"] <= np.pi
        assert isinstance(row["collisions"], int)
    assert set(res["summary"]) == set(ALL)
    for name, s in res["summary"].items():
        assert SUMMARY_KEYS <= set(s)
        assert set(s["targeting_error_m"]) == {"mean", "median", "max"}
        errs = [r["targeting_error_m"] for r in res["trials"] if r["estimator"] == name]
        assert s["n_trials"] == 2
        assert s["targeting_error_m"]["mean"] == pytest.approx(np.mean(errs))
        assert s["targeting_error_m"]["median"] == pytest.approx(np.median(errs))
        assert s["targeting_error_m"]["max"] == pytest.approx(max(errs))
        oms = [r["mean_angular_error_rad"] for r in res["trials"] if r["estimator"] == name]
        assert s["mean_angular_error_rad"] == pytest.approx(np.mean(oms))
    # the oracle's 6-DOF estimate is off the bevel by the shipped gelatin's coil mount (rotation
    # angle |M|), give or take what the tracker's latency lets the tip turn (≤ λ2) and a few noise σ
    from needle_mj.sensors import coil_mount_angle_rad

    sensor = load_tissue("gelatin").sensor_params()
    mount = coil_mount_angle_rad(sensor)
    roll_rms = sensor.roll_rms_6dof_rad if sensor.roll_rms_6dof_rad is not None else sensor.angle_rms_6dof_rad
    bound = sensor.latency_steps * C.CONTROL_PERIOD_S * C.ROLL_SPEED_RAD_PER_S + 3 * roll_rms + np.radians(2.0)
    assert abs(res["summary"]["oracle"]["mean_angular_error_rad"] - mount) < bound
    assert np.degrees(res["summary"]["rigid"]["mean_angular_error_rad"]) > 10.0


def test_progress_reports_every_trial_with_every_estimator(gel_eval):
    _, _, calls = gel_eval
    assert calls == [(0, 2, []), (1, 2, sorted(ALL)), (2, 2, sorted(ALL))]


def test_outputs_are_complete_and_no_temporary_is_left(gel_eval):
    out, report, _ = gel_eval
    names = sorted(p.name for p in out.iterdir())
    written = sorted(
        ["results.json", "fig3_angular_error.png", "fig4_targeting_error.png",
         f"fig6_roll_trial_{report.results['representative_trial']:03d}.png", "trial_000.rrd", "trial_001.rrd"]
    )
    assert names == sorted([*written, OWNERSHIP_FILE])
    assert json.loads((out / OWNERSHIP_FILE).read_text())["files"] == written  # the record of what evaluate wrote
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # no temporary or lock is left


def test_figures_are_valid_png_images(gel_eval):
    from PIL import Image

    out, report, _ = gel_eval
    assert len(report.figures) == 3
    for f in report.figures:
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        with Image.open(f) as im:
            im.verify()
        with Image.open(f) as im:
            w, h = im.size
            assert im.format == "PNG" and w >= 600 and h >= 300


def test_recording_loads_back_with_every_estimators_run(gel_eval):
    from rerun.chunk import RrdReader

    out, report, _ = gel_eval
    reader = RrdReader(out / "trial_000.rrd")
    assert reader.blueprints(), "the blueprint travels with the file"
    store = reader.store()  # needs the footer: the file was finished
    paths = set(store.schema().entity_paths())
    expected = {"/world/tissue", "/world/channel", "/world/target"}
    for n in ALL:
        expected |= {
            f"/world/runs/{n}/needle/links", f"/world/runs/{n}/trajectory", f"/world/runs/{n}/tip",
            f"/world/runs/{n}/estimate", f"/plots/roll/{n}/theta", f"/plots/roll/{n}/estimate",
            f"/plots/roll/{n}/alpha", f"/plots/error/{n}", f"/plots/lag/{n}",
        }
    assert expected <= paths, sorted(expected - paths)
    # every 40 Hz sample of every run is on the shared timeline
    rows = {}
    for ch in store.stream().to_chunks():
        if ch.entity_path.startswith("/plots/error/") and not ch.is_static:
            rows[ch.entity_path] = rows.get(ch.entity_path, 0) + ch.num_rows
    steps = {r["estimator"]: r["steps"] for r in report.results["trials"] if r["trial"] == 0}
    assert rows == {f"/plots/error/{n}": steps[n] + 1 for n in ALL}


# ---------------------------------------------------------------------------- pairing
def test_an_oracle_evaluation_repeated_with_the_same_seed_is_identical(tmp_path):
    spec = EvaluateSpec.create("brain", seed=11, n_trials=3, estimators=("oracle", "rigid"), **_no_figures())
    a = evaluate(spec, tmp_path / "a").results
    b = evaluate(spec, tmp_path / "b", workers=2).results  # trials on two worker processes: the same rows, in order
    assert a["trials"] == b["trials"] and a["summary"] == b["summary"]
    assert [r["trial"] for r in b["trials"]] == [0, 0, 1, 1, 2, 2]
    other = evaluate(EvaluateSpec.create("brain", seed=12, n_trials=3, estimators=("oracle", "rigid"), **_no_figures()), tmp_path / "c")
    assert other.results["trials"] != a["trials"]  # the seed matters: the test could fail


@pytest.mark.parametrize("tissue", ["gelatin", "lung"])
def test_every_estimator_of_a_trial_meets_the_same_tissue_target_and_noise(tissue, tiny_model):
    # the preset's own values (the simulators passed in are used); randomized trials: below
    spec = EvaluateSpec.create(tissue, seed=5, n_trials=2, estimators=ALL, model_dir=tiny_model, randomize=False)
    est = build_estimators(spec)
    sims = {n: spec.simulator() for n in ALL}
    outcome = run_trial(spec, 0, est, sims)
    firsts = [rec.observations[0] for rec in outcome.records.values()]
    for o in firsts[1:]:
        assert np.array_equal(o.sensor5.position_m, firsts[0].sensor5.position_m)
        assert np.array_equal(o.sensor5.axis, firsts[0].sensor5.axis)
        assert np.array_equal(o.sensor6.rotation, firsts[0].sensor6.rotation)
    for rec in outcome.records.values():
        assert np.array_equal(rec.target_m, outcome.setup.commanded_target_m)
    # the same noise sample by sample: the sensor error (reading − truth) agrees over the
    # samples the runs share, although the runs' paths differ. In the lung the field
    # distortion p̂ = (I + D)p (entries of D ~ 1 %) is one field for all, evaluated where
    # each run's tip is, so there the errors differ by D·Δp, a small fraction of the
    # distance between the runs' tips; unshared noise would differ by ~1 mm from the start.
    # With the coil a setback d behind the bevel, the reading is the coil pose extrapolated by
    # d along its axis: its geometric part differs from the tip by at most ~κ·d²/2 (a few µm),
    # which differs between runs by up to κ·d², still far below unshared noise. A tip that
    # slips by β (`curvature.sideslip_rad`) lies d along its track, not along the coil's axis:
    # d·|β| more (57 µm at the shipped 0.115 rad), up to twice that between runs.
    # A tracker latency of L periods reports the pose of L periods ago: the error is taken
    # against that pose (the first L readings repeat the start).
    recs = list(outcome.records.values())
    n = min(len(r.observations) for r in recs)
    lat = sims[ALL[0]].sensor_params.latency_steps
    tip = [np.array([r.observations[max(0, k - lat)].tip_position_m for k in range(n)]) for r in recs]
    err = [np.array([o.sensor5.position_m for o in r.observations[:n]]) - t for r, t in zip(recs, tip)]
    for e, t in zip(err[1:], tip[1:]):
        gap = np.linalg.norm(e - err[0], axis=1)
        d = sims[ALL[0]].sensor_params.coil_setback_m
        setback = 2.0 * sims[ALL[0]].preset.curvature.mean_per_m * d * d
        setback += 2.0 * d * float(np.hypot(*sims[ALL[0]].preset.curvature.sideslip_rad))
        bound = (1e-15 if tissue == "gelatin" else 0.1 * np.linalg.norm(t - tip[0], axis=1) + 1e-15) + setback
        assert np.all(gap <= bound)
    tissues = [sims[n].tissue for n in ALL]
    grid = np.linspace(0.0, 0.08, 41)
    for t in tissues[1:]:
        assert t.curvature_per_m == tissues[0].curvature_per_m and t.coulomb_scale == tissues[0].coulomb_scale
        assert np.array_equal(t.curvature_field(grid), tissues[0].curvature_field(grid))
        assert np.array_equal(t.coulomb_field(grid), tissues[0].coulomb_field(grid))
    if tissue == "lung":
        caps = [[(c.a_m.tolist(), c.b_m.tolist(), c.radius_m) for c in sims[n].obstacles] for n in ALL]
        assert caps[0] and all(c == caps[0] for c in caps)
    # the closed loops themselves differ: each estimator steers its own run
    finals = {tuple(r.summary.final_tip_position_m) for r in outcome.records.values()}
    assert len(finals) > 1
    # and another trial is another tissue and target
    other = run_trial(spec, 1, {"oracle": est["oracle"]}, {"oracle": sims["oracle"]})
    assert not np.array_equal(other.setup.target_m, outcome.setup.target_m)
    assert sims["oracle"].tissue.curvature_per_m != tissues[0].curvature_per_m


def test_randomized_trials_draw_one_start_state_shared_by_every_estimator(tiny_model):
    """Trials start as real insertions do: trial k's simulators carry the draws of its own
    "randomize" stream (the same for every estimator of the trial, different between trials,
    within the preset's ranges); --no-randomize gives the preset's values."""
    spec = EvaluateSpec.create("brain", seed=5, n_trials=2, estimators=("ekf", "rigid", "oracle"))
    ranges = load_tissue("brain").randomize
    assert spec.randomize == ranges
    d0, d1 = trial_setup(spec, 0).draws, trial_setup(spec, 1).draws
    assert d0 == spec.draws(0) and d0 != d1
    lo, hi = ranges.prewind_rad
    assert lo <= d0["prewind_rad"] <= hi
    sims = trial_simulators(spec, 0, spec.estimators)
    for sim in sims.values():
        assert sim.setup.prewind_rad == d0["prewind_rad"] and sim.sensor_params.roll_offset_rad == d0["roll_offset_rad"]
        assert sim.setup.actuator_latency_steps == d0["actuator_latency_steps"]
    outcome = run_trial(spec, 0, build_estimators(spec))
    firsts = [rec.observations[0] for rec in outcome.records.values()]
    assert all(np.array_equal(o.sensor6.rotation, firsts[0].sensor6.rotation) for o in firsts)
    from needle_mj.experiments.pipeline.evaluate import trial_rows

    assert all(r["draws"] == d0 for r in trial_rows(outcome))
    plain = EvaluateSpec.create("brain", seed=5, n_trials=2, estimators=("rigid",), randomize=False)
    assert plain.randomize is None and trial_setup(plain, 0).draws is None
    assert trial_simulators(plain, 0, ("rigid",))["rigid"].setup == plain.setup


def test_the_torsion_filter_starts_randomized_trials_from_the_expected_prewind():
    """A randomized trial carries a drawn twist the filter cannot read at reset: it starts from
    the preset's [recording] pre-wind; an unrandomized trial starts untwisted, as it is."""
    gel = load_tissue("gelatin")
    wound = build_estimators(EvaluateSpec.create("gelatin", seed=1, n_trials=1, estimators=("torsion",)))["torsion"]
    plain = build_estimators(EvaluateSpec.create("gelatin", seed=1, n_trials=1, estimators=("torsion",), randomize=False))
    assert wound.params.prewind_rad == gel.recording.prewind_rad > 0.0 and plain["torsion"].params.prewind_rad == 0.0
    assert wound.params.coil_roll_offset_rad == 0.0  # scored against the bevel's simulated roll


def test_the_papers_ekf_knows_the_gelatin_curvature_and_the_tracker_start(tiny_model):
    """`ekf` (the paper's) assumes the gelatin-calibrated κ in every tissue and starts at the
    tracker's roll; `ekf-informed` assumes the tissue's κ and starts at the bevel's."""
    spec = EvaluateSpec.create("brain", seed=1, n_trials=1, estimators=("ekf", "ekf-informed"), model_dir=tiny_model)
    est = build_estimators(spec)
    assert spec.kappa_calibrated_per_m != spec.kappa_nominal_per_m == load_tissue("brain").curvature.mean_per_m
    assert est["ekf"].params.kappa_per_m == spec.kappa_calibrated_per_m
    assert est["ekf-informed"].params.kappa_per_m == spec.kappa_nominal_per_m
    assert est["ekf"].params.start_roll == "tracker" and est["ekf-informed"].params.start_roll == "actuator"
    no_model = EvaluateSpec.create("lung", seed=1, n_trials=1, estimators=("ekf",))
    assert no_model.kappa_calibrated_per_m == load_tissue("gelatin").curvature.mean_per_m
    assert no_model.params()["ekf_kappa_per_m"] == load_tissue("gelatin").curvature.mean_per_m


def test_a_trial_does_not_depend_on_the_other_estimators_or_the_trial_count(tmp_path):
    alone = evaluate(EvaluateSpec.create("gelatin", seed=2, n_trials=1, estimators=("oracle",), **_no_figures()), tmp_path / "a")
    mixed = evaluate(EvaluateSpec.create("gelatin", seed=2, n_trials=2, estimators=("rigid", "oracle"), **_no_figures()), tmp_path / "b")
    a = [r for r in alone.results["trials"] if r["estimator"] == "oracle"]
    b = [r for r in mixed.results["trials"] if r["estimator"] == "oracle" and r["trial"] == 0]
    assert len(a) == 1 and a == b


# ---------------------------------------------------------------------------- the lung
def _lung(noise_m: float):
    lung = load_tissue("lung")
    return lung.model_copy(update={"registration": RegistrationParams(n_fiducials=4, fiducial_noise_m=noise_m, fiducial_spread_m=0.05)})


def test_without_fiducial_noise_the_registration_is_exact(tmp_path):
    res = evaluate(EvaluateSpec.create(_lung(0.0), seed=4, n_trials=2, estimators=("oracle",), **_no_figures()), tmp_path / "e").results
    for r in res["trials"]:
        assert r["tre_m"] == pytest.approx(0.0, abs=1e-12) and r["fre_m"] == pytest.approx(0.0, abs=1e-12)
        assert np.allclose(r["target_m"], r["commanded_target_m"], rtol=0, atol=1e-12)
        # the tracker frame: the tracker's own final reading of the tip to the commanded target
        assert r["tracker_frame_error_m"] == pytest.approx(
            np.linalg.norm(np.subtract(r["final_sensed_position_m"], r["commanded_target_m"])), abs=1e-15)
        sensed_off = np.linalg.norm(np.subtract(r["final_sensed_position_m"], r["final_tip_position_m"]))
        assert abs(r["targeting_error_m"] - r["tracker_frame_error_m"]) <= sensed_off + 1e-12
    assert res["registration"]["tre_m"]["max"] == pytest.approx(0.0, abs=1e-12)


def test_registration_error_enters_the_targeting_error_but_not_the_tracker_frame_error(tmp_path):
    # fiducial noise large enough that the registration error, not the steering error, sets the
    # targeting error (the statement below is about means over three trials)
    res = evaluate(EvaluateSpec.create(_lung(0.008), seed=4, n_trials=3, estimators=("oracle",), **_no_figures()), tmp_path / "e").results
    for r in res["trials"]:
        tre = np.linalg.norm(np.subtract(r["commanded_target_m"], r["target_m"]))
        assert r["tre_m"] == pytest.approx(tre) and r["tre_m"] > 1e-4 and r["fre_m"] > 1e-4
        # triangle inequality between the final tip, its reading, the commanded and the true target
        sensed_off = np.linalg.norm(np.subtract(r["final_sensed_position_m"], r["final_tip_position_m"]))
        assert abs(r["targeting_error_m"] - r["tracker_frame_error_m"]) <= r["tre_m"] + sensed_off + 1e-12
    # the steering aims at the commanded target: on average it lands nearer to it than to the true one
    assert np.mean([r["tracker_frame_error_m"] for r in res["trials"]]) < np.mean([r["targeting_error_m"] for r in res["trials"]])


def test_trial_setup_maps_the_ct_target_through_the_estimated_registration():
    spec = EvaluateSpec.create("lung", seed=9, n_trials=1, estimators=("oracle",))
    s = trial_setup(spec, 0)
    assert np.allclose(s.registration.to_tracker_true(s.target_ct_m), s.target_m)
    assert np.allclose(s.registration.to_tracker_est(s.target_ct_m), s.commanded_target_m)
    assert trial_setup(EvaluateSpec.create("gelatin", seed=9, n_trials=1, estimators=("oracle",)), 0).registration is None


def test_lung_collisions_are_counted_per_trial_and_summed(tmp_path):
    res = evaluate(EvaluateSpec.create("lung", seed=3, n_trials=3, estimators=("rigid", "oracle"), **_no_figures()), tmp_path / "l").results
    for r in res["trials"]:
        assert r["collisions"] == len(r["obstacles_hit"])
    for name, s in res["summary"].items():
        rows = [r for r in res["trials"] if r["estimator"] == name]
        assert s["collisions"] == sum(r["collisions"] for r in rows)
        assert s["trials_with_collisions"] + s["collision_free_trials"] == len(rows)
    assert sum(r["collisions"] for r in res["trials"]) > 0  # lung obstacles are in the way at this seed


def test_gelatin_has_no_obstacles_and_no_registration(gel_eval):
    _, report, _ = gel_eval
    assert report.results["registration"] is None
    assert all(r["collisions"] == 0 and r["tre_m"] is None for r in report.results["trials"])


# ---------------------------------------------------------------------------- helpers
def test_summary_statistics_and_the_representative_trial():
    rows = [
        {"trial": k, "estimator": "x", "targeting_error_m": e, "mean_angular_error_rad": 0.1 * k, "collisions": c,
         "tracker_frame_error_m": e, "closest_approach_m": e, "final_position_estimate_error_m": e, "reversals": 10, "mean_abs_lag_rad": 0.5, "stop_reason": "target_plane"}
        for k, (e, c) in enumerate([(0.004, 0), (0.001, 2), (0.002, 0), (0.010, 1)])
    ]
    s = summarise(rows, ["x"])["x"]
    assert s["n_trials"] == 4 and s["collisions"] == 3 and s["trials_with_collisions"] == 2
    assert s["targeting_error_m"] == {"mean": pytest.approx(0.00425), "median": pytest.approx(0.003), "max": 0.010}
    assert s["mean_angular_error_rad"] == pytest.approx(0.15)
    assert representative_trial(rows, "x") == 0  # |0.004 − 0.003| ties |0.002 − 0.003|: the lower trial


# ---------------------------------------------------------------------------- refusals
@pytest.mark.parametrize(
    "kwargs,fragment",
    [
        (dict(estimators=("lstm", "kalman")), "unknown estimator 'kalman'"),
        (dict(estimators=("rigid", "rigid")), "listed twice"),
        (dict(estimators=()), "at least one estimator"),
        (dict(n_trials=0), "number of trials"),
        (dict(seed=-1), "seed"),
        (dict(estimators=("lstm",), model_dir=None), "needs a trained model"),
    ],
)
def test_bad_requests_are_refused_with_one_line(kwargs, fragment, tiny_model):
    args = dict(tissue="gelatin", seed=0, n_trials=1, estimators=ALL, model_dir=tiny_model)
    args.update(kwargs)
    with pytest.raises(EvaluateError) as e:
        EvaluateSpec.create(**args)
    assert fragment in str(e.value) and "\n" not in str(e.value)


def test_a_model_with_another_feature_definition_is_refused(tiny_model, tmp_path):
    bad = tmp_path / "bad_model"
    shutil.copytree(tiny_model, bad)
    cfg = json.loads((bad / "config.json").read_text())
    cfg["features"]["z_max_m"] = 0.1
    (bad / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="feature definition") as e:
        EvaluateSpec.create("gelatin", seed=0, n_trials=1, estimators=("lstm",), model_dir=bad)
    assert "\n" not in str(e.value)


def test_a_foreign_output_directory_is_refused_and_left_alone(tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    spec = EvaluateSpec.create("gelatin", seed=0, n_trials=1, estimators=("rigid",), **_no_figures())
    with pytest.raises(OutputError, match="exists and is not an evaluation"):
        evaluate(spec, out)
    assert [p.name for p in out.iterdir()] == ["notes.txt"]


def test_a_failed_evaluation_leaves_the_previous_one_in_place(tmp_path, monkeypatch):
    import needle_mj.experiments.pipeline.evaluate as ev

    out = tmp_path / "e"
    spec = EvaluateSpec.create("gelatin", seed=0, n_trials=2, estimators=("rigid",), figures=False)
    evaluate(spec, out)
    before = (out / "results.json").read_bytes()

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(ev, "record_trial", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        evaluate(EvaluateSpec.create("gelatin", seed=1, n_trials=2, estimators=("rigid",), figures=False), out)
    assert (out / "results.json").read_bytes() == before
    assert sorted(p.name for p in out.iterdir()) == [OWNERSHIP_FILE, "results.json", "trial_000.rrd", "trial_001.rrd"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


# ---------------------------------------------------------------------------- issue 14: never delete what it did not write
def _snapshot(d):
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def test_evaluating_a_model_inside_out_is_refused_and_the_model_kept(tiny_model, tmp_path):
    """Issue 14, defect 3: `evaluate --model ev1/model --out ev1` deleted the model."""
    from tests.cli import assert_refused, invoke

    ev1 = tmp_path / "ev1"
    shutil.copytree(tiny_model, ev1 / "model")
    (ev1 / "notes.txt").write_text("mine")
    before = _snapshot(ev1)
    spec = EvaluateSpec.create("gelatin", seed=0, n_trials=1, estimators=("lstm",), model_dir=ev1 / "model", **_no_figures())
    with pytest.raises(OutputError, match="exists and is not an evaluation"):
        evaluate(spec, ev1)
    assert_refused(invoke("evaluate", "--model", str(ev1 / "model"), "--out", str(ev1), "--estimators", "lstm", "--trials", "1"),
                   "exists and is not an evaluation")
    assert _snapshot(ev1) == before


def test_a_file_added_to_an_earlier_evaluation_is_never_removed(tmp_path):
    out = tmp_path / "e"
    spec = EvaluateSpec.create("gelatin", seed=0, n_trials=1, estimators=("rigid",), **_no_figures())
    evaluate(spec, out)
    (out / "my-analysis.txt").write_text("mine")
    before = _snapshot(out)
    with pytest.raises(OutputError, match=r"did not write \(my-analysis.txt\)"):
        evaluate(spec, out)
    assert _snapshot(out) == before


def test_an_evaluation_from_before_ownership_records_is_replaced(tmp_path):
    out = tmp_path / "e"
    spec = EvaluateSpec.create("gelatin", seed=0, n_trials=1, estimators=("rigid",), figures=False, record_3d_hz=2.0)
    evaluate(spec, out)
    (out / OWNERSHIP_FILE).unlink()  # as an earlier version wrote it: results.json lists its files
    report = evaluate(spec, out)
    assert sorted(p.name for p in out.iterdir()) == [OWNERSHIP_FILE, "results.json", "trial_000.rrd"]
    assert report.results["recordings"] == ["trial_000.rrd"]
