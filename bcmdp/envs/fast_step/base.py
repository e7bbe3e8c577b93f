"""What every task's fast step shares: the object slots of the observation, ids, gripper geometry.

A task is a :class:`Task` subclass naming the objects its observation shows (``objects``: one
:class:`Slot` per object, position then orientation) and computing its reward from the clipped
observation, the action, MuJoCo's arrays and the values Meta-World's reset left in the env's
attribute dict (``self.env``).
"""

from __future__ import annotations

from collections.abc import Callable, MutableMapping
from dataclasses import dataclass
from typing import Any, ClassVar

import mujoco
import numpy as np

from bcmdp.envs.fast_step.rotation import matrix_to_quat
from bcmdp.envs.fast_step.shaping import hamacher, long_tail, norm

_KINDS = {
    "body": mujoco.mjtObj.mjOBJ_BODY,
    "site": mujoco.mjtObj.mjOBJ_SITE,
    "geom": mujoco.mjtObj.mjOBJ_GEOM,
    "joint": mujoco.mjtObj.mjOBJ_JOINT,
}
Reader = Callable[[], list[float]]


@dataclass(frozen=True)
class Slot:
    """One object of the observation (7 numbers: position, quaternion).

    ``pos`` is ``(kind, name)`` or ``(kind, name, offset)``: the world position of a body, site or
    geom, plus a constant offset. ``quat`` is ``("body", name)`` for MuJoCo's body quaternion (w
    first), ``("body_mat" | "geom_mat" | "site_mat", name)`` for SciPy's quaternion (w last) of that
    frame's rotation matrix, or a constant 4-tuple.
    """

    pos: tuple
    quat: tuple


class Task:
    """Observation objects and v2 reward of one Meta-World task, on MuJoCo's arrays."""

    objects: ClassVar[tuple[Slot, ...]] = ()

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, env: MutableMapping[str, Any]) -> None:
        self.model, self.data, self.env = model, data, env
        self.xpos, self.xquat, self.xmat = data.xpos, data.xquat, data.xmat
        self.site_xpos, self.site_xmat = data.site_xpos, data.site_xmat
        self.geom_xpos, self.geom_xmat = data.geom_xpos, data.geom_xmat
        self.qpos = data.qpos
        self._right_tip, self._left_tip = (
            self.id("site", "rightEndEffector"),
            self.id("site", "leftEndEffector"),
        )
        self._left_pad, self._right_pad = self.id("body", "leftpad"), self.id("body", "rightpad")
        self._pad_geoms = (self.id("geom", "leftpad_geom"), self.id("geom", "rightpad_geom"))
        self._readers = [self._slot_reader(slot) for slot in self.objects]
        self._live = (data.xpos, data.xipos, data.site_xpos, data.geom_xpos, data.qpos, data.mocap_pos)
        self._episode_constants: dict[Any, Any] = {}
        self._tcp: np.ndarray | None = None

    # -- ids and views -------------------------------------------------------------------------------
    def id(self, kind: str, name: str) -> int:
        index = mujoco.mj_name2id(self.model, _KINDS[kind], name)
        if index < 0:
            raise KeyError(f"{type(self).__name__}: no {kind} named {name!r} in the model")
        return index

    def joint_qpos_index(self, name: str) -> int:
        return int(self.model.jnt_qposadr[self.id("joint", name)])

    def _position_array(self, kind: str) -> np.ndarray:
        return {"body": self.xpos, "site": self.site_xpos, "geom": self.geom_xpos}[kind]

    def _slot_reader(self, slot: Slot) -> Reader:
        """A function giving the slot's 7 numbers (position, quaternion) from MuJoCo's current arrays."""
        kind, name, *offset = slot.pos
        rows, index = self._position_array(kind), self.id(kind, name)
        if offset:
            shift = tuple(float(v) for v in offset[0])

            def position() -> list[float]:
                return [p + o for p, o in zip(rows[index].tolist(), shift)]
        else:

            def position() -> list[float]:
                return rows[index].tolist()

        source = slot.quat
        if source[0] == "body":
            body = self.id("body", source[1])

            def read() -> list[float]:
                return position() + self.xquat[body].tolist()
        elif isinstance(source[0], str):
            frame_kind = source[0].removesuffix("_mat")
            mats = {"body": self.xmat, "geom": self.geom_xmat, "site": self.site_xmat}[frame_kind]
            frame = self.id(frame_kind, source[1])

            def read() -> list[float]:
                return position() + list(matrix_to_quat(mats[frame].tolist()))
        else:
            constant = [float(v) for v in source]

            def read() -> list[float]:
                return position() + constant

        return read

    # -- per step ------------------------------------------------------------------------------------
    def begin_episode(self) -> None:
        """After Meta-World's reset: forget the last episode's constants."""
        self._episode_constants.clear()

    def episode_constant(self, key: Any, compute: Callable[[], Any], *inputs: np.ndarray) -> Any:
        """``compute()``, remembered for the episode unless an input is a live view of MuJoCo's state.

        Meta-World keeps some reset values as views of ``MjData`` arrays (they move with the sim);
        those are recomputed every step, the others once.
        """
        constants = self._episode_constants
        if key in constants:
            return constants[key]
        value = compute()
        if not any(np.shares_memory(array, live) for array in inputs for live in self._live):
            constants[key] = value
        return value

    def object_values(self) -> list[float]:
        """``obs[4:18]``: each object's position and quaternion, zero-padded to two objects."""
        values = [v for read in self._readers for v in read()]
        return values + [0.0] * (14 - len(values))

    def evaluate(self, action: np.ndarray, obs: np.ndarray) -> tuple[Any, dict[str, Any]]:
        """This step's reward and info (from the clipped observation ``obs``)."""
        self._tcp = None
        return self.reward(action, obs)

    def reward(self, action: np.ndarray, obs: np.ndarray) -> tuple[Any, dict[str, Any]]:
        raise NotImplementedError

    # -- gripper geometry ----------------------------------------------------------------------------
    def tcp(self) -> np.ndarray:
        """Midpoint of the two finger tips (Meta-World's ``tcp_center``), computed once per step."""
        if self._tcp is None:
            self._tcp = (self.site_xpos[self._right_tip] + self.site_xpos[self._left_tip]) / 2.0
        return self._tcp

    def left_pad(self) -> np.ndarray:
        return self.xpos[self._left_pad]

    def right_pad(self) -> np.ndarray:
        return self.xpos[self._right_pad]

    def touching(self, geom: int) -> bool:
        """Both finger pads push on ``geom``: the summed normal force of each pad's contacts is positive.

        Meta-World's ``touching_object``, as an array test over MuJoCo's contact list.
        """
        data = self.data
        if data.ncon == 0:
            return False
        contact = data.contact
        force = data.efc_force
        left_pad, right_pad = self._pad_geoms
        left = right = 0
        for g1, g2, row in zip(contact.geom1.tolist(), contact.geom2.tolist(), contact.efc_address.tolist()):
            if geom == g1 or geom == g2:
                if left_pad == g1 or left_pad == g2:
                    left += force[row]
                if right_pad == g1 or right_pad == g2:
                    right += force[row]
        return 0 < left and 0 < right

    def caging(
        self,
        action: np.ndarray,
        obj: np.ndarray,
        obj_radius: float,
        pad_success_thresh: float,
        object_reach_radius: float,
        xz_thresh: float,
        desired_gripper_effort: float = 1.0,
        high_density: bool = False,
        medium_density: bool = False,
        start: str = "obj_init_pos",
    ) -> Any:
        """Meta-World's shared grasp reward (``SawyerXYZEnv._gripper_caging_reward``).

        How well the two pads straddle ``obj`` along y (each pad's distance to the object against its
        distance to the object's start, ``self.env[start]``), how close the gripper centre is in the
        x-z plane, and, once caged, how hard the gripper closes (``action[3]``, in float32).
        """
        init_obj = self.env[start]
        obj_y = obj[1]
        init_y = init_obj[1]
        factors = []
        for pad in (self.left_pad()[1], self.right_pad()[1]):
            margin = abs(abs(pad - init_y) - pad_success_thresh)
            factors.append(long_tail(abs(pad - obj_y), obj_radius, pad_success_thresh, margin))
        caging_y = hamacher(factors[0], factors[1])

        tcp = self.tcp()
        init_tcp = self.env["init_tcp"]
        xz_start = self.episode_constant(
            ("xz start", start), lambda: norm(_xz_difference(init_obj, init_tcp)), init_obj, init_tcp
        )
        xz_margin = xz_start - xz_thresh
        caging_xz = long_tail(norm(_xz_difference(tcp, obj)), 0, xz_thresh, xz_margin)

        effort = action[-1]
        closed = min(max(0, effort), desired_gripper_effort) / desired_gripper_effort
        caged = hamacher(caging_y, caging_xz)
        gripping = closed if caged > 0.97 else 0.0
        result = hamacher(caged, gripping)
        if high_density:
            result = (result + caged) / 2
        if medium_density:
            start_distance = self.episode_constant(
                ("start", start), lambda: norm(init_obj - init_tcp), init_obj, init_tcp
            )
            reach_margin = abs(start_distance - object_reach_radius)
            reach = long_tail(norm(obj - tcp), 0, object_reach_radius, reach_margin)
            result = (result + reach) / 2
        return result

    def pad_grip(self, obj: np.ndarray, obj_radius: float, grip_margin: float, xz_margin: float) -> Any:
        """The grasp reward of the sweeping and pushing tasks that grade the grip by pad distance alone.

        Caging (each pad's y offset from the object within ``[obj_radius, 0.05]``) combined with the
        x-z distance, plus, once caged above 0.95, gripping (offsets within ``[obj_radius,
        obj_radius + grip_margin]``); the gripper effort plays no part.
        """
        env = self.env
        obj_y = obj[1]
        to_left, to_right = self.left_pad()[1] - obj_y, obj_y - self.right_pad()[1]
        right_margin = abs(abs(obj_y - env["init_right_pad"][1]) - 0.05)
        left_margin = abs(abs(obj_y - env["init_left_pad"][1]) - 0.05)
        grip_upper = obj_radius + grip_margin
        caging_y = hamacher(
            long_tail(to_right, obj_radius, 0.05, right_margin),
            long_tail(to_left, obj_radius, 0.05, left_margin),
        )
        gripping_y = hamacher(
            long_tail(to_right, obj_radius, grip_upper, right_margin),
            long_tail(to_left, obj_radius, grip_upper, left_margin),
        )
        margin = xz_distance(env["obj_init_pos"], env["init_tcp"]) - xz_margin
        caging_xz = long_tail(xz_distance(self.tcp(), obj), 0, xz_margin, margin)
        caged = hamacher(caging_y, caging_xz)
        gripping = gripping_y if caged > 0.95 else 0.0
        return (caged + gripping) / 2


def _xz_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a[[0, 2]] - b[[0, 2]]`` (same dtype), without fancy indexing."""
    return np.array((a[0] - b[0], a[2] - b[2]))


def xz_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Distance in the x-z plane, summed as those tasks sum it (a 3-vector with y zeroed)."""
    return norm(np.array((a[0] - b[0], 0.0, a[2] - b[2])))
