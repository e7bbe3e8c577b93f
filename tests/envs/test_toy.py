"""The toy BC-MDP family: the single env, the batched per-task vector env and the scripted oracle."""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

import bcmdp  # noqa: F401  (registers the ids)
from bcmdp.envs.toy import ToyBCMDP, ToyVectorEnv, make_vector_env, oracle_action

TOY_IDS = ("bcmdp/Toy-v0", "bcmdp/Toy-ZS-v0")
SKILLS = ("reach", "halfway", "mirror")
COLOURS = ("red", "green", "blue", "yellow")
ALL_TASKS = tuple(f"{s}-{c}" for s in SKILLS for c in COLOURS)
ZS_TEST = ("reach-yellow", "halfway-blue", "mirror-green")


def expected_target(state: np.ndarray, task: str) -> np.ndarray:
    """The target written out from the documented slot layout (independent of the env's own code)."""
    skill, colour = task.split("-")
    slot = {"red": 2, "green": 4, "blue": 6, "yellow": 8}[colour]
    marker, goal = state[slot : slot + 2], state[10:12]
    return {"reach": marker, "halfway": (marker + goal) / 2, "mirror": -marker}[skill]


def rollout(env: gym.Env, seed: int, steps: int, action_seed: int = 0) -> list:
    rng = np.random.default_rng(action_seed)
    obs, info = env.reset(seed=seed)
    out = [(obs["observation"].copy(), info["task"])]
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        out.append((obs["observation"].copy(), info["task"], reward, terminated, truncated))
        if terminated or truncated:
            obs, info = env.reset()
            out.append((obs["observation"].copy(), info["task"]))
    return out


@pytest.fixture(scope="module")
def toy_vec() -> ToyVectorEnv:
    return gym.make_vec("bcmdp/Toy-v0")


# --- single env -------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", TOY_IDS)
def test_gymnasium_check_env(env_id: str) -> None:
    env = gym.make(env_id, render_mode="rgb_array")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert not [str(w.message) for w in caught]


@pytest.mark.parametrize("env_id", TOY_IDS)
def test_sb3_check_env(env_id: str) -> None:
    import stable_baselines3.common.env_checker as sb3_checker

    env = gym.make(env_id)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sb3_checker.check_env(env, warn=True)
    assert not [str(w.message) for w in caught]


def test_default_observation_contract() -> None:
    env = gym.make("bcmdp/Toy-v0")
    space = env.observation_space
    assert isinstance(space, gym.spaces.Dict)
    assert set(space) == {"observation", "task_id", "embedding"}
    assert space["observation"].shape == (12,) and space["observation"].dtype == np.float64
    assert space["task_id"] == gym.spaces.Discrete(12)
    assert space["embedding"].dtype == np.float32 and space["embedding"].shape[0] > 1
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    assert env.spec.max_episode_steps == 50


def test_same_seed_same_trajectory_and_different_seeds_differ() -> None:
    a, b = gym.make("bcmdp/Toy-v0"), gym.make("bcmdp/Toy-v0")
    ra, rb = rollout(a, seed=5, steps=120), rollout(b, seed=5, steps=120)
    assert len(ra) == len(rb)
    for x, y in zip(ra, rb, strict=True):
        np.testing.assert_array_equal(x[0], y[0])
        assert x[1:] == y[1:]
    rc = rollout(b, seed=6, steps=120)
    assert not np.array_equal(ra[0][0], rc[0][0])
    assert [x[1] for x in ra] != [x[1] for x in rc] or not np.array_equal(ra[60][0], rc[60][0])
    # reseeding the same instance replays the stream, task choice included
    rd = rollout(a, seed=5, steps=120)
    assert [x[1] for x in ra] == [x[1] for x in rd]
    np.testing.assert_array_equal(np.stack([x[0] for x in ra]), np.stack([x[0] for x in rd]))


def test_observation_in_space_reward_and_success_semantics() -> None:
    env = gym.make("bcmdp/Toy-v0")
    rng = np.random.default_rng(1)
    obs, info = env.reset(seed=3)
    lengths, length = [], 0
    for t in range(600):
        assert env.observation_space.contains(obs), t
        assert set(info) >= {"task", "task_id", "description"}
        assert obs["task_id"] == info["task_id"] == ALL_TASKS.index(info["task"])
        target = expected_target(obs["observation"], info["task"])
        # saturating actions push the agent into the walls; the oracle drives it to the target
        action = np.sign(rng.normal(size=2)) * 3.0 if t % 100 < 50 else oracle_action(obs)
        action = action.astype(np.float32)
        before = obs["observation"][0:2].copy()
        obs, reward, terminated, truncated, info = env.step(action)
        length += 1
        agent = obs["observation"][0:2]
        np.testing.assert_allclose(agent, np.clip(before + 0.1 * np.clip(action.astype(float), -1, 1), -1, 1))
        distance = np.linalg.norm(agent - target)
        assert reward == pytest.approx(-distance)
        assert info["success"] == float(distance < 0.1)
        assert terminated is False
        if truncated:
            lengths.append(length)
            length = 0
            obs, info = env.reset()
    assert lengths == [50] * 12


def test_slots_matter_differently_per_task() -> None:
    """The same state gives different rewards under different tasks (the block structure)."""
    env = ToyBCMDP("Toy")
    env.reset(seed=0)
    rewards = {}
    for task in ALL_TASKS:
        env.reset(seed=11, options={"task": task})
        _, rewards[task], *_ = env.step(np.zeros(2, np.float32))
    assert len({round(r, 9) for r in rewards.values()}) == len(ALL_TASKS)


def test_pickle_round_trip_mid_episode() -> None:
    env = gym.make("bcmdp/Toy-v0")
    env.reset(seed=2)
    for _ in range(7):
        env.step(np.array([0.3, -0.7], np.float32))
    clone = pickle.loads(pickle.dumps(env))
    action = np.array([-0.2, 0.9], np.float32)
    for _ in range(60):  # across the time limit and the next reset
        o1, r1, te1, tr1, i1 = env.step(action)
        o2, r2, te2, tr2, i2 = clone.step(action)
        np.testing.assert_array_equal(o1["observation"], o2["observation"])
        np.testing.assert_array_equal(o1["embedding"], o2["embedding"])
        assert (r1, te1, tr1, i1) == (r2, te2, tr2, i2)
        if tr1:
            np.testing.assert_array_equal(env.reset()[0]["observation"], clone.reset()[0]["observation"])


def test_reset_task_option_and_unknown_task() -> None:
    env = gym.make("bcmdp/Toy-ZS-v0")  # trains on 9 tasks, but any task of the suite can be chosen
    for task in ("mirror-green", "reach-red"):
        obs, info = env.reset(seed=0, options={"task": task})
        assert info["task"] == task and obs["task_id"] == ALL_TASKS.index(task)
    with pytest.raises(ValueError, match="reach-red"):
        env.reset(options={"task": "reach-rde"})
    with pytest.raises(ValueError, match="task"):
        env.reset(options={"tsak": "reach-red"})


def test_round_robin_covers_all_tasks_and_uniform_samples() -> None:
    env = gym.make("bcmdp/Toy-v0")
    seen = [env.reset(seed=4 if i == 0 else None)[1]["task"] for i in range(24)]
    assert sorted(seen[:12]) == sorted(ALL_TASKS)
    assert seen[12:] == seen[:12]
    starts = {gym.make("bcmdp/Toy-v0").reset(seed=s)[1]["task"] for s in range(20)}
    assert len(starts) > 3  # the round-robin start is seeded
    uni = gym.make("bcmdp/Toy-v0", task_sampling="uniform")
    drawn = [uni.reset(seed=0 if i == 0 else None)[1]["task"] for i in range(200)]
    assert set(drawn) == set(ALL_TASKS) and drawn[:12] != seen[:12]
    with pytest.raises(ValueError, match="round-robin"):
        gym.make("bcmdp/Toy-v0", task_sampling="round_robin")


def test_single_task_and_goals_fixed() -> None:
    env = gym.make("bcmdp/Toy-v0", task="halfway-yellow")
    tasks = {env.reset(seed=None if i else 0)[1]["task"] for i in range(5)}
    assert tasks == {"halfway-yellow"}
    fixed = ToyBCMDP("Toy", task="mirror-red", goals="fixed")
    layouts = [fixed.reset(seed=1 if i == 0 else None)[0]["observation"] for i in range(3)]
    assert all(np.array_equal(layouts[0], x) for x in layouts)
    assert not np.array_equal(layouts[0], fixed.reset(seed=2)[0]["observation"])
    resample = ToyBCMDP("Toy", task="mirror-red")
    a, b = (resample.reset(seed=1 if i == 0 else None)[0]["observation"] for i in range(2))
    assert not np.array_equal(a, b)
    with pytest.raises(ValueError, match="fixed"):
        ToyBCMDP("Toy", goals="fixd")


def test_render_rgb_array() -> None:
    env = gym.make("bcmdp/Toy-v0", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    env.step(np.ones(2, np.float32))
    assert not np.array_equal(frame, env.render())
    with pytest.raises(ValueError, match="rgb_array"):
        ToyBCMDP("Toy", render_mode="human")


# --- vector env ---------------------------------------------------------------------------------------


def test_vector_one_sub_env_per_task(toy_vec: ToyVectorEnv) -> None:
    assert isinstance(toy_vec, ToyVectorEnv) and toy_vec.num_envs == 12
    assert toy_vec.tasks == ALL_TASKS
    single = gym.make("bcmdp/Toy-v0")
    assert toy_vec.single_observation_space == single.observation_space
    assert toy_vec.observation_space == batch_space(single.observation_space, 12)
    assert toy_vec.single_action_space == single.action_space
    assert toy_vec.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    obs, info = toy_vec.reset(seed=0)
    assert toy_vec.observation_space.contains(obs)
    np.testing.assert_array_equal(obs["task_id"], np.arange(12))
    assert list(info["task"]) == list(ALL_TASKS)


def test_vector_num_envs_multiple_and_errors() -> None:
    vec = gym.make_vec("bcmdp/Toy-v0", num_envs=24)
    assert vec.num_envs == 24 and vec.tasks == tuple(t for t in ALL_TASKS for _ in range(2))
    with pytest.raises(ValueError, match="multiple of 12"):
        gym.make_vec("bcmdp/Toy-v0", num_envs=5)
    with pytest.raises(ValueError, match="multiple of 9"):
        gym.make_vec("bcmdp/Toy-ZS-v0", num_envs=12)
    with pytest.raises(ValueError, match="async"):
        gym.make_vec("bcmdp/Toy-v0", vector_strategy="asnyc")
    assert gym.make_vec("bcmdp/Toy-v0", vector_strategy="async").num_envs == 12
    # the explicit Gymnasium modes still give copies of the task-sampling single env
    sync = gym.make_vec("bcmdp/Toy-v0", num_envs=3, vectorization_mode="sync")
    assert isinstance(sync, gym.vector.SyncVectorEnv) and sync.num_envs == 3


def test_vector_distinct_seed_streams_match_single_env() -> None:
    vec = make_vector_env("Toy", num_envs=24)
    obs, _ = vec.reset(seed=10)
    states = obs["observation"]
    assert len({s.tobytes() for s in states}) == 24  # copies of one task differ too
    np.testing.assert_array_equal(vec.reset(seed=10)[0]["observation"], states)
    assert not np.array_equal(vec.reset(seed=11)[0]["observation"], states)
    # sub-env i replays ToyBCMDP(task=tasks[i]) seeded with seed + i, across an autoreset
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(70, 24, 2)).astype(np.float32)
    vec_obs = [vec.reset(seed=10)[0]["observation"]]
    vec_rew = []
    for a in actions:
        o, r, *_ = vec.step(a)
        vec_obs.append(o["observation"])
        vec_rew.append(r)
    for i in (0, 7, 23):
        env = gym.make("bcmdp/Toy-v0", task=vec.tasks[i])
        o, _ = env.reset(seed=10 + i)
        np.testing.assert_array_equal(o["observation"], vec_obs[0][i])
        for t, a in enumerate(actions):
            if t == 50:  # the vector env's NEXT_STEP autoreset step
                o, _ = env.reset()
            else:
                o, r, *_ = env.step(a[i])
                assert r == vec_rew[t][i]
            np.testing.assert_array_equal(o["observation"], vec_obs[t + 1][i])


def test_vector_autoreset_next_step(toy_vec: ToyVectorEnv) -> None:
    obs, _ = toy_vec.reset(seed=1)
    zeros = np.zeros((12, 2), np.float32)
    for t in range(50):
        obs, rewards, terminated, truncated, info = toy_vec.step(zeros)
        assert not terminated.any()
        assert truncated.all() == (t == 49) and truncated.any() == (t == 49)
        assert info["success"].shape == (12,) and info["task_id"].shape == (12,)
    last = obs["observation"]
    obs, rewards, terminated, truncated, info = toy_vec.step(np.ones((12, 2), np.float32))
    assert not truncated.any() and not terminated.any()
    np.testing.assert_array_equal(rewards, 0.0)
    assert not info["_success"].any() and info["_task"].all()
    assert not np.isin(obs["observation"][:, 2:], last[:, 2:]).any()  # fresh layouts
    obs, rewards, *_ = toy_vec.step(np.ones((12, 2), np.float32))
    assert (rewards < 0).all()


def test_vector_autoreset_same_step_and_reset_mask() -> None:
    vec = make_vector_env("Toy-ZS", split="test", max_episode_steps=5, autoreset_mode="SameStep")
    assert vec.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    vec.reset(seed=0)
    for _ in range(4):
        obs, *_ = vec.step(np.zeros((3, 2), np.float32))
    before = obs["observation"]
    obs, rewards, terminated, truncated, info = vec.step(np.zeros((3, 2), np.float32))
    assert truncated.all() and info["_final_obs"].all()
    for i in range(3):
        np.testing.assert_array_equal(info["final_obs"][i]["observation"], before[i])
        assert info["final_info"]["task"][i] == vec.tasks[i]
    assert not np.array_equal(obs["observation"], before)
    obs, rewards, *_ = vec.step(np.zeros((3, 2), np.float32))
    assert (rewards < 0).all()
    # partial reset: only the masked sub-env changes
    mask = np.array([False, True, False])
    new, info = vec.reset(options={"reset_mask": mask})
    np.testing.assert_array_equal(new["observation"][~mask], obs["observation"][~mask])
    assert not np.array_equal(new["observation"][1], obs["observation"][1])
    with pytest.raises(RuntimeError, match="reset"):
        ToyVectorEnv("Toy").step(np.zeros((12, 2)))


def test_oracle_solves_every_task_and_random_does_not(toy_vec: ToyVectorEnv) -> None:
    first_hit = []

    def success_rate(policy, seeds=range(5)) -> np.ndarray:
        per_task = np.zeros(12)
        for seed in seeds:
            obs, _ = toy_vec.reset(seed=100 * seed)
            hit = np.zeros(12)
            when = np.full(12, 50)
            for t in range(50):
                obs, _, _, _, info = toy_vec.step(policy(obs))
                when[(info["success"] > 0) & (hit == 0)] = t
                hit = np.maximum(hit, info["success"])
            per_task += hit
            first_hit.append(when)
        return per_task / len(seeds)

    rng = np.random.default_rng(0)
    oracle = success_rate(oracle_action)
    oracle_first_hit = np.array(first_hit)
    random = success_rate(lambda obs: rng.uniform(-1, 1, size=(12, 2)))
    assert oracle.min() >= 0.95
    # it heads straight for the target at full speed: the farthest start (< 2.6 away) takes < 20 steps
    assert oracle_first_hit.max() < 20
    assert random.mean() <= 0.3 and oracle.mean() - random.mean() >= 0.6
    # the single-observation form gives the same action as the batched one
    obs, _ = toy_vec.reset(seed=0)
    one = {k: v[3] for k, v in obs.items()}
    np.testing.assert_array_equal(oracle_action(one), oracle_action(obs)[3])


def test_zero_shot_splits() -> None:
    train = gym.make_vec("bcmdp/Toy-ZS-v0")
    assert train.num_envs == 9 and not set(ZS_TEST) & set(train.tasks)
    test = gym.make_vec("bcmdp/Toy-ZS-v0", split="test")
    assert test.tasks == ZS_TEST and test.num_envs == 3
    obs, _ = test.reset(seed=0)
    np.testing.assert_array_equal(obs["task_id"], [ALL_TASKS.index(t) for t in ZS_TEST])
    assert test.single_observation_space["task_id"] == gym.spaces.Discrete(12)
    # held-out tasks are solvable from their context by the oracle
    hit = np.zeros(3)
    for _ in range(50):
        obs, _, _, _, info = test.step(oracle_action(obs))
        hit = np.maximum(hit, info["success"])
    assert hit.all()
    single = gym.make("bcmdp/Toy-ZS-v0")
    assert {single.reset(seed=None if i else 0)[1]["task"] for i in range(9)} == set(train.tasks)


def test_vector_pickle_round_trip_and_context_keys() -> None:
    vec = gym.make_vec("bcmdp/Toy-ZS-v0", context=("one_hot", "text"))
    obs, info = vec.reset(seed=3)
    assert set(obs) == {"observation", "one_hot", "text"} and vec.observation_space.contains(obs)
    assert obs["text"] == tuple(bcmdp.get_task(t).description for t in vec.tasks)
    assert list(info["description"]) == list(obs["text"])
    for _ in range(5):
        obs, *_ = vec.step(oracle_action(obs))  # the oracle reads the one-hot when there is no task_id
    clone = pickle.loads(pickle.dumps(vec))
    for _ in range(50):
        actions = oracle_action(obs)
        obs, r1, _, tr1, _ = vec.step(actions)
        o2, r2, _, tr2, _ = clone.step(actions)
        np.testing.assert_array_equal(obs["observation"], o2["observation"])
        np.testing.assert_array_equal(r1, r2)
        np.testing.assert_array_equal(tr1, tr2)
    with pytest.raises(KeyError, match="task_id"):
        oracle_action({"observation": obs["observation"]})


def test_descriptions_override_reaches_info_and_text() -> None:
    env = gym.make(
        "bcmdp/Toy-v0", context=("task_id", "text"), descriptions={"reach-red": "Go to the red dot."}
    )
    obs, info = env.reset(seed=0, options={"task": "reach-red"})
    assert obs["text"] == info["description"] == "Go to the red dot."
    obs, info = env.reset(options={"task": "reach-blue"})
    assert info["description"] == bcmdp.get_task("reach-blue").description


def test_variation_option_gives_fifty_deterministic_layouts() -> None:
    from bcmdp.envs.common import N_VARIATIONS
    from bcmdp.envs.toy import variation_layout

    env = ToyBCMDP("Toy", task="halfway-green")
    layouts = []
    for v in range(N_VARIATIONS):
        obs, info = env.reset(seed=v % 3, options={"variation": v})
        assert info["variation"] == v
        np.testing.assert_array_equal(obs["observation"], variation_layout("halfway-green", v))
        layouts.append(obs["observation"].tobytes())
    assert len(set(layouts)) == N_VARIATIONS
    # independent of the seed, the env's history, the goals mode and the suite
    fixed = ToyBCMDP("Toy-ZS", task="halfway-green", goals="fixed")
    fixed.reset(seed=123)
    np.testing.assert_array_equal(
        fixed.reset(options={"variation": 7})[0]["observation"], variation_layout("halfway-green", 7)
    )
    # no variation: a fresh layout, reported as -1; other tasks' variations differ
    assert env.reset(seed=0)[1]["variation"] == -1
    assert not np.array_equal(variation_layout("reach-red", 0), variation_layout("reach-green", 0))
    # the target is at least MIN_START_DISTANCE away at the start of every variation
    for v in range(N_VARIATIONS):
        state = variation_layout("mirror-blue", v)
        assert np.linalg.norm(state[0:2] - expected_target(state, "mirror-blue")) >= 0.3
    for bad in (50, -1, 2.5, True):
        with pytest.raises(ValueError, match="variation"):
            env.reset(options={"variation": bad})


def test_vector_variation_per_task_mapping_and_int() -> None:
    from bcmdp.envs.toy import variation_layout

    vec = make_vector_env("Toy", autoreset_mode=AutoresetMode.DISABLED)
    wanted = {task: i * 4 for i, task in enumerate(ALL_TASKS)}
    obs, info = vec.reset(seed=0, options={"variation": wanted})
    assert info["variation"].tolist() == [wanted[t] for t in vec.tasks]
    for i, task in enumerate(vec.tasks):
        np.testing.assert_array_equal(obs["observation"][i], variation_layout(task, wanted[task]))
    obs, info = vec.reset(options={"variation": 9})
    assert (info["variation"] == 9).all()
    _, _, _, _, step_info = vec.step(np.zeros((12, 2)))
    assert (step_info["variation"] == 9).all()
    # a partial mapping: listed tasks get theirs, the others a fresh draw; masked resets keep the rest
    obs, info = vec.reset(options={"variation": {"mirror-red": 3}})
    assert info["variation"].tolist() == [3 if t == "mirror-red" else -1 for t in vec.tasks]
    mask = np.array([t.startswith("reach") for t in vec.tasks])
    before = obs["observation"].copy()
    obs, info = vec.reset(options={"reset_mask": mask, "variation": 5})
    np.testing.assert_array_equal(obs["observation"][~mask], before[~mask])
    assert (np.asarray(info["variation"])[mask] == 5).all()
    # the single env with the same variation starts from the same state
    single = gym.make("bcmdp/Toy-v0", task=vec.tasks[2])
    np.testing.assert_array_equal(
        single.reset(options={"variation": 5})[0]["observation"], obs["observation"][2]
    )
    with pytest.raises(ValueError, match="variation"):
        vec.reset(options={"variation": {"reach-red": 77}})


def test_fixed_goals_follow_the_goal_seed_like_metaworld() -> None:
    from bcmdp.envs.common import fixed_variation
    from bcmdp.evaluation import variation_schedule

    envs = gym.make_vec("bcmdp/Toy-v0", num_envs=24, goals="fixed")
    _, info = envs.reset(seed=5)
    expected = variation_schedule(envs.task_ids, 1, 5, goals="fixed")[:, 0]
    np.testing.assert_array_equal(info["variation"], expected)
    np.testing.assert_array_equal(info["variation"][0::2], info["variation"][1::2])
    single = ToyBCMDP("Toy", task="mirror-red", goals="fixed")
    tid = single.suite.task_id("mirror-red")
    assert single.reset(seed=5)[1]["variation"] == fixed_variation(5, tid)
    assert single.reset(options={"goal_seed": 9})[1]["variation"] == fixed_variation(9, tid)
