"""Many insertions advanced together, one control period at a time, bit-identical to
stepping each `Simulator` on its own.

    sims = [Simulator("gelatin") for _ in range(16)]
    batch = BatchSimulator(sims)                      # nthread=2 to use two cores
    obs = batch.reset(seeds, targets)                 # list of 16 Observations
    obs = batch.step(u_insert, u_roll)                # (16,) commands → 16 Observations
    obs = batch.step(u_insert[:3], u_roll[:3], ids=[0, 4, 9])   # only some insertions
    batch.sync()                                      # the Simulators now hold the final state

Structure: this module only sequences a period; the physics is the components'. The
period's arithmetic is `needle_mj.kernels` (compiled over rows): the Simulator runs it on a
row of one, this batch on its rows, so the two agree bit for bit by construction:
- MuJoCo: one `mujoco.batch.Batch` holds the B torsion chains as state rows of one model
  (`dof_frictionloss`, `dof_damping` expanded per insertion); each period is one C call
  (three, one per substep, for rows whose stick–slip friction is re-evaluated every
  substep: `torsion.stick_slip_frictionloss`). MuJoCo documents, and
  tests/needle_mj/test_batch.py checks, that a row steps exactly as an MjData would. The
  batch steps the model without its geoms and lights (`_physics_model`): with explicit link
  inertias and contacts off they only cost kinematics time; the dynamics never read them.
- friction: `kernels.link_friction_rows` on the insertions' public tables (raveled per row);
- tip kinematics, the path frame, the raw roll: `kernels.advance_tip_rows`;
- the cut path: `path.PathRows` (the rule of `TissuePath.append`, `path.append_slot`), and
  its lookups over rows: the coil pose (`simulator.coil_pose_rows`, `PathRows.pose_at`) and
  the lung's link frames (`PathRows.pose_quat_rows`, one cached quaternion per sample);
- sensors: `sensors.TrackerRows` (`kernels.tracker_rows` and the noise blocks of `EMTracker`);
- everything else (tissue draw, obstacles, the first reading) is `Simulator.reset` itself,
  and the lung's contact query is each insertion's `Simulator.contacts_at`.
State passes through public accessors only: `Simulator.state` (`InsertionState`),
`TorsionChain.friction_state`, `EMTracker.state` (`TrackerState`), the tissue path. `reset`
resets the Simulators and takes their states over; `sync` (run_batch calls it at the end)
writes them back, so that each Simulator is afterwards as if it had been stepped by itself
(MjData's derived fields, which no step reads, are not recomputed) and can go on alone.

So an insertion's trajectory depends only on its seed, target and commands, never on the
batch it ran in, its position in it, the thread count or when other insertions stopped.

Cost (benchmarks/bench_batch.py): the MuJoCo step of the default needle is most of a
period; the batch's fixed cost per period (a few hundred small numpy calls) pays off from
about four insertions (`MIN_BATCH` of the closed-loop runner), and 16–64 is the useful range.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np
from mujoco.batch import Batch

from needle_mj import constants as C
from needle_mj.geometry import twist_angle, unwrap_next
from needle_mj.kernels import advance_tip_rows, link_friction_rows
from needle_mj.model import build_spec, node_positions_m
from needle_mj.path import PathRows
from needle_mj.sensors import NOISE_BLOCK, TrackerRows
from needle_mj.simulator import InsertionState, Observation, Simulator, coil_pose_rows, drive_executed_rate
from needle_mj.tissue import MAX_DEPTH_M
from needle_mj.torsion import FrictionState, GripState, grip_stiffness, stick_slip_frictionloss

_INTEGRATION = int(mujoco.mjtState.mjSTATE_INTEGRATION)


_PHYSICS_MODELS: dict[tuple[str, ...], mujoco.MjModel] = {}  # by configuration; Batch copies what it is given


def _physics_model(sim: Simulator) -> mujoco.MjModel:
    """The Simulator's model without its geoms and lights, for stepping (cached per
    configuration: compiling costs about as much as 40 control periods).

    The links' inertias are explicit and contacts are off while stepping, so geoms (channel,
    tissue block, link capsules, obstacles) only cost time in every substep's kinematics;
    the dynamics do not read them, and the bodies, joints, tendons and mocap frames (so the
    state layout) stay as they are. The obstacle contact query runs on the Simulator's own
    model. Falls back to the Simulator's model if anything the dynamics read differs."""
    key = tuple(p.model_dump_json() for p in _config_key(sim))
    if key in _PHYSICS_MODELS:
        return _PHYSICS_MODELS[key]
    if len(_PHYSICS_MODELS) >= 8:
        _PHYSICS_MODELS.clear()
    op = sim.preset.obstacles
    spec = build_spec(
        sim.needle, sim.numerics, sim.channel, sim.n_obstacles,
        obstacle_max_radius_m=op.radius_range_m[1] if op else 0.005,
        obstacle_half_length_m=op.length_m / 2 if op else 0.04,
        elastic_grip=sim.chain.elastic_grip,
    )
    for g in list(spec.geoms):
        spec.delete(g)
    for light in list(spec.lights):
        spec.delete(light)
    lean, full = spec.compile(), sim.model
    same = all(getattr(lean, k) == getattr(full, k) for k in ("nq", "nv", "nu", "na", "nbody", "nmocap", "njnt", "ntendon"))
    same = same and all(
        np.array_equal(getattr(lean, f), getattr(full, f))
        for f in ("qpos0", "dof_armature", "jnt_stiffness", "tendon_stiffness", "tendon_damping", "actuator_gainprm",
                  "actuator_biasprm", "dof_solref", "dof_solimp", "body_pos", "body_quat", "jnt_axis")
    )
    moving = full.body_mocapid < 0  # (mocap bodies, the obstacles' included, are fixed frames: their inertia is unused)
    same = same and all(
        np.array_equal(getattr(lean, f)[moving], getattr(full, f)[moving])
        for f in ("body_mass", "body_inertia", "body_ipos", "body_iquat")
    )
    same = same and lean.opt.timestep == full.opt.timestep and lean.stat.meaninertia == full.stat.meaninertia
    if not same:
        return full
    _PHYSICS_MODELS[key] = lean
    return lean


def _config_key(sim: Simulator) -> tuple:
    return (sim.preset, sim.needle, sim.setup, sim.sensor_params, sim.numerics)


# ------------------------------------------------------------------------------ the batch
class BatchSimulator:
    """B insertions of one configuration (tissue preset, needle, setup, sensor, numerics).

    Args:
        sims: B distinct Simulators built with equal parameters (`compatible(sims)`); each
            is the state holder of one insertion (see the module docstring).
        nthread: MuJoCo threads across the insertions (1: the calling thread only).

    Shapes: B insertions; b the insertions of one call (`ids`); N links. Units SI.
    """

    def __init__(self, sims: Sequence[Simulator], nthread: int = 1):
        sims = list(sims)
        if not sims:
            raise ValueError("a batch needs at least one Simulator")
        if len({id(s) for s in sims}) != len(sims):
            raise ValueError("each insertion needs its own Simulator")
        if not self.compatible(sims):
            raise ValueError("the Simulators of a batch must share tissue preset, needle, setup, sensor and numerics")
        if isinstance(nthread, bool) or not isinstance(nthread, (int, np.integer)) or nthread < 1:
            raise ValueError(f"nthread must be a positive integer, got {nthread!r}")
        self.sims = sims
        self.n = B = len(sims)
        s0 = sims[0]
        self.model = m = _physics_model(s0)
        self.nthread = int(nthread)
        # non-persistent: one MjData per thread, state in rows (faster here than one MjData
        # per insertion, and the same bits)
        self._batch = b = Batch(m, B, nthread=self.nthread)
        self._state = b.state
        self._qpos, self._qvel = b.bind("qpos"), b.bind("qvel")
        self._ctrl, self._act = b.bind("ctrl"), b.bind("act")
        self._mocap_pos, self._mocap_quat = b.bind("mocap_pos"), b.bind("mocap_quat")
        self._fl, self._damp = b.expand("dof_frictionloss"), b.expand("dof_damping")
        ch = s0.chain
        self._dofs, self._tip_q, self._qadr = ch.dofs, ch.tip_qadr, ch.qadr
        self._act_id, self._act_adr = ch.act_id, ch.act_adr
        self._L = s0.needle.length_m
        self._bounds_s = s0.link_bounds_m
        self._node_s = node_positions_m(s0.needle)
        self._mocap = s0.link_mocap_ids
        self._channel = s0.channel
        self._substeps = s0.numerics.substeps
        fr = s0.preset.friction
        self._slip = np.array(s0.preset.curvature.sideslip_rad, dtype=float)
        self._ratio = fr.stick_slip_ratio
        self._stick_v = fr.stick_velocity_rad_per_s
        self._visc_setup = s0.setup.viscous_nms_per_m
        self._visc_tissue = fr.viscous_nms_per_m
        self._obstacles = s0.n_obstacles > 0
        self._setback = s0.sensor_params.coil_setback_m
        self._act_latency = s0.setup.actuator_latency_steps
        self._drive_skips = s0.setup.drive_skips_short_slot_reversals
        self._prewound = s0.setup.prewind_rad > 0.0  # α then measured from InsertionState.alpha_ref_rad
        # the elastic tissue grip (TorsionChain.set_grip): tissue friction on the collars
        self._phi = fr.presliding_rad
        if self._phi > 0.0:
            self._collars, self._grips = ch.collar_dofs, ch.grip_tendons
            self._gk, self._gd = b.expand("tendon_stiffness"), b.expand("tendon_damping")
            self._grip_tau = s0.numerics.twist_damping_time_s
        n = s0.needle.n_links
        self._kinetic = np.zeros((B, n))
        self._held = np.zeros((B, n))
        self._extra = np.zeros((B, n))
        self._had_static = np.zeros(B, dtype=bool)
        self._all = np.arange(B)
        self._is_reset = False

    @staticmethod
    def compatible(sims: Sequence[Simulator]) -> bool:
        """Whether the Simulators can share a batch: equal parameters (and so equal
        compiled models, up to the per-insertion friction and obstacle poses)."""
        sims = list(sims)
        if not sims or not all(type(s) is Simulator for s in sims):
            return False
        key = _config_key(sims[0])
        return all(_config_key(s) == key for s in sims[1:])

    # ------------------------------------------------------------------ lifecycle
    def reset(self, seeds: Sequence[int | np.random.SeedSequence], targets: np.ndarray | None = None) -> list[Observation]:
        """Reset every insertion (`Simulator.reset(seed, target)`), then take over its state.

        seeds: B seeds. targets: (B, 3) m, or None. Returns the B first observations.
        """
        B = self.n
        if len(seeds) != B:
            raise ValueError(f"need one seed per insertion ({B}), got {len(seeds)}")
        tg = [None] * B if targets is None else list(np.asarray(targets, dtype=float).reshape(B, 3))
        first = [sim.reset(seed, target=t) for sim, seed, t in zip(self.sims, seeds, tg)]
        m = self.model
        for i, sim in enumerate(self.sims):
            mujoco.mj_getState(m, sim.chain.data, self._state[i], _INTEGRATION)
            self._fl[i] = sim.model.dof_frictionloss
            self._damp[i] = sim.model.dof_damping
            if self._phi > 0.0:
                self._gk[i] = sim.model.tendon_stiffness
                self._gd[i] = sim.model.tendon_damping
        self._batch.warning[...] = 0
        self._kinetic[:] = 0.0
        self._held[:] = 0.0
        self._extra[:] = 0.0
        self._had_static[:] = False

        # tissue tables: the channel's is the setup's (shared), the tissue's per insertion
        tissues = [s.tissue for s in self.sims]
        t0 = tissues[0]
        self._grid, self._ch_bounds, self._ch_cum = t0.grid_m, t0.channel.bounds_m, t0.channel_cum_nm
        if not all(np.array_equal(t.grid_m, self._grid) and np.array_equal(t.channel_cum_nm, self._ch_cum) for t in tissues):
            raise ValueError("the Simulators of a batch must share the channel and the tissue grid")
        self._cum_flat = np.concatenate([t.tissue_cum_nm for t in tissues])
        self._kappa_flat = np.concatenate([t.kappa_per_m for t in tissues])
        self._row0 = np.arange(B) * len(self._grid)

        # kinematic state
        st = [s.state for s in self.sims]
        self._step = np.array([x.step for x in st], dtype=np.int64)
        self._ins = np.array([x.insert_len_m for x in st], dtype=float)
        self._p = np.array([x.tip_position_m for x in st], dtype=float)
        self._R = np.array([x.tip_rotation for x in st], dtype=float)
        self._theta = np.array([x.roll_rad for x in st], dtype=float)
        self._alpha0 = np.array([x.alpha_ref_rad for x in st], dtype=float)
        self._last = list(first)
        # the rate each drive executed last (the drive's timing reads it)
        self._u_exec = np.array([x.observation.u_roll_rad_per_s for x in st], dtype=float)
        # roll commands not yet executed (as a ring: slot k % L is the oldest)
        self._pend = np.zeros((B, max(self._act_latency, 1)))
        self._pend_k = np.zeros(B, dtype=np.int64)
        if self._act_latency:
            self._pend[:] = [x.pending_roll_rad_per_s for x in st]

        # the cut paths and the sensors, batched by their own modules
        self._paths = PathRows(B)
        self._sensors = TrackerRows(self.sims[0].sensor_params, B)
        for i, s in enumerate(self.sims):
            self._paths.load(i, s.tissue_path)
            self._sensors.load(i, s.tracker)
        self._is_reset = True
        self._synced = np.zeros(B, dtype=bool)
        return first

    # ------------------------------------------------------------------ stepping
    def step(self, u_insert: np.ndarray, u_roll: np.ndarray, ids: Sequence[int] | np.ndarray | None = None) -> list[Observation]:
        """Advance insertions `ids` (sorted, distinct; all if None) by one 25 ms control period.

        u_insert (b,) m/s ≥ 0, u_roll (b,) rad/s: the commands, in the order of `ids`.
        Returns their b new observations, as `Simulator.step` would.
        """
        if not self._is_reset:
            raise RuntimeError("call reset() before step()")
        if ids is None:
            I = self._all
        else:
            I = np.asarray(ids, dtype=np.int64).reshape(-1)
            if len(I) == 0:
                return []
            if len(I) > 1 and not (I[1:] > I[:-1]).all():
                raise ValueError("ids must be sorted and distinct")
            if I[0] < 0 or I[-1] >= self.n:
                raise ValueError(f"ids must lie in 0–{self.n - 1}")
        full = len(I) == self.n
        # a slice where every insertion steps: the same elements, without fancy indexing
        sel = slice(None) if full else I
        u1 = np.asarray(u_insert, dtype=float).reshape(-1)
        u2 = np.asarray(u_roll, dtype=float).reshape(-1)
        if u1.shape != I.shape or u2.shape != I.shape:
            raise ValueError(f"need {len(I)} commands of each kind, got {u1.shape} and {u2.shape}")
        if not np.isfinite(u1 + u2).all():
            k = int(np.flatnonzero(~(np.isfinite(u1) & np.isfinite(u2)))[0])
            raise ValueError(f"commands must be finite, got u_insert={u1[k]}, u_roll={u2[k]}")
        if (u1 < 0).any():
            raise ValueError(f"u_insert must be ≥ 0 (no retraction), got {u1[u1 < 0][0]}")
        tip = self._ins[sel].copy()  # (a slice gives a view; the state changes below)
        if (tip > MAX_DEPTH_M).any():
            raise ValueError(f"insertion depth {tip.max():.3f} m is beyond the modelled {MAX_DEPTH_M} m of tissue")
        self._synced[sel] = False
        if self._act_latency:  # the actuator executes the command of `latency` periods ago
            rows = self._all[sel]
            slot = self._pend_k[rows] % self._act_latency
            executed = self._pend[rows, slot]
            self._pend[rows, slot] = u2
            self._pend_k[rows] += 1
            u2 = executed
            if self._drive_skips:  # the drive's timing (simulator.drive_executed_rate)
                next_due = self._pend[rows, self._pend_k[rows] % self._act_latency]
                u2 = drive_executed_rate(u2, self._u_exec[sel], next_due, self._step[sel], True)
                self._u_exec[sel] = u2
        T = C.CONTROL_PERIOD_S
        dofs = self._dofs

        # 1. friction from where each link's material is now (TissueRealization.link_friction)
        row0 = self._row0[sel]
        fr = np.empty((4, len(I), len(self._bounds_s) - 1))
        link_friction_rows(  # (b, N): the Simulator's kernel
            self._bounds_s, self._L, tip, self._ch_bounds, self._ch_cum, self._visc_setup, self._visc_tissue,
            self._grid, self._cum_flat, row0, fr,
        )
        coulomb, tis, visc, held_v = fr
        self._damp[sel, dofs] = visc
        # Simulator.step → TorsionChain.set_friction: the kinetic level always; with
        # stick–slip the static extra on top for sticking links, re-evaluated every substep
        self._kinetic[sel] = coulomb
        self._fl[sel, dofs] = coulomb
        grip = self._phi > 0.0
        if grip:  # Simulator.step → TorsionChain.set_grip, in its operation order
            cols = self._collars
            link_c = self._kinetic[sel] - tis
            self._fl[sel, dofs] = link_c
            self._kinetic[sel] = link_c
            self._damp[sel, dofs] = self._damp[sel, dofs] - held_v
            self._held[sel] = tis
            self._fl[sel, cols] = tis
            self._damp[sel, cols] = held_v
            k = grip_stiffness(self._held[sel], self._phi)
            self._gk[sel, self._grips] = k
            self._gd[sel, self._grips] = self._grip_tau * k
        if self._ratio > 1.0:
            static = tip > 0
            extra = (self._ratio - 1.0) * tis
            if not static.all():
                extra[~static] = 0.0
            self._had_static[sel] |= static
            ss = extra.any(axis=1)
        else:
            extra = np.zeros_like(tis)
            ss = np.zeros(len(I), dtype=bool)
        self._extra[sel] = extra

        # 2. torsion physics: one C call (per substep for stick–slip) for all the insertions
        q0 = self._qpos[sel, self._tip_q].copy()
        self._ctrl[sel, self._act_id] = u2
        if not ss.all():
            self._batch_step(I[~ss], self._substeps)
        if ss.any():
            whole = full and ss.all()
            J = slice(None) if whole else I[ss]
            base = tis if grip else coulomb  # with the grip, the tissue's friction sits on the collars
            kin, ext = (base, extra) if whole else (base[ss], extra[ss])
            sd = self._collars if grip else dofs
            for _ in range(self._substeps):
                self._fl[J, sd] = stick_slip_frictionloss(kin, ext, self._qvel[J, sd], self._stick_v)
                self._batch_step(None if whole else J, 1)
        q1 = self._qpos[sel, self._tip_q].copy()

        # 3. tip kinematics with the simulated tip roll rate
        R = self._R[sel] if not full else self._R  # (in place for a full batch, as the Simulator's pose)
        p = self._p[sel] if not full else self._p
        ins_raw, F = np.empty((2, len(I))), np.empty((len(I), 3, 3))
        advance_tip_rows(R, p, tip, u1, q0, q1, self._grid, self._kappa_flat, row0, T, self._slip, ins_raw, F)
        ins, raw = ins_raw
        if full:  # the observations hold their own rows
            p, R = p.copy(), R.copy()
        else:
            self._p[sel], self._R[sel] = p, R
        self._ins[sel] = ins
        self._paths.append(sel, ins, p, F)
        self._step[sel] += 1
        ilist = I.tolist()
        contacts = self._contacts(sel, ilist, ins) if self._obstacles else [()] * len(I)

        # 4. roll and sensors
        half = np.isnan(raw)
        if half.any():  # near a half turn: the reference swing–twist split (as the Simulator)
            raw[half] = twist_angle(R[half])
        theta = unwrap_next(self._theta[sel], raw)
        self._theta[sel] = theta
        if self._setback > 0.0:  # the coil behind the tip: the Simulator's `coil_pose`, over the rows
            seen_p, seen_R = coil_pose_rows(ins, self._setback, self._paths, sel, self._channel, self._node_s,
                                            self._qpos[sel][:, self._qadr], self._L)
            r5, r6 = self._sensors.measure(sel, seen_p, seen_R)
        else:
            r5, r6 = self._sensors.measure(sel, p, R)
        k = self._step[sel]
        alpha = self._act[sel, self._act_adr]
        if self._prewound:  # Simulator._observe: measured from the first sample
            alpha = alpha - self._alpha0[sel]
        # (map over the columns: the same Observations, the rows of p and R as views, without a loop body)
        out = list(map(
            Observation, k.tolist(), (k * T).tolist(), alpha.tolist(), ins.tolist(),
            u1.tolist(), u2.tolist(), p, R, theta.tolist(), q1.tolist(), r5, r6, contacts,
        ))
        if full:
            self._last = out.copy()
        else:
            for i, o in zip(ilist, out):
                self._last[i] = o
        return out

    def _batch_step(self, ids: np.ndarray | None, nstep: int) -> None:
        """mujoco Batch.step on `ids` (sorted int array, or None for all)."""
        if ids is not None and len(ids) == 0:
            return
        self._batch.step(ids=None if ids is None else ids.astype(np.int32), nstep=nstep)

    def _contacts(self, sel, ilist: list[int], ins: np.ndarray) -> list[tuple[int, ...]]:
        """`Simulator._obstacle_contacts` for the insertions `sel`: the link frames are moved
        to the path poses under them (the channel's part for all insertions in one call),
        written into the batch's mocap state too (the next period's dynamics run from them,
        as in the unbatched Simulator), then each insertion's own Simulator answers the
        contact query (`contacts_at`) with the batch's rolls."""
        sig = ins[:, None] - (self._L - self._node_s)  # Simulator.link_sigma, (b, N)
        inside = sig > 0
        pos = np.empty(sig.shape + (3,))
        quat = np.empty(sig.shape + (4,))  # (mat_to_quat of the path frames, cached per path sample)
        if not inside.all():  # the channel is shared: elementwise, one call for all
            pos[~inside], quat[~inside] = self._channel.pose_quat(sig[~inside])
        rows = self._all[sel]
        if inside.any():  # each insertion's own tissue path, all in one lookup
            pos[inside], quat[inside] = self._paths.pose_quat_rows(np.broadcast_to(rows[:, None], sig.shape)[inside], sig[inside])
        self._mocap_pos[rows[:, None], self._mocap] = pos
        self._mocap_quat[rows[:, None], self._mocap] = quat
        return [self.sims[i].contacts_at(self._qpos[i], pos[j], quat[j]) for j, i in enumerate(ilist)]

    # ------------------------------------------------------------------ state out
    def sync(self, ids: Sequence[int] | np.ndarray | None = None) -> None:
        """Write the batch's state of insertions `ids` (all if None) back into their
        Simulators: afterwards each is as if it had been stepped on its own (MuJoCo state,
        friction, tip pose, path, sensor state and noise position, collisions)."""
        if not self._is_reset:
            return
        I = range(self.n) if ids is None else [int(i) for i in ids]
        m, dofs, La = self.model, self._dofs, self._act_latency
        for i in I:
            if self._synced[i]:
                continue
            sim = self.sims[i]
            data = sim.chain.data
            mujoco.mj_setState(m, data, self._state[i], _INTEGRATION)
            for w in range(self._batch.warning.shape[1]):
                data.warning[w].lastinfo = int(self._batch.warning[i, w, 0])
                data.warning[w].number = int(self._batch.warning[i, w, 1])
            stick_v = self._stick_v if self._had_static[i] else sim.chain.friction_state.stick_velocity_rad_per_s
            sim.chain.friction_state = FrictionState(self._fl[i, dofs], self._damp[i, dofs], self._kinetic[i], self._extra[i], stick_v)
            if self._phi > 0.0:
                sim.chain.grip_state = GripState(self._fl[i, self._collars], self._damp[i, self._collars], self._held[i],
                                                 self._gk[i, self._grips], self._gd[i, self._grips])
            k0 = int(self._pend_k[i])
            sim.state = InsertionState(
                int(self._step[i]), float(self._ins[i]), self._p[i], self._R[i], float(self._theta[i]), self._last[i],
                tuple(float(self._pend[i, (k0 + j) % La]) for j in range(La)), float(self._alpha0[i]),
            )
            sim.tissue_path = self._paths.path(i)
            self._sensors.store(i)
            self._synced[i] = True

    # ------------------------------------------------------------------ queries
    @property
    def observations(self) -> list[Observation]:
        """The latest observation of every insertion."""
        return list(self._last)

    @property
    def insert_len_m(self) -> np.ndarray:
        """(B,) insertion lengths, m."""
        return self._ins.copy()

    def mujoco_warnings(self, i: int) -> dict[str, int]:
        """MuJoCo warnings raised so far in insertion i, by name (empty when clean)."""
        out = {}
        for name, w in mujoco.mjtWarning.__members__.items():
            if name == "mjNWARNING":
                continue
            count = int(self._batch.warning[i, int(w), 1])
            if count:
                out[name] = count
        return out


__all__ = ["NOISE_BLOCK", "BatchSimulator"]
