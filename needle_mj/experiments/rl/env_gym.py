"""Gymnasium forms of the steering environment: `needle_mj/Steer-v0` and a vector env.

    import gymnasium as gym
    import needle_mj                              # registers needle_mj/Steer-v0 (by name)
    env = gym.make("needle_mj/Steer-v0", tissue="gelatin", estimator="oracle")
    obs, info = env.reset(seed=0)
    # or, without any import: gym.make("needle_mj:needle_mj/Steer-v0")

    venv = gym.make_vec("needle_mj/Steer-v0", num_envs=8, tissue="brain")  # SteerVectorEnv
    obs, info = venv.reset(seed=0)
    obs, info = venv.reset(options={"reset_mask": np.array([True] + [False] * 7)})  # insertion 0 only

`SteerEnv` wraps the dm_control environment of `needle_mj.experiments.rl.env` (every step goes
through `dm_control.rl.control.Environment.step`). Observations are a Dict of float64 Boxes
(keys and units in env.py). Actions are normalised to [−1, 1]²: u1 = (a₀ + 1)/2 ·
max_insert_speed (m/s) and u_α = a₁ · max_roll_speed (rad/s); `to_action` converts a
physical (u1, u_α) back, e.g. for `sliding_mode_action`. render_mode="rgb_array" draws
the needle with dm_control's MuJoCo renderer (headless through EGL).

`SteerVectorEnv` steps n insertions with one `needle_mj.batch.BatchSimulator` step per
period (bit-identical to stepping each Simulator) and gymnasium's next-step autoreset.
The batch resets all of its insertions together, so an insertion that autoresets
continues on its own Simulator; the others stay batched until fewer than
`needle_mj.experiments.pipeline.runner.MIN_BATCH` remain, and a full `reset()` batches all again. Results never
depend on which path stepped an insertion. `reset(options={"reset_mask": m})` (Gymnasium 1.x's
partial reset, as `SyncVectorEnv` takes it) starts a new episode for the insertions where m is
true, each on its own Simulator, and leaves the others running.
`gym.make_vec("needle_mj/Steer-v0", num_envs=n)` builds this env (the id's vector entry point);
`vectorization_mode="sync"` builds a `gymnasium.vector.SyncVectorEnv` of `SteerEnv`s instead.

The id is registered by `import needle_mj` (needle_mj/__init__.py says why not by an entry point).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from needle_mj import GYM_ENV_ID
from needle_mj import constants as C
from needle_mj.experiments.rl.env import (
    NeedlePhysics,
    SteerConfig,
    SteeringTask,
    build_estimator,
    checked_action,
    make_dm_env,
    observation_keys,
    observe,
)

ENV_ID = GYM_ENV_ID


POSITION_BOUND_M = 1.0
"""Bound on |positions| in the observations (m): the insertion limit, the 75 mm targets and
any sensor error fall far inside it."""


def observation_space(config: SteerConfig) -> spaces.Dict:
    """Finite bounds: unit vectors in [−1, 1], positions within ±POSITION_BOUND_M, α within
    what the roll rate can reach in the time limit, the insertion within its limit."""
    alpha_max = config.max_roll_speed_rad_per_s * (config.time_limit_s + 1.0)
    ins_max = config.max_insertion_m + config.max_insert_speed_m_per_s * C.CONTROL_PERIOD_S
    bound = {"axis": 1.0, "alpha_sincos": 1.0, "roll_estimate_sincos": 1.0, "alpha_rad": alpha_max}
    out = {}
    for k, s in observation_keys(config.estimator is not None).items():
        if k == "insert_len_m":
            out[k] = spaces.Box(0.0, ins_max, s, np.float64)
        else:
            b = bound.get(k, POSITION_BOUND_M)
            out[k] = spaces.Box(-b, b, s, np.float64)
    return spaces.Dict(out)


def action_space() -> spaces.Box:
    return spaces.Box(-1.0, 1.0, (2,), np.float32)


def from_action(config: SteerConfig, action: np.ndarray) -> np.ndarray:
    """Normalised action(s) (..., 2) in [−1, 1] → physical (u1 m/s, u_α rad/s) (..., 2)."""
    a = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
    return np.stack([(a[..., 0] + 1.0) * 0.5 * config.max_insert_speed_m_per_s,
                     a[..., 1] * config.max_roll_speed_rad_per_s], -1)


def to_action(config: SteerConfig, physical: np.ndarray) -> np.ndarray:
    """Physical (u1 m/s, u_α rad/s) (..., 2) → the normalised action (..., 2), clipped."""
    u = np.asarray(physical, dtype=float)
    a = np.stack([2.0 * u[..., 0] / config.max_insert_speed_m_per_s - 1.0, u[..., 1] / config.max_roll_speed_rad_per_s], -1)
    return np.clip(a, -1.0, 1.0).astype(np.float32)


def _seed_from(rng: np.random.Generator) -> int:
    return int(rng.integers(0, 2**63 - 1))


class SteerEnv(gym.Env):
    """needle_mj/Steer-v0. Keyword arguments are `SteerConfig` fields.

    reset(seed=s) restarts the episode sequence: episode k after it uses child(s, k) (as trial
    k of `evaluate --seed s`). options: {"target": (3,) m} to fix the target, {"difficulty": d}.
    info: distance_m (true tip to target), steps, end (target_plane, insertion_limit,
    time_limit or None), episode_index (not "episode": RL libraries put their statistics
    there), target_m, roll_rad (true θ), collisions.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 40}

    def __init__(self, render_mode: str | None = None, render_size: tuple[int, int] = (240, 320), **config: Any):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.render_size = render_size
        self._camera = None
        self.config = SteerConfig(**config)
        self.dm_env = make_dm_env(self.config)
        self.task: SteeringTask = self.dm_env.task
        self.physics: NeedlePhysics = self.dm_env.physics
        self.observation_space = observation_space(self.config)
        self.action_space = action_space()
        self._seeded = False

    @property
    def simulator(self):
        return self.physics.simulator

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.task.reseed(seed)
        elif not self._seeded:
            self.task.reseed(_seed_from(self.np_random))
        self._seeded = True
        opts = options or {}
        target = opts.get("target")
        if target is not None:
            target = np.asarray(target, dtype=float).reshape(3)
            if not np.all(np.isfinite(target)):
                raise ValueError(f"options['target'] must be finite, got {target}")
        self.task.next_episode(target, opts.get("difficulty"))
        ts = self.dm_env.reset()
        return dict(ts.observation), self.task.info()

    def step(self, action):
        if not self._seeded or self.task.end is not None:
            raise RuntimeError("no episode is running: call reset() before step()")
        ts = self.dm_env.step(from_action(self.config, checked_action(action)))
        terminated = bool(ts.last() and ts.discount == 0.0)
        truncated = bool(ts.last() and not terminated)
        return dict(ts.observation), float(ts.reward), terminated, truncated, self.task.info()

    def render(self):
        """rgb_array: an (H, W, 3) uint8 image by dm_control's renderer (MuJoCo's, through
        MUJOCO_GL, EGL headless) of the needle's links, side view, looking at the tip. The
        link frames are moved to the current path first (`Simulator.sync_mujoco`), which the
        roll dynamics never read, so rendering does not change a rollout."""
        if self.render_mode is None:
            return None
        from dm_control.mujoco.engine import MovableCamera

        sim = self.simulator
        sim.sync_mujoco()
        if self._camera is None:
            self._camera = MovableCamera(self.physics, *self.render_size)
        tip = sim.observation.tip_position_m
        self._camera.set_pose(lookat=0.5 * tip, distance=max(0.1, 1.5 * float(np.linalg.norm(tip))), azimuth=90.0,
                              elevation=-15.0)
        return self._camera.render()

    def close(self):
        self._camera = None

    def mujoco_warnings(self) -> dict[str, int]:
        return self.simulator.mujoco_warnings()


class SteerVectorEnv(VectorEnv):
    """n steering insertions in lockstep on the batched simulator (next-step autoreset).

    Keyword arguments are `SteerConfig` fields. reset(seed=s): insertion i's episodes use
    the task seed child(s, i). Actions (n, 2) normalised as in `SteerEnv`.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, num_envs: int, threads: int = 1, **config: Any):
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        self.config = SteerConfig(**config)
        self.num_envs = n = int(num_envs)
        self.threads = threads
        self.sims = [self.config.simulator() for _ in range(n)]
        proto = build_estimator(self.config, self.sims[0])
        self.tasks = [SteeringTask(self.config, 0, proto) for _ in range(n)]
        self.physics = [NeedlePhysics.from_simulator(s) for s in self.sims]
        self.single_observation_space = observation_space(self.config)
        self.single_action_space = action_space()
        self.observation_space = batch_space(self.single_observation_space, n)
        self.action_space = batch_space(self.single_action_space, n)
        self._engine = None
        self._in_engine = np.zeros(n, dtype=bool)
        self._needs_reset = np.zeros(n, dtype=bool)
        self._seeded = False

    # ------------------------------------------------------------------ helpers
    def _stack(self, obs: list[dict]) -> dict[str, np.ndarray]:
        return {k: np.stack([o[k] for o in obs]) for k in self.single_observation_space.spaces}

    def _infos(self) -> dict[str, Any]:
        return {"distance_m": np.array([t.distance_m for t in self.tasks]),
                "steps": np.array([t.steps for t in self.tasks]),
                "episode_index": np.array([t.episode - 1 for t in self.tasks])}

    def _reset_one(self, i: int) -> None:
        """Autoreset insertion i on its own Simulator (the batch keeps the others)."""
        self._in_engine[i] = False
        task, phys = self.tasks[i], self.physics[i]
        task.next_episode()
        task.initialize_episode(phys)

    def _drop_small_batch(self) -> None:
        from needle_mj.experiments.pipeline.runner import MIN_BATCH

        if self._engine is not None and 0 < self._in_engine.sum() < MIN_BATCH:
            self._engine.sync(np.flatnonzero(self._in_engine))
            self._in_engine[:] = False

    def _reset_mask(self, options: dict | None) -> np.ndarray | None:
        """options["reset_mask"], checked as gymnasium's SyncVectorEnv checks it."""
        mask = (options or {}).get("reset_mask")
        if mask is None:
            return None
        if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_ or mask.shape != (self.num_envs,):
            raise ValueError(f"options['reset_mask'] must be a numpy bool array of shape ({self.num_envs},), got {mask!r}")
        if not mask.any():
            raise ValueError("options['reset_mask'] must select at least one insertion")
        if not self._seeded:
            # the others have no episode to keep running yet
            raise RuntimeError("the first reset() resets every insertion: call it without reset_mask")
        return mask

    def _reset_some(self, mask: np.ndarray, seed: int | None):
        """Start a new episode for the insertions in `mask`, each on its own Simulator; the others
        keep running (batched or not). With a seed, insertion i is reseeded child(seed, i), as a
        full reset(seed) would."""
        from needle_mj.seeding import child

        ids = np.flatnonzero(mask)
        if seed is not None:
            for i in ids:
                self.tasks[i].reseed(child(seed, int(i)))
        if self._engine is not None:
            # leave the batch as an ending insertion does (step), so the batch counts them handed back
            self._engine.sync(ids[self._in_engine[ids]])
        for i in ids:
            self._reset_one(int(i))
        self._needs_reset[ids] = False
        self._drop_small_batch()
        return self._stack([observe(t.obs, t.target, t.estimate) for t in self.tasks]), self._infos()

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        from needle_mj.experiments.pipeline.runner import MIN_BATCH
        from needle_mj.batch import BatchSimulator
        from needle_mj.seeding import child

        mask = self._reset_mask(options)
        super().reset(seed=seed)
        if mask is not None and not mask.all():
            return self._reset_some(mask, seed)
        if seed is None and not self._seeded:
            seed = _seed_from(self.np_random)
        if seed is not None:
            for i, t in enumerate(self.tasks):
                t.reseed(child(seed, i))
        self._seeded = True
        plans = [t.next_episode() for t in self.tasks]
        seeds = [p.seed for p in plans]
        targets = np.array([t.plan_target(s, p) for t, s, p in zip(self.tasks, self.sims, plans)])
        for t in self.tasks:
            t.pending = None
        if self.num_envs >= MIN_BATCH and BatchSimulator.compatible(self.sims):
            if self._engine is None:  # built once; its reset resets every insertion
                self._engine = BatchSimulator(self.sims, nthread=self.threads)
            first = self._engine.reset(seeds, targets)
            self._in_engine[:] = True
        else:
            first = [s.reset(ss, target=tg) for s, ss, tg in zip(self.sims, seeds, targets)]
            self._in_engine[:] = False
        for t, s, o, ss, tg in zip(self.tasks, self.sims, first, seeds, targets):
            t.start(s, o, tg, ss)
        self._needs_reset[:] = False
        return self._stack([observe(t.obs, t.target, t.estimate) for t in self.tasks]), self._infos()

    def step(self, actions):
        u = from_action(self.config, checked_action(actions, (self.num_envs, 2)))
        n = self.num_envs
        rewards = np.zeros(n)
        terminated = np.zeros(n, dtype=bool)
        truncated = np.zeros(n, dtype=bool)
        resetting = np.flatnonzero(self._needs_reset)
        for i in resetting:
            self._reset_one(int(i))
        self._drop_small_batch()
        go = ~self._needs_reset
        clipped = np.array([self.tasks[i].clip(u[i]) for i in range(n)])
        batched = np.flatnonzero(go & self._in_engine)
        alone = np.flatnonzero(go & ~self._in_engine)
        if len(batched):
            new = self._engine.step(clipped[batched, 0], clipped[batched, 1], ids=batched)
            for i, o in zip(batched, new):
                self.physics[i].last = o
        for i in alone:
            self.physics[i].command = tuple(clipped[i])
            self.physics[i].step()
        for i in np.flatnonzero(go):
            t = self.tasks[i]
            t.advance(self.physics[i].last, float(clipped[i, 1]))
            rewards[i] = t.reward()
            terminated[i], truncated[i] = t.terminated, t.truncated
        self._needs_reset = terminated | truncated
        if self._engine is not None:
            # an insertion that ended is reset on its own Simulator next step: leave the batch now
            ended = self._needs_reset & self._in_engine
            if ended.any():
                self._engine.sync(np.flatnonzero(ended))
                self._in_engine[ended] = False
        obs = self._stack([observe(t.obs, t.target, t.estimate) for t in self.tasks])
        return obs, rewards, terminated, truncated, self._infos()

    @property
    def batched(self) -> np.ndarray:
        """(n,) bool: which insertions the batched simulator steps now."""
        return self._in_engine.copy()

    def mujoco_warnings(self, i: int) -> dict[str, int]:
        if self._engine is not None and self._in_engine[i]:
            return self._engine.mujoco_warnings(i)
        return self.sims[i].mujoco_warnings()

    def close_extras(self, **kwargs: Any) -> None:
        if self._engine is not None:
            self._engine.sync(np.flatnonzero(self._in_engine))
        self._engine = None


__all__ = ["ENV_ID", "SteerEnv", "SteerVectorEnv", "action_space", "from_action", "observation_space", "to_action"]
