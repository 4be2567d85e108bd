"""The built-in ``tabletop`` suite: language-conditioned pick-and-place and pushing in MuJoCo.

A LIBERO-Object/Spatial-style scene built in code: a table with four coloured cubes (red,
green, blue, yellow), a brown bowl and a white plate, and a mocap-driven two-finger gripper
seen by one agent-view camera. Two skills:

* ``place-<colour>-<bowl|plate>``: "pick up the red cube and place it in the bowl";
* ``push-<colour>-<left|right>``: "push the blue cube to the left of the plate".

Ten tasks train, four are held out: new colour/target combinations of the same skills,
objects and words (e.g. "red ... plate" is never seen in training, "red" and "plate" are).
Blue and yellow go to both containers in training, so a cube's colour does not imply its
target: the instruction's target word has to.

Observation: ``rgb`` uint8 [S, S, 3] (``image_size``, default 64), ``proprio`` float32 [4]
(gripper centre xyz in metres, finger opening in metres), ``instruction`` str.

Action: float32 [7] in [-1, 1]: ``[0:3]`` end-effector delta xyz, 1.0 = 2.5 cm per control
step; ``[3:6]`` delta roll/pitch/yaw, **ignored** (the gripper keeps a fixed downward
orientation); ``[6]`` gripper, > 0 closes. One control step is 20 physics steps of 2 ms
(25 Hz); the mocap target is interpolated over the substeps so contacts stay gentle.

Grasping is a documented simplification: the fingers close physically, and on the step the
gripper command turns from open to closed with a cube between the fingers, a weld equality
(``eq_active``) attaches that cube to the hand; opening releases it. Pushing is physical
(friction, a closed gripper as pusher).

Each task has 128 fixed initial states (a base layout plus ±2 cm jitter), so
``reset(seed, init_state)`` is deterministic, and a run can train on a few of them and
evaluate on many more (``stage.train_init_states`` < ``stage.eval_init_states``). Like
LIBERO-Goal, **every place task shares one scene** (the same 128 states): only the instruction says which cube goes where, so a held-out
combination is a new instruction in a familiar scene. A push task keeps a layout of its own
(drawn from its name), since a push needs its cube on the goal's side of the plate. The
scene has no noise: ``seed`` only names the episode. Perturbations (the paper's Table 2) are per-env options, see :func:`make`.
"""
from __future__ import annotations

from ..base import default_gl

default_gl()

from .env import TabletopEnv, make, suite  # noqa: E402
from .geometry import *  # noqa: E402,F401,F403
from .geometry import _Task, _t  # noqa: E402,F401
from .layouts import _base, _base_layout, _clearance, _init_state, _init_states, _rng, _valid  # noqa: E402,F401
from .scene import _Frames  # noqa: E402,F401

__all__ = ["TabletopEnv", "make", "suite"]
