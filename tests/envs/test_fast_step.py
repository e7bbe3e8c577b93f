"""The fast step gives Meta-World's numbers bit for bit, on every task (a guard against Meta-World drift).

Two envs step side by side, one with ``fast_step=True`` and one on Meta-World's own code path
(``fast_step=False``), with the same goal variations and the same actions: uniformly random ones and
Meta-World's scripted experts with Gaussian noise of several sizes (so grasps, lifts, successes and
failures all occur). Observations, rewards and every info value must be equal as bits and of the same
type, resets included, and so must the physics state at the end of each episode.
"""

from __future__ import annotations

import pickle
import struct
from typing import Any

import mujoco
import numpy as np
import pytest

from bcmdp.envs.fast_step import FastStepper, supported
from bcmdp.envs.fast_step.rotation import matrix_to_quat
from bcmdp.envs.fast_step.shaping import gaussian, hamacher, long_tail
from bcmdp.envs.metaworld import MetaWorldBCMDP, scripted_action
from bcmdp.suites import SUITES
from bcmdp.tasks import get_task

ALL_TASKS = SUITES["MT50"].tasks
NOISES = (None, 0.0, 0.1, 0.3, 1.0)
"""Per episode, cycled: None is uniform random actions, a number the expert's noise scale."""
DTYPES = (np.float32, np.float64)
"""The actions' dtype per episode, cycled (Meta-World steps in the action's dtype): with NOISES, 10
episodes cover every pair."""
OTHER_DTYPES = (np.float16, np.longdouble)
GRIPPER_TASKS = ("pick-place", "door-open", "box-close", "stick-push", "bin-picking", "sweep-into")
"""Tasks whose rewards read the gripper command (a scalar of the action's dtype) in different ways."""


def _same(a: Any, b: Any) -> bool:
    """Equal as bits and of one type (a float's sign of zero and NaN payload count)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    if isinstance(a, (float, np.floating)):
        fmt = "f" if isinstance(a, np.float32) else "d"
        return struct.pack(fmt, a) == struct.pack(fmt, b)
    return bool(a == b)


def _diff(what: str, fast: Any, ref: Any) -> str | None:
    if _same(fast, ref):
        return None
    if isinstance(fast, np.ndarray) and isinstance(ref, np.ndarray) and fast.shape == ref.shape:
        where = [i for i, (a, b) in enumerate(zip(fast, ref)) if a.tobytes() != b.tobytes()]
        return f"{what}: differs at {where}: fast {fast[where].tolist()} != Meta-World {ref[where].tolist()}"
    return f"{what}: fast {fast!r} ({type(fast).__name__}) != Meta-World {ref!r} ({type(ref).__name__})"


def _compare_step(where: str, fast: tuple, ref: tuple) -> list[str]:
    (obs, reward, info), (ref_obs, ref_reward, ref_info) = fast, ref
    problems = [
        _diff(f"{where} observation", obs["observation"], ref_obs["observation"]),
        _diff(f"{where} reward", reward, ref_reward),
    ]
    if list(info) != list(ref_info):
        problems.append(f"{where} info keys {list(info)} != {list(ref_info)}")
    problems += [_diff(f"{where} info[{k!r}]", info[k], ref_info[k]) for k in ref_info if k in info]
    return [p for p in problems if p]


def _physics_state(env: MetaWorldBCMDP) -> np.ndarray:
    sim = env._sims[env.task]
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(sim.model, spec))
    mujoco.mj_getState(sim.model, sim.data, state, spec)
    return state


def compare_task(
    task: str, episodes: int, steps: int, seed: int = 0, dtypes: tuple[type, ...] = DTYPES
) -> tuple[list[str], dict[str, int]]:
    """Mismatches between the fast step and Meta-World's over ``episodes`` of ``steps`` on ``task``, the
    actions of episode ``e`` in ``dtypes[e % len(dtypes)]``.

    Returns the first few problems (empty if identical) and counts: steps compared, steps with
    ``success``, with ``grasp_success`` and with the success reward of 10.
    """
    fast = MetaWorldBCMDP(suite="MT50", task=task, fast_step=True)
    ref = MetaWorldBCMDP(suite="MT50", task=task, fast_step=False)
    rng = np.random.default_rng([seed, SUITES["MT50"].task_id(task)])
    problems: list[str] = []
    counts = {"steps": 0, "success": 0, "grasp_success": 0, "reward_10": 0}
    for episode in range(episodes):
        variation = int(rng.integers(50))
        noise = NOISES[episode % len(NOISES)]
        dtype = dtypes[episode % len(dtypes)]
        obs, info = fast.reset(seed=seed, options={"task": task, "variation": variation})
        ref_obs, ref_info = ref.reset(seed=seed, options={"task": task, "variation": variation})
        problems += _compare_step(f"{task} ep {episode} reset", (obs, 0.0, info), (ref_obs, 0.0, ref_info))
        for t in range(steps):
            if noise is None:
                action = rng.uniform(-1, 1, 4).astype(dtype)
            else:
                action = scripted_action(task, ref_obs["observation"])
                action = np.clip(action + rng.normal(0, noise, 4), -1, 1).astype(dtype)
            obs, reward, _, _, info = fast.step(action)
            ref_obs, ref_reward, _, _, ref_info = ref.step(action)
            counts["steps"] += 1
            counts["success"] += ref_info["success"] > 0
            counts["grasp_success"] += ref_info["grasp_success"] > 0
            counts["reward_10"] += ref_reward == 10
            where = f"{task} ep {episode} step {t}"
            problems += _compare_step(where, (obs, reward, info), (ref_obs, ref_reward, ref_info))
            if len(problems) >= 5:
                return problems, counts
        problems += [
            p for p in [_diff(f"{task} ep {episode} physics", _physics_state(fast), _physics_state(ref))] if p
        ]
    return problems, counts


def test_every_task_has_a_fast_step():
    missing = [t for t in ALL_TASKS if not supported(get_task(t).env_name)]
    assert not missing


@pytest.mark.parametrize("task", ALL_TASKS)
def test_fast_step_equals_metaworld(task):
    problems, counts = compare_task(task, episodes=3, steps=60)
    assert not problems, "\n".join(problems)
    assert counts["steps"] == 180


@pytest.mark.slow
@pytest.mark.parametrize("task", ALL_TASKS)
def test_fast_step_equals_metaworld_long(task):
    problems, counts = compare_task(task, episodes=10, steps=500, seed=1)
    assert not problems, "\n".join(problems)
    assert counts["steps"] == 5000


@pytest.mark.parametrize(
    "task",
    [*GRIPPER_TASKS, *(pytest.param(t, marks=pytest.mark.slow) for t in ALL_TASKS if t not in GRIPPER_TASKS)],
)
def test_fast_step_equals_metaworld_for_other_float_dtypes(task):
    """float16 and longdouble actions take Meta-World's NumPy expression for the hand and keep their
    dtype in the rewards; every task under ``-m slow``."""
    problems, counts = compare_task(task, episodes=2, steps=60, seed=2, dtypes=OTHER_DTYPES)
    assert not problems, "\n".join(problems)
    assert counts["steps"] == 120


PICKLE_TASKS = ("bin-picking", "pick-place", "door-lock", "basketball", "dial-turn", "stick-pull")
"""Those with state beyond physics or live views of MuJoCo's arrays; every task under ``-m slow``."""


@pytest.mark.parametrize(
    "task",
    [*PICKLE_TASKS, *(pytest.param(t, marks=pytest.mark.slow) for t in ALL_TASKS if t not in PICKLE_TASKS)],
)
def test_unpickled_env_continues_exactly(task):
    """Mid-episode pickling restores the physics and what the rewards remember (bin-picking's margin)."""
    env = MetaWorldBCMDP(suite="MT50", task=task)
    env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (40, 4)).astype(np.float32)
    for action in actions[:20]:
        env.step(action)
    clone = pickle.loads(pickle.dumps(env))
    for t, action in enumerate(actions[20:]):
        original, copy = env.step(action), clone.step(action)
        problems = _compare_step(
            f"{task} step {20 + t}", (original[0], original[1], original[4]), (copy[0], copy[1], copy[4])
        )
        assert not problems, "\n".join(problems)


def test_fast_step_is_on_by_default_and_off_on_request():
    assert MetaWorldBCMDP(suite="MT10").fast_step
    env = MetaWorldBCMDP(suite="MT10", fast_step=False)
    env.reset(seed=0, options={"task": "reach"})
    assert not env._steppers
    on = MetaWorldBCMDP(suite="MT10")
    on.reset(seed=0, options={"task": "reach"})
    assert isinstance(on._steppers["reach"], FastStepper)


def test_shaping_equals_metaworlds_reward_utils_for_every_argument_type():
    from metaworld.utils import reward_utils

    rng = np.random.default_rng(0)
    for i in range(20000):
        x, lower = rng.uniform(-0.5, 1.0), rng.choice([0.0, 0.01, 0.02])
        upper, margin = lower + rng.choice([0.0, 0.005, 0.05]), rng.choice([0.0, rng.uniform(0, 0.5)])
        for convert in (float, np.float64, np.float32):
            args = (convert(x), lower, upper, convert(margin) if i % 2 else margin)
            for sigmoid, ours in (("long_tail", long_tail), ("gaussian", gaussian)):
                ref = reward_utils.tolerance(args[0], bounds=args[1:3], margin=args[3], sigmoid=sigmoid)
                got = ours(*args)
                assert _same(got, ref), (sigmoid, args, got, ref)
        a, b = rng.uniform(0, 1, 2)
        for pair in ((a, b), (np.float64(a), b), (a, np.float32(b)), (0, b), (0.0, 0.0)):
            assert _same(hamacher(*pair), reward_utils.hamacher_product(*pair)), pair
    with pytest.raises(ValueError, match="margin"):
        long_tail(0.5, 0, 0.1, -1.0)


def test_matrix_to_quat_equals_scipy_including_ties_and_non_orthogonal():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    matrices = [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    matrices += [
        np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]),
        np.array([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]]),
    ]
    mat = np.empty(9)
    for i in range(3000):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        mujoco.mju_quat2Mat(mat, q)
        noise = (1e-13, 1e-12, 3e-12, 1e-9)[i % 4] if i % 3 == 0 else 0.0
        matrices.append(mat.reshape(3, 3) + noise * rng.normal(size=(3, 3)))
    for m in matrices:
        ref = Rotation.from_matrix(m).as_quat()
        assert ref.tolist() == list(matrix_to_quat(m.reshape(9).tolist())), m
