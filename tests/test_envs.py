"""Registry-driven checks: every bcmdp id through gymnasium.make and gymnasium.make_vec."""

from __future__ import annotations

import pickle
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import bcmdp
from bcmdp.registration import all_ids

IDS = sorted(all_ids())
KWARGS = {"bcmdp/MT1-v0": {"task": "reach"}}


def make(env_id: str, **kwargs) -> gym.Env:
    return gym.make(env_id, **{**KWARGS.get(env_id, {}), **kwargs})


def rollout(env: gym.Env, seed: int, steps: int) -> list:
    env.action_space.seed(seed)
    obs, info = env.reset(seed=seed)
    out = [(obs, info["task"])]
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        out.append((obs, reward, terminated, truncated, info["task"], info["success"]))
        if terminated or truncated:
            obs, info = env.reset()
            out.append((obs, info["task"]))
    return out


def assert_same(a, b) -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            assert_same(a[k], b[k])
    elif isinstance(a, tuple | list):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert_same(x, y)
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b)
    else:
        assert a == b


@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_check_env(env_id):
    env = make(env_id)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("env_id", IDS)
def test_sb3_check_env(env_id):
    env = make(env_id)
    sb3_check_env(env, warn=True)
    env.close()


@pytest.mark.parametrize("env_id", IDS)
def test_same_seed_same_trajectory_and_observations_in_space(env_id):
    a, b = make(env_id), make(env_id)
    ra, rb = rollout(a, seed=3, steps=60), rollout(b, seed=3, steps=60)
    assert_same(ra, rb)
    for entry in ra:
        assert a.observation_space.contains(entry[0]), entry[0]
    rc = rollout(make(env_id), seed=4, steps=5)
    assert not np.array_equal(ra[0][0]["observation"], rc[0][0]["observation"]) or ra[0][1] != rc[0][1]


@pytest.mark.parametrize("env_id", IDS)
def test_pickle_round_trip_mid_episode(env_id):
    env = make(env_id)
    env.reset(seed=1)
    for _ in range(7):
        env.step(env.action_space.sample())
    clone = pickle.loads(pickle.dumps(env))
    action = env.action_space.sample()
    assert_same(env.step(action), clone.step(action))
    assert_same(env.reset(seed=5), clone.reset(seed=5))


@pytest.mark.parametrize("env_id", IDS)
def test_make_vec_one_sub_env_per_task(env_id):
    envs = gym.make_vec(env_id, **KWARGS.get(env_id, {}))
    obs, info = envs.reset(seed=0)
    expected = bcmdp.get_suite(all_ids()[env_id], **KWARGS.get(env_id, {}))
    tasks = expected.split(expected.default_split)
    assert envs.num_envs == len(tasks)
    assert list(info["task"]) == list(tasks)
    np.testing.assert_array_equal(obs["task_id"], [expected.task_id(t) for t in tasks])
    assert envs.observation_space.contains(obs)
    obs, *_ = envs.step(envs.action_space.sample())
    assert envs.observation_space.contains(obs)
    envs.close()


def test_import_bcmdp_loads_neither_mujoco_nor_torch():
    code = (
        "import sys, gymnasium as gym, bcmdp\n"
        "assert 'bcmdp/MT10-v0' in gym.registry\n"
        "bad = [m for m in ('mujoco', 'metaworld', 'torch', 'transformers') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_spec_serialises():
    env = gym.make("bcmdp/MT10-ZS-v0", split="test")
    assert "MT10-ZS" in env.spec.to_json()
    assert env.spec.max_episode_steps == 500
