"""Meta-World specifics: fidelity to Meta-World, goals, seeding, keywords, every task, bad input."""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from metaworld.env_dict import ALL_V3_ENVIRONMENTS
from metaworld.types import Task
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import bcmdp  # noqa: F401
from bcmdp.envs.common import N_VARIATIONS
from bcmdp.envs.metaworld import scripted_action, state_space, variation_table
from bcmdp.suites import SUITES
from bcmdp.tasks import get_task


def _metaworld_env(env_name: str, variation: int):
    """Meta-World 3.1.1's own env of ``env_name`` on one of the shipped goal variations."""
    cls = ALL_V3_ENVIRONMENTS[env_name]
    ref = cls()
    rand_vec = variation_table()[env_name]["rand_vec"][variation]
    ref.set_task(
        Task(env_name, pickle.dumps({"env_cls": cls, "rand_vec": rand_vec, "partially_observable": False}))
    )
    return ref


@pytest.mark.parametrize(
    "task, dtype",
    [
        ("pick-place", np.float32),
        ("pick-place", np.float64),
        ("peg-unplug-side", np.float64),  # float64 cast to float32 differed by 0.085 here (issue 31)
        ("door-open", np.float16),
        ("box-close", np.longdouble),
    ],
    ids=lambda v: v if isinstance(v, str) else np.dtype(v).name,
)
def test_steps_match_metaworld_exactly(task, dtype):
    """Same goal variation and actions of any float dtype: bcmdp's observation, reward and every info
    value are Meta-World's, as values and as types (Meta-World steps in the action's dtype)."""
    env = gym.make("bcmdp/MT50-v0")
    obs, info = env.reset(seed=0, options={"task": task, "variation": 7})
    ref = _metaworld_env(get_task(task).env_name, 7)
    ref_obs, _ = ref.reset()
    np.testing.assert_array_equal(obs["observation"], ref_obs)
    actions = np.random.default_rng(0).uniform(-1, 1, (40, 4)).astype(dtype)
    for a in actions:
        obs, reward, *_, info = env.step(a)
        ref_obs, ref_reward, _, _, ref_info = ref.step(a)
        np.testing.assert_array_equal(obs["observation"], ref_obs)
        assert reward == ref_reward
        for key, value in ref_info.items():
            assert type(info[key]) is type(value) and info[key] == value, (key, info[key], value)


def test_shipped_variations_are_metaworlds_and_distinct():
    table = variation_table()
    assert list(table) == [get_task(t).env_name for t in SUITES["MT50"].tasks]
    for env_name, entry in table.items():
        assert entry["rand_vec"].shape[0] == N_VARIATIONS
        assert np.unique(entry["rand_vec"], axis=0).shape[0] == N_VARIATIONS, env_name


def test_state_space_contains_every_reset_observation():
    space = state_space(SUITES["MT50"].tasks)
    for env_name, entry in variation_table().items():
        for obs in entry["reset_obs"]:
            assert space.contains(obs), env_name


def test_observation_space_goal_bounds_are_not_metaworlds_zeros():
    space = state_space(SUITES["MT10"].tasks)
    assert np.all(space.high[36:39] > space.low[36:39])


@pytest.mark.parametrize("task", SUITES["MT50"].tasks)
def test_every_mt1_task_passes_gymnasiums_and_sb3s_checkers_without_a_warning(task):
    """Seven tasks have a goal coordinate shared by all 50 variations (assembly, box-close, the four
    plate-slides, soccer); their bounds must still differ, or both checkers warn "maximum and minimum
    values are equal". Every variation's reset observation stays inside the bounds."""
    env = gym.make("bcmdp/MT1-v0", task=task)
    space = env.observation_space["observation"]
    assert np.all(space.low < space.high)
    assert np.all(space.low.astype(np.float32) < space.high.astype(np.float32))
    assert all(space.contains(obs) for obs in variation_table()[get_task(task).env_name]["reset_obs"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # the object slots are unbounded on purpose (an object can be pushed anywhere): Gymnasium's
        # note on infinite bounds is the one warning left
        warnings.filterwarnings("ignore", message=r".*value is -?infinity\. This is probably too")
        check_env(env.unwrapped, skip_render_check=True)
        sb3_check_env(env, warn=True)
    env.close()


@pytest.mark.parametrize("task", ["reach", "drawer-open", "window-close", "button-press-topdown"])
def test_scripted_policy_succeeds_through_bcmdp(task):
    env = gym.make("bcmdp/MT10-v0", max_episode_steps=150)
    obs, _ = env.reset(seed=0, options={"task": task})
    success = False
    for _ in range(150):
        obs, _, _, truncated, info = env.step(scripted_action(task, obs["observation"]))
        success |= info["success"] > 0
    assert success and truncated


def test_goals_fixed_one_per_task_per_seed_and_resample_varies():
    fixed = gym.make("bcmdp/MT10-v0", goals="fixed")
    first = [fixed.reset(seed=11, options={"task": "reach"})[1]["variation"]]
    first += [fixed.reset(options={"task": "reach"})[1]["variation"] for _ in range(5)]
    assert len(set(first)) == 1
    assert fixed.reset(seed=11, options={"task": "reach"})[1]["variation"] == first[0]
    seeds = {fixed.reset(seed=s, options={"task": "reach"})[1]["variation"] for s in range(20)}
    assert len(seeds) > 5
    resample = gym.make("bcmdp/MT10-v0")
    resample.reset(seed=11)
    variations = {resample.reset(options={"task": "reach"})[1]["variation"] for _ in range(20)}
    assert len(variations) > 5


def test_reset_seed_is_honoured_and_task_sampling():
    env = gym.make("bcmdp/MT10-v0")
    seq = lambda seed: [env.reset(seed=seed)[1]["task"]] + [env.reset()[1]["task"] for _ in range(19)]  # noqa: E731
    a, b = seq(0), seq(0)
    assert a == b
    assert sorted(set(a)) == sorted(SUITES["MT10"].tasks)
    assert a[:10] == a[10:20]  # round-robin
    assert seq(1) != a
    uniform = gym.make("bcmdp/MT10-v0", task_sampling="uniform")
    uniform.reset(seed=0)
    draws = [uniform.reset()[1]["task"] for _ in range(30)]
    assert draws[:10] != draws[10:20]


def test_zero_shot_split_and_held_out_ids():
    suite = SUITES["MT10-ZS"]
    env = gym.make("bcmdp/MT10-ZS-v0")
    seen = {env.reset(seed=s)[1]["task"] for s in range(40)}
    assert seen == set(suite.split("train"))
    test_env = gym.make("bcmdp/MT10-ZS-v0", split="test")
    obs, info = test_env.reset(seed=0)
    assert info["task"] in ("drawer-open", "window-open")
    assert obs["task_id"] == suite.task_id(info["task"])


def test_max_episode_steps_and_longer_than_metaworld():
    env = gym.make("bcmdp/MT1-v0", task="reach", max_episode_steps=600)
    env.reset(seed=0)
    for t in range(600):
        *_, truncated, _ = env.step(env.action_space.sample())
        assert truncated == (t == 599)
    envs = gym.make_vec("bcmdp/MT10-v0", max_episode_steps=3)
    envs.reset(seed=0)
    for _ in range(3):
        *_, truncated, _ = envs.step(envs.action_space.sample())
    assert truncated.all()


def test_reward_versions_differ():
    rewards = {}
    for version in ("v1", "v2"):
        env = gym.make("bcmdp/MT1-v0", task="push", reward_version=version)
        env.reset(seed=0)
        rewards[version] = [env.step(np.full(4, 0.5, np.float32))[1] for _ in range(5)]
    assert rewards["v1"] != rewards["v2"]


def test_context_keys_one_hot_and_text():
    env = gym.make("bcmdp/MT10-v0", context=("task_id", "one_hot", "text"))
    obs, info = env.reset(seed=0)
    assert set(obs) == {"observation", "task_id", "one_hot", "text"}
    assert obs["one_hot"].argmax() == obs["task_id"]
    assert obs["text"] == info["description"] == get_task(info["task"]).description
    assert env.observation_space.contains(obs)


def test_descriptions_override_changes_text_and_embedding(tmp_path):
    base = gym.make("bcmdp/MT10-v0")
    custom = gym.make(
        "bcmdp/MT10-v0",
        descriptions={"reach": "Touch the red ball with the gripper."},
        embedding_cache_dir=str(tmp_path),
    )
    o1, i1 = base.reset(seed=0, options={"task": "reach"})
    o2, i2 = custom.reset(seed=0, options={"task": "reach"})
    assert i2["description"] == "Touch the red ball with the gripper."
    assert not np.allclose(o1["embedding"], o2["embedding"])
    o3, _ = base.reset(seed=0, options={"task": "push"})
    o4, _ = custom.reset(seed=0, options={"task": "push"})
    np.testing.assert_allclose(o3["embedding"], o4["embedding"], atol=1e-5)


def test_render_rgb_array_offscreen():
    env = gym.make("bcmdp/MT1-v0", task="reach", render_mode="rgb_array", width=64, height=48)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8 and frame.std() > 1


def test_vector_env_copies_distinct_seed_streams_and_async():
    envs = gym.make_vec("bcmdp/MT10-v0", num_envs=20)
    _, info = envs.reset(seed=0)
    assert list(info["task"][::2]) == list(SUITES["MT10"].tasks)
    v = info["variation"]
    assert sum(v[0::2] != v[1::2]) >= 7  # copies of a task draw their own goals
    envs.close()
    a = gym.make_vec("bcmdp/MT10-ZS-v0", split="test", vector_strategy="async")
    s = gym.make_vec("bcmdp/MT10-ZS-v0", split="test")
    oa, _ = a.reset(seed=5)
    os_, _ = s.reset(seed=5)
    np.testing.assert_array_equal(oa["observation"], os_["observation"])
    act = np.zeros((2, 4), np.float32)
    np.testing.assert_array_equal(a.step(act)[0]["observation"], s.step(act)[0]["observation"])
    a.close()
    s.close()


def test_every_metaworld_task_builds_steps_and_pickles():
    envs = gym.make_vec("bcmdp/MT50-v0")
    obs, info = envs.reset(seed=0)
    assert list(info["task"]) == list(SUITES["MT50"].tasks)
    for _ in range(3):
        obs, reward, *_ = envs.step(envs.action_space.sample())
        assert envs.observation_space.contains(obs)
        assert np.isfinite(reward).all()
    for sub in envs.envs[::7]:
        clone = pickle.loads(pickle.dumps(sub))
        a = np.full(4, 0.3, np.float32)
        np.testing.assert_array_equal(sub.step(a)[0]["observation"], clone.step(a)[0]["observation"])
    envs.close()


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        ({"split": "tset"}, "did you mean 'test'"),
        ({"task": "drawer-opn"}, "did you mean 'drawer-open'"),
        ({"context": ("task_id", "embeding")}, "did you mean 'embedding'"),
        ({"descriptions": {"drawer-opn": "x"}}, "did you mean 'drawer-open'"),
        ({"goals": "fix"}, "did you mean 'fixed'"),
        ({"task_sampling": "roundrobin"}, "did you mean 'round-robin'"),
    ],
)
def test_bad_input_names_the_closest_value(kwargs, fragment):
    with pytest.raises(ValueError, match=fragment):
        gym.make("bcmdp/MT10-ZS-v0", **kwargs)


def test_bad_reset_options_and_num_envs():
    env = gym.make("bcmdp/MT10-v0")
    with pytest.raises(ValueError, match="did you mean 'reach'"):
        env.reset(options={"task": "reahc"})
    with pytest.raises(ValueError, match="variation"):
        env.reset(options={"variation": 50})
    with pytest.raises(ValueError, match="multiple of 10"):
        gym.make_vec("bcmdp/MT10-v0", num_envs=15)
    with pytest.raises(ValueError, match="task="):
        gym.make("bcmdp/MT1-v0")


def test_rng_state_round_trip_continues_exactly():
    import json

    env = gym.make("bcmdp/MT10-v0", goals="fixed")
    env.reset(seed=3)
    state = json.loads(json.dumps(env.unwrapped.get_rng_state()))
    expected = [env.reset()[1] for _ in range(4)]
    other = gym.make("bcmdp/MT10-v0", goals="fixed")
    other.reset(seed=99)
    other.unwrapped.set_rng_state(state)
    got = [other.reset()[1] for _ in range(4)]
    assert [(i["task"], i["variation"]) for i in got] == [(i["task"], i["variation"]) for i in expected]


def test_vector_env_fixed_goals_are_the_care_protocols_and_shared_by_copies():
    from bcmdp.evaluation import variation_schedule

    envs = gym.make_vec("bcmdp/MT10-v0", num_envs=20, goals="fixed")
    _, info = envs.reset(seed=7)
    expected = variation_schedule(envs.task_ids, 1, 7, goals="fixed")[:, 0]
    np.testing.assert_array_equal(info["variation"], expected)
    np.testing.assert_array_equal(info["variation"][0::2], info["variation"][1::2])
    _, again = envs.reset()
    np.testing.assert_array_equal(again["variation"], expected)  # fixed until the next seed
    envs.close()


def test_per_task_vector_env_type_and_async_exact_rng_state():
    import json

    from bcmdp.envs.common import AsyncPerTaskVectorEnv, SyncPerTaskVectorEnv

    sync = gym.make_vec("bcmdp/MT10-ZS-v0", split="test")
    asyn = gym.make_vec("bcmdp/MT10-ZS-v0", split="test", vector_strategy="async")
    assert isinstance(sync, SyncPerTaskVectorEnv) and isinstance(asyn, AsyncPerTaskVectorEnv)
    assert sync.tasks == asyn.tasks == ("drawer-open", "window-open")
    sync.reset(seed=3)
    asyn.reset(seed=11)
    state = json.loads(json.dumps(sync.get_rng_state()))
    asyn.set_rng_state(state)  # set in the worker processes
    assert asyn.get_rng_state() == state
    assert [sync.reset()[1]["variation"].tolist() for _ in range(3)] == [
        asyn.reset()[1]["variation"].tolist() for _ in range(3)
    ]
    with pytest.raises(ValueError, match="expected 2 sub-env states"):
        asyn.set_rng_state(state[:1])
    sync.close()
    asyn.close()


@pytest.mark.parametrize("strategy", ["sync", "async"])
def test_vector_env_refuses_non_finite_and_misshaped_actions_before_stepping(strategy):
    envs = gym.make_vec("bcmdp/MT10-ZS-v0", split="test", vector_strategy=strategy)
    obs, _ = envs.reset(seed=0)
    bad = np.zeros((2, 4), np.float32)
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match="sub-env 1 is not finite"):
        envs.step(bad)
    with pytest.raises(ValueError, match="transposed"):
        envs.step(np.zeros((4, 2), np.float32))
    with pytest.raises(ValueError, match=r"shape \(2, 4\)"):
        envs.step(np.zeros(8, np.float32))
    # nothing moved: the next good step continues from the reset state
    reference = gym.make_vec("bcmdp/MT10-ZS-v0", split="test")
    reference.reset(seed=0)
    good = np.full((2, 4), 0.5, np.float32)
    np.testing.assert_array_equal(envs.step(good)[0]["observation"], reference.step(good)[0]["observation"])
    envs.close()
    reference.close()


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_single_env_refuses_non_finite_actions(value):
    env = gym.make("bcmdp/MT1-v0", task="drawer-close")
    env.reset(seed=0)
    action = np.zeros(4, np.float32)
    action[0] = value
    with pytest.raises(ValueError, match="not finite"):
        env.step(action)
    obs, reward, *_, info = env.step(np.zeros(4, np.float32))
    assert info["success"] == 0.0 and reward < 10  # no silent reset into a "solved" state


def _same_infos(a: dict, b: dict) -> bool:
    if list(a) != list(b):
        return False
    for key in a:
        x, y = a[key], b[key]
        if isinstance(x, dict):
            if not (isinstance(y, dict) and _same_infos(x, y)):
                return False
        elif not (type(x) is type(y) and x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y)):
            return False
    return True


def test_vector_info_assembly_equals_gymnasiums():
    """The sync vector env's faster ``_add_info`` builds what Gymnasium's builds: the same keys in the same
    order, the same dtypes and values and masks, for real Meta-World step and reset infos and for every
    kind of value Gymnasium distinguishes (Python and NumPy scalars, arrays, objects, nested dicts,
    final_obs), including keys that only some sub-envs report."""
    from gymnasium.vector import VectorEnv

    envs = gym.make_vec("bcmdp/MT10-v0")
    envs.reset(seed=0)
    singles = [env.step(env.action_space.sample()) for env in envs.envs]
    infos = [step[4] for step in singles]
    resets = [env.reset(seed=1)[1] for env in envs.envs]
    odd = [
        {"n": 3, "f": 0.5, "b": True, "x": np.float32(1.5), "v": np.arange(3.0), "s": "text", "d": {"k": 1}},
        {"n": 4, "only_second": np.int64(7), "final_obs": {"observation": np.zeros(2)}},
    ] + [{"s": str(i)} for i in range(8)]
    for batch in (infos, resets, odd):
        ours: dict = {}
        theirs: dict = {}
        for i, info in enumerate(batch):
            ours = envs._add_info(ours, info, i)
            theirs = VectorEnv._add_info(envs, theirs, info, i)
        assert _same_infos(ours, theirs)
    _, _, _, _, stepped = envs.step(np.zeros((10, 4), np.float32))
    assert {"success", "_success", "task", "raw_reward"} <= set(stepped) and stepped["success"].shape == (10,)
    envs.close()
