"""bcmdp.evaluation: the protocol, goal coverage, policies and adapters, records and bad input."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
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
    PolicyLoadError,
    ResultFileError,
    evaluate,
    load_result,
    register_policy_loader,
    save_result,
    training_record,
    unregister_policy_loader,
    validate_record,
    variation_schedule,
)
from bcmdp.evaluation.records import SCHEMA_FILE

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


# -- policies and adapters ------------------------------------------------------------------------------


def test_policy_names_module_attribute_factory_file_and_class(tmp_path) -> None:
    plain = evaluate("bcmdp.envs.toy:oracle_action", "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=2)
    assert plain.success == 1.0 and plain["policy"] == "bcmdp.envs.toy:oracle_action"
    file = tmp_path / "my_agent.py"
    file.write_text(
        textwrap.dedent(
            """
            import numpy as np
            from bcmdp.envs.toy import oracle_action

            def make(action_space, seed, tasks):
                assert action_space.shape == (2,) and len(tasks) == 3
                return lambda obs: oracle_action(obs)

            class Agent:
                def __init__(self, observation_space):
                    self.keys = sorted(observation_space.spaces)
                    self.resets = 0
                def reset(self, mask):
                    self.resets += 1
                def __call__(self, obs):
                    return np.zeros((len(obs["observation"]), 2))

            agent = Agent.__new__(Agent)
            agent.resets = 0
            agent.keys = []
            """
        )
    )
    factory = evaluate(f"{file}:make", "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=2)
    assert factory.success == 1.0
    cls = evaluate(f"{file}:Agent", "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=2)
    assert cls.success == 0.0
    obj = evaluate(f"{file}:agent", "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=3, method="mine")
    assert obj["method"] == "mine" and obj["policy"] == f"{file}:agent"


def test_unimportable_policies_say_what_to_do(tmp_path) -> None:
    with pytest.raises(PolicyLoadError, match="cannot import 'no_such_module_xyz'"):
        evaluate("no_such_module_xyz:act", "bcmdp/Toy-v0", episodes_per_task=1)
    with pytest.raises(PolicyLoadError, match="did you mean 'oracle_action'"):
        evaluate("bcmdp.envs.toy:oracle_acton", "bcmdp/Toy-v0", episodes_per_task=1)
    with pytest.raises(PolicyLoadError, match="neither a file nor 'module:attribute'"):
        evaluate("my_policy", "bcmdp/Toy-v0", episodes_per_task=1)
    with pytest.raises(PolicyLoadError, match="does not exist"):
        evaluate(str(tmp_path / "missing.zip"), "bcmdp/Toy-v0", episodes_per_task=1)
    bad_zip = tmp_path / "bad.zip"
    bad_zip.write_text("not a zip")
    with pytest.raises(PolicyLoadError, match="not a Stable-Baselines3 model"):
        evaluate(str(bad_zip), "bcmdp/Toy-v0", episodes_per_task=1)
    other = tmp_path / "weights.bin"
    other.write_bytes(b"\0\1")
    with pytest.raises(PolicyLoadError, match="register_policy_loader"):
        evaluate(str(other), "bcmdp/Toy-v0", episodes_per_task=1)


def test_registered_loader_is_used(tmp_path) -> None:
    ckpt = tmp_path / "agent.ckpt"
    ckpt.write_text("oracle")
    seen = []

    def loader(spec, context):
        seen.append((spec, context.env_id, context.tasks))
        return oracle_action

    register_policy_loader(lambda spec: spec.endswith(".ckpt"), loader)
    try:
        result = evaluate(str(ckpt), "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=2)
    finally:
        unregister_policy_loader(loader)
    assert result.success == 1.0
    assert seen == [(str(ckpt), "bcmdp/Toy-ZS-v0", TOY_ZS_TEST)]
    with pytest.raises(PolicyLoadError):
        evaluate(str(ckpt), "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=2)


def test_sb3_adapter_on_a_saved_model(tmp_path) -> None:
    from stable_baselines3 import SAC

    from bcmdp.evaluation import SB3Policy, load_policy
    from bcmdp.evaluation.policy import PolicyContext

    model = SAC(
        "MultiInputPolicy",
        gym.make("bcmdp/Toy-v0"),
        learning_starts=100,
        batch_size=64,
        policy_kwargs={"net_arch": [32, 32]},
        seed=0,
        verbose=0,
        device="cpu",
    )
    model.learn(total_timesteps=300)
    path = tmp_path / "sac_toy.zip"
    model.save(path)

    result = evaluate(str(path), "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=3, seed=0)
    validate_record(result)
    assert result["policy"] == str(path) and result["overall"]["n_episodes"] == 9
    again = evaluate(str(path), "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=3, seed=0)
    assert again.comparable() == result.comparable()  # deterministic=True

    vec = gym.make_vec("bcmdp/Toy-ZS-v0", split="test")
    obs, _ = vec.reset(seed=0)
    context = PolicyContext(
        vec.single_observation_space, vec.single_action_space, "bcmdp/Toy-ZS-v0", vec.tasks, 0
    )
    policy = load_policy(str(path), context)
    assert isinstance(policy, SB3Policy)
    expect, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(policy(obs), expect, rtol=1e-5, atol=1e-6)
    vec.close()
    # an in-memory model works too
    mem = evaluate(model, "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=3, seed=0)
    np.testing.assert_allclose(
        [t["returns"] for t in mem["tasks"]], [t["returns"] for t in result["tasks"]], atol=1e-4
    )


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


def test_record_round_trip_and_schema(tmp_path) -> None:
    result = evaluate("oracle", "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=4, seed=1)
    path = result.save(tmp_path / "sub" / "r.json")
    back = load_result(path)
    assert back == json.loads(json.dumps(result))
    for key in ("bcmdp", "metaworld", "mujoco", "gymnasium"):
        assert key in back["versions"]
    assert back["versions"]["bcmdp"] == bcmdp.__version__
    assert back["embedding_model"]["dim"] == 384
    schema = json.loads(SCHEMA_FILE.read_text())
    assert set(schema["required"]) <= set(back)
    task_required = set(schema["$defs"]["task"]["required"])
    assert task_required <= set(back["tasks"][0])
    assert set(schema["$defs"]["protocol"]["required"]) <= set(back["protocol"])
    assert schema["properties"]["schema_version"]["const"] == back["schema_version"]


def test_unreadable_or_foreign_result_files(tmp_path) -> None:
    (tmp_path / "text.json").write_text("{not json")
    (tmp_path / "other.json").write_text(json.dumps({"model": "x"}))
    good = evaluate("zeros", "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=1)
    future = dict(good, schema_version=99)
    (tmp_path / "future.json").write_text(json.dumps(future))
    broken = json.loads(json.dumps(good))
    broken["tasks"][0]["successes"] = [1, 0, 1]
    (tmp_path / "broken.json").write_text(json.dumps(broken))
    cases = {
        "missing.json": "no such result file",
        "text.json": "not JSON",
        "other.json": "not a bcmdp result record",
        "future.json": "schema version 99",
        "broken.json": r"\['successes'\] has 3 entries for 1 episodes",
    }
    for name, message in cases.items():
        with pytest.raises(ResultFileError, match=message) as err:
            load_result(tmp_path / name)
        assert "\n" not in str(err.value) and name in str(err.value)


def test_interrupted_write_leaves_the_old_file(tmp_path, monkeypatch) -> None:
    result = evaluate("zeros", "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=1)
    path = tmp_path / "r.json"
    path.write_text("previous")

    def boom(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(KeyboardInterrupt):
        save_result(result, path)
    monkeypatch.undo()
    assert path.read_text() == "previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]  # no temp file left behind
    save_result(result, path)
    assert load_result(path)["env_id"] == "bcmdp/Toy-ZS-v0"


def test_training_record_holds_the_curve_and_the_final_figures() -> None:
    evals = []
    for steps, scale in ((100, 0.0), (200, 1.0), (300, 0.3)):

        def pol(obs, scale=scale):
            return scale * oracle_action(obs)

        evals.append((steps, evaluate(pol, "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=4)))
    record = training_record(evals)
    validate_record(record)
    series = record["time_series"]
    assert series["steps_per_task"] == [100, 200, 300]
    assert series["success"] == [e[1].success for e in evals]
    assert series["success"][1] == 1.0 and series["success"][0] == 0.0
    assert record["overall"] == evals[-1][1]["overall"]  # "final" is the last evaluation
    assert set(series["task_success"]) == set(TOY_ZS_TEST)
    with pytest.raises(ValueError, match="strictly increasing"):
        training_record([(100, evals[0][1]), (100, evals[1][1])])
