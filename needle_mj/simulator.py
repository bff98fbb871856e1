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

Structure: the Simulator composes the components (TorsionChain, TissueRealization,
TissuePath, EMTracker), each of which owns its state and exposes it publicly; the insertion's
own state is `InsertionState` (`state` gets and sets it). The period itself is
`needle_mj.period.PeriodRows` on this insertion's row of one, over the Simulator's own
MjModel/MjData (`period.MjRows`): the implementation `needle_mj.batch.BatchSimulator` runs
on B rows. While the Simulator steps, the rows hold the friction bookkeeping, the cut path and
the tracker's state; `chain` and `tracker` bring their components up to date when read, and
`tissue_path` is a view of the rows.
"""

from __future__ import annotations

import copy
import functools
import math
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
from needle_mj.geometry import frame_with_z, mat_to_quat, rot_z
from needle_mj.model import build_spec, link_spans_m, node_positions_m
from needle_mj.obstacles import Capsule, generate_obstacles
from needle_mj.path import ChannelPath, TissuePath
from needle_mj.period import InsertionState, MjRows, Observation, PeriodRows
from needle_mj.seeding import as_seed_sequence, stream
from needle_mj.sensors import EMTracker
from needle_mj.tissue import TissueRealization
from needle_mj.torsion import FrictionState, GripState, TorsionChain


_ROW0 = np.zeros(1, dtype=np.int64)  # a single insertion is row 0 of its PeriodRows


PREWIND_RATE_RAD_PER_S = 2.0 * math.pi
"""Fastest base rotation while pre-winding (rad/s): one turn a second, the gelatin recordings'
roll rate (their |u_roll| ≤ 2π rad/s), so the shaft winds as it does in an insertion."""

PREWIND_REST_PERIODS = 8
"""Control periods at 0 rad/s after pre-winding (0.2 s): the twist relaxes with the tendons'
damping time (`NumericsParams.twist_damping_time_s`, ms) onto the channel's Coulomb hold, so
the shaft is at rest well before (tests/needle_mj/test_prewind.py checks the rest)."""


@functools.lru_cache(maxsize=16)
def compiled_model(needle: NeedleParams, numerics: NumericsParams, route: tuple, n_obstacles: int,
                   obstacle_max_radius_m: float, obstacle_half_length_m: float, elastic_grip: bool) -> mujoco.MjModel:
    """The compiled scene (`build_spec(...).compile()`) for these parameters, built once per
    process: about 8 ms a build, which a `replay` paid per recording and candidate pre-wind (443
    builds for 17 recordings). MuJoCo's compile is deterministic, so a copy of the cached model
    is the model a fresh build gives. Callers copy it (`copy.copy`, ~0.5 ms) before writing."""
    return build_spec(needle, numerics, ChannelPath.from_route(route), n_obstacles,
                      obstacle_max_radius_m=obstacle_max_radius_m, obstacle_half_length_m=obstacle_half_length_m,
                      elastic_grip=elastic_grip).compile()


class Simulator:
    """A needle in a tissue, stepped at the 40 Hz control rate.

    Args:
        tissue: preset name ("gelatin", "brain", "lung"), a path to a preset .toml, or a
            `TissuePreset`.
        needle: the needle's parameters; None takes the defaults.
        setup: the channel route and friction; None takes the tissue preset's scenario.
        sensor: the tracker's parameters; None takes the tissue preset's sensing conditions.
        numerics: the MuJoCo settings of the torsion chain; None takes the defaults.

    A Simulator cannot be deep-copied or pickled: its period kernel holds the addresses of its
    MuJoCo arrays (`period.MjRows`). Build another and carry an insertion over with `state`,
    `chain.friction_state`, `tissue_path` and `restore`.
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
        self.n_obstacles = self.preset.obstacles.count if self.preset.obstacles else 0
        obs_params = self.preset.obstacles
        # its own copy: the simulator writes obstacle sizes and grip stiffnesses into it
        self.model: mujoco.MjModel = copy.copy(compiled_model(
            self.needle, self.numerics, self.setup.route, self.n_obstacles,
            obs_params.radius_range_m[1] if obs_params else 0.005,
            obs_params.length_m / 2 if obs_params else 0.04,
            self.preset.friction.presliding_rad > 0.0,
        ))
        self._chain = TorsionChain(self.model, self.needle, self.numerics)
        self._tracker = EMTracker(self.sensor_params)
        self._act_latency = self.setup.actuator_latency_steps

        spans = link_spans_m(self.needle)
        # contiguous material boundaries of the links, base to tip: (N+1,)
        self._bounds_s = np.concatenate([spans[:, 0], spans[-1:, 1]])
        self._link_len = spans[:, 1] - spans[:, 0]
        self._node_s = node_positions_m(self.needle)
        assert (np.diff(self._node_s) > 0).all(), "roll nodes must rise base to tip (sync_mujoco splits the links at σ = 0)"
        self._mocap = np.array(
            [self.model.body(C.link_frame_body(i)).mocapid[0] for i in range(1, self.needle.n_links + 1)]
        )
        self._obstacle_geoms = np.array(
            [self.model.geom(f"{C.OBSTACLE_GEOM_PREFIX}{j}").id for j in range(self.n_obstacles)], dtype=int
        )
        self._obstacle_mocap = np.array(
            [self.model.body(f"{C.OBSTACLE_BODY_PREFIX}{j}").mocapid[0] for j in range(self.n_obstacles)], dtype=int
        )
        self._obstacle_max_size = (
            (obs_params.radius_range_m[1], obs_params.length_m / 2) if obs_params else (0.0, 0.0)
        )
        self._obstacle_index = np.full(self.model.ngeom, -1, dtype=int)  # geom id → obstacle index
        self._obstacle_index[self._obstacle_geoms] = np.arange(self.n_obstacles)
        self.tissue: TissueRealization | None = None
        self.target: np.ndarray | None = None
        self.obstacles: list[Capsule] = []
        self.collided: set[int] = set()

        self._dirty = False  # the rows hold a newer friction bookkeeping and tracker state than the components
        self._rows = PeriodRows([self], MjRows.of_data([self.model], [self._chain.data]))
        self._u1, self._u2 = np.zeros(1), np.zeros(1)  # the commands as a row of one

    # ------------------------------------------------------------------ components
    @property
    def chain(self) -> TorsionChain:
        """The torsion chain (its MjData is the one the period steps; its friction bookkeeping is
        brought up to date from the period's rows when read)."""
        self._export()
        return self._chain

    @property
    def tracker(self) -> EMTracker:
        """The EM tracker (its state brought up to date from the period's rows when read)."""
        self._export()
        return self._tracker

    @property
    def tissue_path(self) -> TissuePath | None:
        """The cut path (a view of the period's rows; `from_arrays(copy=False)`)."""
        return None if self.tissue is None else self._rows.paths.path(0, copy=False)

    @tissue_path.setter
    def tissue_path(self, path: TissuePath | None) -> None:
        if path is not None:
            self._rows.paths.load(0, path)

    def _export(self) -> None:
        """Write the period's friction bookkeeping and tracker state into the components."""
        if not self._dirty:
            return
        self._dirty = False
        fs, gs = self._rows.friction_states(0)
        self._chain.friction_state = fs
        if gs is not None:
            self._chain.grip_state = gs
        self._rows.sensors.store(0)

    def restore(self, state: InsertionState, friction: FrictionState, grip: GripState | None, path: TissuePath) -> None:
        """Take an insertion's state back (from a `BatchSimulator` that stepped it; MuJoCo's state
        and the tracker's are written into the MjData and the EMTracker by the caller first):
        afterwards this Simulator steps on as if it had taken every period itself."""
        self._dirty = False
        self._chain.friction_state = friction
        if grip is not None:
            self._chain.grip_state = grip
        self._rows.load(0, state, self.tissue, path, self._tracker, friction.stick_velocity_rad_per_s)

    # ------------------------------------------------------------------ lifecycle
    def reset(self, seed: int | np.random.SeedSequence, target: np.ndarray | None = None) -> Observation:
        """Start an insertion at the entry point: tip at the origin, heading +z, α = θ = 0.

        With `SetupParams.prewind_rad` > 0 the shaft is first wound at the entry point
        (`_prewind`) and carries that twist in; α and θ are still 0 at the first sample.

        The seed fixes the tissue realization and every sensor noise stream, so resetting
        with the same seed (and stepping with the same commands) is bit-identical.
        """
        ss = as_seed_sequence(seed)
        self.seed = ss
        self.tissue = TissueRealization.draw(self.preset, self.setup, self.channel, stream(ss, "tissue"))
        self._tracker.reset(stream(ss, "sensor_5dof"), stream(ss, "sensor_6dof"), stream(ss, "sensor_faults"))
        if target is not None:
            target = np.asarray(target, dtype=float).reshape(3)
            if not np.all(np.isfinite(target)):
                raise ValueError(f"target must be finite, got {target}")
        self.target = target
        self._chain.reset()
        self.collided = set()
        if self.n_obstacles:
            keep = [target] if target is not None else []
            self.obstacles = generate_obstacles(self.preset.obstacles, stream(ss, "obstacles"), keep)
            self._place_obstacles()
        path = TissuePath()
        path.append(0.0, np.zeros(3), np.eye(3))
        start = InsertionState(0, 0.0, np.zeros(3), np.eye(3), 0.0, None, (0.0,) * self._act_latency, 0.0)
        self._dirty = False
        self._rows.load(0, start, self.tissue, path, self._tracker, np.inf)
        if self.setup.prewind_rad > 0.0:
            self._rows.set_alpha_ref(0, self._prewind(self.setup.prewind_rad))
        self._dirty = True
        return self._rows.observe(_ROW0)[0]

    def _prewind(self, prewind_rad: float) -> float:
        """Wind the shaft by prewind_rad before the first sample (`SetupParams.prewind_rad`):
        the base turns at ≤ `PREWIND_RATE_RAD_PER_S` with the tip at the entry point (σ = 0:
        the channel's friction, as a period sets it there), then rests for `PREWIND_REST_PERIODS`;
        every roll (links, collars, the drive's activation) is then shifted by −(tip roll), so
        that θ = 0 at the first sample as a recording measures it, and the chain starts at rest.
        Returns the drive's activation after the shift: the twist carried in (rad)."""
        T = C.CONTROL_PERIOD_S
        n_wind = max(1, math.ceil(prewind_rad / (PREWIND_RATE_RAD_PER_S * T)))
        rate = np.array([prewind_rad / (n_wind * T)])
        rest = np.zeros(1)
        for k in range(n_wind + PREWIND_REST_PERIODS):  # the period's physics, without the drive's latency
            self._rows.physics(_ROW0, rate if k < n_wind else rest, drive=False)
        ch = self._chain
        c = ch.tip_roll
        d = ch.data
        d.qpos[ch.qadr] -= c
        if ch.elastic_grip:  # keep each grip's stretch q_i − c_i
            d.qpos[ch.collar_qadr] -= c
        d.act[ch.act_adr] -= c
        d.qvel[:] = 0.0
        d.qacc_warmstart[:] = 0.0
        d.ctrl[:] = 0.0
        d.time = 0.0
        return float(d.act[ch.act_adr])

    def step(self, u_insert: float, u_roll: float) -> Observation:
        """Advance one control period (25 ms) with insertion speed u_insert (m/s, ≥ 0) and
        actuator roll rate u_roll (rad/s). Returns the new observation (`PeriodRows.step` on
        this insertion's row of one)."""
        if self.tissue is None:
            raise RuntimeError("call reset() before step()")
        u_insert, u_roll = float(u_insert), float(u_roll)
        if not (math.isfinite(u_insert) and math.isfinite(u_roll)):
            raise ValueError(f"commands must be finite, got u_insert={u_insert}, u_roll={u_roll}")
        if u_insert < 0:
            raise ValueError(f"u_insert must be ≥ 0 (no retraction), got {u_insert}")
        u1, u2 = self._u1, self._u2
        u1[0], u2[0] = u_insert, u_roll
        self._dirty = True
        return self._rows.step(_ROW0, u1, u2)[0]

    # ------------------------------------------------------------------ obstacles
    def _place_obstacles(self) -> None:
        m, d = self.model, self._chain.data
        for gid, mid, cap in zip(self._obstacle_geoms, self._obstacle_mocap, self.obstacles):
            axis = cap.b_m - cap.a_m
            length = float(np.linalg.norm(axis))
            d.mocap_pos[mid] = 0.5 * (cap.a_m + cap.b_m)
            d.mocap_quat[mid] = mat_to_quat(frame_with_z(axis / length))
            # never larger than compiled (the collision bounds were built for that size)
            m.geom_size[gid, 0] = min(cap.radius_m, self._obstacle_max_size[0])
            m.geom_size[gid, 1] = min(length / 2, self._obstacle_max_size[1])

    def contacts_at(self, qpos: np.ndarray, link_pos: np.ndarray, link_quat: np.ndarray) -> tuple[int, ...]:
        """The obstacle contact query for the roll state qpos (nq,) and the link frames at
        link_pos (N, 3), link_quat (N, 4) (w, x, y, z): written into this Simulator's MjData,
        then its kinematics and `collide` (for a batch that steps the dynamics elsewhere)."""
        d = self._chain.data
        d.qpos[:] = qpos
        d.mocap_pos[self._mocap] = link_pos
        d.mocap_quat[self._mocap] = link_quat
        mujoco.mj_kinematics(self.model, d)
        return self.collide()

    def collide(self) -> tuple[int, ...]:
        """The contact query on the kinematics in MjData (`sync_mujoco` computed them)."""
        m, d = self.model, self._chain.data
        m.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        try:
            mujoco.mj_collision(m, d)
            # collision filtering admits only link–obstacle pairs; map geoms to obstacles (most
            # periods touch nothing: `d.contact` builds its arrays on every access, so skip it then)
            if d.ncon:
                pairs = np.asarray(d.contact.geom[: d.ncon]).ravel()
                hit = set(self._obstacle_index[pairs[self._obstacle_index[pairs] >= 0]].tolist())
            else:
                hit = set()
        finally:
            m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
            d.ncon = 0
        self.collided |= hit
        return tuple(sorted(hit))

    # ------------------------------------------------------------------ state
    @property
    def state(self) -> InsertionState:
        return self._rows.state(0)

    @state.setter
    def state(self, s: InsertionState) -> None:
        self._export()
        self._rows.set_state(0, s)

    # ------------------------------------------------------------------ queries
    @property
    def observation(self) -> Observation:
        return self._rows.last[0]

    @property
    def link_bounds_m(self) -> np.ndarray:
        """Contiguous material boundaries of the links, base to tip (N+1,), m from the base."""
        return self._bounds_s.copy()

    @property
    def link_mocap_ids(self) -> np.ndarray:
        """The mocap index of every link's path frame (N,), base to tip."""
        return self._mocap.copy()

    @property
    def node_positions_m(self) -> np.ndarray:
        """Material coordinate of every roll node (N,), m from the base."""
        return self._node_s.copy()

    @property
    def insert_len_m(self) -> float:
        return float(self._rows.kin[0, 0])

    def coil_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The pose the tracker sees now: reported position (3,) m and coil rotation (3, 3): for
        an EM coil d = `SensorParams.coil_setback_m` behind the bevel, follow the leader, the coil
        rides the path the tip has cut, at σ_c = σ_tip − d with the path's frame there (the
        channel's while σ_c < 0), rolled by the shaft's roll at material coordinate L − d (linear
        between the roll nodes); the tracker's pivot-calibrated tool tip lies d ahead along the
        coil axis. The tip pose itself when d = 0 (`PeriodRows.coil_pose`, the period's own)."""
        return self._rows.coil_pose(0)

    @property
    def link_lengths_m(self) -> np.ndarray:
        """Material length owned by each link (N,), m (the tip link owns half a spacing)."""
        return self._link_len.copy()

    def link_sigma(self) -> np.ndarray:
        """Path position σ of every roll node (N,), m."""
        return self.insert_len_m - (self.needle.length_m - self._node_s)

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
        return pos, frames @ rot_z(self._chain.rolls)

    def sync_mujoco(self) -> None:
        """Move the link frames in MjData to the current path poses (for rendering or
        collision queries; the roll dynamics do not depend on them)."""
        pos, quat = self._rows.link_frames(_ROW0, np.array([self.insert_len_m]))
        d = self._chain.data
        d.mocap_pos[self._mocap] = pos[0]
        d.mocap_quat[self._mocap] = quat[0]  # (mat_to_quat of the path frames, cached per path sample)
        mujoco.mj_kinematics(self.model, d)

    def mujoco_warnings(self) -> dict[str, int]:
        return self._chain.warnings()
