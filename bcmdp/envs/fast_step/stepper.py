"""One Meta-World step on MuJoCo's arrays: action to mocap and gripper, physics, observation, reward.

:class:`FastStepper` does what ``SawyerXYZEnv.step`` does, number for number, for one task (see
:mod:`bcmdp.envs.fast_step`). It does not hold the episode: Meta-World's env does. The stepper reads
the values each reset leaves there (goal, initial object and gripper positions, ...) from the env's
attribute dict and writes back what a step changes (``curr_path_length``, ``_prev_obs``,
``_last_stable_obs`` and the few task attributes a reward sets on first use), so pickling the env,
rendering it, or stepping it with Meta-World's own ``step`` all see one state.
"""

from __future__ import annotations

import math
from collections.abc import MutableMapping
from typing import Any

import mujoco
import numpy as np

from bcmdp.envs.fast_step.tasks import TASKS, Task

_MOCAP_QUAT = np.array([1.0, 0.0, 1.0, 0.0])
"""The hand orientation Meta-World holds the mocap body at every step."""


def clip(x: float, low: float, high: float) -> float:
    """``np.clip`` of one float: NaN stays NaN; else ``x if x > low else low``, then the same for ``high``."""
    if x != x:
        return x
    x = x if x > low else low
    return x if x < high else high


def supported(env_name: str) -> bool:
    """Whether :class:`FastStepper` knows the Meta-World task ``env_name`` (e.g. ``"reach-v3"``)."""
    return env_name in TASKS


class FastStepper:
    """Steps one Meta-World task (``env_name``) on its ``model`` and ``data``.

    ``env`` is the Meta-World env's attribute dict (``vars(env)``); call :meth:`begin_episode`
    after each of Meta-World's resets.
    """

    def __init__(
        self,
        env_name: str,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        env: MutableMapping[str, Any],
    ) -> None:
        if model.nmocap != 1 or model.nu != 2:
            raise ValueError(f"{env_name}: expected one mocap body and two actuators (Meta-World's Sawyer)")
        self.env_name = env_name
        self.model, self.data, self.env = model, data, env
        self.task: Task = TASKS[env_name](model, data, env)
        self._frame_skip = int(env["frame_skip"])
        # Meta-World multiplies the clipped action by its scale (a Python float) in the action's dtype.
        # float32: the scale rounded to float32, the exact product of two float32 values then rounded
        # to float32 (by storing it in a float32 array); float64: the plain product.
        self._action_scale = float(env["action_scale"])
        self._delta = {
            np.dtype(np.float32): (float(np.float32(self._action_scale)), np.empty(3, dtype=np.float32)),
            np.dtype(np.float64): (self._action_scale, np.empty(3, dtype=np.float64)),
        }
        self._mocap_box = list(
            zip(
                np.asarray(env["mocap_low"], dtype=np.float64).tolist(),
                np.asarray(env["mocap_high"], dtype=np.float64).tolist(),
            )
        )
        body = mujoco.mjtObj.mjOBJ_BODY
        self._hand, self._right_claw, self._left_claw = (
            mujoco.mj_name2id(model, body, name) for name in ("hand", "rightclaw", "leftclaw")
        )
        self._mocap_pos, self._mocap_quat, self._ctrl = data.mocap_pos, data.mocap_quat, data.ctrl
        self._xpos = data.xpos
        self._bounded: list[tuple[int, float, float]] | None = None

    def begin_episode(self, obs_low: np.ndarray, obs_high: np.ndarray) -> None:
        """After Meta-World's reset: the bounds it clips step observations to (its observation space)."""
        if self.env["_partially_observable"]:
            raise ValueError("the fast step serves fully observable tasks (goal in the observation)")
        low, high = np.asarray(obs_low, dtype=np.float64), np.asarray(obs_high, dtype=np.float64)
        finite = np.isfinite(low) | np.isfinite(high)
        self._bounded = [(int(i), float(low[i]), float(high[i])) for i in np.flatnonzero(finite)]
        self.task.begin_episode()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, Any, bool, bool, dict[str, Any]]:
        """Meta-World's ``step(action)`` for a float ``action`` of shape (4,), in its own dtype."""
        if self._bounded is None:
            raise RuntimeError("call begin_episode() after the env's reset, before step()")
        model, data, env = self.model, self.data, self.env
        self._apply_action(action)
        mujoco.mj_step(model, data, nstep=self._frame_skip)
        # Meta-World's mj_forward after the physics is not only for the observation: the constraint
        # solver's result becomes the next step's warm start, so it shapes the trajectory.
        mujoco.mj_forward(model, data)
        env["curr_path_length"] += 1

        obs = self._observe()
        reward, info = self.task.evaluate(action, obs)
        return obs, reward, False, False, info

    def _apply_action(self, action: np.ndarray) -> None:
        # Hand: the mocap target moves by the clipped xyz action times the scale, in the action's dtype
        # as in Meta-World, and stays in the mocap box. Gripper: the raw last component, mirrored.
        fast = self._delta.get(action.dtype)
        if fast is None:  # another float dtype (float16, longdouble): Meta-World's NumPy expression
            moved = self._mocap_pos[0] + np.clip(action[:3], -1, 1) * self._action_scale
            self._mocap_pos[0] = np.clip(moved, self.env["mocap_low"], self.env["mocap_high"])
        else:
            scale, delta = fast
            x, y, z = action[:3].tolist()
            delta[:] = (clip(x, -1.0, 1.0) * scale, clip(y, -1.0, 1.0) * scale, clip(z, -1.0, 1.0) * scale)
            position = self._mocap_pos[0].tolist()
            self._mocap_pos[0] = [
                clip(p + d, low, high) for p, d, (low, high) in zip(position, delta.tolist(), self._mocap_box)
            ]
        self._mocap_quat[0] = _MOCAP_QUAT
        grip = action[3]
        self._ctrl[:] = (grip, -grip)

    def _observe(self) -> np.ndarray:
        """The 39-d observation: hand, gripper opening, objects, the previous frame's 18, goal; clipped.

        The previous frame is kept unclipped, as Meta-World keeps it; only the entries with finite
        bounds (hand, gripper, goal) can change when clipped.
        """
        env, xpos = self.env, self._xpos
        fingers = xpos[self._right_claw] - xpos[self._left_claw]
        current = xpos[self._hand].tolist()
        current.append(clip(math.sqrt(fingers.dot(fingers)) / 0.1, 0.0, 1.0))
        current += self.task.object_values()
        values = current + env["_prev_obs"].tolist() + env["_target_pos"].tolist()
        env["_prev_obs"] = np.array(current)
        for i, low, high in self._bounded:
            values[i] = clip(values[i], low, high)
        obs = np.array(values)
        env["_last_stable_obs"] = obs
        return obs
