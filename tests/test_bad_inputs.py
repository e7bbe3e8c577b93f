"""Bad input on every surface of bcmdp gets a clear error that names the fix, before anything is lost.

One parametrised table per surface: the env, the vector env, ``evaluate`` (its command line and the
policy's failures), ``bcmdp report``, the trainer's command line, the sweep (its files and the run folders
it meets, in its plan, its report and ``adopt``), ``adopt``, checkpoints (damaged ones from ``--resume``
and ``evaluate``) and the embedding cache. Each row is an input a careless or hostile user gave once, and
the words of the error that must tell them what to do. A new class of fault gets a row in the table of
its surface; docs/design.md lists the faults and the tests that show each promise.
"""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import bcmdp  # noqa: F401  (registers the ids)
from agents.sweep.cli import main as sweep_main
from agents.sweep.grid import Grid, expand
from agents.sweep.state import plan
from agents.train import main as train_main
from bcmdp import embeddings as E
from bcmdp.cli import main as cli_main
from bcmdp.evaluation import PolicyLoadError, evaluate, save_result, validate_record
from bcmdp.evaluation.report import write_report
from tests._runs import CELL_AGENT, tiny_config

TOY_ZS_TEST = ("reach-yellow", "halfway-blue", "mirror-green")


def _step(env_id: str, action, **kwargs):
    env = gym.make(env_id, **kwargs)
    try:
        env.reset(seed=0)
        env.step(action)
    finally:
        env.close()


def _vec_step(env_id: str, make_actions, **kwargs):
    envs = gym.make_vec(env_id, **kwargs)
    try:
        envs.reset(seed=0)
        envs.step(make_actions(envs))
    finally:
        envs.close()


def _vec_partial_first_reset(env_id: str, **kwargs):
    envs = gym.make_vec(env_id, **kwargs)
    try:
        mask = np.zeros(envs.num_envs, dtype=bool)
        mask[0] = True
        envs.reset(seed=0, options={"reset_mask": mask})
    finally:
        envs.close()


# -- the single env -------------------------------------------------------------------------------------

ENV_CASES = {
    "toy keyword typo": (lambda: gym.make("bcmdp/Toy-v0", splt="test"), TypeError, "did you mean 'split'"),
    "metaworld keyword typo": (
        lambda: gym.make("bcmdp/MT10-v0", goal="fixed"),
        TypeError,
        "did you mean 'goals'",
    ),
    "toy NaN action": (lambda: _step("bcmdp/Toy-v0", [np.nan, 0.0]), ValueError, "not finite"),
    "toy action of the wrong shape": (
        lambda: _step("bcmdp/Toy-v0", np.zeros((1, 2))),
        ValueError,
        r"action must have shape \(2,\)",
    ),
    "metaworld inf action": (
        lambda: _step("bcmdp/MT1-v0", [np.inf, 0, 0, 0], task="reach"),
        ValueError,
        "not finite",
    ),
    "reset option typo": (
        lambda: gym.make("bcmdp/Toy-v0").reset(options={"taks": "reach-red"}),
        ValueError,
        "did you mean 'task'",
    ),
    "reset to a task of another family": (
        lambda: gym.make("bcmdp/Toy-v0").reset(options={"task": "reach-rde"}),
        ValueError,
        "unknown task for suite Toy 'reach-rde'; did you mean 'reach-red'",
    ),
    "reset with a negative seed": (
        lambda: gym.make("bcmdp/Toy-v0").reset(seed=-1),
        gym.error.Error,
        "Seed must be greater or equal to zero",
    ),
    "reset with a goal seed that is text": (
        lambda: gym.make("bcmdp/Toy-v0").reset(options={"goal_seed": "0"}),
        ValueError,
        r"options\['goal_seed'\] must be an int of 0 or more, got '0'",
    ),
    "reset to a goal variation that does not exist": (
        lambda: gym.make("bcmdp/MT1-v0", task="reach").reset(options={"variation": 50}),
        ValueError,
        r"options\['variation'\] must be an int in \[0, 50\), got 50",
    ),
}


@pytest.mark.parametrize("case", ENV_CASES, ids=list(ENV_CASES))
def test_env(case):
    make, error, message = ENV_CASES[case]
    with pytest.raises(error, match=message):
        make()


REFUSED_RESETS = [
    {"seed": 5, "options": {"taks": "x"}},
    {"seed": 5, "options": {"task": "nope"}},
    {"seed": 5, "options": {"variation": 99}},
    {"seed": 5, "options": {"goal_seed": -3}},
    {"seed": -1},
]


@pytest.mark.parametrize(("env_id", "kwargs"), [("bcmdp/Toy-v0", {}), ("bcmdp/MT1-v0", {"task": "reach"})])
def test_a_refused_reset_changes_nothing(env_id, kwargs):
    """Every reset argument is checked before the reset touches the env (its seed included): after any
    number of refused resets, the env goes on as one that never saw them."""
    refused, plain = gym.make(env_id, **kwargs), gym.make(env_id, **kwargs)
    try:
        for env in (refused, plain):
            env.reset(seed=0)
        for bad in REFUSED_RESETS:
            with pytest.raises((ValueError, gym.error.Error)):
                refused.reset(**bad)
        for _ in range(3):  # the task sampler and the goal draws continue where they were
            a, b = refused.reset()[0], plain.reset()[0]
            np.testing.assert_array_equal(a["observation"], b["observation"])
            assert a["task_id"] == b["task_id"]
    finally:
        refused.close()
        plain.close()


def test_a_refused_first_reset_and_gymnasiums_checker():
    """Gymnasium 1.4's passive env checker (added by gym.make) marks its first reset as checked before it
    calls the env; when the env refuses that reset, every later step fails in the checker, whatever the
    env does, so docs/quickstart.md gives the workaround. This test fails once Gymnasium fixes it: then
    the quickstart's paragraph is to go."""
    env = gym.make("bcmdp/Toy-v0")
    with pytest.raises(ValueError, match="unknown task for suite Toy"):
        env.reset(options={"task": "nope"})
    env.reset(seed=0)
    with pytest.raises(TypeError, match="cannot unpack non-iterable NoneType object"):
        env.step(np.zeros(2))
    env.unwrapped.step(np.zeros(2))  # the env itself is fine: only the checker's record is missing
    env.close()
    # the workarounds: a new env after a refused first reset; a refused reset after a good one is harmless
    env = gym.make("bcmdp/Toy-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="unknown task for suite Toy"):
        env.reset(options={"task": "nope"})
    env.reset(seed=1)
    for _ in range(3):
        env.step(np.zeros(2))
    env.close()


# -- the vector env -------------------------------------------------------------------------------------

VECTOR_CASES = {
    "toy make_vec keyword typo": (
        lambda: gym.make_vec("bcmdp/Toy-v0", splt="test"),
        TypeError,
        "unknown make_vec keyword 'splt'; did you mean 'split'",
    ),
    "async metaworld keyword typo, named before any worker starts": (
        lambda: gym.make_vec("bcmdp/MT10-ZS-v0", split="test", vector_strategy="async", goal="fixed"),
        TypeError,
        "unknown make_vec keyword 'goal'; did you mean 'goals'",
    ),
    "toy transposed actions": (
        lambda: _vec_step("bcmdp/Toy-v0", lambda e: np.zeros((2, e.num_envs))),
        ValueError,
        r"shape \(12, 2\).*got \(2, 12\) \(transposed\?\)",
    ),
    "toy flat actions": (
        lambda: _vec_step("bcmdp/Toy-v0", lambda e: np.zeros(2 * e.num_envs)),
        ValueError,
        r"shape \(12, 2\) \(one row per sub-env\), got \(24,\)",
    ),
    "toy NaN in one sub-env": (
        lambda: _vec_step("bcmdp/Toy-v0", lambda e: np.where(np.eye(e.num_envs, 2) > 0, np.nan, 0.0)),
        ValueError,
        "sub-env 0 is not finite",
    ),
    "metaworld transposed actions": (
        lambda: _vec_step("bcmdp/MT10-ZS-v0", lambda e: np.zeros((4, 2)), split="test"),
        ValueError,
        r"\(transposed\?\)",
    ),
    "toy partial first reset_mask": (
        lambda: _vec_partial_first_reset("bcmdp/Toy-v0"),
        ValueError,
        "out of the first reset",
    ),
    "metaworld partial first reset_mask": (
        lambda: _vec_partial_first_reset("bcmdp/MT10-ZS-v0", split="test"),
        ValueError,
        "out of the first reset",
    ),
    "num_envs that does not fit the tasks": (
        lambda: gym.make_vec("bcmdp/Toy-v0", num_envs=5),
        ValueError,
        "num_envs=5 does not fit the 12 tasks",
    ),
}


@pytest.mark.parametrize("case", VECTOR_CASES, ids=list(VECTOR_CASES))
def test_vector_env(case):
    make, error, message = VECTOR_CASES[case]
    with pytest.raises(error, match=message):
        make()


def test_a_later_partial_reset_still_works():
    envs = gym.make_vec("bcmdp/Toy-v0")
    envs.reset(seed=0)
    mask = np.zeros(envs.num_envs, dtype=bool)
    mask[3] = True
    before = envs.step(np.zeros((envs.num_envs, 2)))[0]["observation"]
    obs, _ = envs.reset(options={"reset_mask": mask})
    np.testing.assert_array_equal(obs["observation"][~mask], before[~mask])
    assert not np.array_equal(obs["observation"][mask], before[mask])


# -- evaluate ---------------------------------------------------------------------------------------------

TOY = {"env_id": "bcmdp/Toy-ZS-v0", "split": "test"}

EVALUATE_CASES = {
    "built-in policy typo": (dict(policy="orcale"), PolicyLoadError, "did you mean 'oracle'"),
    "protocol typo": (dict(protocol="cara"), ValueError, "did you mean 'care'"),
    "no episodes": (dict(episodes_per_task=0), ValueError, "episodes_per_task must be at least 1"),
    "episode length of the wrong type": (dict(max_episode_steps=2.5), TypeError, "must be an int"),
    "goal mode typo": (dict(goals="fixd"), ValueError, "did you mean 'fixed'"),
    "vector strategy typo": (dict(vector_strategy="asynch"), ValueError, "did you mean 'async'"),
    "out_of_range typo": (dict(out_of_range="clp"), ValueError, "did you mean 'clip'"),
    "env keyword typo": (dict(env_kwargs={"contxt": "task_id"}), TypeError, "did you mean 'context'"),
    "a policy option nothing reads": (
        dict(policy_options={"deterministic": "false"}),
        PolicyLoadError,
        "but oracle is not loaded by a policy loader that reads them",
    ),
}


@pytest.mark.parametrize("case", EVALUATE_CASES, ids=list(EVALUATE_CASES))
def test_evaluate(case):
    kwargs, error, message = EVALUATE_CASES[case]
    kwargs = {"policy": "oracle", **TOY, "episodes_per_task": 1, **kwargs}
    with pytest.raises(error, match=message):
        evaluate(kwargs.pop("policy"), kwargs.pop("env_id"), **kwargs)


@pytest.mark.parametrize(
    ("out", "message"),
    [("{tmp}", "is a folder; give a file name"), ("{tmp}/a-file/result.json", "cannot write")],
    ids=["out is a folder", "out under a file"],
)
def test_evaluate_checks_out_before_evaluating(tmp_path, capsys, out, message):
    (tmp_path / "a-file").write_text("")
    policy = tmp_path / "noisy.py"  # importing it would leave a mark: the evaluation had begun
    policy.write_text(
        f"from pathlib import Path\nPath({str(tmp_path / 'imported')!r}).write_text('x')\n"
        "def act(obs):\n    return obs['observation'][:, :2] * 0\n"
    )
    argv = ["evaluate", "--policy", f"{policy}:act", "--env", "Toy-ZS-v0", "--no-progress"]
    assert cli_main([*argv, "--out", out.format(tmp=tmp_path)]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "imported").exists()


CLI_CASES = {
    "demo of an id typo": (["demo", "MT10-v1"], "did you mean 'bcmdp/MT10-v0'"),
    "demo of a toy id": (["demo", "Toy-v0"], "bcmdp evaluate --policy oracle"),
    "describe of an id typo": (["describe", "Toy-ZZ-v0"], "did you mean 'bcmdp/Toy-ZS-v0'"),
    "evaluate with an env keyword typo": (
        ["evaluate", "--policy", "oracle", "--env", "Toy-v0", "--env-kwargs", '{"goal": "fixed"}'],
        "did you mean 'goals'",
    ),
    "evaluate with a policy option without a value": (
        ["evaluate", "--policy", "oracle", "--env", "Toy-v0", "--policy-option", "allow"],
        "--policy-option expects KEY=VALUE",
    ),
    "evaluate the toy family in worker processes": (
        ["evaluate", "--policy", "oracle", "--env", "Toy-ZS-v0", "--workers", "2"],
        "workers=2: the toy family runs in one process",
    ),
    "evaluate more episodes than memory holds": (
        ["evaluate", "--policy", "oracle", "--env", "Toy-ZS-v0", "--split", "test"]
        + ["--episodes", "1000000000000"],
        "episodes_per_task=1,000,000,000,000 on 3 tasks would hold about 409.3 TiB of results in memory, "
        "more than this machine's",
    ),
    "evaluate with a step timeout that is no time": (
        ["evaluate", "--policy", "oracle", "--env", "Toy-v0", "--step-timeout", "0"],
        "step_timeout must be a positive number of seconds, got 0.0",
    ),
}


@pytest.mark.parametrize("case", CLI_CASES, ids=list(CLI_CASES))
def test_cli(case, tmp_path, capsys):
    argv, message = CLI_CASES[case]
    if argv[0] == "evaluate":
        argv = [*argv, "--no-progress", "--out", str(tmp_path / "r.json")]
    assert cli_main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and err.startswith(f"bcmdp {argv[0]}: error:")
    assert not (tmp_path / "r.json").exists()


POLICIES = """
import ctypes, os, time
import numpy as np
import bcmdp

calls = [0]
DRAWER_OPEN = bcmdp.get_suite("MT10").task_id("drawer-open")

def exits(obs):
    raise SystemExit(0)

def hangs(obs):
    while True:
        time.sleep(0.05)

def in_first_worker(obs):  # its batch holds its own rows and copies of them: drawer-open's only
    calls[0] += 1
    return calls[0] > 2 and (np.asarray(obs["task_id"]) == DRAWER_OPEN).all()

def quits_later(obs):  # the first worker's process ends under it
    if in_first_worker(obs):
        os._exit(3)
    return np.zeros((len(obs["observation"]), 4))

def crashes_later(obs):
    if in_first_worker(obs):
        ctypes.string_at(0)  # a segmentation fault
    return np.zeros((len(obs["observation"]), 4))
"""

POLICY_CASES = {
    "a policy that raises SystemExit(0)": (
        ["exits", "Toy-v0"],
        "the policy raised SystemExit in __call__(obs) at step 0 of episode 0 (one call for the 12 sub-envs, "
        "tasks 'reach-red', 'reach-green', 'reach-blue', 'reach-yellow', ...) (exit status 0): a policy "
        "returns actions, it does not end the program",
    ),
    "a policy that never returns, under --step-timeout": (
        ["hangs", "Toy-v0", "--step-timeout", "0.3"],
        "the policy did not return within the step timeout of 0.3 s in __call__(obs) at step 0 of episode 0",
    ),
    "a worker whose process exits under the policy": (
        ["quits_later", "MT10-ZS-v0", "--split", "test", "--workers", "2", "--steps", "5"],
        "evaluation worker 0 (tasks drawer-open) exited with status 3 before it finished: something in it "
        "(the policy, or a library it calls) ended the process; evaluate with workers=1 to see it in this "
        "process",
    ),
    "a worker that segfaults": (
        ["crashes_later", "MT10-ZS-v0", "--split", "test", "--workers", "2", "--steps", "5"],
        "evaluation worker 0 (tasks drawer-open) was killed by SIGSEGV before it finished",
    ),
}


@pytest.mark.parametrize("case", POLICY_CASES, ids=list(POLICY_CASES))
def test_policy_failure(case, tmp_path, capsys):
    """What the policy does wrong stops the evaluation with exit status 2 and a first line that says what
    and when (the policy's own frames follow where it raised), never a silent exit 0 or a hang."""
    (fn, env, *more), message = POLICY_CASES[case]
    (tmp_path / "policies.py").write_text(POLICIES)
    out = tmp_path / "r.json"
    argv = ["evaluate", "--policy", f"{tmp_path / 'policies.py'}:{fn}", "--env", env, "--episodes", "1"]
    assert cli_main([*argv, *more, "--no-progress", "--out", str(out)]) == 2
    first = capsys.readouterr().err.splitlines()[0]
    assert first.startswith(f"bcmdp evaluate: error: {message}"), first
    assert not out.exists()


# -- bcmdp report -----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def good_record():
    return json.loads(json.dumps(evaluate("oracle", **TOY, episodes_per_task=2, seed=0)))


def _edited(record, edit):
    out = copy.deepcopy(record)
    edit(out)
    return out


def _overall(r, value):
    r["overall"]["success_rate"] = value


def _task_rate(r, value):
    r["tasks"][0]["success_rate"] = value


def _duplicate(r):
    r["tasks"][1] = copy.deepcopy(r["tasks"][0])


def _foreign(r):
    r["tasks"][0]["task"] = "reach-red"  # a Toy-ZS train task in a test-split record


def _wrong_id(r):
    r["tasks"][0]["task_id"] += 1


def _bad_success(r):
    r["tasks"][0]["successes"] = [2, 0]


def _one_episode(r):
    task = r["tasks"][0]
    task["episodes"] = 1
    for key in ("variations", "successes", "returns"):
        task[key] = task[key][:1]


def _curve(r, final):
    r["time_series"] = {"steps_per_task": [100, 200], "success": [1.0, final]}


REPORT_CASES = {
    "overall rate that is not the mean of the tasks": (
        lambda r: _overall(r, 0.5),
        "not the mean of its tasks",
    ),
    "task rate that is not the mean of its episodes": (
        lambda r: (_task_rate(r, 0.5), _overall(r, 0.5 / 3 + 2 / 3)),
        "not the mean of its episodes",
    ),
    "a task listed twice": (_duplicate, "more than once"),
    "a task from another split": (_foreign, r"not in the split \['reach-red'\]"),
    "a task under another task's id": (_wrong_id, "has task_id"),
    "success that is not 0 or 1": (_bad_success, "must hold 0 or 1"),
    "fewer episodes than its protocol (and the title) says": (_one_episode, "has 1 episodes; its protocol"),
    "episodes shorter than the protocol's": (
        lambda r: r["tasks"][0].update(mean_length=10.0),
        "mean episode length of 10.0; its protocol's episodes are 50 steps",
    ),
    "env keywords that contradict the protocol": (
        lambda r: r["env_kwargs"].update(max_episode_steps=150),
        r"record\['env_kwargs'\]\['max_episode_steps'\] is 150",
    ),
    "a learning curve that ends away from the final figure": (
        lambda r: _curve(r, 0.5),
        "time_series ends at success 0.5 .* the record's own .* success is 1.0",
    ),
}


@pytest.mark.parametrize("case", REPORT_CASES, ids=list(REPORT_CASES))
def test_report(case, good_record, tmp_path, capsys):
    edit, message = REPORT_CASES[case]
    bad = _edited(good_record, edit)
    with pytest.raises(ValueError, match=message):
        validate_record(bad)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(bad))  # as if edited by hand after `bcmdp evaluate` wrote it
    assert cli_main(["report", str(path), "--out", str(tmp_path / "r"), "--no-plots"]) == 2
    err = capsys.readouterr().err
    assert "bad.json" in err and "\n" not in err.strip()
    assert not (tmp_path / "r" / "report.md").exists()


def test_report_reference_typo_names_the_closest_method(good_record, tmp_path, capsys):
    path = save_result(good_record, tmp_path / "oracle.json")
    argv = ["report", str(path), "--out", str(tmp_path / "r"), "--no-plots", "--reference", "oracel"]
    assert cli_main(argv) == 2
    assert "unknown reference method 'oracel'; did you mean 'oracle'" in capsys.readouterr().err


def test_report_never_compares_different_task_sets_and_escapes_method_names(tmp_path):
    files = []
    for task in ("reach", "push"):  # MT1 records of two tasks share an env id, split and protocol
        record = evaluate(
            "zeros",
            "bcmdp/MT1-v0",
            env_kwargs={"task": task},
            episodes_per_task=1,
            max_episode_steps=2,
            vector_strategy="sync",
            method="a|b *c*",
        )
        files.append(save_result(record, tmp_path / f"{task}.json"))
    md = write_report(files, tmp_path / "r", plots=False).read_text()
    assert "## bcmdp/MT1-v0 (task reach)" in md and "## bcmdp/MT1-v0 (task push)" in md
    rows = [line for line in md.splitlines() if line.startswith("| a")]
    assert rows == [rows[0]] * 2 and rows[0].startswith(r"| a\|b \*c\* | 1 |")
    assert all(len(row.split(" | ")) == len(rows[0].split(" | ")) for row in rows)


# -- the trainer's command line ---------------------------------------------------------------------------

TRAIN = ["--env-id", "bcmdp/Toy-v0", "--agent", "care-toy", "--steps-per-task", "50", "--no-progress"]

TRAIN_CASES = {
    "checkpoint every 0 steps (looped for ever)": (
        ["--checkpoint-every", "0"],
        "--checkpoint-every must be at least 1",
    ),
    "a negative evaluation interval": (
        ["--eval-every", "-5"],
        "--eval-every must be 0 (only at the end) or more",
    ),
    "no evaluation episodes": (["--eval-episodes", "0"], "--eval-episodes must be at least 1"),
    "evaluation protocol typo": (["--eval-protocol", "cara"], "did you mean 'care'"),
    "vector strategy typo": (["--vector-strategy", "snyc"], "did you mean 'sync'"),
    "evaluation vector strategy typo": (["--eval-vector-strategy", "asink"], "did you mean 'async'"),
    "goal mode typo": (["--goals", "fixd"], "did you mean 'fixed'"),
    "episode length 0": (["--max-episode-steps", "0"], "--max-episode-steps must be at least 1"),
    "no steps": (["--steps-per-task", "0"], "--steps-per-task must be at least 1"),
    "negative seed": (["--seed", "-1"], "--seed must be at least 0"),
    "split typo": (["--env-id", "bcmdp/Toy-ZS-v0", "--split", "tset"], "did you mean 'test'"),
    "agent field of the wrong type": (["--set", "batch_per_task=abc"], "expected an integer"),
    "agent field typo": (["--set", "n_expert=4"], "Did you mean n_experts"),
}


@pytest.mark.parametrize("case", TRAIN_CASES, ids=list(TRAIN_CASES))
def test_trainer_cli(case, tmp_path, capsys):
    argv, message = TRAIN_CASES[case]
    run = tmp_path / "run"
    assert train_main([*TRAIN, *argv, "--run-dir", str(run)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.startswith("error:")
    assert not run.exists()  # refused before anything was built or written


def test_trainer_refuses_a_cuda_device_it_does_not_have(tmp_path, capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA GPU")
    assert train_main([*TRAIN, "--device", "cuda", "--run-dir", str(tmp_path / "run")]) == 2
    assert "torch sees no CUDA GPU" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


# -- the sweep ------------------------------------------------------------------------------------------

GRID = 'presets = ["care-toy"]\nseeds = [0]\nenv_ids = ["bcmdp/Toy-v0"]\nsteps_per_task = [100]\n'
CELL = "Toy-v0/care-toy/bcmdp/100/s0"

SWEEP_CASES = {
    "a negative evaluation interval, which the trainer refuses": (
        GRID + "train = { eval_every = -5 }\n",
        f"{CELL}: agents.train would refuse it: --eval-every must be 0 (only at the end) or more, got -5",
    ),
    "checkpoints every 0 steps": (
        GRID + "train = { checkpoint_every = 0 }\n",
        f"{CELL}: agents.train would refuse it: --checkpoint-every must be at least 1, got 0",
    ),
    "no evaluation episodes": (
        GRID + "train = { eval_episodes = 0 }\n",
        f"{CELL}: agents.train would refuse it: --eval-episodes must be at least 1, got 0",
    ),
    "a goal mode that is a path": (
        GRID + 'train = { goals = "../x" }\n',
        f"{CELL}: agents.train would refuse it: unknown goals mode '../x'",
    ),
    "a file that is not UTF-8": (
        GRID.encode() + b'label = "\xff\xfe"\n',
        "is not UTF-8 text (byte 0xff at offset 94), so not a TOML file; save it as UTF-8",
    ),
    "presets as a list of lists": (
        GRID.replace('["care-toy"]', '[["care-toy"]]'),
        "presets: expected a list of names (strings), got [['care-toy']]",
    ),
    "a budget that is a float": (
        GRID.replace("[100]", "[1.5]"),
        "steps_per_task: expected a list of whole numbers or strings, got [1.5]",
    ),
    "grids that are not tables": (GRID + "grid = [1, 2]\n", "write each grid as a [[grid]] table"),
    "a root that is a number": (GRID + "root = 5\n", 'root is a folder name, root = "runs/my-sweep"; got 5'),
    "a seed range of 10**14 seeds": (
        GRID.replace("[0]", '["0-99999999999999"]'),
        "seed range '0-99999999999999' has 100,000,000,000,000 seeds; at most 10,000 do",
    ),
}


@pytest.mark.parametrize("case", SWEEP_CASES, ids=list(SWEEP_CASES))
def test_sweep(case, tmp_path, capsys):
    """A sweep file the trainer or the grid would refuse: one line, exit status 2, before any cell (every
    cell is checked with the trainer's own checker, so none fails after others have run)."""
    text, message = SWEEP_CASES[case]
    config = tmp_path / "sweep.toml"
    config.write_bytes(text if isinstance(text, bytes) else text.encode())
    root = tmp_path / "root"
    assert sweep_main(["--config", str(config), "--root", str(root), "--dry-run"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("error: ") and message in err, err
    assert not root.exists()


def _run_config(edit):
    def damage(run: Path) -> None:
        path = run / "config.json"
        path.write_text(edit(json.loads(path.read_text())))

    return damage


RUN_FOLDER_CASES = {
    "a config.json whose train section is text": (
        _run_config(lambda c: json.dumps({**c, "train": "x"})),
        "config.json is not a readable agents.train config (its 'train' is not an object or its 'preset' not "
        "a name): it was edited or is damaged; put back the file the trainer wrote, or move the folder away",
    ),
    "a config.json with a seed that is text": (
        _run_config(lambda c: json.dumps({**c, "train": {**c["train"], "seed": "0"}})),
        "config.json is not a readable agents.train config (train.seed is '0')",
    ),
    "a config.json nested 100,000 deep": (
        _run_config(lambda c: "[" * 100_000 + "]" * 100_000),
        "config.json is nested too deeply to be a record of a run",
    ),
    "a config.json that is not JSON": (_run_config(lambda c: "{not json"), "config.json is not valid JSON"),
}


@pytest.mark.parametrize("case", RUN_FOLDER_CASES, ids=list(RUN_FOLDER_CASES))
@pytest.mark.parametrize("surface", ["sweep", "report", "adopt"])
def test_run_folder(case, surface, toy_run, tmp_path, capsys):
    """A run folder whose config.json was edited or damaged, met by a sweep (the cell's folder), its report
    and adopt: one line naming the file, exit status 2."""
    damage, message = RUN_FOLDER_CASES[case]
    root = tmp_path / "root"
    run = root / "Toy-ZS-v0_train/care-toy/bcmdp/50/s0" if surface == "sweep" else tmp_path / "run"
    shutil.copytree(toy_run, run)
    damage(run)
    if surface == "sweep":
        grid = ["--presets", "care-toy", "--seeds", "0", "--env-ids", "bcmdp/Toy-ZS-v0", "--splits", "train"]
        argv = ["--root", str(root), *grid, "--steps-per-task", "50", "--dry-run"]
    elif surface == "report":
        argv = ["report", str(run), "--out", str(tmp_path / "report"), "--no-plots"]
    else:
        argv = ["adopt", str(run), "--root", str(root)]
    assert sweep_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("error: ") and message in err, err
    assert not (tmp_path / "report").exists()


ADOPT_CASES = {
    "a folder without a run": (lambda run: (run / "config.json").unlink(), "has no agents.train config.json"),
    "a folder whose config.json is another program's": (
        _run_config(lambda c: json.dumps({"architectures": ["BertModel"]})),
        "has no agents.train config.json; adopt a run folder",
    ),
}


@pytest.mark.parametrize("case", ADOPT_CASES, ids=list(ADOPT_CASES))
def test_adopt(case, toy_run, tmp_path, capsys):
    damage, message = ADOPT_CASES[case]
    run = tmp_path / "run"
    shutil.copytree(toy_run, run)
    damage(run)
    assert sweep_main(["adopt", str(run), "--root", str(tmp_path / "root")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("error: ") and message in err, err
    assert not (tmp_path / "root").exists()


# -- checkpoints ------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def toy_run(tmp_path_factory):
    """A few steps of CARE on the toy zero-shot split: a real run folder with a real checkpoint."""
    from agents.trainer import Trainer

    run = tmp_path_factory.mktemp("bad-inputs") / "run"
    trainer = Trainer(tiny_config(run, env_id="bcmdp/Toy-ZS-v0", steps_per_task=50), quiet=True)
    trainer.run()
    trainer.close()
    return run


CHECKPOINT_CASES = {
    "another suite (other tasks under the same ids)": (
        dict(env_id="bcmdp/MT1-v0", split="all", env_kwargs={"task": "reach"}, vector_strategy="sync"),
        "other tasks under the same ids",
    ),
    "an observation without the embedding it reads": (
        dict(env_kwargs={"context": ["task_id"]}),
        r"lacks \['embedding'\]",
    ),
    "another embedding model": (dict(env_kwargs={"embedding_model": "TINY"}), "trained on embeddings of"),
    "other descriptions of a trained task under the same model": (
        dict(split="train", env_kwargs={"descriptions": {"reach-red": "Stay where you are."}}),
        "obs\\['embedding'\\] of task id 0 is not the embedding",
    ),
    "a policy option the loader does not take": (
        dict(policy_options={"allow_new_embedings": "true"}),
        "allow_new_embeddings",
    ),
}


@pytest.mark.parametrize("case", CHECKPOINT_CASES, ids=list(CHECKPOINT_CASES))
def test_checkpoint(case, toy_run, tiny_model_dir):
    kwargs, message = CHECKPOINT_CASES[case]
    kwargs = {**TOY, "episodes_per_task": 1, **copy.deepcopy(kwargs)}
    if kwargs.get("env_kwargs", {}).get("embedding_model") == "TINY":
        kwargs["env_kwargs"]["embedding_model"] = str(tiny_model_dir)
    with pytest.raises(Exception, match=message):  # noqa: B017 - the loader's or the policy's error
        evaluate(str(toy_run), kwargs.pop("env_id"), **kwargs)


def _edit_checkpoint(run: Path, edit) -> None:
    import torch

    state = torch.load(run / "checkpoint.pt", weights_only=True)
    edit(state)
    torch.save(state, run / "checkpoint.pt")


def _counter(name, value):
    return lambda state: state["counters"].update({name: value})


def _agent_config(**changes):
    def edit(state):
        config = json.loads(state["config"]["agent"])
        state["config"]["agent"] = json.dumps({**config, **changes})

    return edit


def _tensor(state):
    import torch

    nets = state["agent"]["nets"]
    nets[next(iter(nets))] = torch.zeros(3, 3)


DAMAGED_CHECKPOINT_CASES = {
    "an empty checkpoint.pt": (
        lambda run: (run / "checkpoint.pt").write_bytes(b""),
        "checkpoint.pt is empty (0 bytes), not a checkpoint",
    ),
    "a tensor of other sizes": (
        lambda run: _edit_checkpoint(run, _tensor),
        "its agent does not fit (RuntimeError: size mismatch for ",
    ),
    "an agent config the tensors no longer fit": (
        lambda run: _edit_checkpoint(run, _agent_config(hidden_dim=32)),
        "its agent does not fit (RuntimeError: size mismatch for ",
    ),
    "an agent config of another version": (
        lambda run: _edit_checkpoint(run, _agent_config(no_such_field=1)),
        "its agent config does not fit (ValueError: CAREConfig has no field(s) ['no_such_field']",
    ),
    "a step edited to 10**12 (the resume looped for ever)": (
        lambda run: _edit_checkpoint(run, _counter("step", 10**12)),
        "its counters are not those of a run (step 1,000,000,000,000 (the budget is 50))",
    ),
    "a negative step": (
        lambda run: _edit_checkpoint(run, _counter("step", -50)),
        "its counters are not those of a run (step -50 (the budget is 50)",
    ),
}


@pytest.mark.parametrize("case", DAMAGED_CHECKPOINT_CASES, ids=list(DAMAGED_CHECKPOINT_CASES))
@pytest.mark.parametrize("surface", ["resume", "evaluate"])
def test_damaged_checkpoint(case, surface, toy_run, tmp_path, capsys):
    """A checkpoint that is empty, edited or of another version: one line naming the file and what does
    not fit, exit status 2, from a resume and from an evaluation alike."""
    damage, message = DAMAGED_CHECKPOINT_CASES[case]
    run = tmp_path / "run"
    shutil.copytree(toy_run, run)
    damage(run)
    if surface == "resume":
        assert train_main(["--resume", str(run), "--steps-per-task", "100", "--no-progress"]) == 2
        prefix = "error: "
    else:
        argv = ["evaluate", "--policy", str(run), "--env", "Toy-ZS-v0", "--protocol", "care", "--no-progress"]
        assert cli_main([*argv, "--out", str(tmp_path / "r.json")]) == 2
        prefix = "bcmdp evaluate: error: "
    *notes, err = capsys.readouterr().err.strip().splitlines()
    assert all(n.startswith("resume: steps_per_task") for n in notes), notes  # the budget extended
    assert err.startswith(prefix) and str(run / "checkpoint.pt") in err and message in err, err


SWEEP_CHECKPOINT_CASES = (
    "an empty checkpoint.pt",
    "a step edited to 10**12 (the resume looped for ever)",
    "a negative step",
)


@pytest.mark.parametrize("case", SWEEP_CHECKPOINT_CASES)
def test_damaged_checkpoint_in_a_sweep(case, toy_run, tmp_path):
    """The sweep's plan reads a cell's checkpoint with the trainer's own checks: an edited step is never
    planned as finished (10**12 steps of a 50-step budget), and the plan's one line names what is wrong;
    the cell is resumed, where the trainer refuses it in that line (exit status 2)."""
    damage, message = DAMAGED_CHECKPOINT_CASES[case]
    grid = Grid(
        presets=("care-toy",),
        seeds=(0,),
        env_ids=("bcmdp/Toy-ZS-v0",),
        steps_per_task=(50,),
        train={"eval_every": 0, "eval_episodes": 1},
        overrides=CELL_AGENT,
    )
    (cell,) = expand([grid])
    root = tmp_path / "root"
    shutil.copytree(toy_run, root / cell.path)
    assert plan(cell, root).action == "finished"  # the intact run
    damage(root / cell.path)
    planned = plan(cell, root)
    text = planned.describe()
    assert planned.action == "resume" and "\n" not in text and message in text, text


@pytest.mark.parametrize("case", RUN_FOLDER_CASES, ids=list(RUN_FOLDER_CASES))
def test_evaluate_reads_a_run_from_its_checkpoint_whatever_its_config(case, toy_run, tmp_path):
    """``bcmdp evaluate --policy RUN`` takes the run's settings from its checkpoint, the agent it
    evaluates: a config.json that was edited or damaged (nested 100,000 deep, a train section that is
    text) is not read, so it is neither a traceback nor another protocol."""
    from agents.checkpoint import load_checkpoint

    damage, _ = RUN_FOLDER_CASES[case]
    run = tmp_path / "run"
    shutil.copytree(toy_run, run)
    damage(run)
    out = tmp_path / "r.json"
    argv = ["evaluate", "--policy", str(run), "--env", "Toy-ZS-v0", "--no-progress", "--out", str(out)]
    assert cli_main(argv) == 0
    record, train = json.loads(out.read_text()), json.loads(load_checkpoint(toy_run)["config"]["train"])
    ran = (record["seed"], record["protocol"]["episodes_per_task"], record["protocol"]["max_episode_steps"])
    assert ran == (train["seed"], train["eval_episodes"], train["max_episode_steps"])


def test_new_embeddings_are_evaluated_only_when_asked_and_recorded(toy_run):
    other = {"descriptions": {"reach-red": "Stay where you are."}}
    options = {"allow_new_embeddings": "true"}
    kwargs = dict(split="train", episodes_per_task=1, env_kwargs=other, policy_options=options)
    record = evaluate(str(toy_run), "bcmdp/Toy-ZS-v0", **kwargs)
    assert record["policy_options"] == options
    assert evaluate(str(toy_run), **TOY, episodes_per_task=1)["policy_options"] == {}


def test_checkpoint_records_where_the_agent_fits(toy_run):
    from agents.checkpoint import load_checkpoint

    state = load_checkpoint(toy_run)
    fits = state["context"]
    assert state["env_id"] == "bcmdp/Toy-ZS-v0" and state["split"] == "train"
    assert fits["suite_tasks"] == list(bcmdp.get_suite("Toy-ZS").tasks)
    assert fits["observation_keys"] == ["embedding", "observation", "task_id"]
    assert fits["embedding_model"] == E.DEFAULT_MODEL
    trained = bcmdp.get_suite("Toy-ZS").split("train")
    ids = [bcmdp.get_suite("Toy-ZS").task_id(t) for t in trained]
    assert fits["embedding_task_ids"] == sorted(ids)
    np.testing.assert_array_equal(
        fits["embedding_rows"].numpy(), E.embed_tasks(list(bcmdp.get_suite("Toy-ZS").tasks))[sorted(ids)]
    )


# -- the embedding cache ----------------------------------------------------------------------------------

TEXTS = ["Open the drawer.", "Close the window."]


def _row(cache: Path, text: str) -> Path:
    (entry,) = [p for p in cache.iterdir() if p.is_dir()]
    return entry / f"{E.text_sha256(text)}.npy"


def _nan_row(path: Path) -> None:
    np.save(path, np.full(32, np.nan, np.float32))


def _zero_row(path: Path) -> None:
    np.save(path, np.zeros(32, np.float32))


def _empty(path: Path) -> None:
    path.write_bytes(b"")


def _manifest_list(path: Path) -> None:
    (path.parent / "manifest.json").write_text("[1, 2]")


def _manifest_empty(path: Path) -> None:
    (path.parent / "manifest.json").write_text("")


CACHE_CASES = {
    "a row of NaN": (_nan_row, "non-finite values"),
    "a row of zeros (not a unit vector)": (_zero_row, "has norm 0, not 1"),
    "an empty row file": (_empty, "unreadable cache file"),
    "a manifest that is not an object": (_manifest_list, "malformed cache manifest"),
    "an empty manifest": (_manifest_empty, "unreadable cache manifest"),
}


@pytest.mark.parametrize("case", CACHE_CASES, ids=list(CACHE_CASES))
def test_embedding_cache(case, tiny_model_dir, tmp_path):
    damage, message = CACHE_CASES[case]
    E.embed_texts(TEXTS, model=tiny_model_dir, cache_dir=tmp_path)
    damage(_row(tmp_path, TEXTS[0]))
    with pytest.raises(E.CacheError, match=message):
        E.embed_texts(TEXTS, model=tiny_model_dir, cache_dir=tmp_path)


def _nan_in_table(npy: Path, manifest: Path) -> None:
    table = np.load(npy)
    table[5, 7] = np.nan
    np.save(npy, table)


def _empty_table(npy: Path, manifest: Path) -> None:
    npy.write_bytes(b"")


def _manifest_without_rows(npy: Path, manifest: Path) -> None:
    manifest.write_text('{"dim": 384}')


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (_nan_in_table, "row 5 .* holds non-finite values"),
        (_empty_table, "could not be read"),
        (_manifest_without_rows, "manifest .* is malformed"),
    ],
    ids=["shipped table with a NaN", "empty shipped table", "shipped manifest without rows"],
)
def test_shipped_table(tmp_path, damage, message):
    for suffix in (".npy", ".json"):
        shutil.copy(E.TABLE_DIR / f"{E.DEFAULT_MODEL}{suffix}", tmp_path / f"{E.DEFAULT_MODEL}{suffix}")
    npy, man = tmp_path / f"{E.DEFAULT_MODEL}.npy", tmp_path / f"{E.DEFAULT_MODEL}.json"
    manifest = json.loads(man.read_text())
    manifest.pop("array_sha256", None)  # so the damage itself is what is detected
    man.write_text(json.dumps(manifest))
    damage(npy, man)
    with pytest.raises(E.EmbeddingError, match=message):
        E._load_table(tmp_path)
