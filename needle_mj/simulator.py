"""One insertion, one control period at a time: physics → tip → sensors.

    sim = Simulator("gelatin")
    obs = sim.reset(seed=0, target=[0.0, -0.01, 0.06])
    while ...:
        obs = sim.step(u_insert=0.005, u_roll=2*np.pi)   # one 25 ms period

Each period:
1. every link's friction is set from where its material currently is on the path
   (channel: base + curvature term; tissue: the insertion's realization; proximal: none),
   averaged over the link's span;
2. MuJoCo advances the torsion chain with the roll command (`NumericsParams.substeps`, 3 by
   default);
3. the tip advances along Webster's unicycle by the exact SE(3) exponential, with
   u1 = the insertion command and u2 = the *simulated* tip-link roll rate over the period;
4. the EM tracker and encoders are read; with a coil setback d > 0 (`SensorParams.coil_setback_m`)
   the tracker sees the coil d behind the tip (`coil_pose`), not the tip itself.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from needle_mj import constants as C
from needle_mj.config import (
    ConfigError,
    NeedleParams,
    NumericsParams,
    SensorParams,
    SetupParams,
    TissuePreset,
    load_tissue,
)
from needle_mj.geometry import frame_with_z, mat_to_quat, rot_z, rot_z_fast, twist_angle_fast, unicycle_increment, unwrap_next
from needle_mj.model import build_model, link_spans_m, node_positions_m
from needle_mj.obstacles import Capsule, generate_obstacles
from needle_mj.path import ChannelPath, TissuePath
from needle_mj.seeding import as_seed_sequence, stream
from needle_mj.sensors import EMTracker, Reading5, Reading6
from needle_mj.tissue import TissueRealization
from needle_mj.torsion import TorsionChain


@dataclass(frozen=True)
class Observation:
    """Everything known after a control period. SI units; frames as in docs/conventions.md.

    tip_rotation maps tip-frame vectors to the insertion frame; tip_quat is its (w, x, y, z).
    roll is the true swing–twist θ, unwrapped; alpha is the actuator roll α = ∫u_roll dt, and
    u_roll the rate the actuator executed this period (the command of
    `SetupParams.actuator_latency_steps` periods ago; the command itself when that is 0).
    """

    step: int
    t: float
    alpha: float
    insert_len: float
    u_insert: float
    u_roll: float
    tip_position: np.ndarray
    tip_rotation: np.ndarray
    roll: float
    tip_link_roll: float
    sensor5: Reading5
    sensor6: Reading6
    obstacle_contacts: tuple[int, ...] = ()
    """Obstacles (indices into `Simulator.obstacles`) touched by a link this period."""

    @property
    def tip_quat(self) -> np.ndarray:
        return mat_to_quat(self.tip_rotation)


def coil_pose(
    tip_sigma_m: float,
    setback_m: float,
    tissue_path: TissuePath,
    channel: ChannelPath,
    node_s_m: np.ndarray,
    rolls_rad: np.ndarray,
    length_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """What the tracker reports for an EM coil d = setback_m behind the bevel tip.

    Follow the leader: the coil rides the path the tip has cut, so it sits at path position
    σ_c = σ_tip − d with the path's frame there (the channel's while σ_c < 0), rolled by the
    shaft's roll at material coordinate L − d (linear between the roll nodes, node_s_m (N,),
    rolls_rad (N,)). Its heading is therefore the heading the tip had d of insertion ago.
    The tracker's pivot-calibrated tool tip lies d ahead along the coil axis, so the
    reported position is p_coil + d·η_coil. Returns position (3,) m and rotation (3, 3)
    coil→insertion frame."""
    sc = tip_sigma_m - setback_m
    if sc >= 0.0:
        pos, F = tissue_path.pose_at(sc)
    else:
        p_ch, F_ch = channel.pose(np.array([sc]))
        pos, F = p_ch[0], F_ch[0]
    q = float(np.interp(length_m - setback_m, node_s_m, rolls_rad))
    R = F @ rot_z_fast(q)
    return pos + setback_m * R[:, 2], R


class Simulator:
    """A needle in a tissue, stepped at the 40 Hz control rate.

    Args:
        tissue: preset name ("gelatin", "brain", "lung"), a path to a preset .toml, or a
            `TissuePreset`.
        needle, setup, sensor, numerics: parameter sets; None takes the defaults (setup and
            sensor then come from the tissue preset's scenario).
    """

    def __init__(
        self,
        tissue: str | Path | TissuePreset = "gelatin",
        needle: NeedleParams | None = None,
        setup: SetupParams | None = None,
        sensor: SensorParams | None = None,
        numerics: NumericsParams | None = None,
    ):
        self.preset = tissue if isinstance(tissue, TissuePreset) else load_tissue(tissue)
        self.needle = needle or NeedleParams()
        self.setup = setup or self.preset.setup_params()
        self.sensor_params = sensor or self.preset.sensor_params()
        self.numerics = numerics or NumericsParams()
        if self.setup.channel_length_m >= self.needle.length_m:
            raise ConfigError(
                f"channel length {self.setup.channel_length_m:.3f} m must be shorter than the needle "
                f"({self.needle.length_m:.3f} m)"
            )
        self.channel = ChannelPath.from_route(self.setup.route)
        self._n_obstacles = self.preset.obstacles.count if self.preset.obstacles else 0
        obs_params = self.preset.obstacles
        self.model: mujoco.MjModel = build_model(
            self.needle, self.numerics, self.channel, self._n_obstacles,
            obstacle_max_radius_m=obs_params.radius_range_m[1] if obs_params else 0.005,
            obstacle_half_length_m=obs_params.length_m / 2 if obs_params else 0.04,
        )
        self.chain = TorsionChain(self.model, self.needle, self.numerics)
        self.tracker = EMTracker(self.sensor_params)
        self._setback = self.sensor_params.coil_setback_m
        self._act_latency = self.setup.actuator_latency_steps

        spans = link_spans_m(self.needle)
        # contiguous material boundaries of the links, base to tip: (N+1,)
        self._bounds_s = np.concatenate([spans[:, 0], spans[-1:, 1]])
        self._link_len = spans[:, 1] - spans[:, 0]
        self._node_s = node_positions_m(self.needle)
        self._mocap = np.array(
            [self.model.body(C.link_frame_body(i)).mocapid[0] for i in range(1, self.needle.n_links + 1)]
        )
        self._obstacle_geoms = np.array(
            [self.model.geom(f"{C.OBSTACLE_GEOM_PREFIX}{j}").id for j in range(self._n_obstacles)], dtype=int
        )
        self._obstacle_mocap = np.array(
            [self.model.body(f"{C.OBSTACLE_BODY_PREFIX}{j}").mocapid[0] for j in range(self._n_obstacles)], dtype=int
        )
        self._obstacle_max_size = (
            (obs_params.radius_range_m[1], obs_params.length_m / 2) if obs_params else (0.0, 0.0)
        )
        self._obstacle_index = np.full(self.model.ngeom, -1, dtype=int)  # geom id → obstacle index
        self._obstacle_index[self._obstacle_geoms] = np.arange(self._n_obstacles)
        self.tissue: TissueRealization | None = None
        self.target: np.ndarray | None = None
        self.obstacles: list[Capsule] = []
        self.collided: set[int] = set()

    # ------------------------------------------------------------------ lifecycle
    def reset(self, seed: int | np.random.SeedSequence, target: np.ndarray | None = None) -> Observation:
        """Start an insertion at the entry point: tip at the origin, heading +z, α = θ = 0.

        The seed fixes the tissue realization and every sensor noise stream, so resetting
        with the same seed (and stepping with the same commands) is bit-identical.
        """
        ss = as_seed_sequence(seed)
        self.seed = ss
        self.tissue = TissueRealization.draw(self.preset, self.setup, self.channel, stream(ss, "tissue"))
        self.tracker.reset(stream(ss, "sensor_5dof"), stream(ss, "sensor_6dof"), stream(ss, "sensor_faults"))
        if target is not None:
            target = np.asarray(target, dtype=float).reshape(3)
            if not np.all(np.isfinite(target)):
                raise ValueError(f"target must be finite, got {target}")
        self.target = target
        self.chain.reset()
        self.collided = set()
        if self._n_obstacles:
            keep = [target] if target is not None else []
            self.obstacles = generate_obstacles(self.preset.obstacles, stream(ss, "obstacles"), keep)
            self._place_obstacles()
        self._step = 0
        self._insert_len = 0.0
        self._R = np.eye(3)
        self._p = np.zeros(3)
        self._theta = 0.0
        self.tissue_path = TissuePath()
        self.tissue_path.append(0.0, self._p, self._R)
        self._ratio = self.preset.friction.stick_slip_ratio
        # roll commands not yet executed by the actuator (SetupParams.actuator_latency_steps)
        self._pending_roll = deque([0.0] * self._act_latency)
        self._last = self._observe(0.0, 0.0)
        return self._last

    def step(self, u_insert: float, u_roll: float) -> Observation:
        """Advance one control period (25 ms) with insertion speed u_insert (m/s, ≥ 0) and
        actuator roll rate u_roll (rad/s). Returns the new observation."""
        if self.tissue is None:
            raise RuntimeError("call reset() before step()")
        u_insert, u_roll = float(u_insert), float(u_roll)
        if not (math.isfinite(u_insert) and math.isfinite(u_roll)):
            raise ValueError(f"commands must be finite, got u_insert={u_insert}, u_roll={u_roll}")
        if u_insert < 0:
            raise ValueError(f"u_insert must be ≥ 0 (no retraction), got {u_insert}")
        if self._act_latency:  # the actuator executes the command of `latency` periods ago
            self._pending_roll.append(u_roll)
            u_roll = self._pending_roll.popleft()
        T = C.CONTROL_PERIOD_S
        L = self.needle.length_m
        tip_sigma = self._insert_len

        # 1. friction from where each link's material is now
        coulomb_nm, tissue_nm, viscous = self.tissue.link_friction(self._bounds_s - (L - tip_sigma), tip_sigma)
        static_extra = (self._ratio - 1.0) * tissue_nm if self._ratio > 1.0 and tip_sigma > 0 else None
        self.chain.set_friction(
            coulomb_nm, viscous, static_extra, self.preset.friction.stick_velocity_rad_per_s
        )

        # 2. torsion physics
        q0 = self.chain.tip_roll
        self.chain.advance(u_roll, self.numerics.substeps)
        q1 = self.chain.tip_roll

        # 3. tip kinematics with the simulated tip roll rate
        kappa = self.tissue.tip_curvature(tip_sigma + 0.5 * u_insert * T)
        dR, dp = unicycle_increment(u_insert, (q1 - q0) / T, kappa, T)
        self._p = self._p + self._R @ dp
        self._R = self._R @ dR
        self._insert_len = tip_sigma + u_insert * T
        self.tissue_path.append(self._insert_len, self._p, self._R @ rot_z_fast(-q1))
        self._step += 1
        contacts = self._obstacle_contacts() if self._n_obstacles else ()
        self._last = self._observe(u_insert, u_roll, contacts)
        return self._last

    def _observe(self, u_insert: float, u_roll: float, contacts: tuple[int, ...] = ()) -> Observation:
        self._theta = unwrap_next(self._theta, twist_angle_fast(self._R))
        if self._setback > 0.0:
            r5, r6 = self.tracker.measure(*self.coil_pose())
        else:
            r5, r6 = self.tracker.measure(self._p, self._R)
        return Observation(
            step=self._step,
            t=self._step * C.CONTROL_PERIOD_S,
            alpha=self.chain.alpha,
            insert_len=self._insert_len,
            u_insert=u_insert,
            u_roll=u_roll,
            tip_position=self._p.copy(),
            tip_rotation=self._R.copy(),
            roll=self._theta,
            tip_link_roll=self.chain.tip_roll,
            sensor5=r5,
            sensor6=r6,
            obstacle_contacts=contacts,
        )

    # ------------------------------------------------------------------ obstacles
    def _place_obstacles(self) -> None:
        m, d = self.model, self.chain.data
        for gid, mid, cap in zip(self._obstacle_geoms, self._obstacle_mocap, self.obstacles):
            axis = cap.b - cap.a
            length = float(np.linalg.norm(axis))
            d.mocap_pos[mid] = 0.5 * (cap.a + cap.b)
            d.mocap_quat[mid] = mat_to_quat(frame_with_z(axis / length))
            # never larger than compiled (the collision bounds were built for that size)
            m.geom_size[gid, 0] = min(cap.radius_m, self._obstacle_max_size[0])
            m.geom_size[gid, 1] = min(length / 2, self._obstacle_max_size[1])

    def _obstacle_contacts(self) -> tuple[int, ...]:
        """Which obstacles a link touches now. Contacts are enabled only for this query, so
        they never act on the roll dynamics."""
        self.sync_mujoco()
        return self._collide()

    def _collide(self) -> tuple[int, ...]:
        """The contact query on the kinematics in MjData (`sync_mujoco` computed them)."""
        m, d = self.model, self.chain.data
        m.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        try:
            mujoco.mj_collision(m, d)
            # collision filtering admits only link–obstacle pairs; map geoms to obstacles
            pairs = np.asarray(d.contact.geom[: d.ncon]).ravel()
            hit = set(self._obstacle_index[pairs[self._obstacle_index[pairs] >= 0]].tolist())
        finally:
            m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
            d.ncon = 0
        self.collided |= hit
        return tuple(sorted(hit))

    # ------------------------------------------------------------------ queries
    @property
    def observation(self) -> Observation:
        return self._last

    @property
    def insert_len(self) -> float:
        return self._insert_len

    def coil_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The pose the tracker sees now: reported position (3,) m and coil rotation (3, 3)
        (module function `coil_pose`; the tip pose itself when the setback is 0)."""
        if self._setback == 0.0:
            return self._p.copy(), self._R.copy()
        return coil_pose(self._insert_len, self._setback, self.tissue_path, self.channel, self._node_s,
                         self.chain.rolls, self.needle.length_m)

    @property
    def link_lengths_m(self) -> np.ndarray:
        """Material length owned by each link (N,), m (the tip link owns half a spacing)."""
        return self._link_len.copy()

    def link_sigma(self) -> np.ndarray:
        """Path position σ of every roll node (N,), m."""
        return self._insert_len - (self.needle.length_m - self._node_s)

    def _path_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Path position (N, 3) and parallel-transport frame (N, 3, 3) under every node."""
        sig = self.link_sigma()
        pos = np.empty((len(sig), 3))
        frames = np.empty((len(sig), 3, 3))
        inside = sig > 0
        if np.any(~inside):
            pos[~inside], frames[~inside] = self.channel.pose(sig[~inside])
        if np.any(inside):
            pos[inside], frames[inside] = self.tissue_path.pose(sig[inside])
        return pos, frames

    def link_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """World position (N, 3) and orientation (N, 3, 3) of every roll node: the path frame
        under it, rolled by the link's simulated roll."""
        pos, frames = self._path_poses()
        return pos, frames @ rot_z(self.chain.rolls)

    def sync_mujoco(self) -> None:
        """Move the link frames in MjData to the current path poses (for rendering or
        collision queries; the roll dynamics do not depend on them)."""
        pos, frames = self._path_poses()
        self.chain.data.mocap_pos[self._mocap] = pos
        self.chain.data.mocap_quat[self._mocap] = mat_to_quat(frames)
        mujoco.mj_kinematics(self.model, self.chain.data)

    def mujoco_warnings(self) -> dict[str, int]:
        return self.chain.warnings()
