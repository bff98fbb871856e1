"""Rerun sink: log an insertion into a `rerun.RecordingStream`.

The sink never creates or saves recordings itself; callers own the stream. needle-mj's
commands keep it in memory (`BufferedRecording`) and write the file at the end:

    rec = BufferedRecording("run", RerunSink.blueprint(["ekf"]))
    sink = RerunSink(rec.stream)
    sink.log_scene(sim)                       # static geometry, once
    sink.log_step(obs, *sim.link_poses())     # every control period
    close_recording(rec, "run.rrd")           # atomically; a failure is an OSError naming the file

Entities (metres, insertion frame; rerun quaternions are xyzw):
    world/tissue, world/channel, world/obstacles, world/target      static
    world/needle/links            Capsules3D of the N links
    world/needle/trajectory       tip path so far
    world/tip                     true tip frame (axes)
    world/estimates/<name>        each estimator's tip frame
    plots/roll/{theta,alpha,<name>}  degrees, on the shared `time` timeline
    plots/lag/theta_minus_alpha, plots/error/<name> (Ω)

`TrialSink` records one closed-loop *trial* of a paired evaluation: the scene is shared
(same tissue realization, obstacles and target for every estimator), and each estimator's
own closed-loop run is logged beside the others on the same `time` timeline:

    world/tissue, world/channel, world/obstacles/<j>     static, shared
    world/target                  the commanded target (what the controller steers to)
    world/target_true             where the target really is (lung: CT target through the
                                  true registration), when it differs from the commanded one
    world/runs/<name>/needle/links      the N links along channel and tissue path
    world/runs/<name>/trajectory        tip path so far
    world/runs/<name>/tip               true tip frame of that run (axes)
    world/runs/<name>/estimate          the estimator's tip frame p̃, R̃ (axes)
    plots/roll/<name>/{theta,estimate,alpha}   θ, θ̃ and α of that run (deg)
    plots/error/<name>            Ω of that run (deg)
    plots/lag/<name>              θ − α of that run (deg)
"""

from __future__ import annotations

import errno
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from needle_mj import constants as C
from needle_mj.geometry import mat_to_quat
from needle_mj.io import write_bytes_atomic

_STEEL = (190, 192, 198)
_TIP = (245, 140, 25)
_CHANNEL = (60, 115, 215)
_TISSUE = (240, 205, 180)
_TARGET = (40, 200, 80)
_ESTIMATOR_COLOURS = [(30, 120, 230), (220, 50, 50), (140, 80, 200), (20, 170, 170), (200, 160, 20)]


class BufferedRecording:
    """A rerun recording held in memory, with its default blueprint, until `close_recording`
    writes it. Why not rerun's own file sink (`RecordingStream.save`): it writes from a
    background thread; when a write failed (a full disk, a file-size limit) it logged to
    stderr, and `flush` was seen to wait forever (issue 24: 2 of 7 runs), holding the
    command and its lock, deaf to SIGINT. A memory sink does no I/O; the one write is ours."""

    def __init__(self, recording_id: str, blueprint, application_id: str = "needle-mj") -> None:
        self.stream = rr.RecordingStream(application_id, recording_id=recording_id)
        self.memory = self.stream.memory_recording()
        # what save(default_blueprint=...) sends: the default, not forced active
        self.stream.send_blueprint(blueprint, make_active=False, make_default=True)


def close_recording(rec: BufferedRecording, path: str | Path, timeout_sec: float = 60.0) -> None:
    """Encode `rec` (bounded by `timeout_sec`), disconnect it and write it to `path`
    atomically. Any failure is an OSError naming `path`, which the CLI reports in one line."""
    try:
        rec.stream.flush(timeout_sec=timeout_sec)
        data = rec.memory.drain_as_bytes()  # the whole stream with its footer (disconnect then adds an empty one)
    except RuntimeError as err:
        raise OSError(errno.EIO, f"rerun could not encode the recording ({err})", str(path)) from None
    finally:
        rec.stream.disconnect()
    write_bytes_atomic(path, data)


def _xyzw(R: np.ndarray) -> np.ndarray:
    q = mat_to_quat(R)
    return np.concatenate([q[..., 1:], q[..., :1]], -1)


def _spatial_views() -> rrb.Vertical:
    """The 3-D column shared by every blueprint: tissue close-up above the whole needle."""
    return rrb.Vertical(
        rrb.Spatial3DView(
            origin="world", name="tissue (close-up)",
            eye_controls=rrb.EyeControls3D(position=[0.12, -0.10, -0.02], look_target=[0.0, 0.0, 0.04]),
        ),
        rrb.Spatial3DView(origin="world", name="whole needle and channel"),
        row_shares=[3, 2],
    )


def estimator_colour(i: int) -> tuple[int, int, int]:
    return _ESTIMATOR_COLOURS[i % len(_ESTIMATOR_COLOURS)]


def _capsule_frame(axis: np.ndarray) -> np.ndarray:
    """A rotation whose z column is the unit vector along `axis` (3,)."""
    z = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    x = np.cross(z, [1.0, 0.0, 0.0])
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], -1)


def log_static_scene(
    rec: rr.RecordingStream,
    sim,
    target: np.ndarray | None = None,
    true_target: np.ndarray | None = None,
    obstacle_labels: Mapping[int, str] | None = None,
) -> None:
    """Static geometry of a simulator's scene: the tissue block, the channel centreline, the
    obstacles placed at the last reset, the (commanded) target and, where it differs, the
    true target. obstacle_labels: index → label; a labelled obstacle is drawn highlighted
    (e.g. the ones a run collided with)."""
    import mujoco

    m = sim.model
    gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, C.TISSUE_GEOM)
    if gid >= 0:
        rec.log(
            "world/tissue",
            rr.Boxes3D(centers=[m.geom_pos[gid]], half_sizes=[m.geom_size[gid]], colors=[_TISSUE + (40,)]),
            static=True,
        )
    rec.log(
        "world/channel",
        rr.LineStrips3D([sim.channel.positions_m], radii=[C.CHANNEL_RADIUS_M], colors=[_CHANNEL + (90,)]),
        static=True,
    )
    labels = obstacle_labels or {}
    for j, cap in enumerate(getattr(sim, "obstacles", [])):
        axis = np.asarray(cap.b_m) - np.asarray(cap.a_m)
        hit = j in labels
        rec.log(
            f"world/obstacles/{j}",
            rr.Capsules3D(
                lengths=[float(np.linalg.norm(axis))], radii=[cap.radius_m], translations=[cap.a_m],
                quaternions=[_xyzw(_capsule_frame(axis))],
                colors=[(235, 30, 40, 200) if hit else (200, 40, 50, 110)],
                labels=[labels[j]] if hit else None,
            ),
            static=True,
        )
    if target is not None:
        rec.log("world/target", rr.Points3D([target], radii=[1.5e-3], colors=[_TARGET], labels=["target (commanded)"]), static=True)
    if true_target is not None:
        rec.log(
            "world/target_true",
            rr.Points3D([true_target], radii=[1.2e-3], colors=[(250, 250, 60)], labels=["target (true)"]),
            static=True,
        )


def log_needle(
    rec: rr.RecordingStream,
    entity: str,
    link_positions: np.ndarray,
    link_rotations: np.ndarray,
    link_lengths: np.ndarray | None = None,
    tip_colour: tuple[int, int, int] = _TIP,
    radius_m: float = C.NEEDLE_OUTER_DIAMETER_M / 2,
) -> None:
    """The N links as capsules: link_positions (N, 3) m and link_rotations (N, 3, 3) of the
    roll nodes (`Simulator.link_poses`); link_lengths (N,) m, default the node spacing;
    radius_m the tube's outer radius (default: the paper's needle).
    Capsule i is centred on its node; the tip link ends at the tip node."""
    n = len(link_positions)
    if link_lengths is None:
        gaps = np.linalg.norm(np.diff(link_positions, axis=0), axis=1)
        link_lengths = np.concatenate([gaps, [gaps[-1] / 2 if n > 1 else 0.0]])
    axes = link_rotations[:, :, 2]
    starts = link_positions - axes * (np.asarray(link_lengths) / 2)[:, None]
    starts[-1] = link_positions[-1] - axes[-1] * link_lengths[-1]
    colours = np.tile(np.array(_STEEL, dtype=np.uint8), (n, 1))
    colours[-1] = tip_colour
    rec.log(
        entity,
        rr.Capsules3D(
            lengths=link_lengths, radii=np.full(n, radius_m), translations=starts,
            quaternions=_xyzw(link_rotations), colors=colours,
        ),
    )


class RerunSink:
    def __init__(self, rec: rr.RecordingStream, timeline: str = "time"):
        self.rec = rec
        self.timeline = timeline
        self._trajectory: list[np.ndarray] = []
        self._estimators: list[str] = []

    # ------------------------------------------------------------------ blueprint
    @staticmethod
    def blueprint(estimators: Iterable[str] = ()) -> rrb.Blueprint:
        """Tissue close-up and whole-needle 3-D views beside roll, lag and error plots."""
        plots = [
            rrb.TimeSeriesView(origin="plots/roll", name="roll θ, α and estimates (deg)"),
            rrb.TimeSeriesView(origin="plots/lag", name="θ − α (deg)"),
        ]
        if list(estimators):
            plots.append(rrb.TimeSeriesView(origin="plots/error", name="angular error Ω (deg)"))
        return rrb.Blueprint(
            rrb.Horizontal(
                _spatial_views(),
                rrb.Vertical(*plots),
                column_shares=[3, 2],
            ),
            collapse_panels=True,
        )

    # ------------------------------------------------------------------ static scene
    def log_scene(self, sim, target: np.ndarray | None = None) -> None:
        """Static geometry: tissue block, channel centreline, the simulator's obstacles and
        the target (default: `sim.target`; pass the commanded one where they differ)."""
        log_static_scene(self.rec, sim, target if target is not None else sim.target)
        self.rec.log("plots/roll/theta", rr.SeriesLines(colors=[_TIP], names=["θ true"], widths=[2.0]), static=True)
        self.rec.log("plots/roll/alpha", rr.SeriesLines(colors=[(120, 120, 120)], names=["α actuator"]), static=True)
        self.rec.log("plots/lag/theta_minus_alpha", rr.SeriesLines(colors=[(200, 60, 60)], names=["θ − α"]), static=True)

    def declare_estimators(self, names: Iterable[str]) -> None:
        for i, name in enumerate(names):
            col = estimator_colour(i)
            self._estimators.append(name)
            self.rec.log(f"plots/roll/{name}", rr.SeriesLines(colors=[col], names=[f"θ̃ {name}"]), static=True)
            self.rec.log(f"plots/error/{name}", rr.SeriesLines(colors=[col], names=[f"Ω {name}"]), static=True)

    # ------------------------------------------------------------------ per step
    def log_step(
        self,
        obs,
        link_positions: np.ndarray,
        link_rotations: np.ndarray,
        link_lengths: np.ndarray | None = None,
        estimates: Mapping[str, tuple[np.ndarray, np.ndarray, float, float]] | None = None,
    ) -> None:
        """One control period.

        link_positions (N, 3), link_rotations (N, 3, 3): roll nodes from `Simulator.link_poses`.
        link_lengths (N,): capsule lengths; if None, the node spacing is used.
        estimates: name → (p̃ (3,), R̃ (3, 3), θ̃ rad, Ω rad).
        """
        rec = self.rec
        rec.set_time(self.timeline, duration=float(obs.t_s))
        log_needle(rec, "world/needle/links", link_positions, link_rotations, link_lengths)
        self._trajectory.append(obs.tip_position_m.copy())
        if len(self._trajectory) > 1:
            rec.log("world/needle/trajectory", rr.LineStrips3D([np.array(self._trajectory)], radii=[3e-4], colors=[_TIP]))
        rec.log("world/tip", rr.Transform3D(translation=obs.tip_position_m, quaternion=_xyzw(obs.tip_rotation)))
        rec.log("world/tip", rr.TransformAxes3D(axis_length=6e-3))
        rec.log("plots/roll/theta", rr.Scalars(np.degrees(obs.roll_rad)))
        rec.log("plots/roll/alpha", rr.Scalars(np.degrees(obs.alpha_rad)))
        rec.log("plots/lag/theta_minus_alpha", rr.Scalars(np.degrees(obs.roll_rad - obs.alpha_rad)))
        for name, (p_est, R_est, theta_est, omega) in (estimates or {}).items():
            rec.log(f"world/estimates/{name}", rr.Transform3D(translation=p_est, quaternion=_xyzw(R_est)))
            rec.log(f"world/estimates/{name}", rr.TransformAxes3D(axis_length=4e-3))
            rec.log(f"plots/roll/{name}", rr.Scalars(np.degrees(theta_est)))
            rec.log(f"plots/error/{name}", rr.Scalars(np.degrees(omega)))


class TrialSink:
    """One trial of a paired closed-loop evaluation in one recording (see the module
    docstring for the entities). Callers own the stream, as with `RerunSink`:

        rec.save(path, default_blueprint=TrialSink.blueprint(["lstm", "ekf"]))
        sink = TrialSink(rec, ["lstm", "ekf"])
        sink.log_scene(sim, commanded_target, true_target)
        for each run: sink.log_series("lstm", t, θ, θ̃, α, Ω)                # all plot samples
                      sink.log_step("lstm", obs, (p̃, R̃), *sim.link_poses())  # 3-D, per sample

    Runs are logged one after another on the shared `time` timeline (time since insertion
    start), so the runs overlay when scrubbing.
    """

    def __init__(self, rec: rr.RecordingStream, names: Iterable[str], timeline: str = "time"):
        self.rec = rec
        self.timeline = timeline
        self.names = list(names)
        self.colours = {n: estimator_colour(i) for i, n in enumerate(self.names)}
        self._trajectory: dict[str, list[np.ndarray]] = {n: [] for n in self.names}

    @staticmethod
    def blueprint(names: Iterable[str]) -> rrb.Blueprint:
        """3-D views (tissue close-up; whole needle and channel) beside, per estimator, a roll
        plot (θ, θ̃, α of its run) in tabs, and Ω and θ − α of every run overlaid."""
        names = list(names)
        roll = [rrb.TimeSeriesView(origin=f"plots/roll/{n}", name=f"{n}: θ, θ̃, α (deg)") for n in names]
        return rrb.Blueprint(
            rrb.Horizontal(
                _spatial_views(),
                rrb.Vertical(
                    rrb.Tabs(*roll, active_tab=0) if len(roll) > 1 else roll[0],
                    rrb.TimeSeriesView(origin="plots/error", name="angular error Ω per estimator (deg)"),
                    rrb.TimeSeriesView(origin="plots/lag", name="θ − α per run (deg)"),
                    row_shares=[3, 2, 2],
                ),
                column_shares=[3, 2],
            ),
            collapse_panels=True,
        )

    def log_scene(
        self,
        sim,
        target: np.ndarray,
        true_target: np.ndarray | None = None,
        obstacle_labels: Mapping[int, str] | None = None,
    ) -> None:
        """The shared scene (from a simulator reset for this trial) and the series styles."""
        same = true_target is None or np.allclose(true_target, target, rtol=0.0, atol=1e-12)
        log_static_scene(self.rec, sim, target, None if same else true_target, obstacle_labels)
        rec = self.rec
        for n in self.names:
            col = self.colours[n]
            rec.log(f"plots/roll/{n}/theta", rr.SeriesLines(colors=[_TIP], names=["θ true"], widths=[2.0]), static=True)
            rec.log(f"plots/roll/{n}/estimate", rr.SeriesLines(colors=[col], names=[f"θ̃ {n}"], widths=[1.5]), static=True)
            rec.log(f"plots/roll/{n}/alpha", rr.SeriesLines(colors=[(120, 120, 120)], names=["α actuator"]), static=True)
            rec.log(f"plots/error/{n}", rr.SeriesLines(colors=[col], names=[f"Ω {n}"]), static=True)
            rec.log(f"plots/lag/{n}", rr.SeriesLines(colors=[col], names=[f"θ − α ({n} run)"]), static=True)

    def log_step(
        self,
        name: str,
        obs,
        estimate: tuple[np.ndarray, np.ndarray],
        link_positions: np.ndarray,
        link_rotations: np.ndarray,
        link_lengths: np.ndarray | None = None,
    ) -> None:
        """The 3-D state of run `name` at one sample: obs (an `Observation`), estimate =
        (p̃ (3,) m, R̃ (3, 3)), the link poses (`Simulator.link_poses`) and lengths (N,) m.
        Callers may log every sample or a thinned subset; the trajectory joins the logged
        samples."""
        rec = self.rec
        rec.set_time(self.timeline, duration=float(obs.t_s))
        p_est, R_est = estimate[0], estimate[1]
        base = f"world/runs/{name}"
        col = self.colours[name]
        traj = self._trajectory[name]
        traj.append(obs.tip_position_m.copy())
        log_needle(rec, f"{base}/needle/links", link_positions, link_rotations, link_lengths, tip_colour=col)
        if len(traj) > 1:
            rec.log(f"{base}/trajectory", rr.LineStrips3D([np.array(traj)], radii=[3e-4], colors=[col]))
        rec.log(f"{base}/tip", rr.Transform3D(translation=obs.tip_position_m, quaternion=_xyzw(obs.tip_rotation)))
        rec.log(f"{base}/tip", rr.TransformAxes3D(axis_length=6e-3))
        rec.log(f"{base}/estimate", rr.Transform3D(translation=p_est, quaternion=_xyzw(R_est)))
        rec.log(f"{base}/estimate", rr.TransformAxes3D(axis_length=4e-3))

    def log_series(
        self,
        name: str,
        t_s: np.ndarray,
        theta_rad: np.ndarray,
        theta_est_rad: np.ndarray,
        alpha_rad: np.ndarray,
        omega_rad: np.ndarray,
    ) -> None:
        """Every sample of run `name`'s time series at once (columns, (n,) each): t since
        insertion start (s), true roll θ, estimate θ̃, actuator roll α and Ω (rad; logged in
        degrees). Sent as columns: one call per series instead of one per sample."""
        idx = [rr.TimeColumn(self.timeline, duration=np.asarray(t_s, dtype=float))]
        deg = np.degrees
        for entity, values in (
            (f"plots/roll/{name}/theta", theta_rad),
            (f"plots/roll/{name}/estimate", theta_est_rad),
            (f"plots/roll/{name}/alpha", alpha_rad),
            (f"plots/error/{name}", omega_rad),
            (f"plots/lag/{name}", np.asarray(theta_rad) - np.asarray(alpha_rad)),
        ):
            self.rec.send_columns(entity, indexes=idx, columns=rr.Scalars.columns(scalars=deg(np.asarray(values, dtype=float))))
