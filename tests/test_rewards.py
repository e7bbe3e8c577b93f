"""The opt-in reward normaliser (the CARE release's semantics), info["raw_reward"] and env.settings."""

from __future__ import annotations

import json
import math
import pickle

import gymnasium as gym
import numpy as np
import pytest

import bcmdp  # noqa: F401  (registers the ids)
from bcmdp.envs.common import RewardNormalizer
from bcmdp.evaluation import evaluate
from bcmdp.registration import all_ids

IDS = sorted(all_ids())
KWARGS = {"bcmdp/MT1-v0": {"task": "reach"}}
SETTINGS_KEYS = {
    "family",
    "suite",
    "reward_version",
    "normalize_reward",
    "goals",
    "context",
    "descriptions",
    "descriptions_sha256",
    "embedding_model",
    "embedding_transform",
    "embedding_dim",
    "embedding_sha256",
}


def make(env_id: str, **kwargs) -> gym.Env:
    return gym.make(env_id, **{**KWARGS.get(env_id, {}), **kwargs})


class Reference:
    """The released wrapper's arithmetic, written out from the issue's figures: one (mean, var) per key."""

    def __init__(self) -> None:
        self.stats: dict[object, tuple[float, float]] = {}

    def __call__(self, key: object, r: float) -> float:
        mean, var = self.stats.get(key, (0.0, 1.0))
        mean = 0.999 * mean + 0.001 * r
        var = 0.999 * var + 0.001 * (r - mean) ** 2
        self.stats[key] = (mean, var)
        return r / (math.sqrt(var) + 1e-8)


def test_normaliser_arithmetic_is_the_released_one():
    rng = np.random.default_rng(0)
    rewards = rng.normal(3.0, 2.0, size=500)
    norm, ref = RewardNormalizer(2), Reference()
    for i, r in enumerate(rewards):
        assert norm(i % 2, float(r)) == ref(i % 2, float(r))
    assert norm.get_state() == {
        "mean": [ref.stats[0][0], ref.stats[1][0]],
        "var": [ref.stats[0][1], ref.stats[1][1]],
    }
    # batched streams give bit-identical results to one stream at a time
    batched, single = RewardNormalizer(3), [RewardNormalizer(1) for _ in range(3)]
    for row in rng.normal(size=(20, 3)):
        out = batched(np.arange(3), row)
        assert out.tolist() == [single[j](0, float(row[j])) for j in range(3)]


@pytest.mark.parametrize("env_id", IDS)
def test_each_task_is_normalised_on_its_own_and_raw_reward_is_the_simulators(env_id):
    """Same seed and actions with and without normalisation: the raw rewards and successes agree, and the
    normalised reward follows the released formula per task, across episodes and tasks."""
    steps = 10
    norm = make(env_id, normalize_reward=True, max_episode_steps=steps)
    plain = make(env_id, max_episode_steps=steps)
    ref = Reference()
    rng = np.random.default_rng(1)
    tasks = set()
    for episode in range(4):
        seed = 7 if episode == 0 else None
        _, info_n = norm.reset(seed=seed)
        _, info_p = plain.reset(seed=seed)
        assert info_n["task"] == info_p["task"]
        tasks.add(info_n["task"])
        for _ in range(steps):
            action = rng.uniform(-1, 1, size=norm.action_space.shape).astype(np.float32)
            _, r_n, _, _, info_n = norm.step(action)
            _, r_p, _, _, info_p = plain.step(action)
            assert info_n["raw_reward"] == info_p["raw_reward"] == r_p
            assert info_n["success"] == info_p["success"]
            assert r_n == ref(info_n["task"], r_p)
    assert len(tasks) > 1 or env_id == "bcmdp/MT1-v0"
    assert norm.unwrapped.settings["normalize_reward"] and not plain.unwrapped.settings["normalize_reward"]
    norm.close()
    plain.close()


def test_toy_vector_sub_envs_match_single_envs_with_normalisation():
    """Each sub-env has its own stream; a sub-env that autoresets on a step does not update it."""
    vec = gym.make_vec("bcmdp/Toy-ZS-v0", normalize_reward=True, max_episode_steps=5)
    singles = [
        gym.make("bcmdp/Toy-ZS-v0", task=t, normalize_reward=True, max_episode_steps=5) for t in vec.tasks
    ]
    vec.reset(seed=10)
    for i, env in enumerate(singles):
        env.reset(seed=10 + i)
    rng = np.random.default_rng(2)
    for _ in range(13):
        actions = rng.uniform(-1, 1, size=(vec.num_envs, 2)).astype(np.float32)
        _, rewards, _, _, info = vec.step(actions)
        for i, env in enumerate(singles):
            if not info["_raw_reward"][i]:  # this sub-env was reset instead of stepped
                assert rewards[i] == 0.0
                env.reset()
                continue
            _, r, _, _, single_info = env.step(actions[i])
            assert rewards[i] == r and info["raw_reward"][i] == single_info["raw_reward"]
    assert vec.settings == singles[0].unwrapped.settings


def test_metaworld_vector_env_normalises_each_sub_env():
    envs = gym.make_vec("bcmdp/MT10-v0", vector_strategy="sync", normalize_reward=True, max_episode_steps=4)
    ref = Reference()
    envs.reset(seed=0)
    rng = np.random.default_rng(3)
    for _ in range(7):  # crosses an autoreset
        _, rewards, _, _, info = envs.step(rng.uniform(-1, 1, size=(envs.num_envs, 4)).astype(np.float32))
        stepped = info.get("_raw_reward", np.zeros(envs.num_envs, dtype=bool))
        for i in range(envs.num_envs):
            if stepped[i]:
                assert rewards[i] == ref(i, float(info["raw_reward"][i]))
            else:
                assert rewards[i] == 0.0
    assert envs.settings["normalize_reward"] and envs.settings["family"] == "metaworld"
    envs.close()


def _steps(env: gym.Env, actions: np.ndarray) -> list[float]:
    out = []
    for a in actions:
        _, r, terminated, truncated, _ = env.step(a)
        out.append(r)
        assert not (terminated or truncated)
    return out


@pytest.mark.parametrize("env_id", ["bcmdp/Toy-v0", "bcmdp/MT10-v0"])
def test_resume_state_carries_the_normaliser_exactly(env_id):
    a = make(env_id, normalize_reward=True, max_episode_steps=50)
    rng = np.random.default_rng(4)
    _, info = a.reset(seed=3)
    _steps(a, rng.uniform(-1, 1, size=(20,) + a.action_space.shape).astype(np.float32))
    again = {"task": info["task"]}  # continue on the task whose statistics have moved
    state = json.loads(json.dumps(a.unwrapped.get_resume_state()))
    assert state["reward_normalizer"]["mean"] != [0.0] * len(state["reward_normalizer"]["mean"])
    b = make(env_id, normalize_reward=True, max_episode_steps=50)
    b.reset(seed=99)
    b.unwrapped.set_resume_state(state)
    fresh = make(env_id, normalize_reward=True, max_episode_steps=50)
    fresh.reset(seed=99)
    n = len(state["reward_normalizer"]["mean"])
    fresh.unwrapped.set_resume_state({**state, "reward_normalizer": {"mean": [0.0] * n, "var": [1.0] * n}})
    actions = rng.uniform(-1, 1, size=(10,) + a.action_space.shape).astype(np.float32)
    oa, ia = a.reset(options=again)
    ob, ib = b.reset(options=again)
    fresh.reset(options=again)
    np.testing.assert_array_equal(oa["observation"], ob["observation"])
    ra, rb, rf = _steps(a, actions), _steps(b, actions), _steps(fresh, actions)
    assert ra == rb
    assert ra != rf  # the statistics matter: without them the rewards differ
    # the old method names still work
    assert b.unwrapped.get_rng_state() == b.unwrapped.get_resume_state()


@pytest.mark.parametrize("env_id", ["bcmdp/Toy-v0", "bcmdp/MT10-v0"])
def test_pickling_mid_episode_keeps_the_normaliser(env_id):
    env = make(env_id, normalize_reward=True)
    rng = np.random.default_rng(5)
    env.reset(seed=1)
    _steps(env, rng.uniform(-1, 1, size=(15,) + env.action_space.shape).astype(np.float32))
    clone = pickle.loads(pickle.dumps(env))
    actions = rng.uniform(-1, 1, size=(10,) + env.action_space.shape).astype(np.float32)
    assert _steps(env, actions) == _steps(clone, actions)
    assert clone.unwrapped.settings == env.unwrapped.settings


def test_toy_vector_resume_state_carries_each_sub_envs_normaliser():
    kw = dict(normalize_reward=True, autoreset_mode=gym.vector.AutoresetMode.DISABLED, max_episode_steps=20)
    a = gym.make_vec("bcmdp/Toy-v0", **kw)
    rng = np.random.default_rng(6)
    a.reset(seed=2)
    for _ in range(20):
        a.step(rng.uniform(-1, 1, size=(a.num_envs, 2)))
    state = json.loads(json.dumps(a.get_resume_state()))
    b = gym.make_vec("bcmdp/Toy-v0", **kw)
    b.reset(seed=50)
    b.set_resume_state(state)
    a.reset()
    b.reset()
    for _ in range(5):
        actions = rng.uniform(-1, 1, size=(a.num_envs, 2))
        np.testing.assert_array_equal(a.step(actions)[1], b.step(actions)[1])
    assert len({s["reward_normalizer"]["var"][0] for s in a.get_resume_state()}) == a.num_envs


def test_a_state_from_the_other_setting_is_refused():
    on, off = gym.make("bcmdp/Toy-v0", normalize_reward=True), gym.make("bcmdp/Toy-v0")
    on.reset(seed=0)
    off.reset(seed=0)
    with pytest.raises(ValueError, match="build the env with normalize_reward=True"):
        off.unwrapped.set_resume_state(on.unwrapped.get_resume_state())
    with pytest.raises(ValueError, match="build the env with normalize_reward=False"):
        on.unwrapped.set_resume_state(off.unwrapped.get_resume_state())
    old_format = {k: v for k, v in off.unwrapped.get_resume_state().items() if k != "reward_normalizer"}
    off.unwrapped.set_resume_state(old_format)  # states saved before the normaliser existed still load
    with pytest.raises(ValueError, match="normalize_reward=False"):
        on.unwrapped.set_resume_state(old_format)
    vec = gym.make_vec("bcmdp/Toy-v0", normalize_reward=True)
    with pytest.raises(ValueError, match="expected 1 of each"):
        vec.unwrapped.reward_normalizer.set_state({"mean": [0.0, 0.0], "var": [1.0, 1.0]}, [0])


@pytest.mark.parametrize("env_id", IDS)
def test_normalize_reward_must_be_a_bool(env_id):
    with pytest.raises(TypeError, match="normalize_reward must be True or False"):
        make(env_id, normalize_reward="yes")
    with pytest.raises(TypeError, match="normalize_reward must be True or False"):
        gym.make_vec(env_id, normalize_reward=1, **KWARGS.get(env_id, {}))


@pytest.mark.parametrize("env_id", IDS)
def test_settings_are_read_only_json_and_the_same_keys_everywhere(env_id):
    env = make(env_id, goals="fixed")
    settings = env.unwrapped.settings
    assert set(settings) == SETTINGS_KEYS
    loaded = json.loads(json.dumps(settings))
    assert loaded == {**settings, "context": list(settings["context"])}
    assert settings["goals"] == "fixed" and settings["normalize_reward"] is False
    assert settings["context"] == ("task_id", "embedding") and settings["descriptions"] == "bcmdp"
    assert settings["embedding_model"] == "all-MiniLM-L6-v2" and settings["embedding_dim"] == 384
    assert settings["reward_version"] == (None if "Toy" in env_id else "v2")
    for mutate in (
        lambda s: s.__setitem__("goals", "resample"),
        lambda s: s.update(goals="resample"),
        lambda s: s.pop("goals"),
        lambda s: s.clear(),
    ):
        with pytest.raises(TypeError, match="read-only"):
            mutate(settings)
    assert pickle.loads(pickle.dumps(settings)) == settings
    env.close()


def test_settings_tell_contexts_and_rewards_apart():
    base = make("bcmdp/MT10-v0").unwrapped.settings
    v1 = make("bcmdp/MT10-v0", reward_version="v1").unwrapped.settings
    paper = make("bcmdp/MT10-v0", descriptions="mtrl", embedding_model="mtrl-roberta").unwrapped.settings
    minilm_mtrl = make("bcmdp/MT10-v0", descriptions="mtrl").unwrapped.settings
    custom = make("bcmdp/MT10-v0", descriptions={"reach": "Touch the goal."}).unwrapped.settings
    assert v1["reward_version"] == "v1" and base["reward_version"] == "v2"
    assert paper["embedding_dim"] == 768 and paper["embedding_transform"] == "none"
    assert minilm_mtrl["descriptions_sha256"] == paper["descriptions_sha256"] != base["descriptions_sha256"]
    assert len({base["embedding_sha256"], paper["embedding_sha256"], minilm_mtrl["embedding_sha256"]}) == 3
    assert custom["descriptions"] == "custom" and custom["descriptions_sha256"] != base["descriptions_sha256"]
    no_embedding = make("bcmdp/MT10-v0", context="task_id").unwrapped.settings
    assert no_embedding["embedding_model"] is None and no_embedding["embedding_sha256"] is None


def test_evaluation_returns_are_raw_rewards_whatever_the_env_normalises():
    plain = evaluate("random", "bcmdp/Toy-v0", episodes_per_task=2, seed=0)
    normed = evaluate(
        "random", "bcmdp/Toy-v0", episodes_per_task=2, seed=0, env_kwargs={"normalize_reward": True}
    )
    assert [t["returns"] for t in plain["tasks"]] == [t["returns"] for t in normed["tasks"]]
    assert normed["env_kwargs"]["normalize_reward"] is True
    record = evaluate(
        "random", "bcmdp/Toy-v0", episodes_per_task=1, env_kwargs={"embedding_transform": "center"}
    )
    assert record["embedding_model"]["embedding_transform"] == "center"
