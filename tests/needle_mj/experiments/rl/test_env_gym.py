"""Gymnasium's conventions for `needle_mj/Steer-v0` (needle_mj.experiments.rl.env_gym).

Truths checked: a plain `import needle_mj` registers the id (and its vector entry point) without
loading the environment modules, whether gymnasium is imported before it or after it (needle_mj
itself does not import gymnasium); `gym.make("needle_mj:needle_mj/Steer-v0")` works from a
fresh interpreter that imported nothing of needle-mj; `check_env` passes on what `gym.make`
builds, rendering included; `gym.make_vec` gives the native batched env, or a SyncVectorEnv; a
partial reset (`options={"reset_mask": m}`) starts new episodes for exactly the masked
insertions, bit for bit as single environments would, and leaves the others running.

Episodes are short (1 cm insertions, 2 s limit) so that every test takes seconds.
"""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import needle_mj
from needle_mj.experiments.rl.env import SteerConfig, make_dm_env
from needle_mj.experiments.rl.env_gym import ENV_ID, SteerEnv, SteerVectorEnv, from_action
from needle_mj.seeding import child

SHORT = dict(max_insertion_m=0.01, time_limit_s=2.0)


def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


def test_import_needle_mj_registers_the_id_by_name_only():
    r = _python(
        "import sys, gymnasium, needle_mj\n"
        "spec = gymnasium.spec('needle_mj/Steer-v0')\n"
        "print(spec.entry_point, spec.vector_entry_point)\n"
        # registering must not load the environment (dm_control, the experiment layer)
        "print(sorted(m for m in sys.modules if m.startswith(('needle_mj.experiments', 'dm_control'))))\n")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0] == "needle_mj.experiments.rl.env_gym:SteerEnv needle_mj.experiments.rl.env_gym:SteerVectorEnv"
    assert lines[1] == "[]"
    assert ENV_ID == needle_mj.GYM_ENV_ID == "needle_mj/Steer-v0"


def test_the_id_is_registered_when_gymnasium_is_imported_after_needle_mj():
    """`import needle_mj` does not import gymnasium (a pool worker or a command never needs it);
    the id is there as soon as gymnasium is, however it is imported."""
    for late in ("import gymnasium", "import gymnasium.envs.registration", "from gymnasium import make"):
        r = _python(
            "import sys, needle_mj\n"
            "print('gymnasium' in sys.modules)\n"
            f"{late}\n"
            "import gymnasium\n"
            "spec = gymnasium.spec('needle_mj/Steer-v0')\n"
            "print(spec.entry_point, spec.vector_entry_point, 'CartPole-v1' in gymnasium.registry)\n"
            "print(sorted(m for m in sys.modules if m.startswith(('needle_mj.experiments', 'dm_control'))))\n")
        assert r.returncode == 0, r.stderr
        assert r.stdout.splitlines() == [
            "False",
            "needle_mj.experiments.rl.env_gym:SteerEnv needle_mj.experiments.rl.env_gym:SteerVectorEnv True",
            "[]"], late


def test_gymnasium_module_prefix_form_works_without_importing_needle_mj():
    # Gymnasium 1.x's way to name a plugin's env: "module:id" imports the top-level package
    r = _python(
        "import sys, gymnasium as gym\n"
        "assert 'needle_mj' not in sys.modules\n"
        "env = gym.make('needle_mj:needle_mj/Steer-v0', estimator=None, max_insertion_m=0.01)\n"
        "obs, info = env.reset(seed=0)\n"
        "print(type(env.unwrapped).__name__, sorted(obs), info['episode_index'])\n")
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[0] == "SteerEnv"
    assert "'target_swing_m'" in r.stdout and "'target_tip_m'" not in r.stdout  # no estimator


@pytest.mark.parametrize("kwargs", [dict(estimator="oracle"), dict(estimator=None, render_mode="rgb_array")])
def test_check_env_passes_through_gym_make(kwargs):
    env = gym.make(ENV_ID, **SHORT, **kwargs)
    assert isinstance(env.unwrapped, SteerEnv) and env.unwrapped.spec.id == ENV_ID
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a checker warning fails the test too
        if "render_mode" not in kwargs:
            warnings.filterwarnings("ignore", message=".*render modes.*")  # "not checking render"
        check_env(env.unwrapped)
    # the wrappers gym.make adds (order enforcing, passive checker) pass an episode through
    obs, info = env.reset(seed=5)
    assert env.observation_space.contains(obs) and info["episode_index"] == 0
    done = False
    while not done:
        obs, reward, term, trunc, info = env.step(np.array([1.0, 0.3], np.float32))
        assert env.observation_space.contains(obs) and np.isfinite(reward)
        done = term or trunc
    assert info["end"] in ("target_plane", "insertion_limit", "time_limit")
    if "render_mode" in kwargs:
        img = env.render()
        assert img.dtype == np.uint8 and img.shape == (240, 320, 3) and img.std() > 0


def test_make_vec_gives_the_batched_env_or_a_sync_vector_env():
    venv = gym.make_vec(ENV_ID, num_envs=4, **SHORT)
    assert isinstance(venv, SteerVectorEnv) and venv.num_envs == 4 and venv.config.max_insertion_m == 0.01
    sync = gym.make_vec(ENV_ID, num_envs=4, vectorization_mode="sync", **SHORT)
    assert isinstance(sync, gym.vector.SyncVectorEnv)
    assert sync.single_observation_space == venv.single_observation_space
    assert sync.single_action_space == venv.single_action_space
    # SyncVectorEnv seeds sub-env i with 7 + i: its first observations are those of SteerEnvs
    obs_s, _ = sync.reset(seed=7)
    firsts = [SteerEnv(**SHORT).reset(seed=7 + i)[0] for i in range(4)]
    for k in obs_s:
        assert np.array_equal(obs_s[k], np.stack([f[k] for f in firsts]))
    obs_b, _ = venv.reset(seed=7)
    assert venv.observation_space.contains(obs_b) and venv.batched.all()
    venv.close()
    sync.close()


def _actions(n: int, steps: int) -> np.ndarray:
    return np.random.default_rng(0).uniform(-1, 1, (steps, n, 2)).astype(np.float32)


def test_partial_reset_of_the_batched_env_matches_single_envs():
    """6 insertions, batched; after 8 steps insertions 1 and 4 are reset (4 stay batched), after
    8 more insertion 2 too (3 left: below MIN_BATCH, so the rest leave the batch). Every
    observation must equal single dm_control environments driven the same way."""
    n, seed = 6, 11
    venv = SteerVectorEnv(n, estimator="oracle", **SHORT)
    singles = [make_dm_env(SteerConfig(estimator="oracle", **SHORT), seed=child(seed, i)) for i in range(n)]
    ts = [e.reset() for e in singles]
    obs, _ = venv.reset(seed=seed)
    assert venv.batched.all()
    acts = _actions(n, 24)
    masks = {8: np.isin(np.arange(n), [1, 4]), 16: np.isin(np.arange(n), [2])}
    episodes = np.zeros(n, dtype=int)
    for k in range(24):
        if k in masks:
            obs, info = venv.reset(options={"reset_mask": masks[k]})
            episodes += masks[k]
            for i in np.flatnonzero(masks[k]):
                ts[i] = singles[i].reset()  # its next episode, as a full env would
            assert np.array_equal(info["episode_index"], episodes)
            assert np.array_equal(info["steps"][masks[k]], np.zeros(masks[k].sum()))
            if k == 8:
                assert venv.batched.sum() == 4 and not venv.batched[[1, 4]].any()
            else:
                assert not venv.batched.any()
            for key, v in obs.items():
                for i in range(n):
                    assert np.array_equal(v[i], ts[i].observation[key]), (k, i, key)
        obs, rew, term, trunc, _ = venv.step(acts[k])
        # a 1 cm insertion takes longer than 24 periods: nothing ends, so nothing autoresets here
        assert not (term.any() or trunc.any())
        for i in range(n):
            ts[i] = singles[i].step(from_action(venv.config, acts[k, i]))
            for key, v in ts[i].observation.items():
                assert np.array_equal(obs[key][i], v), (k, i, key)
            assert rew[i] == ts[i].reward
    assert all(venv.mujoco_warnings(i) == {} for i in range(n))


def test_partial_reset_of_the_sync_vector_env_resets_only_the_mask():
    sync = gym.make_vec(ENV_ID, num_envs=3, vectorization_mode="sync", estimator="oracle", **SHORT)
    obs0, _ = sync.reset(seed=2)
    for a in _actions(3, 5):
        obs, *_ = sync.step(a)
    mask = np.array([False, True, False])
    obs2, info = sync.reset(options={"reset_mask": mask})
    assert info["episode_index"][1] == 1 and info["_episode_index"].tolist() == mask.tolist()
    for k in obs2:
        assert np.array_equal(obs2[k][~mask], obs[k][~mask])  # the others keep their state
    assert obs2["insert_len_m"][1, 0] == 0.0 and obs["insert_len_m"][1, 0] > 0.0
    sync.close()


def test_reset_mask_is_checked():
    venv = SteerVectorEnv(2, estimator=None, **SHORT)
    with pytest.raises(RuntimeError, match="without reset_mask"):
        venv.reset(options={"reset_mask": np.array([True, False])})
    venv.reset(seed=0)
    for bad in (np.array([1, 0]), np.array([True]), [True, False], np.array([False, False])):
        with pytest.raises(ValueError, match="reset_mask"):
            venv.reset(options={"reset_mask": bad})
    obs, info = venv.reset(options={"reset_mask": np.array([True, True])})  # all: a full reset
    assert info["episode_index"].tolist() == [1, 1]
