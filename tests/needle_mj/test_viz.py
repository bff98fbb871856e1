"""Rerun recordings read back through the rerun SDK: entities, blueprint and values."""

from __future__ import annotations

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from needle_mj.simulator import Simulator
from needle_mj.viz import RerunSink, TrialSink


def _scalars(store, entity):
    vals = []
    for ch in store.stream().to_chunks():
        if ch.entity_path == entity and not ch.is_static:
            rb = ch.to_record_batch()
            col = rb.column(rb.schema.names.index("Scalars:scalars")).to_pylist()
            times = rb.column(rb.schema.names.index("time")).to_pylist()
            vals += list(zip(times, [v[0] for v in col]))
    return [v for _, v in sorted(vals, key=lambda tv: tv[0])]


@pytest.mark.parametrize("tissue", ["gelatin", "lung"])
def test_a_trial_recording_holds_the_scene_and_each_run(tissue, tmp_path):
    sim = Simulator(tissue)
    target = np.array([0.002, -0.003, 0.05])
    obs = [sim.reset(1, target=target)]
    for k in range(12):
        obs.append(sim.step(0.005, 6.0 if k < 6 else -6.0))
    path = tmp_path / "t.rrd"
    names = ["a", "b"]
    rec = rr.RecordingStream("needle-mj-test", recording_id="viz")
    rec.save(str(path), default_blueprint=TrialSink.blueprint(names))
    sink = TrialSink(rec, names)
    true_target = target + 1e-3
    sink.log_scene(sim, target, true_target, {0: "obstacle 0 hit by a"} if sim.obstacles else None)
    theta = np.array([o.roll_rad for o in obs])
    for i, n in enumerate(names):
        est = theta + 0.1 * (i + 1)
        sink.log_series(n, np.array([o.t_s for o in obs]), theta, est, np.array([o.alpha_rad for o in obs]), np.full(len(obs), 0.1 * (i + 1)))
        pos, rot = sim.link_poses()
        sink.log_step(n, obs[-1], (obs[-1].sensor5.position_m, obs[-1].tip_rotation), pos, rot, sim.link_lengths_m)
    rec.flush(timeout_sec=30)
    rec.disconnect()

    reader = RrdReader(path)
    assert [s.application_id for s in reader.recordings()] == ["needle-mj-test"] and reader.blueprints()
    store = reader.store()
    paths = set(store.schema().entity_paths())
    expected = {"/world/tissue", "/world/channel", "/world/target", "/world/target_true"}
    for n in names:
        expected |= {f"/world/runs/{n}/needle/links", f"/world/runs/{n}/tip", f"/world/runs/{n}/estimate",
                     f"/plots/roll/{n}/theta", f"/plots/roll/{n}/estimate", f"/plots/roll/{n}/alpha",
                     f"/plots/error/{n}", f"/plots/lag/{n}"}
    if tissue == "lung":
        expected |= {f"/world/obstacles/{j}" for j in range(len(sim.obstacles))}
    assert expected <= paths, sorted(expected - paths)
    assert not any(p.startswith("/world/obstacles") for p in paths) or tissue == "lung"
    # values come back in degrees, one per sample
    assert _scalars(store, "/plots/roll/b/estimate") == pytest.approx(np.degrees(theta + 0.2).tolist())
    assert _scalars(store, "/plots/error/a") == pytest.approx([np.degrees(0.1)] * len(obs))


def test_the_single_run_sink_still_records_a_demo(tmp_path):
    from needle_mj.experiments.pipeline.demo import record_demo

    path = tmp_path / "d.rrd"
    record_demo(Simulator("gelatin"), 0, path, depth_m=0.004)
    paths = set(RrdReader(path).store().schema().entity_paths())
    assert {"/world/needle/links", "/world/tip", "/plots/roll/theta", "/plots/roll/alpha", "/world/tissue"} <= paths
    assert RerunSink.blueprint(["x"]) is not None


def test_close_recording_names_the_file_when_rerun_cannot_encode(tmp_path):
    import errno

    from needle_mj.viz import close_recording

    class Stream:
        disconnected = False

        def flush(self, timeout_sec):
            raise RuntimeError("encoder gone")

        def disconnect(self):
            self.disconnected = True

    class Rec:
        stream, memory = Stream(), None

    rec, path = Rec(), tmp_path / "x.rrd"
    with pytest.raises(OSError) as err:
        close_recording(rec, path)
    assert err.value.errno == errno.EIO and err.value.filename == str(path) and "encoder gone" in str(err.value)
    assert rec.stream.disconnected and list(tmp_path.iterdir()) == []


def test_a_recording_is_written_by_python_so_a_full_disk_names_the_file(tmp_path, monkeypatch):
    """Issue 24, defects 4 and 7: rerun's own file sink hung in flush, or raised from its
    encoder, when the disk was full or a file-size limit was hit. The recording is kept in
    memory and written in one go: write(2)'s error (which names no file) names the .rrd."""
    import errno
    import pathlib

    from needle_mj.viz import BufferedRecording, close_recording

    rec = BufferedRecording("t", RerunSink.blueprint())
    rec.stream.log("world/p", rr.Points3D([[0.0, 0.0, 0.0]]))

    def full(self, data):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(pathlib.Path, "write_bytes", full)
    path = tmp_path / "x.rrd"
    with pytest.raises(OSError) as err:
        close_recording(rec, path)
    assert err.value.errno == errno.ENOSPC and err.value.filename == str(path)
    assert list(tmp_path.iterdir()) == []  # no temporary left
    monkeypatch.undo()
    rec = BufferedRecording("t", RerunSink.blueprint())
    rec.stream.log("world/p", rr.Points3D([[0.0, 0.0, 0.0]]))
    close_recording(rec, path)
    reader = RrdReader(path)
    assert reader.blueprints() and "/world/p" in set(reader.store().schema().entity_paths())
