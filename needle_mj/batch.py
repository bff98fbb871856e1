"""Many insertions advanced together, one control period at a time, bit-identical to
stepping each `Simulator` on its own.

    sims = [Simulator("gelatin") for _ in range(16)]
    batch = BatchSimulator(sims)                      # nthread=2 to use two cores
    obs = batch.reset(seeds, targets)                 # list of 16 Observations
    obs = batch.step(u_insert, u_roll)                # (16,) commands → 16 Observations
    obs = batch.step(u_insert[:3], u_roll[:3], ids=[0, 4, 9])   # only some insertions
    batch.sync()                                      # the Simulators now hold the final state

What is batched, and why the result is the same bits as `Simulator.step`:

- MuJoCo. One `mujoco.batch.Batch` holds the B torsion chains as state rows (qpos, qvel,
  act, warm start, mocap poses, ...) of one model, with `dof_frictionloss` and
  `dof_damping` expanded to per-insertion values; each period is one C call (three, one
  per substep, for insertions whose stick–slip friction is re-evaluated every substep), on
  `nthread` threads, with no Python between substeps. MuJoCo documents, and
  tests/needle_mj/test_batch.py checks, that a row steps exactly as an MjData would. The
  batch steps the Simulator's model without its geoms and lights (`_physics_model`): with
  explicit link inertias and contacts off they only cost kinematics time in every
  substep (about 5 % of it); the dynamics never read them.
- Friction, tip kinematics, roll and sensors are the `Simulator`'s formulas evaluated over
  the batch with numpy, in the same operation order. Elementwise IEEE arithmetic and sqrt
  give the same bits in numpy as in Python floats. Three things need care:
  * small matrix products go through BLAS, which fuses multiply–adds (FMA), so they are
    done with stacked `np.matmul`, which calls the same BLAS routine on every 3×3 slice as
    the 2-D product does in the Simulator (never with einsum or written-out sums);
  * sin, cos and atan2 are evaluated with `math` element by element, because numpy's own
    SIMD transcendentals may differ from libm in the last bit on some CPUs;
  * `np.interp` with a different table per insertion is replaced by `interp_rows`, which
    performs numpy's interpolation arithmetic exactly (checked against np.interp).
- Randomness. Each insertion keeps its own Generators (drawn by `Simulator.reset` from
  its own seed). Noise is drawn in blocks of `NOISE_BLOCK` periods per insertion; numpy's
  Generators fill a block with the same values as that many single draws, so no value
  depends on the batch or on the block size.
- Everything else (tissue draw, obstacles, the first reading) is `Simulator.reset` itself.
  The lung's obstacle contact query is the Simulator's: the link frames from its path
  functions (the shared channel's for all insertions in one call, elementwise), then each
  insertion's own `mj_kinematics` and `Simulator._collide` on its model and data.

So an insertion's trajectory depends only on its seed, target and commands, never on the
batch it ran in, its position in it, the thread count or when other insertions stopped.

The Simulators are the per-insertion state holders: `reset` resets them, the batch then
owns the state while it steps, and `sync` (run_batch calls it at the end) writes the state
back, so that each Simulator is afterwards as if it had been stepped by itself (its RNGs
included: a block's unused draws are undone; MjData's derived fields, which no step reads,
are not recomputed). A Simulator can then go on stepping alone from exactly there.

Cost (benchmarks/bench_batch.py): the MuJoCo step of the default needle is most of a
period, so one core tops out near 25 ms / 53 µs ≈ 470× real time however the Python side
is arranged; the batch's fixed cost per period (a few hundred small numpy calls) pays off
from about four insertions (`control.runner.MIN_BATCH`), and 16–64 is the useful range.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence

import mujoco
import numpy as np
from mujoco.batch import Batch

from needle_mj import constants as C
from needle_mj.geometry import mat_to_quat, twist_angle_fast_rows, unwrap_next_rows
from needle_mj.model import build_spec, node_positions_m
from needle_mj.sensors import Reading5, Reading6
from needle_mj.simulator import Observation, Simulator, coil_pose
from needle_mj.tissue import _MAX_DEPTH_M

NOISE_BLOCK = 64
"""Periods of sensor noise drawn per insertion at a time (any value gives the same bits)."""

_INTEGRATION = int(mujoco.mjtState.mjSTATE_INTEGRATION)


# ------------------------------------------------------------------------------ exact helpers
def interp_rows(x: np.ndarray, xp: np.ndarray, fp_flat: np.ndarray, row_offset: np.ndarray) -> np.ndarray:
    """`np.interp(x[r], xp, fp[r])` for every row r at once, with numpy's arithmetic.

    x: (b, M) query points. xp: (G,) increasing sample points shared by all rows. fp_flat:
    the (B·G,) raveled per-insertion tables fp (B, G); row_offset: (b,) index of each row's
    table start in fp_flat (insertion index · G). Returns (b, M).

    numpy computes slope·(x − xp[j]) + fp[j] with slope = (fp[j+1] − fp[j])/(xp[j+1] −
    xp[j]) for xp[j] ≤ x < xp[j+1], fp[j] when x equals xp[j], and the end values outside
    (tests/needle_mj/test_batch.py checks the bits against np.interp). Its fallback for a
    NaN result (infinite slopes) is not reproduced; the tables here are finite.
    """
    G = len(xp)
    j = np.searchsorted(xp, x, side="right") - 1
    left, right = j < 0, j >= G - 1
    jc = np.clip(j, 0, G - 2)
    base = row_offset[:, None] + jc
    f0, f1 = fp_flat[base], fp_flat[base + 1]
    x0 = xp[jc]
    slope = (f1 - f0) / (xp[jc + 1] - x0)
    out = slope * (x - x0) + f0
    out = np.where(x == x0, f0, out)
    out = np.where(left, fp_flat[row_offset][:, None], out)
    return np.where(right, fp_flat[row_offset + G - 1][:, None], out)


def _sin(v: np.ndarray) -> np.ndarray:
    return np.fromiter(map(math.sin, v.tolist()), float, len(v))


def _cos(v: np.ndarray) -> np.ndarray:
    return np.fromiter(map(math.cos, v.tolist()), float, len(v))


def _atan2(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    return np.fromiter(map(math.atan2, y.tolist(), x.tolist()), float, len(y))


def _so3_exp(wx: np.ndarray, wy: np.ndarray, wz: np.ndarray) -> np.ndarray:
    """`geometry.so3_exp_fast` over arrays (b,) → (b, 3, 3), the same operations in order."""
    th2 = wx * wx + wy * wy + wz * wz
    small = th2 < 1e-16
    a = 1.0 - th2 / 6.0
    b = 0.5 - th2 / 24.0
    big = ~small
    if big.any():
        th = np.sqrt(th2[big])
        a[big] = _sin(th) / th
        b[big] = (1.0 - _cos(th)) / th2[big]
    bx, by = b * wx, b * wy
    R = np.empty(wx.shape + (3, 3))
    R[:, 0, 0] = 1.0 - b * (wy * wy + wz * wz)
    R[:, 0, 1] = bx * wy - a * wz
    R[:, 0, 2] = bx * wz + a * wy
    R[:, 1, 0] = bx * wy + a * wz
    R[:, 1, 1] = 1.0 - b * (wx * wx + wz * wz)
    R[:, 1, 2] = by * wz - a * wx
    R[:, 2, 0] = bx * wz - a * wy
    R[:, 2, 1] = by * wz + a * wx
    R[:, 2, 2] = 1.0 - b * (wx * wx + wy * wy)
    return R


def _unicycle_increment(u1: np.ndarray, u2: np.ndarray, kappa: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """`geometry.unicycle_increment` over arrays (b,) → dR (b, 3, 3), dp (b, 3)."""
    wx, wz, vz = kappa * u1 * dt, u2 * dt, u1 * dt
    th2 = wx * wx + wz * wz
    a = 1.0 - th2 / 6.0
    b = 0.5 - th2 / 24.0
    c = 1.0 / 6.0 - th2 / 120.0
    big = ~(th2 < 1e-12)
    if big.any():
        t2 = th2[big]
        th = np.sqrt(t2)
        sn, cs = _sin(th), _cos(th)
        a[big], b[big], c[big] = sn / th, (1.0 - cs) / t2, (th - sn) / (t2 * th)
    # the products associate left to right, as in the scalar code: (b·wz)·wz, (vz·c)·wx·wz
    bwz, awz, awx, bwx = b * wz, a * wz, a * wx, b * wx
    dR = np.empty(wx.shape + (3, 3))
    dR[:, 0, 0] = 1.0 - bwz * wz
    dR[:, 0, 1] = -a * wz
    dR[:, 0, 2] = bwx * wz
    dR[:, 1, 0] = awz
    dR[:, 1, 1] = 1.0 - b * th2
    dR[:, 1, 2] = -a * wx
    dR[:, 2, 0] = bwx * wz
    dR[:, 2, 1] = awx
    dR[:, 2, 2] = 1.0 - bwx * wx
    dp = np.empty(wx.shape + (3,))
    dp[:, 0] = vz * c * wx * wz
    dp[:, 1] = -vz * b * wx
    dp[:, 2] = vz * (1.0 - c * wx * wx)
    return dR, dp


def _mv(A: np.ndarray, v: np.ndarray) -> np.ndarray:
    """A (b, 3, 3) @ v (b, 3) → (b, 3) through BLAS gemv per slice, as `A[i] @ v[i]` is."""
    return np.matmul(A, v[..., None])[..., 0]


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
        sim.needle, sim.numerics, sim.channel, sim._n_obstacles,
        obstacle_max_radius_m=op.radius_range_m[1] if op else 0.005,
        obstacle_half_length_m=op.length_m / 2 if op else 0.04,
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
        self._s0 = s0
        self.model = m = _physics_model(s0)
        self.nthread = int(nthread)
        # non-persistent: one MjData per thread, state in rows (faster here than one MjData
        # per insertion, and the same bits)
        self._batch = Batch(m, B, nthread=self.nthread)
        b = self._batch
        self._state = b.state
        self._qpos, self._qvel = b.bind("qpos"), b.bind("qvel")
        self._ctrl, self._act = b.bind("ctrl"), b.bind("act")
        self._mocap_pos, self._mocap_quat = b.bind("mocap_pos"), b.bind("mocap_quat")
        self._fl, self._damp = b.expand("dof_frictionloss"), b.expand("dof_damping")
        ch = s0.chain
        self._dofs = ch._dofs
        self._tip_q = int(ch.qadr[-1])
        self._act_id, self._act_adr = ch.act_id, ch.act_adr
        self._L = s0.needle.length_m
        self._bounds_s = s0._bounds_s
        self._substeps = s0.numerics.substeps
        fr = s0.preset.friction
        self._ratio = fr.stick_slip_ratio
        self._stick_v = fr.stick_velocity_rad_per_s
        self._visc_setup = s0.setup.viscous_nms_per_m
        self._visc_tissue = fr.viscous_nms_per_m
        self._obstacles = s0._n_obstacles > 0
        tr = s0.tracker
        p = tr.params
        self._latency = p.latency_steps
        self._dropout = p.dropout_probability
        self._ga, self._gb, self._slow, self._jit = tr._a, tr._b, tr._slow, tr._jit
        self._sig5, self._sig6 = tr._sig5, tr._sig6
        self._roll_offset = p.roll_offset_rad
        self._setback = p.coil_setback_m
        self._qadr = ch.qadr
        self._node_s = node_positions_m(s0.needle)
        self._act_latency = s0.setup.actuator_latency_steps
        n = s0.needle.n_links
        self._kinetic = np.zeros((B, n))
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
        s0, m = self._s0, self.model
        for i, sim in enumerate(self.sims):
            mujoco.mj_getState(m, sim.chain.data, self._state[i], _INTEGRATION)
            self._fl[i] = sim.model.dof_frictionloss
            self._damp[i] = sim.model.dof_damping
        self._batch.warning[...] = 0
        self._kinetic[:] = 0.0
        self._extra[:] = 0.0
        self._had_static[:] = False

        # tissue tables: the channel's is the setup's (shared), the tissue's per insertion
        t0 = s0.tissue
        self._grid = t0._grid
        self._ch_bounds, self._ch_cum = t0.channel.bounds, t0._channel_cum
        for sim in self.sims[1:]:
            if not (np.array_equal(sim.tissue._grid, self._grid) and np.array_equal(sim.tissue._channel_cum, self._ch_cum)):
                raise ValueError("the Simulators of a batch must share the channel and the tissue grid")
        G = len(self._grid)
        self._cum_flat = np.concatenate([s.tissue._tissue_cum for s in self.sims])
        self._kappa_flat = np.concatenate([s.tissue._kappa for s in self.sims])
        self._row0 = np.arange(B) * G

        # kinematic state
        self._step = np.array([s._step for s in self.sims], dtype=np.int64)
        self._ins = np.array([s._insert_len for s in self.sims], dtype=float)
        self._p = np.array([s._p for s in self.sims], dtype=float)
        self._R = np.array([s._R for s in self.sims], dtype=float)
        self._theta = np.array([s._theta for s in self.sims], dtype=float)
        self._last = list(first)
        # roll commands not yet executed (Simulator._pending_roll as a ring: slot k % L is the oldest)
        La = max(self._act_latency, 1)
        self._pend = np.zeros((B, La))
        self._pend_k = np.zeros(B, dtype=np.int64)
        for i, s in enumerate(self.sims):
            if self._act_latency:
                self._pend[i] = list(s._pending_roll)

        # the path the tips cut (TissuePath's storage, batched; grown on demand)
        cap = 512
        self._path_sig = np.zeros((B, cap))
        self._path_pos = np.zeros((B, cap, 3))
        self._path_frm = np.zeros((B, cap, 3, 3))
        self._path_n = np.zeros(B, dtype=np.int64)
        for i, s in enumerate(self.sims):
            k = s.tissue_path._n
            self._path_sig[i, :k] = s.tissue_path.sigma
            self._path_pos[i, :k] = s.tissue_path._pos[:k]
            self._path_frm[i, :k] = s.tissue_path._frames[:k]
            self._path_n[i] = k

        # sensors: per-insertion distortion, bias and Gauss–Markov state; the latency line
        trs = [s.tracker for s in self.sims]
        self._bias = np.array([t.bias_m for t in trs])
        self._dist = np.array([t.distortion for t in trs])
        self._g5 = np.array([t._g5 for t in trs])
        self._g6 = np.array([t._g6 for t in trs])
        L1 = self._latency + 1
        self._line_p = np.zeros((B, L1, 3))
        self._line_R = np.zeros((B, L1, 3, 3))
        for i, t in enumerate(trs):  # after reset the line holds the first sample only
            (pos, R), = t._delay
            self._line_p[i, 0], self._line_R[i, 0] = pos, R
        self._last5 = [t._last5 for t in trs]
        self._last6 = [t._last6 for t in trs]
        # noise blocks, drawn lazily; the RNG states before each block, to undo unused draws
        self._w5 = np.zeros((B, NOISE_BLOCK, 10))
        self._w6 = np.zeros((B, NOISE_BLOCK, 12))
        self._uf = np.zeros((B, NOISE_BLOCK))
        self._cursor = np.full(B, NOISE_BLOCK, dtype=np.int64)
        self._rng_saved: list[tuple | None] = [None] * B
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
        if (tip > _MAX_DEPTH_M).any():
            raise ValueError(f"insertion depth {tip.max():.3f} m is beyond the modelled {_MAX_DEPTH_M} m of tissue")
        self._synced[sel] = False
        if self._act_latency:  # the actuator executes the command of `latency` periods ago
            rows = self._all[sel]
            slot = self._pend_k[rows] % self._act_latency
            executed = self._pend[rows, slot]
            self._pend[rows, slot] = u2
            self._pend_k[rows] += 1
            u2 = executed
        T = C.CONTROL_PERIOD_S
        dofs = self._dofs

        # 1. friction from where each link's material is now (TissueRealization.link_friction)
        bnd = self._bounds_s - (self._L - tip)[:, None]
        cum_ch = np.interp(bnd, self._ch_bounds, self._ch_cum)  # one table for all: np.interp itself
        in_tis = np.minimum(np.maximum(bnd, 0.0), tip[:, None])
        cum_t = interp_rows(in_tis, self._grid, self._cum_flat, self._row0[sel])
        in_ch = np.minimum(np.maximum(bnd, self._ch_bounds[0]), 0.0)
        tis = cum_t[:, 1:] - cum_t[:, :-1]
        coulomb = (cum_ch[:, 1:] - cum_ch[:, :-1]) + tis
        self._damp[sel, dofs] = (
            self._visc_setup * (in_ch[:, 1:] - in_ch[:, :-1]) + self._visc_tissue * (in_tis[:, 1:] - in_tis[:, :-1])
        )
        # TorsionChain.set_friction: the kinetic level always; with stick–slip the static
        # extra on top for sticking links, re-evaluated every substep
        self._kinetic[sel] = coulomb
        self._fl[sel, dofs] = coulomb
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
            kin, ext = coulomb[ss] if not whole else coulomb, extra[ss] if not whole else extra
            for _ in range(self._substeps):
                sticking = np.abs(self._qvel[J, dofs]) < self._stick_v
                self._fl[J, dofs] = kin + sticking * ext
                self._batch_step(None if whole else J, 1)
        q1 = self._qpos[sel, self._tip_q].copy()

        # 3. tip kinematics with the simulated tip roll rate
        kappa = interp_rows((tip + 0.5 * u1 * T)[:, None], self._grid, self._kappa_flat, self._row0[sel])[:, 0]
        dR, dp = _unicycle_increment(u1, (q1 - q0) / T, kappa, T)
        R = self._R[sel]
        p = self._p[sel] + _mv(R, dp)
        R = R @ dR
        ins = tip + u1 * T
        self._p[sel], self._R[sel], self._ins[sel] = p, R, ins
        rz = np.zeros((len(I), 3, 3))  # geometry.rot_z_fast(−q1)
        c, s = _cos(-q1), _sin(-q1)
        rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = c, -s, s, c, 1.0
        self._path_append(sel, ins, p, R @ rz)
        self._step[sel] += 1
        ilist = I.tolist()
        contacts = self._contacts(sel, ilist, ins) if self._obstacles else [()] * len(I)

        # 4. roll and sensors
        theta = unwrap_next_rows(self._theta[sel], twist_angle_fast_rows(R))
        self._theta[sel] = theta
        if self._setback > 0.0:  # the coil behind the tip: the Simulator's own function, per insertion
            seen_p, seen_R = np.empty_like(p), np.empty_like(R)
            for j, i in enumerate(ilist):
                self._attach_path(i)
                sim = self.sims[i]
                seen_p[j], seen_R[j] = coil_pose(float(ins[j]), self._setback, sim.tissue_path, sim.channel,
                                                 self._node_s, self._qpos[i, self._qadr], self._L)
            r5, r6 = self._measure(sel, ilist, seen_p, seen_R)
        else:
            r5, r6 = self._measure(sel, ilist, p, R)
        k = self._step[sel]
        out = []
        last = self._last
        for j, (i, kk, tt, a, il, v1, v2, th, q) in enumerate(zip(
            ilist, k.tolist(), (k * T).tolist(), self._act[sel, self._act_adr].tolist(), ins.tolist(),
            u1.tolist(), u2.tolist(), theta.tolist(), q1.tolist(),
        )):
            o = Observation(kk, tt, a, il, v1, v2, p[j], R[j], th, q, r5[j], r6[j], contacts[j])
            last[i] = o
            out.append(o)
        return out

    def _batch_step(self, ids: np.ndarray | None, nstep: int) -> None:
        """mujoco Batch.step on `ids` (sorted int array, or None for all)."""
        if ids is not None and len(ids) == 0:
            return
        self._batch.step(ids=None if ids is None else ids.astype(np.int32), nstep=nstep)

    def _path_append(self, sel, sigma: np.ndarray, pos: np.ndarray, frames: np.ndarray) -> None:
        """`TissuePath.append` for the insertions `sel` (a slice or sorted indices)."""
        n = self._path_n[sel].copy()
        if (n >= self._path_sig.shape[1]).any():
            grow = self._path_sig.shape[1]
            B = self.n
            self._path_sig = np.concatenate([self._path_sig, np.zeros((B, grow))], 1)
            self._path_pos = np.concatenate([self._path_pos, np.zeros((B, grow, 3))], 1)
            self._path_frm = np.concatenate([self._path_frm, np.zeros((B, grow, 3, 3))], 1)
        rows = self._all[sel]
        prev = self._path_sig[rows, np.maximum(n - 1, 0)]
        n = n - ((n > 0) & (sigma <= prev))  # no new length cut: the latest sample replaces the last
        self._path_sig[rows, n] = sigma
        self._path_pos[rows, n] = pos
        self._path_frm[rows, n] = frames
        self._path_n[sel] = n + 1

    def _contacts(self, sel, ilist: list[int], ins: np.ndarray) -> list[tuple[int, ...]]:
        """`Simulator._obstacle_contacts` for the insertions `sel`: the link frames are moved
        to the path poses under them (the channel's part for all insertions in one call),
        written into the batch's mocap state too (the next period's dynamics run from them,
        as in the unbatched Simulator), then each insertion's own model and data answer the
        contact query with the batch's rolls."""
        s0 = self._s0
        sig = ins[:, None] - (self._L - s0._node_s)  # Simulator.link_sigma, (b, N)
        inside = sig > 0
        pos = np.empty(sig.shape + (3,))
        frames = np.empty(sig.shape + (3, 3))
        if not inside.all():  # the channel is shared: elementwise, one call for all
            pos[~inside], frames[~inside] = s0.channel.pose(sig[~inside])
        for j in np.flatnonzero(inside.any(axis=1)).tolist():  # each insertion's own tissue path
            self._attach_path(ilist[j])
            pos[j, inside[j]], frames[j, inside[j]] = self.sims[ilist[j]].tissue_path.pose(sig[j, inside[j]])
        quat = mat_to_quat(frames)
        rows = self._all[sel]
        mocap = s0._mocap
        self._mocap_pos[rows[:, None], mocap] = pos
        self._mocap_quat[rows[:, None], mocap] = quat
        out = []
        for j, i in enumerate(ilist):
            sim = self.sims[i]
            d = sim.chain.data
            d.qpos[:] = self._qpos[i]
            d.mocap_pos[mocap] = pos[j]
            d.mocap_quat[mocap] = quat[j]
            mujoco.mj_kinematics(sim.model, d)
            out.append(sim._collide())
        return out

    def _attach_path(self, i: int) -> None:
        tp = self.sims[i].tissue_path
        tp._sigma, tp._pos, tp._frames = self._path_sig[i], self._path_pos[i], self._path_frm[i]
        tp._n = int(self._path_n[i])

    # ------------------------------------------------------------------ sensors
    def _noise(self, sel, ilist: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """This period's w5 (b, 10), w6 (b, 12) and dropout uniforms (b,), from each
        insertion's own Generators."""
        rows = self._all[sel]
        k = self._cursor[rows]
        if (k >= NOISE_BLOCK).any():
            for i in rows[k >= NOISE_BLOCK].tolist():
                tr = self.sims[i].tracker
                self._rng_saved[i] = (
                    tr._rng5.bit_generator.state, tr._rng6.bit_generator.state, tr._rngf.bit_generator.state,
                )
                self._w5[i] = tr._rng5.standard_normal((NOISE_BLOCK, 10))
                self._w6[i] = tr._rng6.standard_normal((NOISE_BLOCK, 12))
                if self._dropout > 0:
                    self._uf[i] = tr._rngf.random(NOISE_BLOCK)
                self._cursor[i] = 0
            k = self._cursor[rows]
        self._cursor[rows] = k + 1
        return self._w5[rows, k], self._w6[rows, k], self._uf[rows, k]

    def _measure(self, sel, ilist: list[int], position: np.ndarray, rotation: np.ndarray) -> tuple[list[Reading5], list[Reading6]]:
        """`EMTracker.measure` for the insertions `sel`, whose true tip poses are (b, 3), (b, 3, 3)."""
        if self._latency == 0:
            pos, R = position, rotation
        else:
            L1 = self._latency + 1
            rows = self._all[sel]
            k = self._step[sel]  # sample index of this reading
            self._line_p[rows, k % L1] = position
            self._line_R[rows, k % L1] = rotation
            oldest = np.where(k >= self._latency, (k + 1) % L1, 0)
            pos, R = self._line_p[rows, oldest], self._line_R[rows, oldest]
        seen = _mv(self._dist[sel], pos) + self._bias[sel]
        w5, w6, uf = self._noise(sel, ilist)
        g5 = self._ga * self._g5[sel] + self._gb * w5[:, :5]
        g6 = self._ga * self._g6[sel] + self._gb * w6[:, :6]
        self._g5[sel], self._g6[sel] = g5, g6
        e5 = self._sig5 * (self._slow * g5 + self._jit * w5[:, 5:])
        e6 = self._sig6 * (self._slow * g6 + self._jit * w6[:, 6:])
        # axis noise: a rotation about an axis perpendicular to η (tip x/y); both sensors'
        # rotation noise in one call
        b = len(ilist)
        w = R[:, :, 0] * e5[:, 3:4] + R[:, :, 1] * e5[:, 4:5]
        rv = np.concatenate([w, e6[:, 3:]])
        S = _so3_exp(rv[:, 0], rv[:, 1], rv[:, 2])
        axis = np.matmul(S[:b], R[:, :, 2:3])[..., 0]
        axis = axis / np.sqrt(np.matmul(axis[:, None, :], axis[:, :, None])[:, 0])
        p5 = seen + e5[:, :3]
        p6 = seen + e6[:, :3]
        if self._roll_offset != 0.0:  # EMTracker: the coil frame's mounting roll R·Rz(δ), then the noise
            c, s = math.cos(self._roll_offset), math.sin(self._roll_offset)
            R6 = (R @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])) @ S[b:]
        else:
            R6 = R @ S[b:]
        r5s, r6s = [], []
        last5, last6 = self._last5, self._last6
        dropped = (uf < self._dropout).tolist() if self._dropout > 0 else [False] * b
        for j, i in enumerate(ilist):
            if dropped[j] and last5[i] is not None:
                l5, l6 = last5[i], last6[i]
                r5, r6 = Reading5(l5.position, l5.axis, False), Reading6(l6.position, l6.rotation, False)
            else:
                r5, r6 = Reading5(p5[j], axis[j], True), Reading6(p6[j], R6[j], True)
                last5[i], last6[i] = r5, r6
            r5s.append(r5)
            r6s.append(r6)
        return r5s, r6s

    # ------------------------------------------------------------------ state out
    def sync(self, ids: Sequence[int] | np.ndarray | None = None) -> None:
        """Write the batch's state of insertions `ids` (all if None) back into their
        Simulators: afterwards each is as if it had been stepped on its own (MuJoCo state,
        friction, tip pose, path, sensor state and RNG positions, collisions)."""
        if not self._is_reset:
            return
        I = range(self.n) if ids is None else [int(i) for i in ids]
        m = self.model
        for i in I:
            if self._synced[i]:
                continue
            sim = self.sims[i]
            mujoco.mj_setState(m, sim.chain.data, self._state[i], _INTEGRATION)
            for w in range(self._batch.warning.shape[1]):
                sim.chain.data.warning[w].lastinfo = int(self._batch.warning[i, w, 0])
                sim.chain.data.warning[w].number = int(self._batch.warning[i, w, 1])
            ch = sim.chain
            ch._frictionloss[:] = self._fl[i, self._dofs]
            ch._damping[:] = self._damp[i, self._dofs]
            ch._kinetic[:] = self._kinetic[i]
            ch._static_extra[:] = self._extra[i]
            if self._had_static[i]:
                ch._stick_velocity = self._stick_v
            sim._step = int(self._step[i])
            sim._insert_len = float(self._ins[i])
            sim._p = self._p[i].copy()
            sim._R = self._R[i].copy()
            sim._theta = float(self._theta[i])
            sim._last = self._last[i]
            if self._act_latency:
                La, k0 = self._act_latency, int(self._pend_k[i])
                sim._pending_roll = deque(float(self._pend[i, (k0 + j) % La]) for j in range(La))
            n = int(self._path_n[i])
            tp = sim.tissue_path
            cap = max(4096, n)
            tp._sigma, tp._pos, tp._frames = np.zeros(cap), np.zeros((cap, 3)), np.zeros((cap, 3, 3))
            tp._sigma[:n], tp._pos[:n], tp._frames[:n] = self._path_sig[i, :n], self._path_pos[i, :n], self._path_frm[i, :n]
            tp._n = n
            tr = sim.tracker
            tr._g5, tr._g6 = self._g5[i].copy(), self._g6[i].copy()
            tr._last5, tr._last6 = self._last5[i], self._last6[i]
            L1 = self._latency + 1
            k = int(self._step[i])
            if self._latency == 0:
                tr._delay = deque([(self._p[i].copy(), self._R[i].copy())], maxlen=1)
            else:
                tr._delay = deque(
                    ((self._line_p[i, j % L1].copy(), self._line_R[i, j % L1].copy())
                     for j in range(max(0, k - self._latency), k + 1)),
                    maxlen=L1,
                )
            saved = self._rng_saved[i]
            if saved is not None:  # undo the block's unused draws: redraw the used ones
                used = int(self._cursor[i])
                tr._rng5.bit_generator.state, tr._rng6.bit_generator.state, tr._rngf.bit_generator.state = saved
                tr._rng5.standard_normal((used, 10))
                tr._rng6.standard_normal((used, 12))
                if self._dropout > 0:
                    tr._rngf.random(used)
                self._rng_saved[i] = None
                self._cursor[i] = NOISE_BLOCK
            self._synced[i] = True

    # ------------------------------------------------------------------ queries
    @property
    def observations(self) -> list[Observation]:
        """The latest observation of every insertion."""
        return list(self._last)

    @property
    def insert_len(self) -> np.ndarray:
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


__all__ = ["NOISE_BLOCK", "BatchSimulator", "interp_rows"]
