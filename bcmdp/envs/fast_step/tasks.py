"""The 50 Meta-World v3 tasks: which objects each observation shows and each v2 reward with its info.

Each class mirrors one ``metaworld.envs.sawyer_*_v3`` environment, number for number and type for type
(``info`` values are floats, NumPy scalars, bools or ints exactly where Meta-World's are, so a vector
env stacks them into the same dtypes). Per-episode values come from ``self.env``, the Meta-World env's
attribute dict, read at every step because some are live views of MuJoCo's arrays (Meta-World keeps,
e.g., ``init_left_pad`` as a view of the pad's current position). Constants (radii, thresholds,
offsets) are Meta-World's, as facts of each task's definition.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from bcmdp.envs.fast_step.base import Slot, Task, xz_distance
from bcmdp.envs.fast_step.shaping import gaussian, hamacher, long_tail, norm

Info = dict[str, Any]
_ZERO_QUAT = (0.0, 0.0, 0.0, 0.0)
_PI = np.pi


def _info(success, near_object, grasp_success, grasp_reward, in_place_reward, obj_to_target, reward) -> Info:
    return {
        "success": success,
        "near_object": near_object,
        "grasp_success": grasp_success,
        "grasp_reward": grasp_reward,
        "in_place_reward": in_place_reward,
        "obj_to_target": obj_to_target,
        "unscaled_reward": reward,
    }


def _info_reward_first(
    success, near_object, grasp_success, grasp_reward, in_place, obj_to_target, reward
) -> Info:
    """The same fields with ``grasp_reward`` before ``grasp_success`` (the sweeping and sliding tasks)."""
    return {
        "success": success,
        "near_object": near_object,
        "grasp_reward": grasp_reward,
        "grasp_success": grasp_success,
        "in_place_reward": in_place,
        "obj_to_target": obj_to_target,
        "unscaled_reward": reward,
    }


def _scalar_norm(x: Any) -> float:
    """``np.linalg.norm`` of a scalar: the square root of its square."""
    return math.sqrt(x * x)


def _clip_unit(x: Any) -> Any:
    """``np.clip(x, 0.0, 1.0)`` of a scalar (a NumPy float64, as NumPy returns it)."""
    return np.float64(min(max(x, 0.0), 1.0) if x == x else x)


def _quat_reward(obs: np.ndarray, ideal: np.ndarray, tolerance: float) -> float:
    """1 minus the distance of the object's quaternion from ``ideal`` in units of ``tolerance``, >= 0."""
    return max(1.0 - norm(obs[7:11] - ideal) / tolerance, 0.0)


def _effort(action: np.ndarray) -> Any:
    """The gripper command clipped to [-1, 1], a NumPy scalar of the action's dtype (as ``np.clip``)."""
    kind = action.dtype.type
    return min(max(action[3], kind(-1)), kind(1))


class _Touching(Task):
    """A task whose info asks whether both pads touch its main object (a geom)."""

    main_geom = "objGeom"

    def __init__(self, model, data, env):
        super().__init__(model, data, env)
        self._main = self.id("geom", self.main_geom)

    def touching_main(self) -> bool:
        return self.touching(self._main)

    def grasp_info(self, obs, reward, to_target, tcp_to_obj, grasped, in_place, radius=0.07) -> Info:
        """The info of the pick, push and place tasks: success within ``radius`` of the target,
        near within 3 cm, and a grasp when both pads touch the object with the gripper open and the
        object 2 cm above its start."""
        grasp = float(self.touching_main() and obs[3] > 0 and obs[6] - 0.02 > self.env["obj_init_pos"][2])
        near = float(tcp_to_obj <= 0.03)
        return _info(float(to_target <= radius), near, grasp, grasped, in_place, to_target, reward)


# -- reaching ----------------------------------------------------------------------------------------
class Reach(Task):
    objects = (Slot(("body", "obj"), ("geom_mat", "objGeom")),)

    def _in_place(self):
        target = self.env["_target_pos"]
        to_target = norm(self.tcp() - target)
        return to_target, long_tail(to_target, 0, 0.05, norm(self.env["hand_init_pos"] - target))

    def reward(self, action, obs):
        to_target, in_place = self._in_place()
        reward = 10 * in_place
        return reward, _info(float(to_target <= 0.05), to_target, 1.0, to_target, in_place, to_target, reward)


class ReachWall(Reach):
    def reward(self, action, obs):
        to_target, in_place = self._in_place()
        reward = 10 * in_place
        return reward, _info(float(to_target <= 0.05), 0.0, 0.0, 0.0, in_place, to_target, reward)


# -- pushing, picking, placing ----------------------------------------------------------------------
class Push(_Touching):
    objects = (Slot(("body", "obj"), ("geom_mat", "objGeom")),)

    def reward(self, action, obs):
        env = self.env
        obj, opened, target, init = obs[4:7], obs[3], env["_target_pos"], env["obj_init_pos"]
        tcp_to_obj = norm(obj - self.tcp())
        to_target = norm(obj - target)
        in_place = long_tail(to_target, 0, 0.05, norm(init - target))
        grasped = self.caging(action, obj, 0.015, 0.05, 0.01, 0.005, high_density=True)
        reward = 2 * grasped
        if tcp_to_obj < 0.02 and opened > 0:
            reward += 1.0 + reward + 5.0 * in_place
        if to_target < 0.05:
            reward = 10.0
        return reward, self.grasp_info(obs, reward, to_target, tcp_to_obj, grasped, in_place, radius=0.05)


class PushWall(_Touching):
    objects = (Slot(("geom", "objGeom"), ("geom_mat", "objGeom")),)
    _SCALE = np.array([3.0, 1.0, 1.0])

    def reward(self, action, obs):
        env = self.env
        obj, opened, target, init = obs[4:7], obs[3], env["_target_pos"], env["obj_init_pos"]
        midpoint = np.array([-0.05, 0.77, obj[2]])
        tcp_to_obj = norm(obj - self.tcp())
        to_mid = long_tail(
            norm((obj - midpoint) * self._SCALE), 0, 0.05, norm((init - midpoint) * self._SCALE)
        )
        to_target = norm(obj - target)
        in_place = long_tail(to_target, 0, 0.05, norm(init - target))
        grasped = self.caging(action, obj, 0.015, 0.05, 0.01, 0.005, high_density=True)
        reward = 2 * grasped
        if tcp_to_obj < 0.02 and opened > 0:
            reward = 2.0 * grasped + 1.0 + 4.0 * to_mid
            if obj[1] > 0.75:
                reward = 2 * grasped + 1.0 + 4.0 + 3.0 * in_place
        if to_target < 0.05:
            reward = 10.0
        return reward, self.grasp_info(obs, reward, to_target, tcp_to_obj, grasped, in_place)


class PushBack(_Touching):
    objects = (Slot(("geom", "objGeom"), ("geom_mat", "objGeom")),)

    def reward(self, action, obs):
        env = self.env
        obj, opened, target, init = obs[4:7], obs[3], env["_target_pos"], env["obj_init_pos"]
        tcp_to_obj = norm(obj - self.tcp())
        to_target = norm(obj - target)
        start_to_target = norm(init - target)
        in_place = long_tail(to_target, 0, 0.05, start_to_target)
        grasped = self.pad_grip(obj, 0.007, 0.003, 0.01)
        reward = hamacher(grasped, in_place)
        if tcp_to_obj < 0.01 and 0 < opened < 0.55 and start_to_target - to_target > 0.01:
            reward += 1.0 + 5.0 * in_place
        if to_target < 0.05:
            reward = 10.0
        return reward, self.grasp_info(obs, reward, to_target, tcp_to_obj, grasped, in_place)


class PickPlace(_Touching):
    objects = (Slot(("body", "obj"), ("geom_mat", "objGeom")),)

    def _grasp(self, action, obj):
        # Pick-place's own caging: each pad's y offset from the object within [0.015, 0.05], the
        # x-z distance of the gripper centre, and the closing effort once caged.
        env = self.env
        obj_y = obj[1]
        left = long_tail(
            self.left_pad()[1] - obj_y, 0.015, 0.05, abs(abs(obj_y - env["init_left_pad"][1]) - 0.05)
        )
        right = long_tail(
            obj_y - self.right_pad()[1], 0.015, 0.05, abs(abs(obj_y - env["init_right_pad"][1]) - 0.05)
        )
        caging_y = hamacher(left, right)
        xz_margin = xz_distance(env["obj_init_pos"], env["init_tcp"]) - 0.005
        caging_xz = long_tail(xz_distance(self.tcp(), obj), 0, 0.005, xz_margin)
        closed = min(max(0, action[-1]), 1)
        caged = hamacher(caging_y, caging_xz)
        gripping = closed if caged > 0.97 else 0.0
        return (hamacher(caged, gripping) + caged) / 2

    def reward(self, action, obs):
        env = self.env
        obj, opened, target, init = obs[4:7], obs[3], env["_target_pos"], env["obj_init_pos"]
        to_target = norm(obj - target)
        tcp_to_obj = norm(obj - self.tcp())
        in_place = long_tail(to_target, 0, 0.05, norm(init - target))
        grasped = self._grasp(action, obj)
        reward = hamacher(grasped, in_place)
        if tcp_to_obj < 0.02 and opened > 0 and obj[2] - 0.01 > init[2]:
            reward += 1.0 + 5.0 * in_place
        if to_target < 0.05:
            reward = 10.0
        return reward, self.grasp_info(obs, reward, to_target, tcp_to_obj, grasped, in_place)


class PickPlaceWall(_Touching):
    objects = (Slot(("geom", "objGeom"), ("geom_mat", "objGeom")),)
    _SCALE = np.array([1.0, 1.0, 3.0])

    def reward(self, action, obs):
        env = self.env
        obj, opened, target, init = obs[4:7], obs[3], env["_target_pos"], env["obj_init_pos"]
        midpoint = np.array([target[0], 0.77, 0.25])
        tcp_to_obj = norm(obj - self.tcp())
        to_mid = long_tail(
            norm((obj - midpoint) * self._SCALE), 0, 0.05, norm((init - midpoint) * self._SCALE)
        )
        to_target = norm(obj - target)
        in_place = long_tail(to_target, 0, 0.05, norm(init - target))
        grasped = self.caging(action, obj, 0.015, 0.05, 0.01, 0.005)
        grasped_mid = hamacher(grasped, to_mid)
        reward = grasped_mid
        if tcp_to_obj < 0.02 and opened > 0 and obj[2] - 0.015 > init[2]:
            reward = grasped_mid + 1.0 + 4.0 * to_mid
            if obj[1] > 0.75:
                reward = grasped_mid + 1.0 + 4.0 + 3.0 * in_place
        if to_target < 0.05:
            reward = 10.0
        return reward, self.grasp_info(obs, reward, to_target, tcp_to_obj, grasped, in_place)


class PickOutOfHole(Task):
    objects = (Slot(("body", "obj"), ("body", "obj")),)

    def reward(self, action, obs):
        env = self.env
        obj, target, init = obs[4:7], env["_target_pos"], env["obj_init_pos"]
        gripper = self.tcp()
        to_target = norm(obj - target)
        tcp_to_obj = norm(obj - gripper)
        radius = norm(gripper[:2] - init[:2])
        floor = 0.0 if radius <= 0.03 else 0.015 * np.log(radius - 0.03) + 0.15
        above_floor = 1.0 if gripper[2] >= floor else long_tail(max(floor - gripper[2], 0.0), 0.0, 0.01, 0.02)
        grasped = self.caging(
            action, obj, 0.015, 0.02, 0.01, 0.03, desired_gripper_effort=0.1, high_density=True
        )
        in_place = long_tail(to_target, 0, 0.02, norm(init - target))
        reward = hamacher(grasped, in_place)
        holding = tcp_to_obj < 0.04 and obj[2] - 0.02 > init[2] and not obs[3] < 0.33
        if holding:
            reward += 1.0 + 5.0 * hamacher(in_place, above_floor)
        if to_target < 0.05:
            reward = 10.0
        return reward, _info(
            float(to_target <= 0.07),
            float(tcp_to_obj <= 0.03),
            float(holding),
            grasped,
            in_place,
            to_target,
            reward,
        )


class BinPicking(Task):
    objects = (Slot(("body", "obj"), ("body", "obj")),)

    def reward(self, action, obs):
        env = self.env
        hand, obj, target, init = obs[:3], obs[4:7], env["_target_pos"], env["obj_init_pos"]
        to_target = norm(obj - target)
        if env["_target_to_obj_init"] is None:  # Meta-World's margin is the first step's distance
            env["_target_to_obj_init"] = to_target
        in_place = long_tail(to_target, 0, 0.05, env["_target_to_obj_init"])
        floor = min(
            0.02 * np.log(radius - 0.03) + 0.2 if radius > 0.03 else 0.0
            for radius in (norm(hand[:2] - init[:2]), norm(hand[:2] - target[:2]))
        )
        above_floor = 1.0 if hand[2] >= floor else long_tail(max(floor - hand[2], 0.0), 0.0, 0.01, 0.05)
        grasped = self.caging(
            action, obj, 0.015, 0.05, 0.01, 0.01, desired_gripper_effort=0.7, high_density=True
        )
        reward = hamacher(grasped, in_place)
        near = norm(obj - hand) < 0.04
        holding = near and bool(obj[2] - 0.02 > init[2]) and not bool(obs[3] < 0.43)
        if holding:
            reward += 1.0 + 5.0 * hamacher(above_floor, in_place)
        if to_target < 0.05:
            reward = 10.0
        return reward, _info(
            float(to_target <= 0.05), float(near), float(holding), grasped, in_place, to_target, reward
        )


class Basketball(Task):
    objects = (Slot(("body", "bsktball"), ("body", "bsktball")),)
    _SCALE = np.array([1.0, 1.0, 2.0])

    def reward(self, action, obs):
        env = self.env
        obj, init = obs[4:7], env["obj_init_pos"]
        target = env["_target_pos"].copy()
        target[2] = 0.3
        to_target = norm((obj - target) * self._SCALE)
        in_place = long_tail(to_target, 0, 0.08, norm((init - target) * self._SCALE))
        opened = float(obs[3])
        tcp_to_obj = norm(obj - self.tcp())
        grasped = self.caging(action, obj, 0.025, 0.06, 0.01, 0.005, high_density=True)
        holding = tcp_to_obj < 0.035 and opened > 0 and obj[2] - 0.01 > init[2]
        if holding:
            grasped = 1.0
        reward = hamacher(grasped, in_place)
        if holding:
            reward += 1.0 + 5.0 * in_place
        if to_target < 0.08:
            reward = 10.0
        grasp = float(opened > 0 and obj[2] - 0.03 > init[2])
        return reward, _info(
            float(to_target <= 0.08), float(tcp_to_obj <= 0.05), grasp, grasped, in_place, to_target, reward
        )


class ShelfPlace(_Touching):
    objects = (Slot(("body", "obj"), ("geom_mat", "objGeom")),)

    def reward(self, action, obs):
        env = self.env
        obj, opened, target, init = obs[4:7], obs[3], env["_target_pos"], env["obj_init_pos"]
        to_target = norm(obj - target)
        tcp_to_obj = norm(obj - self.tcp())
        in_place = long_tail(to_target, 0, 0.05, norm(init - target))
        grasped = self.caging(action, obj, 0.02, 0.05, 0.01, 0.01)
        reward = hamacher(grasped, in_place)
        below_shelf = 0.0 < obj[2] < 0.24 and target[0] - 0.15 < obj[0] < target[0] + 0.15
        if below_shelf and target[1] - 3 * 0.05 < obj[1] < target[1]:
            # Under the shelf in front of it: the closer to the table and the shelf, the less credit.
            z_scaling = (0.24 - obj[2]) / 0.24
            y_scaling = (obj[1] - (target[1] - 3 * 0.05)) / (3 * 0.05)
            in_place = _clip_unit(in_place - hamacher(y_scaling, z_scaling))
        if below_shelf and obj[1] > target[1]:
            in_place = 0.0
        if tcp_to_obj < 0.025 and opened > 0 and obj[2] - 0.01 > init[2]:
            reward += 1.0 + 5.0 * in_place
        if to_target < 0.05:
            reward = 10.0
        return reward, self.grasp_info(obs, reward, to_target, tcp_to_obj, grasped, in_place)


class HandInsert(_Touching):
    objects = (Slot(("body", "obj"), ("body", "obj")),)

    def reward(self, action, obs):
        env = self.env
        obj, opened, target, init = obs[4:7], obs[3], env["_target_pos"], env["obj_init_pos"]
        to_target = norm(obj - target)
        in_place = long_tail(to_target, 0, 0.05, norm(init - target))
        grasped = self.caging(action, obj, 0.015, 0.05, 0.01, 0.005, high_density=True)
        reward = hamacher(grasped, in_place)
        tcp_to_obj = norm(obj - self.tcp())
        if tcp_to_obj < 0.02 and opened > 0:
            reward += 1.0 + 7.0 * in_place
        if to_target < 0.05:
            reward = 10.0
        return reward, self.grasp_info(obs, reward, to_target, tcp_to_obj, grasped, in_place, radius=0.05)


class PegInsertSide(Task):
    objects = (Slot(("site", "pegGrasp"), ("site_mat", "pegGrasp")),)
    _SCALE = np.array([1.0, 2.0, 2.0])

    def __init__(self, model, data, env):
        super().__init__(model, data, env)
        self._head = self.id("site", "pegHead")
        self._boxes = [
            (
                self.id("site", f"bottom_right_corner_collision_box_{i}"),
                self.id("site", f"top_left_corner_collision_box_{i}"),
            )
            for i in (1, 2)
        ]

    @staticmethod
    def _inside_box(point: np.ndarray, zero: np.ndarray, one: np.ndarray):
        # 1 outside the box; inside, the product of the point's fractions of the way from ``zero``.
        for p, a, b in zip(point.tolist(), zero.tolist(), one.tolist()):
            if not (a <= p <= b if b >= a else b <= p <= a):
                return 1.0
        diff = one - zero
        x = (point[0] - zero[0]) / diff[0]
        y = (point[1] - zero[1]) / diff[1]
        z = (point[2] - zero[2]) / diff[2]
        return x * y * z

    def reward(self, action, obs):
        env, sites = self.env, self.site_xpos
        obj, opened, target, init = obs[4:7], obs[3], env["_target_pos"], env["obj_init_pos"]
        head = sites[self._head].copy()
        tcp_to_obj = norm(obj - self.tcp())
        to_target = norm((head - target) * self._SCALE)
        in_place = long_tail(to_target, 0, 0.07, norm((env["peg_head_pos_init"] - target) * self._SCALE))
        (zero1, one1), (zero2, one2) = self._boxes
        box_1 = self._inside_box(head, sites[zero1].copy(), sites[one1].copy())
        box_2 = self._inside_box(head, sites[zero2].copy(), sites[one2].copy())
        in_place = hamacher(in_place, hamacher(box_2, box_1))
        grasped = self.caging(action, obj, 0.0075, 0.03, 0.01, 0.005, high_density=True)
        lifted = tcp_to_obj < 0.08 and opened > 0 and obj[2] - 0.01 > init[2]
        if lifted:
            grasped = 1.0
        reward = hamacher(grasped, in_place)
        if lifted:
            reward += 1.0 + 5 * in_place
        if to_target <= 0.07:
            reward = 10.0
        grasp = float(tcp_to_obj < 0.02 and opened > 0 and obj[2] - 0.01 > init[2])
        return reward, _info(
            float(to_target <= 0.07), float(tcp_to_obj <= 0.03), grasp, grasped, in_place, to_target, reward
        )


class PegUnplugSide(Task):
    objects = (Slot(("site", "pegEnd"), ("body", "plug1")),)

    def reward(self, action, obs):
        env = self.env
        obj, opened, target, init = obs[4:7], obs[3], env["_target_pos"], env["obj_init_pos"]
        tcp_to_obj = norm(obj - self.tcp())
        to_target = norm(obj - target)
        grasped = self.caging(
            action, obj, 0.025, 0.05, 0.01, 0.005, desired_gripper_effort=0.8, high_density=True
        )
        in_place = long_tail(to_target, 0, 0.05, norm(init - target))
        pulled = opened > 0.5 and obj[0] - init[0] > 0.015
        reward = 2 * grasped
        if pulled and tcp_to_obj < 0.035:
            reward = 1 + 2 * grasped + 5 * in_place
        if to_target <= 0.05:
            reward = 10.0
        return reward, _info(
            float(to_target <= 0.07),
            float(tcp_to_obj <= 0.03),
            float(pulled),
            grasped,
            in_place,
            to_target,
            reward,
        )


# -- sweeping, sliding, kicking ----------------------------------------------------------------------
class Sweep(_Touching):
    objects = (Slot(("body", "obj"), ("body", "obj")),)

    def _target(self, obs):
        return self.env["_target_pos"]

    def reward(self, action, obs):
        obj, opened = obs[4:7], obs[3]
        target = self._target(obs)
        to_target = norm(obj - target)
        tcp_to_obj = norm(obj - self.tcp())
        in_place = long_tail(to_target, 0, 0.05, norm(self.env["obj_init_pos"] - target))
        grasped = self._grip(obj)
        reward = (2 * grasped) + (6 * hamacher(grasped, in_place))
        if to_target < 0.05:
            reward = 10.0
        grasp = float(self.touching_main() and opened > 0)
        return reward, _info_reward_first(
            float(to_target <= 0.05), float(tcp_to_obj <= 0.03), grasp, grasped, in_place, to_target, reward
        )

    def _grip(self, obj):
        return self.pad_grip(obj, 0.02, 0.01, 0.005)


class SweepInto(Sweep):
    objects = (Slot(("body", "obj"), ("geom_mat", "objGeom")),)

    def _target(self, obs):
        target = self.env["_target_pos"]
        return np.array([target[0], target[1], obs[6]])

    def _grip(self, obj):
        return self.pad_grip(obj, 0.02, 0.005, 0.01)


class Soccer(_Touching):
    objects = (Slot(("body", "soccer_ball"), ("body_mat", "soccer_ball")),)
    _SCALE = np.array([3.0, 1.0, 1.0])

    def reward(self, action, obs):
        env = self.env
        obj, target, init = obs[4:7], env["_target_pos"], env["obj_init_pos"]
        tcp_to_obj = norm(obj - self.tcp())
        scaled_to_target = norm((obj - target) * self._SCALE)
        in_place = long_tail(scaled_to_target, 0, 0.07, norm((obj - init) * self._SCALE))
        goal_line = target[1] - 0.1
        if obj[1] > goal_line and abs(obj[0] - target[0]) > 0.10:  # past the line beside the goal
            in_place = _clip_unit(in_place - 2 * ((obj[1] - goal_line) / (1 - goal_line)))
        grasped = self.pad_grip(obj, 0.013, 0.01, 0.005)
        reward = (3 * grasped) + (6.5 * in_place)
        if scaled_to_target < 0.07:
            reward = 10.0
        to_target = norm(obj - target)
        return reward, self.grasp_info(obs, reward, to_target, tcp_to_obj, grasped, in_place)


class PlateSlide(Task):
    objects = (Slot(("geom", "puck"), ("geom_mat", "puck")),)

    def _distances(self, obs, margin_offset: float):
        env = self.env
        obj, target, init = obs[4:7], env["_target_pos"], env["obj_init_pos"]
        tcp = self.tcp()
        to_target = norm(obj - target)
        in_place = long_tail(to_target, 0, 0.05, norm(init - target) - margin_offset)
        tcp_to_obj = norm(tcp - obj)
        grasped = long_tail(tcp_to_obj, 0, 0.05, norm(env["init_tcp"] - init) - margin_offset)
        return tcp, to_target, tcp_to_obj, in_place, grasped

    def reward(self, action, obs):
        _, to_target, tcp_to_obj, in_place, grasped = self._distances(obs, 0.0)
        reward = 8 * hamacher(grasped, in_place)
        if to_target < 0.05:
            reward = 10.0
        return reward, _info_reward_first(
            float(to_target <= 0.07), float(tcp_to_obj <= 0.03), 0.0, grasped, in_place, to_target, reward
        )


class PlateSlideSide(PlateSlide):
    def _slide_reward(self, obs, low: Any, gain: Any):
        tcp, to_target, tcp_to_obj, in_place, grasped = self._distances(obs, 0.05)
        reward = 1.5 * grasped
        if tcp[2] <= 0.03 and tcp_to_obj < 0.07:
            reward = low + (gain * in_place)
        if to_target < 0.05:
            reward = 10.0
        return to_target, tcp_to_obj, in_place, grasped, reward

    def reward(self, action, obs):
        to_target, tcp_to_obj, in_place, grasped, reward = self._slide_reward(obs, 2.0, 7.0)
        return reward, _info_reward_first(
            float(to_target <= 0.07), float(tcp_to_obj <= 0.03), 0.0, grasped, in_place, to_target, reward
        )


class PlateSlideBack(PlateSlideSide):
    def reward(self, action, obs):
        to_target, tcp_to_obj, in_place, grasped, reward = self._slide_reward(obs, 2.0, 7.0)
        return reward, _info(
            float(to_target <= 0.07), float(tcp_to_obj <= 0.03), 0.0, grasped, in_place, to_target, reward
        )


class PlateSlideBackSide(PlateSlideSide):
    def reward(self, action, obs):
        to_target, tcp_to_obj, in_place, grasped, reward = self._slide_reward(obs, 2, 7)
        return reward, _info(
            float(to_target <= 0.07), float(tcp_to_obj <= 0.03), 0.0, grasped, in_place, to_target, reward
        )


# -- tools --------------------------------------------------------------------------------------------
class Hammer(Task):
    objects = (
        Slot(("body", "hammer"), ("body", "hammer")),
        Slot(("body", "nail_link"), ("body", "nail_link")),
    )
    _UPRIGHT = np.array([1.0, 0.0, 0.0, 0.0])
    _HEAD = np.array([0.16, 0.06, 0.0])

    def __init__(self, model, data, env):
        super().__init__(model, data, env)
        self._nail = self.joint_qpos_index("NailSlideJoint")

    def reward(self, action, obs):
        hand, hammer = obs[:3], obs[4:7]
        head = hammer + self._HEAD
        held = hammer.copy()
        if abs(hammer[0] - hand[0]) < 0.14 / 2.0:
            held[0] = hand[0]
        upright = _quat_reward(obs, self._UPRIGHT, 0.4)
        grab = self.caging(action, held, 0.015, 0.02, 0.01, 0.01, high_density=True)
        head_to_nail = np.float64(norm(self.env["_target_pos"] - head))
        in_place = 0.1 * float(head[2] > 0.02) + 0.9 * long_tail(head_to_nail, 0, 0.02, 0.2)
        reward = (2.0 * grab + 6.0 * in_place) * upright
        success = bool(self.qpos[self._nail] > 0.09)
        if success and reward > 5.0:
            reward = 10.0
        return reward, _info(float(success), upright, grab >= 0.5, grab, in_place, 0, reward)


class StickPull(_Touching):
    objects = (
        Slot(("body", "stick"), ("body_mat", "stick")),
        Slot(("site", "insertion"), _ZERO_QUAT),
    )
    _SCALE = np.array([1.0, 1.0, 2.0])
    _LIP = np.array([0.05, 0.0, 0.0])

    def __init__(self, model, data, env):
        super().__init__(model, data, env)
        self._stick_end = self.id("site", "stick_end")

    @staticmethod
    def _inserted(handle: np.ndarray, end: np.ndarray) -> Any:
        return (
            end[0] >= handle[0]
            and np.abs(end[1] - handle[1]) <= 0.040
            and np.abs(end[2] - handle[2]) <= 0.060
        )

    def reward(self, action, obs):
        env = self.env
        stick, handle, opened = obs[4:7], obs[11:14], obs[3]
        target, init, stick_init = env["_target_pos"], env["obj_init_pos"], env["stick_init_pos"]
        end = self.site_xpos[self._stick_end].copy()
        container = handle + self._LIP
        tcp_to_stick = norm(stick - self.tcp())
        handle_to_target = norm(handle - target)
        stick_in_place = long_tail(
            norm((stick - container) * self._SCALE),
            0,
            0.05,
            norm((stick_init - (init + self._LIP)) * self._SCALE),
        )
        stick_at_target = long_tail(norm(stick - target), 0, 0.05, norm(stick_init - target))
        container_in_place = long_tail(norm(container - target), 0, 0.05, norm(init - target))
        grasped = self.caging(action, stick, 0.014, 0.05, 0.01, 0.01, high_density=True)
        holding = tcp_to_stick < 0.02 and opened > 0 and stick[2] - 0.01 > stick_init[2]
        grasped = 1 if holding else grasped
        grasped_in_place = hamacher(grasped, stick_in_place)
        reward = grasped_in_place
        inserted = self._inserted(handle, end)
        if holding:
            reward = 1.0 + grasped_in_place + 5.0 * stick_in_place
            if inserted:
                reward = 1.0 + grasped_in_place + 5.0 + 2.0 * stick_at_target + 1.0 * container_in_place
                if handle_to_target <= 0.12:
                    reward = 10.0
        success = float(np.float64(handle_to_target) <= 0.12 and inserted)
        grasp = float(self.touching_main() and opened > 0 and stick[2] - 0.02 > init[2])
        return reward, _info(
            success, float(tcp_to_stick <= 0.03), grasp, grasped, stick_in_place, handle_to_target, reward
        )


class StickPush(_Touching):
    objects = (
        Slot(("body", "stick"), ("body_mat", "stick")),
        Slot(("site", "insertion", (0.0, 0.09, 0.0)), _ZERO_QUAT),
    )
    _TIP = np.array([0.015, 0.0, 0.0])

    def reward(self, action, obs):
        env = self.env
        stick, container, opened = obs[4:7] + self._TIP, obs[11:14], obs[3]
        target, stick_init = env["_target_pos"], env["stick_init_pos"]
        tcp_to_stick = norm(stick - self.tcp())
        stick_in_place = long_tail(norm(stick - target), 0, 0.12, norm(stick_init - target) - 0.12)
        container_to_target = norm(container - target)
        container_in_place = long_tail(
            container_to_target, 0, 0.12, norm(env["obj_init_pos"] - target) - 0.12
        )
        grasped = self.caging(
            action, stick, 0.04, 0.05, 0.01, 0.01, high_density=True, start="stick_init_pos"
        )
        reward = grasped
        if tcp_to_stick < 0.02 and opened > 0 and stick[2] - 0.01 > stick_init[2]:
            grasped = 1
            reward = 2.0 + 5.0 * stick_in_place + 3.0 * container_in_place
            if container_to_target <= 0.12:
                reward = 10.0
        placed = float(np.float64(norm(obs[11:14] - target)) <= 0.12)
        grasp = float(self.touching_main() and opened > 0 and obs[6] - 0.01 > stick_init[2])
        return reward, _info(
            grasp and placed,
            float(tcp_to_stick <= 0.03),
            grasp,
            grasped,
            stick_in_place,
            container_to_target,
            reward,
        )


class _Wrench(Task):
    """The nut tasks: grasp the wrench handle, keep the nut level, move it on or off the peg."""

    objects = (Slot(("site", "RoundNut-8"), ("body", "RoundNut")),)
    _LEVEL = np.array([0.707, 0, 0, 0.707])

    def __init__(self, model, data, env):
        super().__init__(model, data, env)
        self._nut = self.id("site", "RoundNut")

    def _grab(self, action, obs, **density):
        hand, wrench = obs[:3], obs[4:7]
        held = wrench.copy()
        if abs(wrench[0] - hand[0]) < 0.02 / 2.0:
            held[0] = hand[0]
        return self.caging(action, held, 0.015, 0.02, 0.01, 0.01, **density)


class Assembly(_Wrench):
    def reward(self, action, obs):
        level = _quat_reward(obs, self._LEVEL, 0.4)
        grab = self._grab(action, obs, medium_density=True)
        nut = self.site_xpos[self._nut].copy()
        error = self.env["_target_pos"] - nut
        radius = norm(error[:2])
        success = bool(radius < 0.02 and error[2] > 0.0)
        threshold = 0.02 if success else 0.01
        height = 0.02 * np.log(radius - threshold) + 0.2 if radius > threshold else 0.0
        error[2] = height - nut[2]
        lifted = nut[2] > 0.02 or radius < threshold
        in_place = 0.1 * float(lifted) + 0.9 * long_tail(
            norm(error * np.array([1.0, 1.0, 3.0])), 0, 0.02, 0.4
        )
        reward = (2.0 * grab + 6.0 * in_place) * level
        if success:
            reward = 10.0
        return reward, _info(float(success), level, grab >= 0.5, grab, in_place, 0, reward)


class Disassemble(_Wrench):
    _LIFT = np.array([0.0, 0.0, 0.1])

    def reward(self, action, obs):
        target = self.env["_target_pos"]
        level = _quat_reward(obs, self._LEVEL, 0.4)
        grab = self._grab(action, obs, high_density=True)
        nut = self.site_xpos[self._nut].copy()
        error = target + self._LIFT - nut
        in_place = 0.1 * float(nut[2] > 0.02) + 0.9 * long_tail(norm(error), 0, 0.02, 0.2)
        reward = (2.0 * grab + 6.0 * in_place) * level
        success = obs[6] > target[2]
        if success:
            reward = 10.0
        return reward, _info(float(success), level, grab >= 0.5, grab, in_place, 0, reward)


class BoxClose(Task):
    objects = (Slot(("body", "top_link"), ("body", "top_link")),)
    _LEVEL = np.array([0.707, 0, 0, 0.707])
    _HANDLE = np.array([0.0, 0.0, 0.02])
    _SCALE = np.array([1.0, 1.0, 3.0])

    def reward(self, action, obs):
        target = self.env["_target_pos"]
        grab = float(min(max((_effort(action) + 1.0) / 2.0, 0.0), 1.0))
        level = _quat_reward(obs, self._LEVEL, 0.2)
        hand = obs[:3]
        lid = obs[4:7] + self._HANDLE
        radius = norm(hand[:2] - lid[:2])
        floor = 0.0 if radius <= 0.02 else 0.04 * np.log(radius - 0.02) + 0.4
        above_floor = 1.0 if hand[2] >= floor else long_tail(floor - hand[2], 0.0, 0.01, floor / 2.0)
        ready = hamacher(above_floor, long_tail(norm(hand - lid), 0, 0.02, 0.5))
        lifted = 0.2 * float(lid[2] > 0.04) + 0.8 * long_tail(
            norm((target - lid) * self._SCALE), 0, 0.05, 0.25
        )
        reward = 2.0 * hamacher(grab, ready) + 8.0 * lifted
        success = norm(obs[4:7] - target) < 0.08
        if success:
            reward = 10.0
        reward *= level
        return reward, _info(float(success), ready, grab >= 0.5, grab, lifted, 0, reward)


# -- buttons ------------------------------------------------------------------------------------------
class _Button(Task):
    """Press a button along one axis: reach it with the gripper closed, then push it down its travel."""

    axis = 1
    near_radius = 0.05
    success_distance = 0.02

    def _press(self, obs):
        env = self.env
        obj = obs[4:7]
        tcp_to_obj = norm(obj - self.tcp())
        near = long_tail(tcp_to_obj, 0, self.near_radius, norm(obj - env["init_tcp"]))
        to_target = abs(env["_target_pos"][self.axis] - obj[self.axis])
        pressed = long_tail(to_target, 0, 0.005, self._travel())
        return tcp_to_obj, near, to_target, pressed

    def _travel(self):
        return self.env["_obj_to_target_init"]

    def _info(self, obs, tcp_to_obj, near, to_target, pressed, reward):
        return _info(
            float(to_target <= self.success_distance),
            float(tcp_to_obj <= 0.05),
            float(obs[3] > 0),
            near,
            pressed,
            to_target,
            reward,
        )


class ButtonPress(_Button):
    objects = (Slot(("body", "button", (0.0, -0.193, 0.0)), ("body", "button")),)

    def reward(self, action, obs):
        tcp_to_obj, near, to_target, pressed = self._press(obs)
        reward = 2 * hamacher(max(obs[3], 0.0), near)
        if tcp_to_obj <= 0.05:
            reward += 8 * pressed
        return reward, self._info(obs, tcp_to_obj, near, to_target, pressed, reward)


class CoffeeButton(ButtonPress):
    objects = (Slot(("site", "buttonStart"), (1.0, 0.0, 0.0, 0.0)),)

    def _travel(self):
        return self.env["max_dist"]


class ButtonPressWall(_Button):
    objects = (Slot(("body", "button", (0.0, -0.193, 0.0)), ("body", "button")),)
    near_radius = 0.01
    success_distance = 0.03

    def reward(self, action, obs):
        tcp_to_obj, near, to_target, pressed = self._press(obs)
        if tcp_to_obj > 0.07:
            reward = 2 * hamacher((1 - obs[3]) / 2.0, near)
        else:
            reward = 2
            reward += 2 * (1 + obs[3])
            reward += 4 * pressed**2
        return reward, self._info(obs, tcp_to_obj, near, to_target, pressed, reward)


class ButtonPressTopdown(_Button):
    objects = (Slot(("body", "button", (0.0, 0.0, 0.193)), ("body", "button")),)
    axis = 2
    near_radius = 0.01
    success_distance = 0.024

    def _closed(self, obs):
        return 1 - obs[3]

    def reward(self, action, obs):
        tcp_to_obj, near, to_target, pressed = self._press(obs)
        reward = 5 * hamacher(self._closed(obs), near)
        if tcp_to_obj <= 0.03:
            reward += 5 * pressed
        return reward, self._info(obs, tcp_to_obj, near, to_target, pressed, reward)


class ButtonPressTopdownWall(ButtonPressTopdown):
    def _closed(self, obs):
        return max(obs[3], 0.0)


# -- doors, locks, drawers, windows, handles, levers, faucets, dials ----------------------------------
class DoorOpen(Task):
    objects = (Slot(("geom", "handle"), ("geom_mat", "handle")),)
    _HANDLE_OFFSET = np.array([-0.05, 0, 0])
    _GRIP_OFFSET = np.array([0.05, 0.03, -0.01])

    def __init__(self, model, data, env):
        super().__init__(model, data, env)
        self._hinge = self.joint_qpos_index("doorjoint")

    def reward(self, action, obs):
        theta = float(self.qpos[self._hinge])
        grab = float((_effort(action) + 1.0) / 2.0)
        hand = obs[:3]
        door = obs[4:7] + self._HANDLE_OFFSET
        radius = norm(hand[:2] - door[:2])
        floor = 0.0 if radius <= 0.12 else 0.04 * np.log(radius - 0.12) + 0.4
        above_floor = 1.0 if hand[2] >= floor else long_tail(floor - hand[2], 0.0, 0.01, floor / 2.0)
        in_place = long_tail(norm(hand - door - self._GRIP_OFFSET), 0, 0.12 / 2.0, 0.5)
        ready = hamacher(above_floor, in_place)
        opened = 0.2 * float(theta < -_PI / 90.0) + 0.8 * long_tail(
            _PI / 2.0 + _PI / 6 - (-theta), 0, 0.5, _PI / 3.0
        )
        reward = 2.0 * hamacher(ready, grab) + 8.0 * opened
        success = abs(obs[4] - self.env["_target_pos"][0]) <= 0.08
        if success:
            reward = 10.0
        return reward, _info(float(success), ready, grab >= 0.5, grab, opened, 0, reward)


class DoorClose(Task):
    objects = (Slot(("geom", "handle"), ("geom_mat", "handle")),)

    def reward(self, action, obs):
        env = self.env
        obj, target = obs[4:7], env["_target_pos"]
        tcp_to_target = norm(self.tcp() - target)
        to_target = norm(obj - target)
        in_place = gaussian(to_target, 0, 0.05, norm(env["obj_init_pos"] - target))
        hand_in_place = gaussian(tcp_to_target, 0, 0.25 * 0.05, norm(env["hand_init_pos"] - obj) + 0.1)
        reward = 3 * hand_in_place + 6 * in_place
        if to_target < 0.05:
            reward = 10
        return reward, {
            "obj_to_target": to_target,
            "in_place_reward": hand_in_place,
            "success": float(to_target <= 0.08),
            "near_object": 0.0,
            "grasp_success": 1.0,
            "grasp_reward": 1.0,
            "unscaled_reward": reward,
        }


class _Lock(Task):
    """Push a door lock's lever down (lock) or sideways (unlock)."""

    _SCALE = np.array([0.25, 1.0, 0.5])

    def _info(self, obs, reach_distance, to_target, near, pushed, reward):
        return _info(
            float(to_target <= 0.02),
            float(reach_distance <= 0.05),
            float(obs[3] > 0),
            near,
            pushed,
            to_target,
            reward,
        )


class DoorLock(_Lock):
    objects = (Slot(("site", "lockStartLock"), ("body", "door_link")),)

    def reward(self, action, obs):
        env = self.env
        obj = obs[4:7]
        pad_to_obj = norm((obj - self.left_pad()) * self._SCALE)
        near = long_tail(pad_to_obj, 0, 0.01, norm((obj - env["init_left_pad"]) * self._SCALE))
        to_target = abs(env["_target_pos"][2] - obj[2])
        pressed = long_tail(to_target, 0, 0.005, env["_lock_length"])
        reward = 2 * hamacher(max(obs[3], 0.0), near)
        reward += 8 * pressed
        return reward, self._info(obs, pad_to_obj, to_target, near, pressed, reward)


class DoorUnlock(_Lock):
    objects = (Slot(("site", "lockStartUnlock"), ("body", "door_link")),)
    _SHOULDER = np.array([0.0, 0.055, 0.07])

    def reward(self, action, obs):
        env = self.env
        gripper, lock = obs[:3], obs[4:7]
        shoulder_to_lock = norm((gripper + self._SHOULDER - lock) * self._SCALE)
        start = norm((env["init_tcp"] + self._SHOULDER - env["obj_init_pos"]) * self._SCALE)
        ready = long_tail(shoulder_to_lock, 0, 0.02, start)
        to_target = abs(float(env["_target_pos"][0] - lock[0]))
        pushed = long_tail(to_target, 0, 0.005, env["_lock_length"])
        reward = 2 * ready + 8 * pushed
        return reward, self._info(obs, shoulder_to_lock, to_target, ready, pushed, reward)


class DrawerOpen(Task):
    objects = (Slot(("body", "drawer_link", (0.0, -0.16, 0.0)), ("body", "drawer_link")),)
    _SCALE = np.array([3.0, 3.0, 1.0])

    def reward(self, action, obs):
        env = self.env
        gripper, handle, target = obs[:3], obs[4:7], env["_target_pos"]
        max_dist = env["maxDist"]
        handle_error = norm(handle - target)
        opening = long_tail(handle_error, 0, 0.02, max_dist)
        handle_start = target + np.array([0.0, max_dist, 0.0])
        caging = long_tail(
            norm((handle - gripper) * self._SCALE),
            0,
            0.01,
            norm((handle_start - env["init_tcp"]) * self._SCALE),
        )
        reward = caging + opening
        reward *= 5.0
        gripper_error = norm(handle - gripper)
        return reward, _info(
            float(handle_error <= 0.03),
            float(gripper_error <= 0.03),
            float(obs[3] > 0),
            caging,
            opening,
            handle_error,
            reward,
        )


class _Reach(Task):
    """Tasks whose reward is "reach the handle, move it to the target" with no grasp."""

    def _reach_and_move(self, handle, target_radius, reach_radius, sigmoid):
        env = self.env
        target, start = env["_target_pos"], env["obj_init_pos"]
        to_target = np.float64(norm(handle - target))
        in_place = long_tail(to_target, 0, target_radius, abs(norm(start - target) - target_radius))
        tcp_to_obj = norm(handle - self.tcp())
        reach = sigmoid(tcp_to_obj, 0, reach_radius, abs(norm(start - env["init_tcp"]) - reach_radius))
        return to_target, in_place, tcp_to_obj, reach


class DrawerClose(_Reach):
    objects = (Slot(("body", "drawer_link", (0.0, -0.16, 0.05)), _ZERO_QUAT),)

    def reward(self, action, obs):
        to_target, in_place, tcp_to_obj, reach = self._reach_and_move(obs[4:7], 0.05, 0.005, gaussian)
        reach = hamacher(reach, min(max(0, action[-1]), 1))
        reward = hamacher(reach, in_place)
        if to_target <= 0.05 + 0.015:
            reward = 1.0
        reward *= 10
        return reward, _info(
            float(to_target <= 0.05 + 0.015),
            float(tcp_to_obj <= 0.01),
            1.0,
            reach,
            in_place,
            to_target,
            reward,
        )


class DialTurn(Task):
    objects = (Slot(("body", "dial"), ("body", "dial")),)
    _PUSH_POINT = np.array([0.05, 0.02, 0.09])

    def __init__(self, model, data, env):
        super().__init__(model, data, env)
        self._dial = self.id("body", "dial")
        self._knob = self.joint_qpos_index("knob_Joint_1")

    def _dial_point(self) -> np.ndarray:
        # A point on the dial's rim at its current angle.
        angle = self.qpos[self._knob : self._knob + 1]
        offset = np.array([np.sin(angle).item(), -np.cos(angle).item(), 0.0])
        offset *= 0.05
        return self.xpos[self._dial].copy() + offset

    def object_values(self):
        return self._dial_point().tolist() + super().object_values()[3:]

    def reward(self, action, obs):
        env = self.env
        point = self._dial_point()
        push = point + self._PUSH_POINT
        target = env["_target_pos"]
        to_target = norm(point - target)
        in_place = long_tail(to_target, 0, 0.07, abs(norm(env["dial_push_position"] - target) - 0.07))
        tcp_to_obj = norm(push - self.tcp())
        reach_margin = abs(norm(env["dial_push_position"] - env["init_tcp"]) - 0.005)
        reach = hamacher(gaussian(tcp_to_obj, 0, 0.005, reach_margin), min(max(0, action[-1]), 1))
        reward = 10 * hamacher(reach, in_place)
        return reward, _info(
            float(to_target <= 0.07), float(tcp_to_obj <= 0.01), 1.0, reach, in_place, to_target, reward
        )


class _Faucet(_Reach):
    def _handle(self, obs):
        return obs[4:7]

    def reward(self, action, obs):
        to_target, in_place, tcp_to_obj, reach = self._reach_and_move(self._handle(obs), 0.07, 0.01, gaussian)
        reward = 2 * reach + 3 * in_place
        reward *= 2
        reward = 10 if to_target <= 0.07 else reward
        return reward, _info(
            float(to_target <= 0.07), float(tcp_to_obj <= 0.01), 1.0, reach, in_place, to_target, reward
        )


class FaucetOpen(_Faucet):
    objects = (Slot(("site", "handleStartOpen", (0.0, 0.0, -0.01)), ("body", "faucetBase")),)
    _HANDLE_END = np.array([-0.04, 0.0, 0.03])

    def _handle(self, obs):
        return obs[4:7] + self._HANDLE_END


class FaucetClose(_Faucet):
    objects = (Slot(("site", "handleStartClose", (0.0, 0.0, -0.01)), ("body", "faucetBase")),)


class _Window(Task):
    """Slide a window along x by its handle; the reward only asks to reach the handle and move it."""

    handle_site = ""
    start = ""
    """The env attribute whose x is the handle's start (Meta-World's two tasks read different ones)."""
    reach = staticmethod(long_tail)

    def __init__(self, model, data, env):
        super().__init__(model, data, env)
        self._handle = self.id("site", self.handle_site)

    def reward(self, action, obs):
        env = self.env
        handle = self.site_xpos[self._handle].copy()
        target = env["_target_pos"]
        start = env["window_handle_pos_init"]
        to_target = _scalar_norm(handle[0] - target[0])
        in_place = long_tail(to_target, 0, 0.05, abs(_scalar_norm(env[self.start][0] - target[0]) - 0.05))
        tcp_to_obj = norm(handle - self.tcp())
        reach = self.reach(tcp_to_obj, 0, 0.02, abs(norm(start - env["init_tcp"]) - 0.02))
        reward = 10 * hamacher(reach, in_place)
        return reward, _info(
            float(to_target <= 0.05), float(tcp_to_obj <= 0.05), 1.0, reach, in_place, to_target, reward
        )


class WindowOpen(_Window):
    objects = (Slot(("site", "handleOpenStart"), _ZERO_QUAT),)
    handle_site = "handleOpenStart"
    start = "obj_init_pos"


class WindowClose(_Window):
    objects = (Slot(("site", "handleCloseStart"), _ZERO_QUAT),)
    handle_site = "handleCloseStart"
    start = "window_handle_pos_init"
    reach = staticmethod(gaussian)


class _Handle(Task):
    objects = (Slot(("site", "handleStart"), _ZERO_QUAT),)
    distance_type: type = float
    """The type Meta-World's task gives the handle's height error (it differs between the two)."""

    def __init__(self, model, data, env):
        super().__init__(model, data, env)
        self._handle = self.id("site", "handleStart")

    def reward(self, action, obs):
        env = self.env
        handle = self.site_xpos[self._handle].copy()
        start = env["_handle_init_pos"]
        target = env["_target_pos"]
        to_target = self.distance_type(_scalar_norm(handle[2] - target[2]))
        in_place = long_tail(to_target, 0, 0.02, abs(np.float64(_scalar_norm(start[2] - target[2])) - 0.02))
        tcp_to_obj = norm(handle - self.tcp())
        reach = long_tail(tcp_to_obj, 0, 0.02, abs(norm(start - env["init_tcp"]) - 0.02))
        reward = hamacher(reach, in_place)
        reward = 1.0 if to_target <= 0.02 else reward
        reward *= 10
        return reward, _info(
            float(to_target <= 0.02), float(tcp_to_obj <= 0.05), 1.0, reach, in_place, to_target, reward
        )


class HandlePress(_Handle):
    distance_type = np.float64


class HandlePressSide(_Handle):
    distance_type = float


class _HandlePull(Task):
    def _finish(
        self, action, obs, to_target, start_to_target, pad_thresh, obj_radius, lift_axis, success_distance
    ):
        env = self.env
        obj, init, opened = obs[4:7], env["obj_init_pos"], obs[3]
        in_place = long_tail(to_target, 0, 0.05, start_to_target)
        grasped = self.caging(action, obj, obj_radius, pad_thresh, 0.01, 0.01, high_density=True)
        reward = hamacher(grasped, in_place)
        tcp_to_obj = norm(obj - self.tcp())
        if tcp_to_obj < 0.035 and opened > 0 and obj[lift_axis] - 0.01 > init[2]:
            reward += 1.0 + 5.0 * in_place
        if to_target < 0.05:
            reward = 10.0
        grasp = float(opened > 0 and obj[2] - 0.03 > init[2])
        return reward, _info(
            float(to_target <= success_distance),
            float(tcp_to_obj <= 0.05),
            grasp,
            grasped,
            in_place,
            to_target,
            reward,
        )


class HandlePull(_HandlePull):
    objects = (Slot(("site", "handleRight"), _ZERO_QUAT),)

    def reward(self, action, obs):
        target, init = self.env["_target_pos"], self.env["obj_init_pos"]
        to_target = abs(target[2] - obs[6])
        return self._finish(action, obs, to_target, abs(target[2] - init[2]), 0.05, 0.022, 1, 0.05)


class HandlePullSide(_HandlePull):
    objects = (Slot(("site", "handleCenter"), _ZERO_QUAT),)
    _SCALE = np.array([1.0, 1.0, 1.0])

    def reward(self, action, obs):
        target, init = self.env["_target_pos"], self.env["obj_init_pos"]
        to_target = np.float64(norm((obs[4:7] - target) * self._SCALE))
        start_to_target = np.float64(norm((init - target) * self._SCALE))
        return self._finish(action, obs, to_target, start_to_target, 0.06, 0.032, 2, 0.08)


class LeverPull(Task):
    objects = (Slot(("site", "leverStart"), ("geom_mat", "objGeom")),)
    _SCALE = np.array([4.0, 1.0, 4.0])
    _SHOULDER = np.array([0.0, 0.055, 0.07])

    def __init__(self, model, data, env):
        super().__init__(model, data, env)
        self._axis = self.joint_qpos_index("LeverAxis")

    def reward(self, action, obs):
        env = self.env
        gripper, lever, target, lever_start = obs[:3], obs[4:7], env["_target_pos"], env["_lever_pos_init"]
        shoulder_to_lever = norm((gripper + self._SHOULDER - lever) * self._SCALE)
        ready = long_tail(
            shoulder_to_lever, 0, 0.02, norm((env["init_tcp"] + self._SHOULDER - lever_start) * self._SCALE)
        )
        angle = float(-self.qpos[self._axis])
        error = abs(angle - _PI / 2.0)
        engagement = long_tail(error, 0, _PI / 48.0, (_PI / 2.0) - (_PI / 12.0))
        in_place = long_tail(norm(lever - target), 0, 0.04, norm(lever_start - target))
        reward = 10.0 * hamacher(ready, in_place)
        return reward, _info(
            float(error <= _PI / 24),
            float(shoulder_to_lever < 0.03),
            float(ready > 0.9),
            ready,
            engagement,
            shoulder_to_lever,
            reward,
        )


class CoffeePush(_Touching):
    """Coffee pull and push: move the mug (pulled or pushed) to the target."""

    objects = (Slot(("body", "obj"), ("geom_mat", "mug")),)
    main_geom = "mug"
    _SCALE = np.array([2.0, 2.0, 1.0])

    def reward(self, action, obs):
        env = self.env
        obj, opened, target = obs[4:7], obs[3], env["_target_pos"]
        scaled_to_target = np.float64(norm((obj - target) * self._SCALE))
        in_place = long_tail(scaled_to_target, 0, 0.05, norm((env["obj_init_pos"] - target) * self._SCALE))
        tcp_to_obj = norm(obj - self.tcp())
        grasped = self.caging(
            action, obj, 0.02, 0.05, 0.04, 0.05, desired_gripper_effort=0.7, medium_density=True
        )
        reward = hamacher(grasped, in_place)
        if tcp_to_obj < 0.04 and opened > 0:
            reward += 1.0 + 5.0 * in_place
        if scaled_to_target < 0.05:
            reward = 10.0
        to_target = norm(obj - target)
        grasp = float(self.touching_main() and opened > 0)
        return reward, _info(
            float(to_target <= 0.07), float(tcp_to_obj <= 0.03), grasp, grasped, in_place, to_target, reward
        )


TASKS: dict[str, type[Task]] = {
    "assembly-v3": Assembly,
    "basketball-v3": Basketball,
    "bin-picking-v3": BinPicking,
    "box-close-v3": BoxClose,
    "button-press-topdown-v3": ButtonPressTopdown,
    "button-press-topdown-wall-v3": ButtonPressTopdownWall,
    "button-press-v3": ButtonPress,
    "button-press-wall-v3": ButtonPressWall,
    "coffee-button-v3": CoffeeButton,
    "coffee-pull-v3": CoffeePush,
    "coffee-push-v3": CoffeePush,
    "dial-turn-v3": DialTurn,
    "disassemble-v3": Disassemble,
    "door-close-v3": DoorClose,
    "door-lock-v3": DoorLock,
    "door-open-v3": DoorOpen,
    "door-unlock-v3": DoorUnlock,
    "hand-insert-v3": HandInsert,
    "drawer-close-v3": DrawerClose,
    "drawer-open-v3": DrawerOpen,
    "faucet-open-v3": FaucetOpen,
    "faucet-close-v3": FaucetClose,
    "hammer-v3": Hammer,
    "handle-press-side-v3": HandlePressSide,
    "handle-press-v3": HandlePress,
    "handle-pull-side-v3": HandlePullSide,
    "handle-pull-v3": HandlePull,
    "lever-pull-v3": LeverPull,
    "pick-place-wall-v3": PickPlaceWall,
    "pick-out-of-hole-v3": PickOutOfHole,
    "pick-place-v3": PickPlace,
    "plate-slide-v3": PlateSlide,
    "plate-slide-side-v3": PlateSlideSide,
    "plate-slide-back-v3": PlateSlideBack,
    "plate-slide-back-side-v3": PlateSlideBackSide,
    "peg-insert-side-v3": PegInsertSide,
    "peg-unplug-side-v3": PegUnplugSide,
    "soccer-v3": Soccer,
    "stick-push-v3": StickPush,
    "stick-pull-v3": StickPull,
    "push-v3": Push,
    "push-wall-v3": PushWall,
    "push-back-v3": PushBack,
    "reach-v3": Reach,
    "reach-wall-v3": ReachWall,
    "shelf-place-v3": ShelfPlace,
    "sweep-into-v3": SweepInto,
    "sweep-v3": Sweep,
    "window-open-v3": WindowOpen,
    "window-close-v3": WindowClose,
}
"""Meta-World env name -> its fast-step task (the 50 of ``metaworld.env_dict.ALL_V3_ENVIRONMENTS``)."""
