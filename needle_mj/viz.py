"""Rerun sink: log an insertion into a `rerun.RecordingStream`.

The sink never creates or saves recordings itself; callers own the stream:

    rec = rr.RecordingStream("needle-mj")
    rec.save("run.rrd", default_blueprint=RerunSink.blueprint(["ekf"]))
    sink = RerunSink(rec)
    sink.log_scene(sim)                       # static geometry, once
    sink.log_step(obs, *sim.link_poses())     # every control period

Entities (metres, insertion frame; rerun quaternions are xyzw):
    world/tissue, world/channel, world/obstacles, world/target      static
    world/needle/links            Capsules3D of the N links
    world/needle/trajectory       tip path so far
    world/tip                     true tip frame (axes)
    world/estimates/<name>        each estimator's tip frame
    plots/roll/{theta,alpha,<name>}  degrees, on the shared `time` timeline
    plots/lag/theta_minus_alpha, plots/error/<name> (Ω)
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from needle_mj.geometry import mat_to_quat

_STEEL = (190, 192, 198)
_TIP = (245, 140, 25)
_CHANNEL = (60, 115, 215)
_TISSUE = (240, 205, 180)
_TARGET = (40, 200, 80)
_ESTIMATOR_COLOURS = [(30, 120, 230), (220, 50, 50), (140, 80, 200), (20, 170, 170), (200, 160, 20)]


def _xyzw(R: np.ndarray) -> np.ndarray:
    q = mat_to_quat(R)
    return np.concatenate([q[..., 1:], q[..., :1]], -1)


def estimator_colour(i: int) -> tuple[int, int, int]:
    return _ESTIMATOR_COLOURS[i % len(_ESTIMATOR_COLOURS)]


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
                rrb.Vertical(
                    rrb.Spatial3DView(
                        origin="world", name="tissue (close-up)",
                        eye_controls=rrb.EyeControls3D(position=[0.12, -0.10, -0.02], look_target=[0.0, 0.0, 0.04]),
                    ),
                    rrb.Spatial3DView(origin="world", name="whole needle and channel"),
                    row_shares=[3, 2],
                ),
                rrb.Vertical(*plots),
                column_shares=[3, 2],
            ),
            collapse_panels=True,
        )

    # ------------------------------------------------------------------ static scene
    def log_scene(self, sim, target: np.ndarray | None = None) -> None:
        """Static geometry: tissue block, channel centreline, the simulator's obstacles and
        the target (default: `sim.target`; pass the commanded one where they differ)."""
        import mujoco

        m = sim.model
        gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "tissue_block")
        if gid >= 0:
            self.rec.log(
                "world/tissue",
                rr.Boxes3D(centers=[m.geom_pos[gid]], half_sizes=[m.geom_size[gid]], colors=[_TISSUE + (40,)]),
                static=True,
            )
        self.rec.log(
            "world/channel",
            rr.LineStrips3D([sim.channel.positions], radii=[1.4e-3], colors=[_CHANNEL + (90,)]),
            static=True,
        )
        for j, cap in enumerate(getattr(sim, "obstacles", [])):
            a, b, r = cap.a, cap.b, cap.radius_m
            axis = np.asarray(b) - np.asarray(a)
            length = float(np.linalg.norm(axis))
            z = axis / length
            x = np.cross(z, [1.0, 0.0, 0.0])
            if np.linalg.norm(x) < 1e-6:
                x = np.cross(z, [0.0, 1.0, 0.0])
            x /= np.linalg.norm(x)
            R = np.stack([x, np.cross(z, x), z], -1)
            self.rec.log(
                f"world/obstacles/{j}",
                rr.Capsules3D(lengths=[length], radii=[r], translations=[a], quaternions=[_xyzw(R)], colors=[(200, 40, 50, 140)]),
                static=True,
            )
        target = sim.target if target is None else target
        if target is not None:
            self.rec.log("world/target", rr.Points3D([target], radii=[1.5e-3], colors=[_TARGET]), static=True)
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
        rec.set_time(self.timeline, duration=float(obs.t))
        n = len(link_positions)
        if link_lengths is None:
            gaps = np.linalg.norm(np.diff(link_positions, axis=0), axis=1)
            link_lengths = np.concatenate([gaps, [gaps[-1] / 2 if n > 1 else 0.0]])
        axes = link_rotations[:, :, 2]
        # capsule i is centred on its node, the tip link ends at the tip node
        starts = link_positions - axes * (link_lengths / 2)[:, None]
        starts[-1] = link_positions[-1] - axes[-1] * link_lengths[-1]
        colours = np.tile(np.array(_STEEL, dtype=np.uint8), (n, 1))
        colours[-1] = _TIP
        rec.log(
            "world/needle/links",
            rr.Capsules3D(
                lengths=link_lengths, radii=np.full(n, 0.62e-3), translations=starts,
                quaternions=_xyzw(link_rotations), colors=colours,
            ),
        )
        self._trajectory.append(obs.tip_position.copy())
        if len(self._trajectory) > 1:
            rec.log("world/needle/trajectory", rr.LineStrips3D([np.array(self._trajectory)], radii=[3e-4], colors=[_TIP]))
        rec.log("world/tip", rr.Transform3D(translation=obs.tip_position, quaternion=_xyzw(obs.tip_rotation)))
        rec.log("world/tip", rr.TransformAxes3D(axis_length=6e-3))
        rec.log("plots/roll/theta", rr.Scalars(np.degrees(obs.roll)))
        rec.log("plots/roll/alpha", rr.Scalars(np.degrees(obs.alpha)))
        rec.log("plots/lag/theta_minus_alpha", rr.Scalars(np.degrees(obs.roll - obs.alpha)))
        for name, (p_est, R_est, theta_est, omega) in (estimates or {}).items():
            rec.log(f"world/estimates/{name}", rr.Transform3D(translation=p_est, quaternion=_xyzw(R_est)))
            rec.log(f"world/estimates/{name}", rr.TransformAxes3D(axis_length=4e-3))
            rec.log(f"plots/roll/{name}", rr.Scalars(np.degrees(theta_est)))
            rec.log(f"plots/error/{name}", rr.Scalars(np.degrees(omega)))
