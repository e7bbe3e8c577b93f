"""Task metadata: one :class:`TaskSpec` per task, for the 50 Meta-World v3 tasks and the toy family.

This module is pure data and never imports a simulator (in particular not ``metaworld``): everything here
is written out as literals, and the tests compare it with Meta-World itself.

The descriptions are this project's own text. Each was written after reading the task's source in
``metaworld/envs/sawyer_*_v3.py`` (``_get_pos_objects``, ``_get_quat_objects``, ``reset_model`` and the
success test in ``evaluate_state`` / ``compute_reward``), so that it states what the task's success check
actually rewards, and so that near-twins (``window-open`` / ``window-close``, ``plate-slide`` /
``plate-slide-back``, ``door-lock`` / ``door-unlock`` ...) read differently.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from bcmdp._errors import unknown

__all__ = [
    "METAWORLD_OBSERVATION_LAYOUT",
    "METAWORLD_TASKS",
    "OBJECTS",
    "SKILLS",
    "TOY_COLOURS",
    "TOY_OBJECTS",
    "TOY_OBSERVATION_LAYOUT",
    "TOY_SKILLS",
    "TOY_TASKS",
    "UNUSED",
    "TaskSpec",
    "all_tasks",
    "all_texts",
    "get_task",
]


@dataclass(frozen=True)
class TaskSpec:
    """Everything bcmdp knows about one task, independent of any simulator."""

    name: str
    """Short name, e.g. ``"drawer-open"``; the key used everywhere in bcmdp."""
    env_name: str
    """The simulator's name for the task, e.g. ``"drawer-open-v3"`` (toy tasks: the same as ``name``)."""
    description: str
    """The primary natural-language description (the text that is embedded by default)."""
    paraphrases: tuple[str, ...]
    """At least two alternative wordings of ``description``."""
    skills: tuple[str, ...]
    """Motor skills the task needs, from a small shared vocabulary (e.g. ``("pull",)``)."""
    objects: tuple[str, ...]
    """Objects the task manipulates, from a shared vocabulary (e.g. ``("drawer",)``)."""
    slots: dict[str, str] = field(default_factory=dict)
    """What each observation slot means for this task (keys: ``object_1``, ``object_2``, ``goal``)."""
    success: str = ""
    """What the simulator's success flag checks, in words (from the task's ``evaluate_state``)."""
    family: str = "metaworld"
    """``"metaworld"`` or ``"toy"``: which simulator runs the task."""

    @property
    def texts(self) -> tuple[str, ...]:
        """The primary description followed by the paraphrases."""
        return (self.description, *self.paraphrases)


# --------------------------------------------------------------------------------------------------
# Vocabularies
# --------------------------------------------------------------------------------------------------

SKILLS: tuple[str, ...] = (
    "reach",  # move the gripper to a point
    "push",  # move something away from the gripper / the robot by pushing
    "pull",  # move something toward the robot, or drag it by a handle
    "pick",  # grasp an object and lift it off its support
    "place",  # put a held object down at / into a target
    "press",  # push a button or handle along its travel until it stops
    "turn",  # rotate something about an axis (dial, faucet, lock)
    "slide",  # move a flat object along the table without lifting it
    "sweep",  # brush an object along the table with the side of the gripper
    "insert",  # fit an object into a hole
    "unplug",  # withdraw an inserted object from its socket
    "lift",  # raise an object (or a lever) upward
    "hit",  # strike something with a held tool
    "open",  # the task's effect is to open something
    "close",  # the task's effect is to close something
    "lock",  # the task's effect is to lock something
    "unlock",  # the task's effect is to unlock something
)
"""Skill vocabulary of the Meta-World tasks: motor primitives plus the effect words open/close/lock/unlock."""

OBJECTS: tuple[str, ...] = (
    "puck",
    "block",
    "ball",
    "nut",
    "peg",
    "hoop",
    "bin",
    "box",
    "lid",
    "button",
    "wall",
    "coffee machine",
    "mug",
    "dial",
    "door",
    "drawer",
    "faucet",
    "hammer",
    "nail",
    "handle",
    "lever",
    "hole",
    "plate",
    "cabinet",
    "soccer goal",
    "stick",
    "thermos",
    "shelf",
    "table edge",
    "window",
)
"""Object vocabulary of the Meta-World tasks."""

UNUSED = "unused (zeros)"
"""The slot text for an observation slot that the task leaves at zero."""

METAWORLD_OBSERVATION_LAYOUT: tuple[tuple[str, int, int, str], ...] = (
    ("hand_pos", 0, 3, "end-effector (hand) position xyz"),
    ("gripper_opening", 3, 4, "gripper opening: finger distance / 0.1, clipped to [0, 1]"),
    ("object_1", 4, 11, "object 1: position xyz then quaternion (task-specific, see TaskSpec.slots)"),
    ("object_2", 11, 18, "object 2: position xyz then quaternion; zeros when the task has one object"),
    ("previous_frame", 18, 36, "the previous step's values of dims 0:18 (frame stacking)"),
    ("goal_pos", 36, 39, "goal position xyz (task-specific, see TaskSpec.slots)"),
)
"""The 39-d Meta-World v3 state: ``(slice name, start, stop, meaning)``, contiguous and covering 0:39."""


def _mw(
    name: str,
    description: str,
    paraphrases: tuple[str, ...],
    skills: tuple[str, ...],
    objects: tuple[str, ...],
    object_1: str,
    object_2: str,
    goal: str,
    success: str,
) -> TaskSpec:
    return TaskSpec(
        name=name,
        env_name=f"{name}-v3",
        description=description,
        paraphrases=paraphrases,
        skills=skills,
        objects=objects,
        slots={"object_1": object_1, "object_2": object_2, "goal": goal},
        success=success,
        family="metaworld",
    )


_NO_QUAT = "; its quaternion slots are always zeros"

# In the order of metaworld.env_dict.ALL_V3_ENVIRONMENTS (checked by tests/test_tasks.py).
_METAWORLD: tuple[TaskSpec, ...] = (
    _mw(
        "assembly",
        "Pick up the nut by its handle and fit it down over the peg.",
        (
            "Grab the ring-shaped nut and drop it onto the upright peg.",
            "Lift the nut by its grip and lower it so the peg passes through its ring.",
        ),
        ("pick", "place"),
        ("nut", "peg"),
        "nut: a point on the nut's handle (the grasp site) and the nut's quaternion",
        UNUSED,
        "top of the peg that the nut has to go over",
        "nut centred within 2 cm of the peg (horizontally) and below the peg's top",
    ),
    _mw(
        "basketball",
        "Pick up the basketball and drop it through the hoop.",
        (
            "Grab the ball off the table and dunk it into the basket.",
            "Carry the basketball up to the hoop and put it through the ring.",
        ),
        ("pick", "place"),
        ("ball", "hoop"),
        "basketball: centre position and quaternion",
        UNUSED,
        "the hoop's goal point, above the basket",
        "ball within 8 cm of the point in the hoop (height error weighted double)",
    ),
    _mw(
        "bin-picking",
        "Pick the block up out of its bin and put it into the other bin.",
        (
            "Move the small cube from the first bin over into the second bin.",
            "Lift the block from one bin and drop it in the neighbouring bin.",
        ),
        ("pick", "place"),
        ("block", "bin"),
        "block: centre position and quaternion",
        UNUSED,
        "centre of the target bin",
        "block within 5 cm of the target bin's centre",
    ),
    _mw(
        "box-close",
        "Pick up the lid and set it on top of the box to close it.",
        (
            "Grab the box's lid by its handle and put it onto the box.",
            "Close the box by lifting its loose lid and placing it over the opening.",
        ),
        ("pick", "place", "close"),
        ("lid", "box"),
        "lid: position and quaternion of the lid",
        UNUSED,
        "where the lid sits when it closes the box",
        "lid within 8 cm of its closed position on the box",
    ),
    _mw(
        "button-press-topdown",
        "Press the button straight down from above.",
        (
            "Push the upward-facing button downward with the gripper.",
            "Come down on top of the button and press it into its housing.",
        ),
        ("press",),
        ("button",),
        "button: position of the button's top face and its quaternion",
        UNUSED,
        "position of the button's top face when fully pressed",
        "button pressed down to within 2.4 cm of its fully pressed height",
    ),
    _mw(
        "button-press-topdown-wall",
        "Press the button straight down from above, reaching past the wall in front of it.",
        (
            "With a wall standing in front of the button box, push the upward-facing button down.",
            "Get past the low wall and press down on top of the button.",
        ),
        ("press",),
        ("button", "wall"),
        "button: position of the button's top face and its quaternion",
        UNUSED,
        "position of the button's top face when fully pressed",
        "button pressed down to within 2.4 cm of its fully pressed height",
    ),
    _mw(
        "button-press",
        "Push the front-facing button horizontally into its housing, away from the robot.",
        (
            "Press the button on the front of the box straight in.",
            "Poke the sideways-pointing button forward until it is fully pressed.",
        ),
        ("press",),
        ("button",),
        "button: position of the button's front face and its quaternion",
        UNUSED,
        "position of the button's front face when fully pressed",
        "button pushed in to within 2 cm of its fully pressed depth",
    ),
    _mw(
        "button-press-wall",
        "Push the front-facing button horizontally into its housing, "
        "reaching around the wall in front of it.",
        (
            "A wall stands between the robot and the button box; "
            "get around it and press the front button in.",
            "Avoid the wall and poke the forward-facing button until it is fully pressed.",
        ),
        ("press",),
        ("button", "wall"),
        "button: position of the button's front face and its quaternion",
        UNUSED,
        "position of the button's front face when fully pressed",
        "button pushed in to within 3 cm of its fully pressed depth",
    ),
    _mw(
        "coffee-button",
        "Press the button on the front of the coffee machine.",
        (
            "Push in the coffee maker's start button.",
            "Poke the coffee machine's button to start brewing.",
        ),
        ("press",),
        ("button", "coffee machine"),
        "coffee machine button: position of the button; its quaternion slots are a constant identity",
        UNUSED,
        "position of the button when fully pressed",
        "button pushed in to within 2 cm of its fully pressed depth",
    ),
    _mw(
        "coffee-pull",
        "Pull the mug out from under the coffee machine toward the robot, to the goal.",
        (
            "Drag the coffee cup back from beneath the machine's spout to the target spot.",
            "Take the mug away from the coffee maker by sliding it toward the gripper's side of the table.",
        ),
        ("pull",),
        ("mug", "coffee machine"),
        "mug: position and quaternion",
        UNUSED,
        "where the mug must end up, nearer the robot than the machine",
        "mug within 7 cm of the goal",
    ),
    _mw(
        "coffee-push",
        "Push the mug forward until it sits under the coffee machine's spout.",
        (
            "Slide the coffee cup away from the robot into place beneath the coffee maker.",
            "Move the mug across the table to the spot under the coffee machine.",
        ),
        ("push",),
        ("mug", "coffee machine"),
        "mug: position and quaternion",
        UNUSED,
        "the spot under the coffee machine's spout",
        "mug within 7 cm of the goal",
    ),
    _mw(
        "dial-turn",
        "Turn the dial about half a turn, until its marker points away from the robot.",
        (
            "Rotate the knob so its notch moves from the near side round to the far side.",
            "Spin the dial around to the target angle on its far side.",
        ),
        ("turn",),
        ("dial",),
        "dial: a point on the dial's rim (it moves as the dial turns) and the dial's quaternion",
        UNUSED,
        "where the rim point must be brought, on the far side of the dial",
        "rim point within 7 cm of the goal",
    ),
    _mw(
        "disassemble",
        "Grab the nut by its handle and lift it up off the peg.",
        (
            "Pull the ring nut upward until it comes free of the peg.",
            "Remove the nut from its peg by raising it clear of the top.",
        ),
        ("pick", "lift"),
        ("nut", "peg"),
        "nut: a point on the nut's handle (the grasp site) and the nut's quaternion",
        UNUSED,
        "a point 15 cm above the nut's starting position",
        "the nut's handle point higher than the goal height",
    ),
    _mw(
        "door-close",
        "Push the open door shut.",
        (
            "Swing the door, which starts wide open, closed.",
            "Close the door by pushing it back against its frame.",
        ),
        ("push", "close"),
        ("door",),
        "door handle: position and quaternion of the handle",
        UNUSED,
        "where the handle is when the door is closed",
        "handle within 8 cm of its closed position",
    ),
    _mw(
        "door-lock",
        "Lock the door by turning its lock lever down from horizontal.",
        (
            "Rotate the door's lock knob downward into the locked position.",
            "Press the lock lever on the door down so that the door is locked.",
        ),
        ("turn", "lock"),
        ("door",),
        "lock lever: position of a point on the lever and the door's quaternion",
        UNUSED,
        "the lever point's position when the lock is turned down",
        "lever point within 2 cm of the goal height",
    ),
    _mw(
        "door-open",
        "Pull the door open by its handle.",
        (
            "Grab the door handle and swing the door open toward the robot.",
            "Open the closed door by pulling on its handle.",
        ),
        ("pull", "open"),
        ("door",),
        "door handle: position and quaternion of the handle",
        UNUSED,
        "where the handle is when the door is swung open",
        "handle within 8 cm of the goal along x",
    ),
    _mw(
        "door-unlock",
        "Unlock the door by turning its lock lever up from pointing down to horizontal.",
        (
            "Rotate the door's lock knob upward out of the locked position.",
            "Swing the lock lever on the door up and to the side so that the door is unlocked.",
        ),
        ("turn", "unlock"),
        ("door",),
        "lock lever: position of a point on the lever and the door's quaternion",
        UNUSED,
        "the lever point's position when the lock is turned to horizontal",
        "lever point within 2 cm of the goal along x",
    ),
    _mw(
        "hand-insert",
        "Grab the block and lower it into the hole in the table.",
        (
            "Pick up the small block and put it down into the opening in the tabletop.",
            "Carry the block over to the hole in the table and insert it.",
        ),
        ("pick", "insert"),
        ("block", "hole"),
        "block: position and quaternion",
        UNUSED,
        "a point inside the hole, below the table surface",
        "block within 5 cm of the point in the hole",
    ),
    _mw(
        "drawer-close",
        "Push the open drawer shut.",
        (
            "Slide the pulled-out drawer back in until it is closed.",
            "Close the drawer by pushing it into the cabinet.",
        ),
        ("push", "close"),
        ("drawer",),
        "drawer handle: position" + _NO_QUAT,
        UNUSED,
        "where the handle is when the drawer is closed",
        "handle within 6.5 cm of its closed position",
    ),
    _mw(
        "drawer-open",
        "Pull the drawer open by its handle.",
        (
            "Grab the drawer handle and slide the drawer out toward the robot.",
            "Open the closed drawer by pulling it out.",
        ),
        ("pull", "open"),
        ("drawer",),
        "drawer handle: position, and the drawer's quaternion",
        UNUSED,
        "where the handle is when the drawer is pulled fully open",
        "handle within 3 cm of its open position",
    ),
    _mw(
        "faucet-open",
        "Open the faucet by turning its handle counter-clockwise, seen from above.",
        (
            "Swing the tap's lever anticlockwise to turn the water on.",
            "Turn the faucet on by rotating the handle counter-clockwise about the spout.",
        ),
        ("turn", "open"),
        ("faucet",),
        "faucet handle: position of the handle's end, and the faucet base's quaternion",
        UNUSED,
        "where the handle's end is when the faucet is open",
        "handle end within 7 cm of the open position",
    ),
    _mw(
        "faucet-close",
        "Close the faucet by turning its handle clockwise, seen from above.",
        (
            "Swing the tap's lever clockwise to turn the water off.",
            "Turn the faucet off by rotating the handle clockwise about the spout.",
        ),
        ("turn", "close"),
        ("faucet",),
        "faucet handle: position of the handle's end, and the faucet base's quaternion",
        UNUSED,
        "where the handle's end is when the faucet is closed",
        "handle end within 7 cm of the closed position",
    ),
    _mw(
        "hammer",
        "Pick up the hammer and use it to drive the nail into the block.",
        (
            "Grab the hammer and strike the sticking-out nail until it goes in.",
            "Hammer the nail home: lift the hammer and knock the nail into its block.",
        ),
        ("pick", "hit"),
        ("hammer", "nail"),
        "hammer: position and quaternion",
        "nail: position and quaternion of the nail",
        "where the nail's head should be once it is driven in (fixed)",
        "nail driven in by more than 9 cm (with the hammer's reward above 5)",
    ),
    _mw(
        "handle-press-side",
        "Press down the handle that sticks out sideways from the box beside the robot.",
        (
            "Push the side-mounted handle downward until it stops.",
            "From the side of the table, press the horizontal handle all the way down.",
        ),
        ("press",),
        ("handle",),
        "handle: position of the handle's tip" + _NO_QUAT,
        UNUSED,
        "the handle tip's position when pressed all the way down",
        "handle tip within 2 cm of the pressed height",
    ),
    _mw(
        "handle-press",
        "Press the handle in front of the robot down until it stops.",
        (
            "Push the forward-facing handle downward all the way.",
            "Press down on the handle that points at the robot.",
        ),
        ("press",),
        ("handle",),
        "handle: position of the handle's tip" + _NO_QUAT,
        UNUSED,
        "the handle tip's position when pressed all the way down",
        "handle tip within 2 cm of the pressed height",
    ),
    _mw(
        "handle-pull-side",
        "Pull up the handle that sticks out sideways from the box beside the robot.",
        (
            "Lift the side-mounted handle upward from its lowest position.",
            "From the side of the table, pull the horizontal handle all the way up.",
        ),
        ("pull",),
        ("handle",),
        "handle: position of the handle's centre" + _NO_QUAT,
        UNUSED,
        "the handle's position when pulled all the way up",
        "handle within 8 cm of the raised position",
    ),
    _mw(
        "handle-pull",
        "Pull the handle in front of the robot up until it stops.",
        (
            "Lift the forward-facing handle upward from its lowest position.",
            "Raise the handle that points at the robot all the way up.",
        ),
        ("pull",),
        ("handle",),
        "handle: position of a point on the handle" + _NO_QUAT,
        UNUSED,
        "the handle's position when pulled all the way up",
        "handle within 5 cm of the raised height",
    ),
    _mw(
        "lever-pull",
        "Pull the lever up until it points straight up.",
        (
            "Rotate the lever arm upward to vertical.",
            "Raise the lever from lying flat until it stands upright.",
        ),
        ("pull", "lift"),
        ("lever",),
        "lever: position of the lever's end and the lever's quaternion",
        UNUSED,
        "where the lever's end is when the lever is vertical",
        "lever angle within 7.5 degrees of vertical",
    ),
    _mw(
        "pick-place-wall",
        "Pick up the puck, lift it over the wall and place it at the goal behind the wall.",
        (
            "Grab the puck and carry it over the wall to the target on the far side.",
            "With a wall in the way, lift the puck up and over it and put it at the goal position.",
        ),
        ("pick", "place"),
        ("puck", "wall"),
        "puck: position and quaternion",
        UNUSED,
        "target point for the puck, behind the wall (may be in the air)",
        "puck within 7 cm of the goal",
    ),
    _mw(
        "pick-out-of-hole",
        "Lift the puck out of the hole and bring it to the goal above the table.",
        (
            "Pick the puck up from inside the hole and hold it at the target in the air.",
            "Reach into the hole, grab the puck, and raise it out to the goal point.",
        ),
        ("pick", "lift"),
        ("puck", "hole"),
        "puck: position and quaternion",
        UNUSED,
        "target point for the puck, above the table",
        "puck within 7 cm of the goal",
    ),
    _mw(
        "pick-place",
        "Pick up the puck and place it at the goal position.",
        (
            "Grab the puck from the table and move it to the target point, which may be in the air.",
            "Lift the puck and carry it to the goal location.",
        ),
        ("pick", "place"),
        ("puck",),
        "puck: position and quaternion",
        UNUSED,
        "target point for the puck (may be in the air)",
        "puck within 7 cm of the goal",
    ),
    _mw(
        "plate-slide",
        "Slide the plate forward across the table into the cabinet.",
        (
            "Push the plate away from the robot until it is inside the cabinet in front of it.",
            "Shove the plate along the table into the cabinet ahead.",
        ),
        ("slide", "push"),
        ("plate", "cabinet"),
        "plate: position and quaternion",
        UNUSED,
        "the plate's target position inside the cabinet",
        "plate within 7 cm of the goal",
    ),
    _mw(
        "plate-slide-side",
        "Slide the plate sideways across the table into the cabinet.",
        (
            "Push the plate to the side until it is inside the cabinet there.",
            "Shove the plate along the table sideways into the cabinet beside it.",
        ),
        ("slide", "push"),
        ("plate", "cabinet"),
        "plate: position and quaternion",
        UNUSED,
        "the plate's target position inside the side cabinet",
        "plate within 7 cm of the goal",
    ),
    _mw(
        "plate-slide-back",
        "Slide the plate back out of the cabinet toward the robot.",
        (
            "Drag the plate from inside the cabinet back across the table to the goal near the robot.",
            "Pull the plate out of the cabinet and toward the gripper.",
        ),
        ("slide", "pull"),
        ("plate", "cabinet"),
        "plate: position and quaternion",
        UNUSED,
        "the plate's target position outside the cabinet, nearer the robot",
        "plate within 7 cm of the goal",
    ),
    _mw(
        "plate-slide-back-side",
        "Slide the plate sideways back out of the cabinet onto the table.",
        (
            "Drag the plate out of the side cabinet along the table to the goal.",
            "Pull the plate sideways from inside the cabinet back toward the middle of the table.",
        ),
        ("slide", "pull"),
        ("plate", "cabinet"),
        "plate: position and quaternion",
        UNUSED,
        "the plate's target position outside the side cabinet",
        "plate within 7 cm of the goal",
    ),
    _mw(
        "peg-insert-side",
        "Pick up the peg and push it sideways into the hole in the box.",
        (
            "Grab the peg and insert it horizontally into the opening on the side of the box.",
            "Lift the peg, line it up with the box's side hole, and slide it in.",
        ),
        ("pick", "insert"),
        ("peg", "box", "hole"),
        "peg: position of the grasp point on the peg and its quaternion",
        UNUSED,
        "a point inside the box's hole that the peg's head must reach",
        "peg head within 7 cm of the point in the hole",
    ),
    _mw(
        "peg-unplug-side",
        "Pull the peg sideways out of the hole it is plugged into.",
        (
            "Grab the inserted peg and draw it horizontally out of the box.",
            "Unplug the peg by sliding it out of its socket to the side.",
        ),
        ("pull", "unplug"),
        ("peg", "box", "hole"),
        "peg: position of the peg's end and the peg's quaternion",
        UNUSED,
        "where the peg's end must be once it is pulled out",
        "peg end within 7 cm of the goal",
    ),
    _mw(
        "soccer",
        "Push the soccer ball across the table into the goal net.",
        (
            "Knock the ball along the table until it is inside the soccer goal.",
            "Score a goal: roll the ball into the net.",
        ),
        ("push",),
        ("ball", "soccer goal"),
        "soccer ball: position and quaternion",
        UNUSED,
        "position of the soccer goal",
        "ball within 7 cm of the goal (lateral error weighted)",
    ),
    _mw(
        "stick-push",
        "Grab the stick and use it to push the thermos to the goal.",
        (
            "Pick up the stick and shove the thermos along the table with it.",
            "Use the stick as a tool to push the thermos to the target spot.",
        ),
        ("pick", "push"),
        ("stick", "thermos"),
        "stick: position and quaternion",
        "thermos: position of a point on the thermos; its quaternion slots are always zeros",
        "where the thermos must be pushed to",
        "thermos within 12 cm of the goal",
    ),
    _mw(
        "stick-pull",
        "Grab the stick, hook it into the thermos's handle and pull the thermos to the goal.",
        (
            "Pick up the stick, insert it through the thermos handle, and drag the thermos to the target.",
            "Use the stick as a hook to pull the thermos over to the goal.",
        ),
        ("pick", "pull"),
        ("stick", "thermos"),
        "stick: position and quaternion",
        "thermos handle: position of the handle's opening; its quaternion slots are always zeros",
        "where the thermos handle must be pulled to",
        "stick hooked into the handle and the handle within 12 cm of the goal",
    ),
    _mw(
        "push",
        "Push the puck across the table to the goal.",
        (
            "Shove the puck along the tabletop, away from the robot, to the target.",
            "Slide the puck over to the goal position by pushing it.",
        ),
        ("push",),
        ("puck",),
        "puck: position and quaternion",
        UNUSED,
        "target position for the puck on the table",
        "puck within 5 cm of the goal",
    ),
    _mw(
        "push-wall",
        "Push the puck around the wall to the goal behind it.",
        (
            "Shove the puck past the wall that blocks the way to the target.",
            "With a wall in between, slide the puck around it to the goal position.",
        ),
        ("push",),
        ("puck", "wall"),
        "puck: position and quaternion",
        UNUSED,
        "target position for the puck on the table, behind the wall",
        "puck within 7 cm of the goal",
    ),
    _mw(
        "push-back",
        "Bring the block back toward the robot, to the goal nearer the robot.",
        (
            "Draw the block across the table in the direction of the robot until it reaches the target.",
            "Move the block backward, toward the gripper's starting side, to the goal.",
        ),
        ("pull",),
        ("block",),
        "block: position and quaternion",
        UNUSED,
        "target position for the block on the table, nearer the robot",
        "block within 7 cm of the goal",
    ),
    _mw(
        "reach",
        "Move the gripper to the goal position.",
        (
            "Bring the robot's hand to the target point in space.",
            "Reach out and touch the goal location with the end effector.",
        ),
        ("reach",),
        (),
        "puck: position and quaternion (a distractor; success ignores it)",
        UNUSED,
        "the point the gripper must reach",
        "gripper within 5 cm of the goal",
    ),
    _mw(
        "reach-wall",
        "Move the gripper to the goal position on the far side of the wall.",
        (
            "Reach around the wall to bring the robot's hand to the target point.",
            "With a wall in the way, get the end effector to the goal location behind it.",
        ),
        ("reach",),
        ("wall",),
        "puck: position and quaternion (a distractor; success ignores it)",
        UNUSED,
        "the point the gripper must reach, behind the wall",
        "gripper within 5 cm of the goal",
    ),
    _mw(
        "shelf-place",
        "Pick up the block and place it on the shelf.",
        (
            "Grab the block from the table and set it down on the shelf's target spot.",
            "Lift the block up onto the shelf.",
        ),
        ("pick", "place"),
        ("block", "shelf"),
        "block: position and quaternion",
        UNUSED,
        "the block's target position on the shelf",
        "block within 7 cm of the goal",
    ),
    _mw(
        "sweep-into",
        "Sweep the block across the table into the hole.",
        (
            "Brush the block along the tabletop until it drops into the opening.",
            "Slide the block with the gripper's side over to the hole in the table.",
        ),
        ("sweep",),
        ("block", "hole"),
        "block: position and quaternion",
        UNUSED,
        "the hole in the table",
        "block within 5 cm of the hole (horizontally)",
    ),
    _mw(
        "sweep",
        "Sweep the block sideways off the edge of the table.",
        (
            "Brush the block along the tabletop to the side until it reaches the table's edge.",
            "Push the block sideways with the gripper so it goes over the edge of the table.",
        ),
        ("sweep",),
        ("block", "table edge"),
        "block: position and quaternion",
        UNUSED,
        "a point at the side edge of the table",
        "block within 5 cm of the point at the table's edge",
    ),
    _mw(
        "window-open",
        "Slide the window open by pushing its handle sideways.",
        (
            "Open the closed window by sliding its pane along its track.",
            "Push the window's handle to the side until the window is open.",
        ),
        ("push", "open"),
        ("window",),
        "window handle: position" + _NO_QUAT,
        UNUSED,
        "where the handle is when the window is open",
        "handle within 5 cm of its open position (along x)",
    ),
    _mw(
        "window-close",
        "Slide the open window shut by pushing its handle sideways.",
        (
            "Close the open window by sliding its pane back along its track.",
            "Push the window's handle back to the side until the window is closed.",
        ),
        ("push", "close"),
        ("window",),
        "window handle: position" + _NO_QUAT,
        UNUSED,
        "where the handle is when the window is closed",
        "handle within 5 cm of its closed position (along x)",
    ),
)

METAWORLD_TASKS: dict[str, TaskSpec] = {spec.name: spec for spec in _METAWORLD}
"""The 50 Meta-World v3 tasks by short name, in the order of ``metaworld.env_dict.ALL_V3_ENVIRONMENTS``."""

# --------------------------------------------------------------------------------------------------
# The toy family (simulated by bcmdp/envs/toy.py from this spec; no MuJoCo)
# --------------------------------------------------------------------------------------------------

TOY_SKILLS: tuple[str, ...] = ("reach", "halfway", "mirror")
"""Toy skills: ``reach`` = go onto the marker; ``halfway`` = stop at the midpoint of the marker and the goal;
``mirror`` = go to the point opposite the marker through the arena's centre, i.e. ``-marker``."""

TOY_COLOURS: tuple[str, ...] = ("red", "green", "blue", "yellow")
"""The toy markers' colours, in observation order."""

TOY_OBJECTS: tuple[str, ...] = tuple(f"{colour} marker" for colour in TOY_COLOURS)
"""Toy object vocabulary: one marker per colour."""

TOY_OBSERVATION_LAYOUT: tuple[tuple[str, int, int, str], ...] = (
    ("agent", 0, 2, "agent position xy"),
    ("red", 2, 4, "red marker position xy"),
    ("green", 4, 6, "green marker position xy"),
    ("blue", 6, 8, "blue marker position xy"),
    ("yellow", 8, 10, "yellow marker position xy"),
    ("goal", 10, 12, "goal location xy"),
)
"""The 12-d toy observation (arena ``[-1, 1]^2``): ``(slice name, start, stop, meaning)``."""

_TOY_TARGETS: dict[str, str] = {
    "reach": "the {colour} marker's position",
    "halfway": "the midpoint between the {colour} marker and the goal",
    "mirror": "minus the {colour} marker's position (its reflection through the arena's centre)",
}

_TOY_TEMPLATES: dict[str, tuple[str, str, str]] = {
    "reach": (
        "Move onto the {colour} marker.",
        "Go to where the {colour} marker is.",
        "Travel to the {colour} marker and stop on it.",
    ),
    "halfway": (
        "Stop halfway between the {colour} marker and the goal.",
        "Go to the midpoint of the {colour} marker and the goal.",
        "Travel to the point midway from the {colour} marker to the goal.",
    ),
    "mirror": (
        "Move to the point opposite the {colour} marker through the centre of the arena.",
        "Go to the reflection of the {colour} marker through the arena's centre.",
        "Travel to the mirror image of the {colour} marker, on the other side of the centre.",
    ),
}


def _toy(skill: str, colour: str) -> TaskSpec:
    name = f"{skill}-{colour}"
    start = 2 + 2 * TOY_COLOURS.index(colour)
    texts = tuple(t.format(colour=colour) for t in _TOY_TEMPLATES[skill])
    slots = {
        "agent": "agent position xy (obs[0:2])",
        "object_1": f"{colour} marker position xy (obs[{start}:{start + 2}])",
        "object_2": "unused: the other three markers are distractors",
        "goal": "goal location xy (obs[10:12])" + ("" if skill == "halfway" else "; ignored by this skill"),
        "target": _TOY_TARGETS[skill].format(colour=colour),
    }
    return TaskSpec(
        name=name,
        env_name=name,
        description=texts[0],
        paraphrases=texts[1:],
        skills=(skill,),
        objects=(f"{colour} marker",),
        slots=slots,
        success=f"agent close to {_TOY_TARGETS[skill].format(colour=colour)}",
        family="toy",
    )


TOY_TASKS: dict[str, TaskSpec] = {
    f"{skill}-{colour}": _toy(skill, colour) for skill in TOY_SKILLS for colour in TOY_COLOURS
}
"""The 12 toy tasks, skill-major: reach-red, reach-green, ..., mirror-yellow."""

# --------------------------------------------------------------------------------------------------
# Look-ups
# --------------------------------------------------------------------------------------------------


def all_tasks() -> dict[str, TaskSpec]:
    """Every task by short name: the 50 Meta-World tasks (in ``ALL_V3_ENVIRONMENTS`` order), then the toy."""
    return {**METAWORLD_TASKS, **TOY_TASKS}


_ENV_NAME_TO_NAME: dict[str, str] = {spec.env_name: spec.name for spec in all_tasks().values()}


def canonical_name(name: str) -> str:
    """The short name for ``name`` (a short name or a ``-v3`` simulator name); unknown -> ``ValueError``."""
    tasks = all_tasks()
    if isinstance(name, str):
        if name in tasks:
            return name
        if name in _ENV_NAME_TO_NAME:
            return _ENV_NAME_TO_NAME[name]
    raise unknown("task", name, tasks)


def get_task(name: str) -> TaskSpec:
    """The :class:`TaskSpec` for ``name``: a short name (``"drawer-open"``) or a ``-v3`` name, or a toy task.

    Raises ``ValueError`` naming the closest valid task for an unknown name.
    """
    return all_tasks()[canonical_name(name)]


def all_texts() -> tuple[str, ...]:
    """Every description and paraphrase of every task, deduplicated, in a stable order.

    The order is task order of :func:`all_tasks`, and within a task the primary description first and then
    the paraphrases. The shipped embedding tables are built from exactly this tuple.
    """
    return tuple(dict.fromkeys(text for spec in all_tasks().values() for text in spec.texts))
