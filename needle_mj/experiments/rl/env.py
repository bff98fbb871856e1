"""Needle steering as a reinforcement-learning environment, on dm_control.

    from needle_mj.experiments.rl.env import SteerConfig, make_dm_env, sliding_mode_action
    env = make_dm_env(SteerConfig(tissue="gelatin", estimator="oracle"), seed=0)
    ts = env.reset()
    while not ts.last():
        ts = env.step(sliding_mode_action(ts.observation))

The Gymnasium form (`needle_mj/Steer-v0`, and a vectorised one on the batched simulator)
is in `needle_mj.experiments.rl.env_gym`; it wraps this environment.

What dm_control does here:
- `NeedlePhysics` is a `dm_control.mujoco.Physics` over the Simulator's own MjModel and
  MjData (the torsion chain), so `physics.named.data.qpos[...]`, `physics.model`, state
  get/set and the invalid-state check work as for any dm_control model. Its `step` is one
  25 ms control period of the `Simulator` (friction from the path, the MuJoCo substeps of
  the chain, the unicycle tip and the sensors), run inside `check_invalid_state`, so a
  MuJoCo warning raised by the chain becomes dm_control's `PhysicsError`.
- `SteeringTask` is a `dm_control.rl.control.Task`: episode set-up, actions, observations,
  reward and termination; `dm_control.rl.control.Environment` runs the loop, the time limit
  and the specs (`dm_env` TimeStep, discount 0 on termination and 1 on the time limit).

Episode. Episode k of a task seeded s uses `child(s, k)` exactly as trial k of
`needle-mj evaluate --seed s` does: the same tissue realization (curvature, friction, lung
obstacles), sensor noise and target (drawn uniformly in the reachable workspace,
`control.targets`, with the evaluation's reachability margin). The lung's CT-to-tracker
registration is not applied: observations give the true target, not a registered one. A curriculum scales the
target's lateral offset by a difficulty in [0, 1] (0: straight ahead); a smaller offset
needs a smaller curvature, so a scaled target stays reachable.

Actions (physical units): insertion speed u1 in [0, max_insert_speed] m/s and actuator roll
rate u_α in [−max_roll_speed, max_roll_speed] rad/s; out-of-range actions are clipped.

Observations (float64, SI units):
    position_m (3,)        the 5-DOF sensed tip position p (insertion frame)
    axis (3,)              the 5-DOF sensed axis η
    alpha_rad (1,)         the actuator roll α (encoder), unwrapped
    alpha_sincos (2,)      (sin α, cos α)
    insert_len_m (1,)      the insertion length (encoder)
    target_swing_m (3,)    S(η)ᵀ(target − p): the target in the sensor's roll-free frame
                           (S(η) the minimal rotation e_z → η; what a 5-DOF sensor can give)
  with an estimator in the loop, also
    roll_estimate_sincos (2,)  (sin θ̃, cos θ̃)
    target_tip_m (3,)      R̃ᵀ(target − p̃): the target in the *estimated* tip frame, what the
                           sliding-mode controller acts on (oracle: the 6-DOF sensor's frame)

Reward: progress, (d_{k−1} − d_k)/reward_scale_m with d the true tip-to-target distance,
and at the end of the episode −final_error_weight·d_final/reward_scale_m (the targeting
error). The episode terminates when the target is no longer ahead of the true tip
(e_z = η_trueᵀ(target − p_true) ≤ 0) or at the insertion limit, and is truncated at the
time limit.
"""

from __future__ import annotations

import collections
import math
import os
import sys
from collections.abc import Sequence
from dataclasses import replace
from typing import Annotated, Any, NamedTuple

# dm_control picks a GL backend on import and warns (GLFW/X11) on a headless Linux machine;
# EGL renders headless (docs/tooling.md). A user's own MUJOCO_GL, or a display, wins.
if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
    os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from dm_control.mujoco import Physics  # noqa: E402
from dm_control.mujoco import wrapper as mj_wrapper  # noqa: E402
from dm_control.rl import control  # noqa: E402
from dm_env import specs  # noqa: E402
from pydantic import BaseModel, ConfigDict, Field  # noqa: E402

from control.sliding_mode import roll_rate_command, sliding_variable  # noqa: E402
from control.targets import draw_target as draw_reachable_target  # noqa: E402
from control.targets import needle_curvature_floor_per_m  # noqa: E402
from estimation.base import Estimate, Estimator, Measurement  # noqa: E402
from needle_mj import constants as C  # noqa: E402
from needle_mj.config import NeedleParams  # noqa: E402
from needle_mj.geometry import from_swing_twist_scalar  # noqa: E402
from needle_mj.seeding import as_seed_sequence, child, stream  # noqa: E402
from needle_mj.world import World  # noqa: E402
from needle_mj.simulator import Observation, Simulator  # noqa: E402

END_TARGET_PLANE = "target_plane"
END_INSERTION_LIMIT = "insertion_limit"
END_TIME_LIMIT = "time_limit"

_Pos = Annotated[float, Field(gt=0, allow_inf_nan=False)]


class EpisodePlan(NamedTuple):
    """An episode before it starts: its seed, a fixed target (3,) m or None, its difficulty."""

    seed: np.random.SeedSequence
    target: np.ndarray | None
    difficulty: float


class SteerConfig(BaseModel):
    """Options of the steering environment (SI units).

    tissue: preset name or preset .toml path. n_links: needle links (None: the default).
    estimator: a registered estimator name (built-in or plugin) run in the loop, or None
        (the observations then hold only what the 5-DOF sensor and encoders give).
    model_dir: its model directory (lstm weights; the EKF's tuned Q).
    curriculum: difficulty of episode k's target, curriculum[min(k, len − 1)] in [0, 1]
        (the lateral offset's scale); empty: 1 for every episode.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    tissue: str = "gelatin"
    n_links: Annotated[int, Field(ge=2, le=512)] | None = None
    estimator: str | None = "oracle"
    model_dir: str | None = None
    max_insert_speed_m_per_s: _Pos = 2 * C.INSERTION_SPEED_M_PER_S
    max_roll_speed_rad_per_s: _Pos = C.ROLL_SPEED_RAD_PER_S
    max_insertion_m: _Pos = 0.12
    time_limit_s: _Pos = 40.0
    reward_scale_m: _Pos = 1e-3
    final_error_weight: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 1.0
    curriculum: tuple[Annotated[float, Field(ge=0, le=1)], ...] = ()
    curvature_margin_sigmas: Annotated[float, Field(ge=0, le=10)] = 2.0

    def simulator(self) -> Simulator:
        """A Simulator of the episode's world: the preset with the paper's needle (or `n_links` links)."""
        needle = NeedleParams(n_links=self.n_links) if self.n_links is not None else None
        return World.of_tissue(self.tissue, needle=needle).simulator()

    def difficulty(self, episode: int) -> float:
        return 1.0 if not self.curriculum else float(self.curriculum[min(episode, len(self.curriculum) - 1)])

    @property
    def max_steps(self) -> int:
        return int(math.ceil(self.time_limit_s / C.CONTROL_PERIOD_S - 1e-9))


def build_estimator(cfg: SteerConfig, sim: Simulator) -> Estimator | None:
    """The estimator in the loop, told what `evaluate` tells it (`estimation.registry.
    estimator_options` on the episode's world): the tissue, needle, set-up and sensor, the
    tissue's nominal κ, and the gelatin-calibrated κ the paper's EKF assumes."""
    if cfg.estimator is None:
        return None
    from estimation.registry import calibrated_kappa_per_m, estimator_options, make_estimator

    world = replace(World.of_simulator(sim), kappa_calibrated_per_m=calibrated_kappa_per_m(cfg.model_dir))
    return make_estimator(cfg.estimator, model_dir=cfg.model_dir, **estimator_options(cfg.estimator, world))


def draw_target(sim: Simulator, episode_seed: np.random.SeedSequence, difficulty: float = 1.0,
                margin_sigmas: float = 2.0, lead_m: float | None = None) -> np.ndarray:
    """The target (3,) m of an episode: `control.targets.draw_target`, as `evaluate`'s trial
    targets, its lateral offset scaled by `difficulty`."""
    kappa = needle_curvature_floor_per_m(sim.preset, margin_sigmas)
    lead = C.INSERTION_SPEED_M_PER_S * math.pi / C.ROLL_SPEED_RAD_PER_S if lead_m is None else lead_m
    return draw_reachable_target(stream(episode_seed, "targets"), kappa, lead, difficulty=difficulty)


def observation_keys(with_estimate: bool) -> dict[str, tuple[int, ...]]:
    keys = {"position_m": (3,), "axis": (3,), "alpha_rad": (1,), "alpha_sincos": (2,), "insert_len_m": (1,),
            "target_swing_m": (3,)}
    if with_estimate:
        keys |= {"roll_estimate_sincos": (2,), "target_tip_m": (3,)}
    return keys


def observe(obs: Observation, target: np.ndarray, estimate: Estimate | None) -> collections.OrderedDict:
    """The observation dict (see the module docstring) of one simulator observation."""
    p, eta = obs.sensor5.position_m, obs.sensor5.axis
    d = target - p
    S = from_swing_twist_scalar(eta, 0.0)
    out = collections.OrderedDict(
        position_m=np.array(p, dtype=float),
        axis=np.array(eta, dtype=float),
        alpha_rad=np.array([obs.alpha_rad]),
        alpha_sincos=np.array([math.sin(obs.alpha_rad), math.cos(obs.alpha_rad)]),
        insert_len_m=np.array([obs.insert_len_m]),
        target_swing_m=S.T @ d,
    )
    if estimate is not None:
        out["roll_estimate_sincos"] = np.array([math.sin(estimate.theta_rad), math.cos(estimate.theta_rad)])
        out["target_tip_m"] = estimate.rotation.T @ (target - estimate.position_m)
    return out


def sliding_mode_action(observation: dict, insertion_speed_m_per_s: float = C.INSERTION_SPEED_M_PER_S,
                        roll_speed_rad_per_s: float = C.ROLL_SPEED_RAD_PER_S) -> np.ndarray:
    """Rucker et al.'s law on `target_tip_m` (needs an estimator in the loop): (u1, u_α) in
    physical units, u1 = λ1, u_α = λ2·sign(σ), σ = atan2(e_x, −e_y). Broadcasts over a
    leading batch dimension (a vector env's observations)."""
    e = np.asarray(observation["target_tip_m"], dtype=float)
    ua = roll_rate_command(sliding_variable(e), roll_speed_rad_per_s)
    return np.stack([np.full(np.shape(ua), insertion_speed_m_per_s), ua], -1)


# ------------------------------------------------------------------------------ dm_control
def checked_action(action: Any, shape: tuple[int, ...] = (2,)) -> np.ndarray:
    """`action` as a float array of exactly `shape` with finite entries, else a ValueError in one
    line: the one check of every form (dm_env, Gymnasium, the vector env), so that they accept
    and refuse the same actions. No reshape: (3,) or (2, 1) is a caller's bug, not a command."""
    try:
        a = np.asarray(action, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"action must be an array of shape {shape} of numbers, got {type(action).__name__} "
                         f"{str(action)[:60]!r}") from None
    if action is None or a.shape != shape:
        got = "None" if action is None else f"shape {a.shape}"
        raise ValueError(f"action must have shape {shape}, got {got}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action must be finite, got {a.tolist()}")
    return a


class NeedlePhysics(Physics):
    """dm_control Physics over a Simulator's MjModel/MjData; `step` is one control period.

    `command` holds (u1 m/s, u_α rad/s) for the next period (the task sets it); `last`
    is the Simulator's latest Observation. `timestep()` is the control period (25 ms), so
    dm_control's time limit counts control periods."""

    @classmethod
    def from_simulator(cls, sim: Simulator) -> "NeedlePhysics":
        phys = cls(mj_wrapper.MjData(sim.chain.data))
        phys.simulator = sim
        phys.command = (0.0, 0.0)
        phys.last = sim.observation if sim.tissue is not None else None
        return phys

    def timestep(self) -> float:
        return C.CONTROL_PERIOD_S

    def step(self, nstep: int = 1) -> None:
        with self.check_invalid_state():
            for _ in range(nstep):
                self.last = self.simulator.step(*self.command)

    def reset(self, keyframe_id=None) -> None:
        # the task's initialize_episode resets the Simulator (and with it this MjData)
        pass


class SteeringTask(control.Task):
    """The steering task on a `NeedlePhysics` (see the module docstring)."""

    def __init__(self, config: SteerConfig, seed: int | np.random.SeedSequence = 0,
                 estimator: Estimator | None = None):
        self.config = config
        self._proto = estimator
        self._est: Estimator | None = None
        self.reseed(seed)

    # -------------------------------------------------------------- episodes
    def reseed(self, seed: int | np.random.SeedSequence) -> None:
        """Episode k from now on uses child(seed, k)."""
        self._root = as_seed_sequence(seed)
        self.episode = 0
        self.pending: EpisodePlan | None = None

    def next_episode(self, target: np.ndarray | None = None, difficulty: float | None = None) -> EpisodePlan:
        """Plan the next episode (advances the episode counter); `initialize_episode` runs it.
        target: a fixed target (3,) m, else drawn; difficulty: overrides the curriculum."""
        ss = child(self._root, self.episode)
        d = self.config.difficulty(self.episode) if difficulty is None else float(difficulty)
        self.episode += 1
        self.pending = EpisodePlan(ss, None if target is None else np.asarray(target, dtype=float).reshape(3), d)
        return self.pending

    def plan_target(self, sim: Simulator, plan: EpisodePlan) -> np.ndarray:
        """The plan's target (3,) m: the fixed one, or drawn from the episode's seed."""
        if plan.target is not None:
            return plan.target
        return draw_target(sim, plan.seed, plan.difficulty, self.config.curvature_margin_sigmas)

    def start(self, sim: Simulator, obs: Observation, target: np.ndarray, seed: np.random.SeedSequence) -> None:
        """Begin an episode from the Simulator's first observation."""
        self.seed, self.target = seed, np.asarray(target, dtype=float).copy()
        if self._proto is None and self.config.estimator is not None:
            self._proto = build_estimator(self.config, sim)
        self._est = None if self._proto is None else self._proto.clone()
        self._needs6 = self._est is not None and self._est.needs_6dof
        # the reset carries the tracker's starting pose, as in the closed-loop runner
        self.estimate = None if self._est is None else self._est.reset(Measurement.from_observation(obs, True))
        self.obs = obs
        self.steps = 0
        self.distance_m = float(np.linalg.norm(obs.tip_position_m - self.target))
        self._progress = 0.0
        self.end: str | None = None
        self.collisions: set[int] = set()

    def initialize_episode(self, physics: NeedlePhysics) -> None:
        plan = self.pending if self.pending is not None else self.next_episode()
        self.pending = None
        sim = physics.simulator
        target = self.plan_target(sim, plan)
        obs = sim.reset(plan.seed, target=target)
        physics.last = obs
        physics.command = (0.0, 0.0)
        self.start(sim, obs, target, plan.seed)

    # -------------------------------------------------------------- stepping
    def clip(self, action: Sequence[float]) -> tuple[float, float]:
        a = checked_action(action)
        c = self.config
        u1, ua = a.tolist()
        return (min(max(u1, 0.0), c.max_insert_speed_m_per_s),
                min(max(ua, -c.max_roll_speed_rad_per_s), c.max_roll_speed_rad_per_s))

    def before_step(self, action, physics: NeedlePhysics) -> None:
        physics.command = self.clip(action)

    def after_step(self, physics: NeedlePhysics) -> None:
        self.advance(physics.last, physics.command[1])

    def advance(self, obs: Observation, u_roll_command: float | None = None) -> None:
        """Take the observation of the period just stepped (and the roll rate commanded for
        it, rad/s, which an EKF fed the commands reads): estimate, progress, ending."""
        self.obs = obs
        self.steps += 1
        if self._est is not None:
            self.estimate = self._est.update(Measurement.from_observation(obs, self._needs6, u_roll_command))
        d = float(np.linalg.norm(obs.tip_position_m - self.target))
        self._progress = self.distance_m - d
        self.distance_m = d
        self.collisions.update(obs.obstacle_contacts)
        ez = float(obs.tip_rotation[:, 2] @ (self.target - obs.tip_position_m))
        self.e_z_m = ez
        if ez <= 0.0:
            self.end = END_TARGET_PLANE
        elif obs.insert_len_m >= self.config.max_insertion_m - 1e-12:
            self.end = END_INSERTION_LIMIT
        elif self.steps >= self.config.max_steps:
            self.end = END_TIME_LIMIT

    @property
    def terminated(self) -> bool:
        return self.end in (END_TARGET_PLANE, END_INSERTION_LIMIT)

    @property
    def truncated(self) -> bool:
        return self.end == END_TIME_LIMIT

    def reward(self) -> float:
        c = self.config
        r = self._progress / c.reward_scale_m
        if self.end is not None:
            r -= c.final_error_weight * self.distance_m / c.reward_scale_m
        return float(r)

    def info(self) -> dict[str, Any]:
        return {"distance_m": self.distance_m, "steps": self.steps, "end": self.end, "episode_index": self.episode - 1,
                "target_m": self.target.copy(), "roll_rad": self.obs.roll_rad, "collisions": len(self.collisions)}

    # -------------------------------------------------------------- dm_control interface
    def get_observation(self, physics: NeedlePhysics) -> collections.OrderedDict:
        return observe(self.obs, self.target, self.estimate)

    def get_reward(self, physics: NeedlePhysics) -> float:
        return self.reward()

    def get_termination(self, physics: NeedlePhysics) -> float | None:
        return 0.0 if self.terminated else None

    def action_spec(self, physics: NeedlePhysics) -> specs.BoundedArray:
        c = self.config
        return specs.BoundedArray((2,), np.float64, minimum=[0.0, -c.max_roll_speed_rad_per_s],
                                  maximum=[c.max_insert_speed_m_per_s, c.max_roll_speed_rad_per_s],
                                  name="u_insert_m_per_s,u_roll_rad_per_s")

    def observation_spec(self, physics: NeedlePhysics) -> collections.OrderedDict:
        with_est = self.config.estimator is not None
        return collections.OrderedDict(
            (k, specs.Array(s, np.float64, name=k)) for k, s in observation_keys(with_est).items()
        )


def make_dm_env(config: SteerConfig | None = None, seed: int = 0, sim: Simulator | None = None,
                estimator: Estimator | None = None) -> control.Environment:
    """A dm_control Environment for steering. `sim` (built from the config if None) is the
    Simulator it steps; `estimator` overrides the config's estimator (an instance)."""
    config = config or SteerConfig()
    sim = sim or config.simulator()
    if estimator is None:
        estimator = build_estimator(config, sim)  # now, so a bad name or model fails here
    physics = NeedlePhysics.from_simulator(sim)
    task = SteeringTask(config, seed, estimator)
    return control.Environment(physics, task, time_limit=config.time_limit_s, n_sub_steps=1)


__all__ = [
    "END_INSERTION_LIMIT", "END_TARGET_PLANE", "END_TIME_LIMIT", "EpisodePlan", "NeedlePhysics", "SteerConfig", "SteeringTask",
    "build_estimator", "checked_action", "draw_target", "make_dm_env", "observation_keys", "observe", "sliding_mode_action",
]
