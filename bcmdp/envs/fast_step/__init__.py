"""Meta-World's step, recomputed on MuJoCo's arrays: the same numbers at a fraction of the cost.

Most of a Meta-World 3.1.1 step is not physics: a contact test that walks ``data.contact`` in Python,
SciPy's matrix-to-quaternion conversion, observation assembly with ``hstack``/``split`` and reward
helpers that run NumPy on scalars. :class:`FastStepper` replaces all of them for one task while
leaving the physics (``mj_step`` with Meta-World's frame skip) and Meta-World's reset untouched:

- the action moves the mocap target and drives the gripper exactly as ``SawyerXYZEnv.step`` does;
- the observation is written into one array from MuJoCo's position arrays; orientations that
  Meta-World takes from SciPy are computed by :func:`~bcmdp.envs.fast_step.rotation.matrix_to_quat`;
- each task's v2 reward and info (:mod:`~bcmdp.envs.fast_step.tasks`) uses the scalar arithmetic
  of :mod:`~bcmdp.envs.fast_step.shaping`, written to give Meta-World's floats bit for bit;
- ``mj_forward`` runs after the physics as in Meta-World (its constraint solution warm-starts the
  next step, so it is part of the trajectory); ``mj_rnePostConstraint`` does not: it only fills
  ``cacc``/``cfrc_int``/``cfrc_ext``, which no observation, reward or later step reads.

This package imports neither Meta-World nor SciPy: it reads the values Meta-World's reset leaves in
the env (``vars(env)``) and MuJoCo's arrays. ``bcmdp.envs.metaworld`` wires it in (``fast_step=True``);
``tests/test_fast_step.py`` checks every task against Meta-World's own step.
"""

from bcmdp.envs.fast_step.stepper import FastStepper, supported

__all__ = ["FastStepper", "supported"]
