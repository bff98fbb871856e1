"""The steering environment: dm_control Physics/Task, Gymnasium `needle_mj/Steer-v0`, vector env.

Truths checked: the dm_control wrapper steps exactly the Simulator (bit-identical
observations for the same seed, target and commands); episode k of seed s is trial k of
`evaluate --seed s` (same target); the reward telescopes to (d₀ − 2·d_final)/scale; the
sliding-mode policy with the oracle's observation reaches the target; the vector env on
the batched simulator gives the same bits as single environments, across autoresets.
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from needle_mj.experiments.rl.env import (
    END_TARGET_PLANE,
    END_TIME_LIMIT,
    SteerConfig,
    make_dm_env,
    sliding_mode_action,
)
from needle_mj.experiments.rl.env_gym import ENV_ID, SteerEnv, SteerVectorEnv, from_action, to_action
from needle_mj.seeding import child
from needle_mj.simulator import Simulator


def test_check_env_passes_with_and_without_an_estimator():
    for est in ("oracle", None):
        env = SteerEnv(estimator=est)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no checker warning either (spec/render-mode note excepted)
            warnings.filterwarnings("ignore", message=".*render modes.*")
            check_env(env)
    assert ENV_ID in gym.registry
    env = gym.make(ENV_ID, estimator="rigid", tissue="brain")
    obs, _ = env.reset(seed=3)
    assert env.observation_space.contains(obs) and "target_tip_m" in obs
    # the module:id form registers on the fly; a bad estimator fails at construction
    assert gym.make("needle_mj.experiments.rl.env_gym:" + ENV_ID, estimator=None).unwrapped.config.estimator is None
    with pytest.raises(ValueError, match="unknown estimator"):
        SteerEnv(estimator="nope")
    with pytest.raises(ValueError, match="needs a trained model"):
        SteerEnv(estimator="lstm")
    with pytest.raises(RuntimeError, match="call reset"):
        SteerEnv(estimator=None).step(np.zeros(2, np.float32))


def test_actions_normalise_and_clip():
    cfg = SteerConfig()
    u = np.array([[0.005, -1.0], [0.0, np.pi * 2], [0.01, 0.0]])
    assert np.allclose(from_action(cfg, to_action(cfg, u)), u, atol=1e-6)
    assert np.allclose(from_action(cfg, [[5.0, -5.0]]), [[cfg.max_insert_speed_m_per_s, -cfg.max_roll_speed_rad_per_s]])


@pytest.mark.parametrize("action,fragment", [  # issue 24 (17): (3,) passed Steer-v0 silently, (1,), 0.0, None: IndexError
    (np.zeros(3), "action must have shape (2,), got shape (3,)"),
    (np.zeros(1), "action must have shape (2,), got shape (1,)"),
    (0.0, "action must have shape (2,), got shape ()"),
    (None, "action must have shape (2,), got None"),
    (np.zeros((2, 1)), "action must have shape (2,), got shape (2, 1)"),  # the dm form reshaped it into a command
    ([np.nan, 0.0], "action must be finite"),
    ("ab", "action must be an array of shape (2,) of numbers"),
])
def test_every_form_refuses_the_same_actions_with_one_clear_line(action, fragment):
    gym_env, dm = SteerEnv(estimator=None), make_dm_env(SteerConfig(estimator=None))
    gym_env.reset(seed=0)
    dm.reset()
    for step in (gym_env.step, dm.step):
        with pytest.raises(ValueError) as err:
            step(action)
        assert str(err.value).startswith(fragment) and "\n" not in str(err.value)
    gym_env.step(np.zeros(2, np.float32))  # the episode goes on: a refused action changed nothing
    venv = SteerVectorEnv(2, estimator=None)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must have shape \(2, 2\), got shape \(4,\)"):
        venv.step(np.zeros(4))


def test_seeding_is_deterministic():
    def rollout(env, seed, n=60):
        obs, info = env.reset(seed=seed)
        rng = np.random.default_rng(7)
        out = [np.concatenate(list(obs.values()))]
        rewards = []
        for _ in range(n):
            obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
            out.append(np.concatenate(list(obs.values())))
            rewards.append(r)
        return np.array(out), np.array(rewards), info["target_m"]

    a = rollout(SteerEnv(estimator="ekf"), 11)
    b = rollout(SteerEnv(estimator="ekf"), 11)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    env = SteerEnv(estimator="ekf")
    rollout(env, 12)
    c = rollout(env, 11)  # reset(seed) restarts the episode sequence
    assert all(np.array_equal(x, y) for x, y in zip(a, c))
    d = rollout(SteerEnv(estimator="ekf"), 12)
    assert not np.array_equal(a[2], d[2])


def test_episode_is_evaluate_trial_and_dm_physics_is_the_simulator():
    """Episode k of seed s has evaluate's trial-k target, and stepping through dm_control
    gives the bits of stepping the Simulator by hand with the same commands."""
    from needle_mj.experiments.pipeline.evaluate import EvaluateSpec, trial_setup

    spec = EvaluateSpec.create("gelatin", seed=5, n_trials=2, estimators=("oracle",), recordings=False, figures=False)
    env = make_dm_env(SteerConfig(estimator="oracle"), seed=5)
    env.reset()
    ts = env.reset()  # episode 1
    assert np.array_equal(env.task.target, trial_setup(spec, 1).target_m)
    cmds, obs = [], [env.task.obs]
    for _ in range(120):
        a = sliding_mode_action(ts.observation)
        cmds.append(env.task.clip(a))
        ts = env.step(a)
        obs.append(env.task.obs)
    # dm_control's named indexing reads the same MjData the Simulator steps
    sim_env = env.physics.simulator
    assert np.array_equal(env.physics.named.data.qpos[:], sim_env.chain.data.qpos)
    sim = Simulator("gelatin")
    ref = [sim.reset(child(5, 1), target=trial_setup(spec, 1).target_m)]
    ref += [sim.step(u1, ua) for u1, ua in cmds]
    for o, r in zip(obs, ref):
        assert np.array_equal(o.tip_position_m, r.tip_position_m) and o.alpha_rad == r.alpha_rad
        assert np.array_equal(o.sensor5.position_m, r.sensor5.position_m)


def test_sliding_mode_with_oracle_observation_reaches_the_target():
    env = SteerEnv(estimator="oracle")
    cfg = env.config
    for ep in range(3):
        obs, info = env.reset(seed=0) if ep == 0 else env.reset()
        d0 = info["distance_m"]
        total, done = 0.0, False
        while not done:
            obs, r, term, trunc, info = env.step(to_action(cfg, sliding_mode_action(obs)))
            total += r
            done = term or trunc
        assert term and info["end"] == END_TARGET_PLANE
        with pytest.raises(RuntimeError, match="call reset"):
            env.step(np.zeros(2, np.float32))
        # < 2 mm from the target (the oracle's 6-DOF noise and the 0.125 mm last step)
        assert info["distance_m"] < 2e-3, info
        # progress telescopes: Σ r = (d0 − d_final)/scale − d_final/scale
        assert total == pytest.approx((d0 - 2 * info["distance_m"]) / cfg.reward_scale_m, abs=1e-6)
        assert env.mujoco_warnings() == {}


def test_random_policy_has_no_mujoco_warnings_and_time_limit_truncates():
    env = SteerEnv(estimator=None, tissue="lung", time_limit_s=4.0)
    env.action_space.seed(0)
    obs, _ = env.reset(seed=2)
    steps = 0
    while True:
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        steps += 1
        assert env.observation_space.contains(obs)
        if term or trunc:
            break
    assert trunc and info["end"] == END_TIME_LIMIT and steps == 160
    assert env.mujoco_warnings() == {}


def test_curriculum_scales_the_lateral_offset():
    env = SteerEnv(estimator="rigid", curriculum=(0.0, 0.5, 1.0))
    _, i0 = env.reset(seed=4)
    _, i1 = env.reset()
    _, i2 = env.reset()
    full = make_dm_env(SteerConfig(estimator="rigid"), seed=4)
    t = []
    for _ in range(3):
        full.reset()
        t.append(full.task.target)
    assert np.array_equal(i0["target_m"], [0.0, 0.0, t[0][2]])
    assert np.allclose(i1["target_m"], [0.5 * t[1][0], 0.5 * t[1][1], t[1][2]], rtol=0, atol=1e-15)
    assert np.array_equal(i2["target_m"], t[2])
    _, fixed = env.reset(options={"target": [0.001, -0.002, 0.05]})
    assert np.array_equal(fixed["target_m"], [0.001, -0.002, 0.05])
    with pytest.raises(ValueError):
        SteerEnv(curriculum=(1.5,))


def test_vector_env_on_the_batch_equals_single_envs_across_autoresets():
    """6 insertions steered by the sliding mode: they end at different steps, so the run
    goes through batched stepping, a mix of batched and autoreset ones, and single ones."""
    n, seed = 6, 3
    cfg = dict(estimator="oracle")
    venv = SteerVectorEnv(n, **cfg)
    obs, _ = venv.reset(seed=seed)
    assert venv.observation_space.contains(obs)
    singles = [make_dm_env(SteerConfig(**cfg), seed=child(seed, i)) for i in range(n)]
    s_ts = [e.reset() for e in singles]
    ended = np.zeros(n, dtype=int)
    mixed = False
    for k in range(1500):
        a = to_action(venv.config, sliding_mode_action(obs))
        obs, rew, term, trunc, info = venv.step(a)
        mixed |= bool(venv.batched.any() and not venv.batched.all())
        for i, e in enumerate(singles):
            if s_ts[i].last():  # next-step autoreset, as the vector env does
                s_ts[i] = e.reset()
                r_ref, done_ref = 0.0, False
            else:
                s_ts[i] = e.step(from_action(venv.config, a[i]))
                r_ref, done_ref = s_ts[i].reward, s_ts[i].last()
            for key, v in s_ts[i].observation.items():
                assert np.array_equal(obs[key][i], v), (k, i, key)
            assert rew[i] == r_ref and (term[i] or trunc[i]) == done_ref
        ended += term | trunc
        if ended.min() >= 1 and k > 20:
            break
    assert ended.min() >= 1 and mixed
    assert np.all(info["distance_m"] >= 0)
    assert all(venv.mujoco_warnings(i) == {} for i in range(n))


def test_rgb_render_shows_the_needle_and_leaves_the_rollout_unchanged():
    def run(render: bool):
        env = SteerEnv(render_mode="rgb_array" if render else None, estimator="oracle")
        obs, _ = env.reset(seed=1)
        out, img = [], None
        for _ in range(80):
            obs, *_ = env.step(to_action(env.config, sliding_mode_action(obs)))
            out.append(obs["position_m"].copy())
            if render:
                img = env.render()
        return np.array(out), img

    try:
        plain, _ = run(False)
        drawn, img = run(True)
    except Exception as err:  # no OpenGL (EGL/OSMesa) on this machine
        if "gl" in type(err).__module__.lower() or "render" in str(err).lower() or "GL" in str(err):
            pytest.skip(f"no OpenGL context: {err}")
        raise
    assert np.array_equal(plain, drawn)
    assert img.shape == (240, 320, 3) and img.dtype == np.uint8
    # the links are drawn in colour against the grey background: some pixels are far from grey
    rgb = img.astype(int)
    assert (np.abs(rgb[..., 0] - rgb[..., 2]) > 40).sum() > 50


def test_lstm_in_the_loop_observes_its_own_estimate(tmp_path):
    """With estimator="lstm" the observation carries exactly what the LSTM estimates from
    the 5-DOF measurements of the episode, and the target in its estimated tip frame."""
    from estimation.base import Measurement
    from estimation.lstm import Architecture, LSTMEstimator
    from tests.estimation.test_onnx_export import random_model

    model = random_model(tmp_path / "model", Architecture(hidden_size=8, fc_size=5))
    env = SteerEnv(estimator="lstm", model_dir=str(model))
    ref = LSTMEstimator.from_model_dir(model)
    obs, _ = env.reset(seed=9)
    e = ref.reset(Measurement.from_observation(env.task.obs))
    rng = np.random.default_rng(1)
    for _ in range(40):
        assert np.array_equal(obs["roll_estimate_sincos"], [np.sin(e.theta_rad), np.cos(e.theta_rad)])
        assert np.allclose(obs["target_tip_m"], e.rotation.T @ (env.task.target - e.position_m), rtol=0, atol=1e-15)
        obs, *_ = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        e = ref.update(Measurement.from_observation(env.task.obs))
