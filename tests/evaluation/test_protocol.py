"""bcmdp.evaluation.protocol: the evaluation protocol, its presets, goal coverage and action checks."""

from __future__ import annotations

import json
import multiprocessing
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest

import bcmdp
from bcmdp.envs.common import N_VARIATIONS
from bcmdp.envs.toy import oracle_action, variation_layout
from bcmdp.evaluation import (
    PROTOCOLS,
    ActionClippedWarning,
    PolicyError,
    evaluate,
    variation_schedule,
)

TOY_ZS_TEST = ("reach-yellow", "halfway-blue", "mirror-green")


class StartRecorder:
    """A policy that remembers the state of every sub-env at the first step after each reset."""

    def __init__(self, inner=oracle_action) -> None:
        self.inner = inner
        self.starts: list[np.ndarray] = []
        self.resets = 0
        self._fresh = False

    def reset(self, mask: np.ndarray) -> None:
        assert mask.dtype == bool and mask.all()
        self.resets += 1
        self._fresh = True

    def __call__(self, obs):
        if self._fresh:
            self.starts.append(np.array(obs["observation"]))
            self._fresh = False
        return self.inner(obs)


# -- the protocol -------------------------------------------------------------------------------------


def test_random_scores_low_and_oracle_high_on_the_toy_suite() -> None:
    random = evaluate("random", "bcmdp/Toy-v0", seed=0)
    oracle = evaluate("oracle", "bcmdp/Toy-v0", seed=0)
    assert oracle.success == 1.0
    assert random.success < 0.2
    assert all(rate == 1.0 for rate in oracle.task_success.values())
    assert list(oracle.task_success) == list(bcmdp.get_suite("Toy").tasks)
    for task in oracle["tasks"]:
        assert task["episodes"] == 50 and task["mean_length"] == 50
        assert task["mean_return"] > max(t["mean_return"] for t in random["tasks"])
    assert oracle["overall"]["n_episodes"] == 12 * 50


def test_zero_shot_test_split_evaluates_only_held_out_tasks() -> None:
    result = evaluate("oracle", "Toy-ZS-v0", split="test", episodes_per_task=3)
    assert result["env_id"] == "bcmdp/Toy-ZS-v0" and result["split"] == "test"
    assert [t["task"] for t in result["tasks"]] == list(TOY_ZS_TEST)
    suite = bcmdp.get_suite("Toy-ZS")
    assert [t["task_id"] for t in result["tasks"]] == [suite.task_id(t) for t in TOY_ZS_TEST]
    default = evaluate("zeros", "bcmdp/Toy-ZS-v0", episodes_per_task=1)
    assert default["split"] == "train" and len(default["tasks"]) == 9


def test_same_seed_same_record_and_other_seed_differs() -> None:
    a = evaluate("random", "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=10, seed=3)
    b = evaluate("random", "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=10, seed=3)
    c = evaluate("random", "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=10, seed=4)
    assert a.comparable() == b.comparable()
    assert json.dumps(a.comparable(), sort_keys=True) == json.dumps(b.comparable(), sort_keys=True)
    assert a.comparable() != c.comparable()
    assert "run" in a and a["run"]["env_steps"] == 3 * 10 * 50


def test_fifty_episodes_cover_each_variation_once_checked_on_the_states() -> None:
    recorder = StartRecorder()
    result = evaluate(recorder, "bcmdp/Toy-ZS-v0", split="test", seed=5)
    assert recorder.resets == 50 and len(recorder.starts) == 50
    starts = np.stack(recorder.starts)  # (episodes, tasks, 12)
    for k, task in enumerate(TOY_ZS_TEST):
        layouts = {variation_layout(task, v).tobytes(): v for v in range(N_VARIATIONS)}
        seen = [layouts[s.tobytes()] for s in starts[:, k]]  # KeyError: a start that is no variation
        assert sorted(seen) == list(range(N_VARIATIONS))  # every variation exactly once
        assert seen == result["tasks"][k]["variations"]  # and the record says which, in order
        assert seen != sorted(seen)  # in a seeded order, not 0..49


def test_fewer_episodes_take_a_seeded_subset_and_more_cycle() -> None:
    few = variation_schedule([0, 1, 2], 10, seed=1)
    assert few.shape == (3, 10)
    assert all(len(set(row)) == 10 for row in few)
    np.testing.assert_array_equal(few, variation_schedule([0, 1, 2], 10, seed=1))
    assert not np.array_equal(few, variation_schedule([0, 1, 2], 10, seed=2))
    assert not np.array_equal(few[0], few[1])  # tasks get their own subsets
    many = variation_schedule([7], 120, seed=0)[0]
    assert sorted(many[:50]) == list(range(50)) and sorted(many[50:100]) == list(range(50))
    counts = np.bincount(many, minlength=50)
    assert counts.min() == 2 and counts.max() == 3
    # a task's schedule does not depend on which split (which other tasks) it is evaluated with
    np.testing.assert_array_equal(variation_schedule([3, 9], 10, 4)[1], variation_schedule([9], 10, 4)[0])
    record = evaluate("zeros", "bcmdp/Toy-v0", episodes_per_task=7, seed=1)
    suite = bcmdp.get_suite("Toy")
    for task in record["tasks"]:
        expect = variation_schedule([suite.task_id(task["task"])], 7, seed=1)[0]
        assert task["variations"] == expect.tolist()


def test_presets_are_recorded_and_overrides_named() -> None:
    assert (PROTOCOLS["metaworld"].episodes_per_task, PROTOCOLS["metaworld"].max_episode_steps) == (50, 500)
    assert PROTOCOLS["metaworld"].goals == "resample"
    assert (PROTOCOLS["care"].episodes_per_task, PROTOCOLS["care"].max_episode_steps) == (5, 150)
    assert PROTOCOLS["care"].goals == "fixed"
    care = evaluate("oracle", "bcmdp/Toy-ZS-v0", split="test", protocol="care", seed=2)
    p = care["protocol"]
    assert p["name"] == "care" and p["overrides"] == {} and p["goals"] == "fixed"
    assert p["episodes_per_task"] == 5 and p["max_episode_steps"] == 50  # the toy keeps its 50 steps
    assert care["env_kwargs"]["goals"] == "fixed" and care["env_kwargs"]["max_episode_steps"] == 50
    for task in care["tasks"]:
        assert len(set(task["variations"])) == 1  # one fixed goal per task per seed
    other = evaluate("oracle", "bcmdp/Toy-ZS-v0", split="test", protocol="care", seed=3)
    assert [t["variations"][0] for t in care["tasks"]] != [t["variations"][0] for t in other["tasks"]]
    custom = evaluate("zeros", "bcmdp/Toy-v0", episodes_per_task=2, max_episode_steps=20, seed=0)
    assert custom["protocol"]["overrides"] == {"episodes_per_task": 2, "max_episode_steps": 20}
    assert custom["tasks"][0]["mean_length"] == 20
    with pytest.raises(ValueError, match="did you mean 'care'"):
        evaluate("zeros", "bcmdp/Toy-v0", protocol="cared")


def test_copies_per_task_give_the_same_episodes() -> None:
    one = evaluate("oracle", "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=7, seed=4)
    three = evaluate("oracle", "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=7, seed=4, envs_per_task=3)
    for a, b in zip(one["tasks"], three["tasks"]):
        assert a["variations"] == b["variations"]
        assert a["returns"] == b["returns"] and a["successes"] == b["successes"]


class TouchAndLeave:
    """The oracle for 35 steps (enough to reach any target), then a run to the far corner."""

    def reset(self, mask) -> None:
        self.t = 0

    def __call__(self, obs):
        self.t += 1
        if self.t <= 35:
            return oracle_action(obs)
        agent = np.asarray(obs["observation"])[:, 0:2]
        return np.where(agent >= 0, -1.0, 1.0).astype(np.float32)


def test_success_counts_any_step_not_just_the_last() -> None:
    result = evaluate(TouchAndLeave(), "bcmdp/Toy-v0", episodes_per_task=3, seed=0)
    assert result.success == 1.0
    # the same first episodes by hand: no sub-env is at its target at the final step
    vec = gym.make_vec("bcmdp/Toy-v0", autoreset_mode=gym.vector.AutoresetMode.DISABLED)
    variation = {t["task"]: t["variations"][0] for t in result["tasks"]}
    obs, _ = vec.reset(seed=0, options={"variation": variation})
    policy = TouchAndLeave()
    policy.reset(None)
    hit = np.zeros(vec.num_envs, dtype=bool)
    for _ in range(50):
        obs, _, _, _, info = vec.step(policy(obs))
        hit |= info["success"] > 0
    assert hit.all() and (info["success"] == 0).all()
    vec.close()


def test_metaworld_oracle_on_the_held_out_pair() -> None:
    result = evaluate(
        "oracle",
        "bcmdp/MT10-ZS-v0",
        split="test",
        episodes_per_task=2,
        max_episode_steps=150,
        vector_strategy="sync",
        seed=0,
    )
    assert [t["task"] for t in result["tasks"]] == ["drawer-open", "window-open"]
    assert result.success == 1.0
    assert result["versions"]["metaworld"] and result["versions"]["mujoco"]
    assert result["embedding_model"]["model"] == "all-MiniLM-L6-v2"
    assert result["protocol"]["overrides"] == {"episodes_per_task": 2, "max_episode_steps": 150}
    expect = variation_schedule([4, 8], 2, seed=0)  # drawer-open and window-open's MT10 task ids
    assert [t["variations"] for t in result["tasks"]] == expect.tolist()


def wobble(obs):
    """A deterministic float64 policy (a function of the observation alone, so a rollout can replay it)."""
    return np.tanh(3.0 * np.asarray(obs["observation"])[:, 4:8])


@pytest.mark.parametrize("workers", [1, 2])
def test_float64_actions_step_the_env_as_given(workers) -> None:
    """The evaluation steps Meta-World with the policy's own float64 actions (not cast to float32, which
    changes the trajectory): its returns are those of a rollout with the same float64 actions."""
    kwargs = {"episodes_per_task": 1, "max_episode_steps": 40, "seed": 3}
    record = evaluate(f"{__name__}:wobble", "bcmdp/MT10-ZS-v0", split="test", workers=workers, **kwargs)
    as_float32 = evaluate(
        lambda obs: wobble(obs).astype(np.float32), "bcmdp/MT10-ZS-v0", split="test", workers=1, **kwargs
    )
    for task in record["tasks"]:
        env = gym.make("bcmdp/MT10-v0", max_episode_steps=40)
        obs, _ = env.reset(seed=3, options={"task": task["task"], "variation": task["variations"][0]})
        total = 0.0
        for _ in range(40):
            batch = {k: np.asarray(v)[None] for k, v in obs.items()}
            obs, _, _, _, info = env.step(wobble(batch)[0])
            total += info["raw_reward"]
        assert task["returns"][0] == round(total, 6), task["task"]  # the record keeps 6 decimals
    assert [t["returns"] for t in record["tasks"]] != [t["returns"] for t in as_float32["tasks"]]


# -- worker processes -------------------------------------------------------------------------------------
def nan_for_window_open(obs):
    """A picklable policy that fails on one task (for the error path of workers)."""
    actions = np.zeros((len(obs["observation"]), 4), dtype=np.float32)
    actions[np.asarray(obs["task_id"]) == 8] = np.nan  # window-open's MT10 task id
    return actions


class ZerosOnlyHere:
    """A policy that pickles but cannot be rebuilt in a worker process (the workers' setup failure)."""

    def __call__(self, obs):
        return np.zeros((len(obs["observation"]), 4), dtype=np.float32)

    def __reduce__(self):
        return (_rebuilt_only_in_the_main_process, ())


def _rebuilt_only_in_the_main_process():
    if multiprocessing.parent_process() is not None:
        raise RuntimeError("this policy does not load in worker processes")
    return ZerosOnlyHere()


def too_large(obs):
    return np.full((len(obs["observation"]), 4), 2.0, dtype=np.float32)


@pytest.mark.parametrize(
    ("policy", "env_id", "kwargs"),
    [
        ("random", "bcmdp/MT10-v0", {"episodes_per_task": 2, "max_episode_steps": 30}),
        ("oracle", "bcmdp/MT10-v0", {"episodes_per_task": 2, "max_episode_steps": 30}),
        (
            "random",
            "bcmdp/MT10-ZS-v0",
            {
                "split": "test",
                "protocol": "care",
                "episodes_per_task": 3,
                "max_episode_steps": 20,
                "envs_per_task": 2,
            },
        ),
    ],
)
def test_workers_give_the_sequential_record(policy, env_id, kwargs) -> None:
    """A process per group of tasks, each policy call on the whole batch: the same record as one process
    (the random policy's batched draws included)."""
    one = evaluate(policy, env_id, seed=3, workers=1, **kwargs)
    two = evaluate(policy, env_id, seed=3, workers=2, **kwargs)
    assert (one["run"]["workers"], two["run"]["workers"]) == (1, 2)
    assert two.comparable() == one.comparable()
    assert two["run"]["env_steps"] == one["run"]["env_steps"]


def test_meta_world_uses_one_worker_per_core_by_default(monkeypatch) -> None:
    monkeypatch.setattr("bcmdp.evaluation.protocol.usable_cores", lambda: 2)
    result = evaluate("zeros", "bcmdp/MT10-ZS-v0", split="test", episodes_per_task=1, max_episode_steps=5)
    assert result["run"]["workers"] == 2
    toy = evaluate("zeros", "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=1)
    assert toy["run"]["workers"] == 1
    chosen = evaluate(
        "zeros",
        "bcmdp/MT10-ZS-v0",
        split="test",
        episodes_per_task=1,
        max_episode_steps=5,
        vector_strategy="sync",
    )
    assert chosen["run"]["workers"] == 1


def test_unpicklable_policy_runs_in_one_process_with_a_warning() -> None:
    kwargs = {"split": "test", "episodes_per_task": 1, "max_episode_steps": 10}
    with pytest.warns(RuntimeWarning, match="cannot be pickled"):
        result = evaluate(
            lambda obs: np.zeros((len(obs["observation"]), 4)), "bcmdp/MT10-ZS-v0", workers=2, **kwargs
        )
    assert result["run"]["workers"] == 1
    assert result.comparable()["tasks"] == evaluate("zeros", "bcmdp/MT10-ZS-v0", workers=1, **kwargs)["tasks"]


def test_a_policy_the_workers_cannot_load_runs_in_this_process_with_a_warning() -> None:
    kwargs = {"split": "test", "episodes_per_task": 1, "max_episode_steps": 10}
    with pytest.warns(RuntimeWarning, match="could not load the policy"):
        result = evaluate(ZerosOnlyHere(), "bcmdp/MT10-ZS-v0", workers=2, **kwargs)
    assert result["run"]["workers"] == 1
    assert result.comparable()["tasks"] == evaluate("zeros", "bcmdp/MT10-ZS-v0", workers=1, **kwargs)["tasks"]


def test_a_worker_policy_error_is_raised_with_its_task() -> None:
    with pytest.raises(PolicyError, match="window-open"):
        evaluate(
            f"{__name__}:nan_for_window_open",
            "bcmdp/MT10-ZS-v0",
            split="test",
            episodes_per_task=1,
            max_episode_steps=5,
            workers=2,
        )


def test_workers_clip_and_warn_like_one_process() -> None:
    kwargs = {"split": "test", "episodes_per_task": 1, "max_episode_steps": 5}
    with pytest.warns(ActionClippedWarning):
        two = evaluate(f"{__name__}:too_large", "bcmdp/MT10-ZS-v0", workers=2, **kwargs)
    with pytest.warns(ActionClippedWarning):
        one = evaluate(f"{__name__}:too_large", "bcmdp/MT10-ZS-v0", workers=1, **kwargs)
    assert two.comparable() == one.comparable()
    assert two["overall"]["clipped_actions"] == 2 * 5


def test_workers_need_a_sync_vector_env() -> None:
    with pytest.raises(ValueError, match="workers=1"):
        evaluate(
            "zeros", "bcmdp/MT10-ZS-v0", split="test", episodes_per_task=1, workers=2, vector_strategy="async"
        )


# -- policies and adapters ------------------------------------------------------------------------------


@pytest.mark.parametrize("workers", [1, 2])
def test_progress_moves_per_finished_round_in_workers_too(workers) -> None:
    """Each round of lockstep episodes reports its episodes as it ends, from worker processes as from
    the evaluating one (workers run whole episodes, so a round is the finest step there is)."""
    calls: list[tuple[int, int]] = []
    evaluate(
        "zeros",
        "bcmdp/MT10-ZS-v0",
        split="test",
        episodes_per_task=3,
        max_episode_steps=5,
        workers=workers,
        progress=lambda done, total: calls.append((done, total)),
    )
    per_call = 2 if workers == 1 else 1  # one process: both tasks' episodes end together
    assert calls == [(done, 6) for done in range(per_call, 7, per_call)]


def test_importing_evaluation_imports_neither_torch_nor_metaworld() -> None:
    code = (
        "import sys, bcmdp.evaluation, bcmdp.evaluation.report, bcmdp.cli\n"
        "heavy = ('torch', 'metaworld', 'mujoco', 'stable_baselines3', 'matplotlib')\n"
        "bad = [m for m in heavy if m in sys.modules]\n"
        "print(bad); raise SystemExit(1 if bad else 0)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


# -- bad input --------------------------------------------------------------------------------------------


def test_wrong_action_shape_names_the_step() -> None:
    with pytest.raises(PolicyError, match=r"shape \(2,\) at step 0.*expected \(3, 2\)"):
        evaluate(lambda obs: np.zeros(2), "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=1)
    with pytest.raises(PolicyError, match="not an array of numbers"):
        evaluate(lambda obs: "left", "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=1)


def test_nan_action_names_task_and_step() -> None:
    def nan_late(obs, t=[0]):  # noqa: B006 - a step counter
        t[0] += 1
        out = np.zeros((3, 2))
        if t[0] == 8:
            out[1, 0] = np.nan
        return out

    with pytest.raises(
        PolicyError, match=r"non-finite action \[nan, 0.0\] for task 'halfway-blue' at step 7"
    ):
        evaluate(nan_late, "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=1)


def test_out_of_range_actions_clip_with_a_warning_or_fail() -> None:
    def big(obs):
        return 5.0 * oracle_action(obs)

    with pytest.warns(ActionClippedWarning, match="for task 'reach-yellow' at step 0 is outside") as caught:
        result = evaluate(big, "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=2)
    assert len([w for w in caught if issubclass(w.category, ActionClippedWarning)]) == 1  # once, not per step
    assert result["overall"]["clipped_actions"] > 0
    assert all(t["clipped_actions"] > 0 for t in result["tasks"])
    assert result.success == 1.0  # clipped, the oracle's direction still solves the tasks
    with pytest.raises(PolicyError, match="reach-yellow.*at step 0.*out_of_range='raise'"):
        evaluate(big, "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=2, out_of_range="raise")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        clean = evaluate("oracle", "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=2)
    assert clean["overall"]["clipped_actions"] == 0


def test_unknown_env_id_and_split_name_the_closest() -> None:
    with pytest.raises(
        ValueError, match="unknown environment id 'bcmdp/Toy-ZZ-v0'; did you mean 'bcmdp/Toy-ZS-v0'"
    ):
        evaluate("zeros", "bcmdp/Toy-ZZ-v0")
    with pytest.raises(ValueError, match="unknown split of bcmdp/Toy-ZS-v0 'tset'; did you mean 'test'"):
        evaluate("zeros", "bcmdp/Toy-ZS-v0", split="tset")
    with pytest.raises(ValueError, match="at least 1"):
        evaluate("zeros", "bcmdp/Toy-v0", episodes_per_task=0)


# -- records ---------------------------------------------------------------------------------------------
