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
TissuePath, EMTracker), each of which owns its state and kernels and exposes both
publicly; the Simulator's own per-insertion state is `InsertionState` (`state` gets and
sets it). `needle_mj.batch.BatchSimulator` steps many insertions with the same kernels over
a leading batch axis, taking the states over through these public accessors.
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
from needle_mj.geometry import (
    frame_with_z,
    mat_to_quat,
    rot_z,
    rot_z_rows,
    rot_z_scalar,
    twist_angle,
    twist_angle_scalar,
    unwrap_next_scalar,
)
from needle_mj.kernels import advance_tip_rows, link_friction_rows
from needle_mj.model import build_model, link_spans_m, node_positions_m
from needle_mj.obstacles import Capsule, generate_obstacles
from needle_mj.path import ChannelPath, PathRows, TissuePath
from needle_mj.seeding import as_seed_sequence, stream
from needle_mj.sensors import EMTracker, Reading5, Reading6
from needle_mj.tissue import MAX_DEPTH_M, TissueRealization
from needle_mj.torsion import TorsionChain


@dataclass(frozen=True)
class Observation:
    """Everything known after a control period. SI units, each in its field's name (the
    rule of docs/conventions.md); frames as there.

    tip_rotation maps tip-frame vectors to the insertion frame; tip_quat is its (w, x, y, z).
    roll_rad is the true swing–twist θ, unwrapped; alpha_rad is the actuator roll α = ∫u_roll dt
    since the first sample (the drive's activation less `InsertionState.alpha_ref_rad`, the twist
    a pre-wound needle carries in: `SetupParams.prewind_rad`), and u_roll_rad_per_s the rate the
    actuator executed this period (the command of `SetupParams.actuator_latency_steps` periods
    ago; the command itself when that is 0).
    """

    step: int
    t_s: float
    alpha_rad: float
    insert_len_m: float
    u_insert_m_per_s: float
    u_roll_rad_per_s: float
    tip_position_m: np.ndarray
    tip_rotation: np.ndarray
    roll_rad: float
    tip_link_roll_rad: float
    sensor5: Reading5
    sensor6: Reading6
    obstacle_contacts: tuple[int, ...] = ()
    """Obstacles (indices into `Simulator.obstacles`) touched by a link this period."""

    @property
    def tip_quat(self) -> np.ndarray:
        return mat_to_quat(self.tip_rotation)


@dataclass(frozen=True)
class InsertionState:
    """The Simulator's own per-insertion state (its components hold theirs): the period
    count, the insertion length (m), the true tip pose (position (3,) m, rotation (3, 3)),
    the unwrapped roll θ (rad), the latest observation, and the roll commands the actuator
    has not executed yet (rad/s, oldest first; `SetupParams.actuator_latency_steps` long), and
    the encoder's reference alpha_ref_rad: the drive's activation at the first sample, which
    `Observation.alpha_rad` is measured from (the carried twist of a pre-wound start, ≥ 0;
    0 otherwise)."""

    step: int
    insert_len_m: float
    tip_position_m: np.ndarray
    tip_rotation: np.ndarray
    roll_rad: float
    observation: Observation
    pending_roll_rad_per_s: tuple[float, ...] = ()
    alpha_ref_rad: float = 0.0


def drive_executed_rate(candidate, previous, next_due, step, skips: bool):
    """The roll rate the drive executes this period (rad/s), scalar or numpy rows.

    candidate: the command due now (after `SetupParams.actuator_latency_steps`); previous: the
    rate executed in the period before; next_due: the command due in the next period (the
    head of the latency queue); step: this period's index. With `skips`
    (`SetupParams.drive_skips_short_slot_reversals`), a one-period reversal (candidate against
    previous, and next_due back with previous) due in a short (even) period is not executed:
    the drive keeps `previous`. The result is always exactly one of the inputs, so the scalar
    and the row paths agree bit for bit."""
    if not skips:
        return candidate
    if isinstance(candidate, float):
        brief = candidate * previous < 0.0 and next_due * previous > 0.0
        return previous if step % 2 == 0 and brief else candidate
    brief = (candidate * previous < 0.0) & (next_due * previous > 0.0)
    return np.where((np.asarray(step) % 2 == 0) & brief, previous, candidate)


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
    q = float(_interp_at(length_m - setback_m, node_s_m, rolls_rad))
    R = F @ rot_z_scalar(q)
    return pos + setback_m * R[:, 2], R


def _interp_at(x: float, xp: np.ndarray, fp: np.ndarray):
    """np.interp(x, xp, fp[..., :]) at one point x for tables fp (..., n) on the last axis,
    with its arithmetic: slope·(x − xp[j]) + fp[j], slope = (fp[j+1] −
    fp[j]) / (xp[j+1] − xp[j]) for xp[j] < x < xp[j+1], fp[j] where x equals xp[j], the end
    values outside. One search serves every row (the coil's roll: one x, one node table)."""
    j = int(xp.searchsorted(x, side="right")) - 1
    n = len(xp)
    if j < 0:
        return fp[..., 0]
    if j >= n - 1:
        return fp[..., n - 1]
    x0, x1 = xp[j : j + 2].tolist()
    f0 = fp[..., j]
    if x0 == x:
        return f0
    return (fp[..., j + 1] - f0) / (x1 - x0) * (x - x0) + f0


def coil_pose_rows(
    tip_sigma_m: np.ndarray,
    setback_m: float,
    paths: PathRows,
    sel,
    channel: ChannelPath,
    node_s_m: np.ndarray,
    rolls_rad: np.ndarray,
    length_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """`coil_pose` of the batch's rows `sel` of `paths` at once, with its bits: tip_sigma_m
    (b,), rolls_rad (b, N) → positions (b, 3) m, rotations (b, 3, 3) (`PathRows.pose_at`;
    the channel's pose elementwise; the roll by `_interp_at`, np.interp's arithmetic)."""
    sc = tip_sigma_m - setback_m
    pos, F = paths.pose_at(sel, sc)
    behind = sc < 0.0
    if behind.any():
        pos[behind], F[behind] = channel.pose(sc[behind])
    q = _interp_at(length_m - setback_m, node_s_m, rolls_rad)
    R = F @ rot_z_rows(q)
    return pos + setback_m * R[:, :, 2], R


_ROW0 = np.zeros(1, dtype=np.int64)  # a single insertion's table starts at row 0
_ENTRY = np.zeros(1)  # the tip at the entry point, σ = 0, as a row of one


PREWIND_RATE_RAD_PER_S = 2.0 * math.pi
"""Fastest base rotation while pre-winding (rad/s): one turn a second, the gelatin recordings'
roll rate (their |u_roll| ≤ 2π rad/s), so the shaft winds as it does in an insertion."""

PREWIND_REST_PERIODS = 8
"""Control periods at 0 rad/s after pre-winding (0.2 s): the twist relaxes with the tendons'
damping time (`NumericsParams.twist_damping_time_s`, ms) onto the channel's Coulomb hold, so
the shaft is at rest well before (tests/needle_mj/test_prewind.py checks the rest)."""


class Simulator:
    """A needle in a tissue, stepped at the 40 Hz control rate.

    Args:
        tissue: preset name ("gelatin", "brain", "lung"), a path to a preset .toml, or a
            `TissuePreset`.
        needle: the needle's parameters; None takes the defaults.
        setup: the channel route and friction; None takes the tissue preset's scenario.
        sensor: the tracker's parameters; None takes the tissue preset's sensing conditions.
        numerics: the MuJoCo settings of the torsion chain; None takes the defaults.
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
        self.model: mujoco.MjModel = build_model(
            self.needle, self.numerics, self.channel, self.n_obstacles,
            obstacle_max_radius_m=obs_params.radius_range_m[1] if obs_params else 0.005,
            obstacle_half_length_m=obs_params.length_m / 2 if obs_params else 0.04,
            elastic_grip=self.preset.friction.presliding_rad > 0.0,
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
        self._slip = np.array(self.preset.curvature.sideslip_rad, dtype=float)
        self.tracker.reset(stream(ss, "sensor_5dof"), stream(ss, "sensor_6dof"), stream(ss, "sensor_faults"))
        if target is not None:
            target = np.asarray(target, dtype=float).reshape(3)
            if not np.all(np.isfinite(target)):
                raise ValueError(f"target must be finite, got {target}")
        self.target = target
        self.chain.reset()
        self.collided = set()
        if self.n_obstacles:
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
        self._alpha0 = 0.0
        if self.setup.prewind_rad > 0.0:
            self._alpha0 = self._prewind(self.setup.prewind_rad)
        self._last = self._observe(0.0, 0.0)
        return self._last

    def _prewind(self, prewind_rad: float) -> float:
        """Wind the shaft by prewind_rad before the first sample (`SetupParams.prewind_rad`):
        the base turns at ≤ `PREWIND_RATE_RAD_PER_S` with the tip at the entry point (σ = 0:
        the channel's friction, as `step` sets it there), then rests for `PREWIND_REST_PERIODS`;
        every roll (links, collars, the drive's activation) is then shifted by −(tip roll), so
        that θ = 0 at the first sample as a recording measures it, and the chain starts at rest.
        Returns the drive's activation after the shift: the twist carried in (rad)."""
        T = C.CONTROL_PERIOD_S
        n_wind = max(1, math.ceil(prewind_rad / (PREWIND_RATE_RAD_PER_S * T)))
        rate = prewind_rad / (n_wind * T)
        ch, n_sub = self.chain, self.numerics.substeps
        for k in range(n_wind + PREWIND_REST_PERIODS):
            self._set_friction(_ENTRY)
            ch.advance(rate if k < n_wind else 0.0, n_sub)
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
        if self._act_latency:  # the drive's timing needs the next command: the queue's head
            u_roll = drive_executed_rate(u_roll, self._last.u_roll_rad_per_s, self._pending_roll[0], self._step,
                                         self.setup.drive_skips_short_slot_reversals)
        T = C.CONTROL_PERIOD_S
        tip_sigma = self._insert_len
        tip_row = np.array((tip_sigma,))

        # 1. friction from where each link's material is now
        self._set_friction(tip_row)

        # 2. torsion physics
        q0 = self.chain.tip_roll
        self.chain.advance(u_roll, self.numerics.substeps)
        q1 = self.chain.tip_roll

        # 3. tip kinematics with the simulated tip roll rate (the batch's kernel on one row;
        # it updates the pose in place: observations and `state` hold copies)
        tis = self.tissue
        ins_raw, F = np.empty((2, 1)), np.empty((1, 3, 3))
        advance_tip_rows(self._R[None], self._p[None], tip_row, np.array((u_insert,)), np.array((q0,)), np.array((q1,)),
                         tis.grid_m, tis.kappa_per_m, _ROW0, T, self._slip, ins_raw, F)
        self._insert_len = float(ins_raw[0, 0])
        self.tissue_path.append(self._insert_len, self._p, F[0])
        self._step += 1
        contacts = self._obstacle_contacts() if self.n_obstacles else ()
        self._last = self._observe(u_insert, u_roll, contacts, float(ins_raw[1, 0]))
        return self._last

    def _set_friction(self, tip_row: np.ndarray) -> None:
        """Every link's friction from where its material is with the tip at path position
        tip_row[0] (m, a row of one: `kernels.link_friction_rows`): channel, the insertion's
        tissue realization, the elastic grip."""
        tip_sigma = float(tip_row[0])
        if tip_sigma > MAX_DEPTH_M:
            raise ValueError(f"insertion depth {tip_sigma:.3f} m is beyond the modelled {MAX_DEPTH_M} m of tissue")
        tis = self.tissue
        out = np.empty((4, 1, self.needle.n_links))
        link_friction_rows(
            self._bounds_s, self.needle.length_m, tip_row, tis.channel.bounds_m, tis.channel_cum_nm,
            self.setup.viscous_nms_per_m, self.preset.friction.viscous_nms_per_m, tis.grid_m, tis.tissue_cum_nm, _ROW0, out,
        )
        coulomb, tissue_nm, viscous, held_v = out[:, 0]
        static_extra = (self._ratio - 1.0) * tissue_nm if self._ratio > 1.0 and tip_sigma > 0 else None
        self.chain.set_friction(
            coulomb, viscous, static_extra, self.preset.friction.stick_velocity_rad_per_s
        )
        phi = self.preset.friction.presliding_rad
        if phi > 0.0:  # the tissue's share through its elastic grip (TorsionChain.set_grip)
            self.chain.set_grip(tissue_nm, held_v, phi)

    def _observe(self, u_insert: float, u_roll: float, contacts: tuple[int, ...] = (), raw_roll: float | None = None) -> Observation:
        """The observation of the current state; raw_roll (rad) is the tip's wrapped twist angle
        when the caller has it (`kernels.advance_tip_rows`; NaN near a half turn)."""
        if raw_roll is None:
            raw_roll = twist_angle_scalar(self._R)
        elif raw_roll != raw_roll:  # NaN: near a half turn, the reference swing–twist split
            raw_roll = float(twist_angle(self._R[None])[0])
        self._theta = unwrap_next_scalar(self._theta, raw_roll)
        if self._setback > 0.0:
            r5, r6 = self.tracker.measure(*self.coil_pose())
        else:
            r5, r6 = self.tracker.measure(self._p, self._R)
        ch = self.chain
        alpha = ch.alpha_rad
        if self._alpha0:  # measured from the first sample (a pre-wound start)
            alpha -= self._alpha0
        return Observation(  # (positional, in field order: keywords cost this per-period call ~0.5 µs)
            self._step, self._step * C.CONTROL_PERIOD_S, alpha, self._insert_len, u_insert, u_roll,
            self._p.copy(), self._R.copy(), self._theta, ch.tip_roll, r5, r6, contacts,
        )

    # ------------------------------------------------------------------ obstacles
    def _place_obstacles(self) -> None:
        m, d = self.model, self.chain.data
        for gid, mid, cap in zip(self._obstacle_geoms, self._obstacle_mocap, self.obstacles):
            axis = cap.b_m - cap.a_m
            length = float(np.linalg.norm(axis))
            d.mocap_pos[mid] = 0.5 * (cap.a_m + cap.b_m)
            d.mocap_quat[mid] = mat_to_quat(frame_with_z(axis / length))
            # never larger than compiled (the collision bounds were built for that size)
            m.geom_size[gid, 0] = min(cap.radius_m, self._obstacle_max_size[0])
            m.geom_size[gid, 1] = min(length / 2, self._obstacle_max_size[1])

    def _obstacle_contacts(self) -> tuple[int, ...]:
        """Which obstacles a link touches now. Contacts are enabled only for this query, so
        they never act on the roll dynamics."""
        self.sync_mujoco()
        return self.collide()

    def contacts_at(self, qpos: np.ndarray, link_pos: np.ndarray, link_quat: np.ndarray) -> tuple[int, ...]:
        """The obstacle contact query for the roll state qpos (nq,) and the link frames at
        link_pos (N, 3), link_quat (N, 4) (w, x, y, z): written into this Simulator's MjData,
        then its kinematics and `collide` (for a batch that steps the dynamics elsewhere)."""
        d = self.chain.data
        d.qpos[:] = qpos
        d.mocap_pos[self._mocap] = link_pos
        d.mocap_quat[self._mocap] = link_quat
        mujoco.mj_kinematics(self.model, d)
        return self.collide()

    def collide(self) -> tuple[int, ...]:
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

    # ------------------------------------------------------------------ state
    @property
    def state(self) -> InsertionState:
        return InsertionState(self._step, self._insert_len, self._p.copy(), self._R.copy(), self._theta, self._last,
                              tuple(self._pending_roll), self._alpha0)

    @state.setter
    def state(self, s: InsertionState) -> None:
        if len(s.pending_roll_rad_per_s) != self._act_latency:
            raise ValueError(f"need {self._act_latency} pending roll commands, got {len(s.pending_roll_rad_per_s)}")
        self._step, self._insert_len, self._theta, self._last = int(s.step), float(s.insert_len_m), float(s.roll_rad), s.observation
        self._p, self._R = np.array(s.tip_position_m, dtype=float, order="C"), np.array(s.tip_rotation, dtype=float, order="C")
        self._pending_roll = deque(float(u) for u in s.pending_roll_rad_per_s)
        self._alpha0 = float(s.alpha_ref_rad)

    # ------------------------------------------------------------------ queries
    @property
    def observation(self) -> Observation:
        return self._last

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
        sig = self.link_sigma()
        pos = np.empty((len(sig), 3))
        quat = np.empty((len(sig), 4))
        k = int(sig.searchsorted(0.0, side="right"))  # σ rises base to tip: links k… are in the tissue (σ > 0)
        if k > 0:
            pos[:k], quat[:k] = self.channel.pose_quat(sig[:k])
        if k < len(sig):
            pos[k:], quat[k:] = self.tissue_path.pose_quat(sig[k:])
        d = self.chain.data
        d.mocap_pos[self._mocap] = pos
        d.mocap_quat[self._mocap] = quat  # (mat_to_quat of the path frames, cached per path sample)
        mujoco.mj_kinematics(self.model, d)

    def mujoco_warnings(self) -> dict[str, int]:
        return self.chain.warnings()
