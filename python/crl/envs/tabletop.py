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

import atexit
import weakref
import zlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .base import ACTION_DIM, Suite, TaskSpec


from .base import default_gl  # noqa: E402

default_gl()
import mujoco  # noqa: E402

N_INIT = 128
STEP_M = 0.025          # metres per unit action per control step
SUBSTEPS = 20
TIMESTEP = 0.002
CUBE_H = 0.02           # cube half size
HOVER_Z = 0.11          # gripper centre height when travelling
CARRY_Z = 0.12
MIN_Z = 0.018           # the fingertips stay above the table
WORKSPACE = np.array([[-0.30, -0.22, MIN_Z], [0.30, 0.22, 0.30]])
HAND_START = np.array([0.0, -0.14, 0.20])
OPEN_W = 0.04           # finger travel, each side
COLOURS = {
    "red": (0.90, 0.08, 0.08),
    "green": (0.10, 0.75, 0.10),
    "blue": (0.10, 0.20, 0.95),
    "yellow": (0.95, 0.85, 0.05),
}
CONTAINERS = {"bowl": (0.40, 0.22, 0.08), "plate": (0.97, 0.97, 0.97)}
BOWL_R, PLATE_R = 0.06, 0.06
PUSH_OFFSET = 0.11      # goal of a push: this far left/right of the plate's centre
PUSH_TOL = 0.035
CAMERA = dict(lookat=(0.0, 0.02, 0.0), distance=0.78, azimuth=90.0, elevation=-52.0)
HORIZON = {"place": 60, "push": 60}
PERTURBATION_KEYS = ("camera", "lighting", "base")


_LIVE: "weakref.WeakSet[TabletopEnv]" = weakref.WeakSet()
_ATEXIT = False


def _close_all() -> None:
    """Frees GL contexts before interpreter teardown (else EGL complains in ``__del__``).
    Registered after the first GL context exists, so it runs before MuJoCo's
    ``eglTerminate`` (atexit runs last-registered first)."""
    for env in list(_LIVE):
        env.close()
    for frames in list(_Frames.shared.values()):
        frames.free()


class _Frames:
    """The offscreen GL context, MuJoCo render context and scene with which every tabletop env
    of one image size in this process draws its frames. Every env compiles the same scene and
    differs only in its state, lights and camera, which each draw takes from the env's own
    model, data and camera, so one context serves them all: an env costs no GL context of its
    own (a context of its own, with its first draw, took ~85 ms per env here, most of building
    an actor's envs). Draws are made one at a time, from the thread that steps the envs."""

    shared: "dict[int, _Frames]" = {}

    @classmethod
    def acquire(cls, model: "mujoco.MjModel", size: int) -> "_Frames":
        """The process's frames for ``size``, created from ``model`` on first use."""
        global _ATEXIT
        frames = cls.shared.get(size)
        if frames is None:
            frames = cls.shared[size] = cls(model, size)
            if not _ATEXIT:
                atexit.register(_close_all)
                _ATEXIT = True
        frames.users += 1
        return frames

    def __init__(self, model: "mujoco.MjModel", size: int):
        from mujoco import gl_context

        self.size, self.users = size, 0
        self.gl = gl_context.GLContext(size, size) if gl_context.GLContext is not None else None
        if self.gl is not None:
            self.gl.make_current()
        self.con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self.con)
        self.scene = mujoco.MjvScene(model, maxgeom=10000)
        self.option = mujoco.MjvOption()
        self.rect = mujoco.MjrRect(0, 0, size, size)

    def draw(self, model: "mujoco.MjModel", data: "mujoco.MjData", camera: "mujoco.MjvCamera") -> np.ndarray:
        """The frame of ``data`` under ``model``'s lights seen from ``camera``, uint8 [S, S, 3]."""
        mujoco.mjv_updateScene(model, data, self.option, None, camera, mujoco.mjtCatBit.mjCAT_ALL.value, self.scene)
        if self.gl is not None:
            self.gl.make_current()
        mujoco.mjr_render(self.rect, self.scene, self.con)
        out = np.empty((self.size, self.size, 3), np.uint8)
        mujoco.mjr_readPixels(out, None, self.rect, self.con)
        return np.ascontiguousarray(out[::-1]) if self.gl is not None else out

    def release(self) -> None:
        """One env fewer draws with these frames; the last one frees them."""
        self.users -= 1
        if self.users <= 0:
            self.free()

    def free(self) -> None:
        """Frees the GL and render contexts (the frames are no longer shared)."""
        if self.gl is not None:
            self.gl.free()
            self.gl = None
        if self.con is not None:
            self.con.free()
            self.con = None
        if _Frames.shared.get(self.size) is self:
            del _Frames.shared[self.size]


@dataclass(frozen=True)
class _Task:
    """What a task asks for: skill, which cube, and the target (container or side)."""

    skill: str    # "place" | "push"
    colour: str
    target: str   # "bowl" | "plate" for place; "left" | "right" for push

    @property
    def instruction(self) -> str:
        """The task's instruction in words."""
        if self.skill == "place":
            prep = "in" if self.target == "bowl" else "on"
            return f"pick up the {self.colour} cube and place it {prep} the {self.target}"
        return f"push the {self.colour} cube to the {self.target} of the plate"


def _t(name: str) -> _Task:
    """Parses a task name ``skill-colour-target``."""
    skill, colour, target = name.split("-")
    return _Task(skill, colour, target)


TRAIN = ["place-red-bowl", "place-green-plate", "place-blue-bowl", "place-yellow-plate",
         "place-blue-plate", "place-yellow-bowl",
         "push-red-left", "push-green-right", "push-blue-left", "push-yellow-right"]
HELD_OUT = ["place-red-plate", "place-green-bowl", "push-red-right", "push-green-left"]
TASKS = {n: _t(n) for n in TRAIN + HELD_OUT}


# ----------------------------------------------------------------------------- scene (MJCF)

def _mjcf() -> str:
    """The scene's MJCF, identical for every task (tasks differ in layout and goal only)."""
    cubes = "\n".join(
        f'''    <body name="cube_{c}" pos="0 0 {CUBE_H}">
      <freejoint name="cube_{c}"/>
      <geom type="box" size="{CUBE_H} {CUBE_H} {CUBE_H}" rgba="{r} {g} {b} 1" mass="0.1"
            friction="1.0 0.005 0.0001" condim="4"/>
    </body>''' for c, (r, g, b) in COLOURS.items())
    br, bg, bb = CONTAINERS["bowl"]
    walls = "\n".join(
        f'      <geom type="box" size="0.008 {BOWL_R * 0.42:.4f} 0.018" pos="{BOWL_R * np.cos(a):.4f} '
        f'{BOWL_R * np.sin(a):.4f} 0.018" euler="0 0 {a:.4f}" rgba="{br} {bg} {bb} 1"/>'
        for a in np.linspace(0, 2 * np.pi, 8, endpoint=False))
    welds = "\n".join(f'    <weld name="grab_{c}" body1="hand" body2="cube_{c}" active="false" '
                      f'solref="0.01 1"/>' for c in COLOURS)
    pr, pg, pb = CONTAINERS["plate"]
    return f'''<mujoco model="tabletop">
  <compiler angle="radian"/>
  <option timestep="{TIMESTEP}" cone="elliptic" impratio="5"/>
  <visual>
    <quality shadowsize="0"/>
    <headlight ambient="0.25 0.25 0.25" diffuse="0.35 0.35 0.35" specular="0 0 0"/>
  </visual>
  <default><geom solref="0.005 1"/></default>
  <worldbody>
    <light name="sun" directional="true" pos="0 -0.3 1.5" dir="0 0.3 -1" diffuse="0.55 0.55 0.55"
           specular="0.1 0.1 0.1"/>
    <geom name="floor" type="plane" size="2 2 0.1" pos="0 0 -0.5" rgba="0.25 0.27 0.30 1"/>
    <geom name="table" type="box" size="0.45 0.35 0.02" pos="0 0 -0.02" rgba="0.62 0.56 0.46 1"/>
    <body name="bowl" mocap="true" pos="0.15 0.1 0">
      <geom type="cylinder" size="{BOWL_R} 0.003" pos="0 0 0.003" rgba="{br} {bg} {bb} 1"/>
{walls}
    </body>
    <body name="plate" mocap="true" pos="-0.15 0.1 0">
      <geom type="cylinder" size="{PLATE_R} 0.004" pos="0 0 0.004" rgba="{pr} {pg} {pb} 1"/>
    </body>
{cubes}
    <body name="hand" mocap="true" pos="{HAND_START[0]} {HAND_START[1]} {HAND_START[2]}">
      <geom type="box" size="0.05 0.014 0.008" pos="0 0 0.043" rgba="0.15 0.15 0.17 1"/>
      <geom type="cylinder" size="0.008 0.025" pos="0 0 0.075" rgba="0.15 0.15 0.17 1"/>
      <body name="finger_l" pos="-0.006 0 0.01">
        <joint name="finger_l" type="slide" axis="-1 0 0" range="0 {OPEN_W}" damping="2"/>
        <geom type="box" size="0.006 0.012 0.025" mass="0.02" rgba="0.3 0.3 0.33 1" friction="1.5 0.005 0.0001"/>
      </body>
      <body name="finger_r" pos="0.006 0 0.01">
        <joint name="finger_r" type="slide" axis="1 0 0" range="0 {OPEN_W}" damping="2"/>
        <geom type="box" size="0.006 0.012 0.025" mass="0.02" rgba="0.3 0.3 0.33 1" friction="1.5 0.005 0.0001"/>
      </body>
    </body>
  </worldbody>
  <contact>
    <exclude body1="finger_l" body2="finger_r"/>
    <exclude body1="hand" body2="finger_l"/>
    <exclude body1="hand" body2="finger_r"/>
  </contact>
  <actuator>
    <position name="finger_l" joint="finger_l" kp="60" ctrlrange="0 {OPEN_W}"/>
    <position name="finger_r" joint="finger_r" kp="60" ctrlrange="0 {OPEN_W}"/>
  </actuator>
  <equality>
{welds}
  </equality>
</mujoco>'''


@lru_cache(maxsize=1)
def _model_xml() -> str:
    """The MJCF, built once per process."""
    return _mjcf()


# ----------------------------------------------------------------------------- layouts

def _rng(*parts) -> np.random.Generator:
    """A generator seeded from strings/ints, stable across processes (unlike ``hash``)."""
    return np.random.default_rng(zlib.crc32("/".join(map(str, parts)).encode()))


def _seg_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance from point ``p`` to the segment ``a``-``b`` (layout clearance checks)."""
    ab = b - a
    t = np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-12), 0, 1)
    return float(np.linalg.norm(p - (a + t * ab)))


def _clearance(a: str, b: str) -> float:
    """How far apart the centres of objects ``a`` and ``b`` must be in a layout (m)."""
    if a in CONTAINERS and b in CONTAINERS:
        return 0.17
    if a in CONTAINERS or b in CONTAINERS:
        return 0.105
    return 0.075


def _valid(task: _Task, pos: dict[str, np.ndarray]) -> bool:
    """Whether a layout is usable: nothing overlaps, everything is on the table and in view,
    and for a push the cube's path to its goal (and the goal itself) is free."""
    names = list(pos)
    for i, a in enumerate(names):
        p = pos[a]
        if not (-0.24 <= p[0] <= 0.24 and -0.14 <= p[1] <= 0.16):
            return False
        for b in names[i + 1:]:
            if np.linalg.norm(p - pos[b]) < _clearance(a, b):
                return False
    if task.skill == "push":
        goal = _push_goal(task, pos["plate"])
        if not (-0.26 <= goal[0] <= 0.26):
            return False
        cube = pos[task.colour]
        side = -1.0 if task.target == "left" else 1.0
        if (cube[0] - pos["plate"][0]) * side < 0.06:   # start on the goal's side of the plate
            return False
        d = np.linalg.norm(goal - cube)
        if not (0.09 <= d <= 0.20):
            return False
        corner = _push_corner(cube, goal, pos["plate"])
        for leg0, leg1 in ((cube, corner), (corner, goal)):
            if np.linalg.norm(leg1 - leg0) < 1e-9:
                continue
            u = (leg1 - leg0) / np.linalg.norm(leg1 - leg0)
            pusher = leg0 - u * 0.05
            if not (-0.27 <= pusher[0] <= 0.27 and -0.2 <= pusher[1] <= 0.2):
                return False
            for n, p in pos.items():
                if n == task.colour:
                    continue
                clear = 0.12 if n == "bowl" else (0.1 if n == "plate" else 0.075)
                if _seg_dist(p, pusher, leg1) < clear:
                    return False
    return True


def _push_corner(cube: np.ndarray, goal: np.ndarray, plate: np.ndarray) -> np.ndarray:
    """Pushes go in two axis-aligned legs (a flat pusher moves a cube along a face normal);
    the corner is the one farther from the plate."""
    a = np.array([cube[0], goal[1]])   # y first
    b = np.array([goal[0], cube[1]])   # x first
    return a if np.linalg.norm(a - plate) >= np.linalg.norm(b - plate) else b


def _push_goal(task: _Task, plate_xy: np.ndarray) -> np.ndarray:
    """Where a push task wants its cube: beside the plate, on the named side."""
    return plate_xy + np.array([-PUSH_OFFSET if task.target == "left" else PUSH_OFFSET, 0.0])


def _base_layout(task: _Task, rng: np.random.Generator, batch: int = 1000) -> dict[str, np.ndarray]:
    """The first valid layout among ``rng``'s candidates, each drawn as x ~ U(-0.22, 0.22),
    y ~ U(-0.12, 0.14) per object in turn. A push task needs thousands of candidates, so they
    are drawn ``batch`` at a time and screened at once by the pairwise ``_clearance`` (a hair
    looser than ``_valid``'s test of it, so that no candidate it would accept is dropped);
    ``_valid`` decides on the rest in order. The answer is the one a candidate-by-candidate
    loop gives (``test_tabletop`` checks it for every task); that loop took 0.32 s for
    push-red-left's 7,518 candidates, this 0.04 s."""
    objs = list(COLOURS) + list(CONTAINERS)
    low, span = np.array([-0.22, -0.12]), np.array([0.22, 0.14]) - np.array([-0.22, -0.12])
    need = np.array([[_clearance(a, b) for b in objs] for a in objs])
    apart = ~np.eye(len(objs), dtype=bool)
    for _ in range(100000 // batch):
        cands = low + span * rng.random((batch, len(objs), 2))
        gaps = np.sqrt(((cands[:, :, None, :] - cands[:, None, :, :]) ** 2).sum(-1))
        for i in np.flatnonzero(((gaps >= need - 1e-9) | ~apart).all(axis=(1, 2))):
            layout = {o: cands[i, k].copy() for k, o in enumerate(objs)}
            if _valid(task, layout):
                return layout
    raise RuntimeError(f"no valid layout for {task.skill}-{task.colour}-{task.target}")  # pragma: no cover - the constraints are loose enough


@lru_cache(maxsize=None)
def _base(name: str) -> dict[str, np.ndarray]:
    """The layout every initial state of ``name`` jitters: the place tasks' shared scene, or
    one drawn from a push task's name."""
    task = TASKS[name]
    return _base_layout(task, _rng("scene", "0") if task.skill == "place" else _rng("layout", name))


@lru_cache(maxsize=None)
def _init_state(name: str, i: int) -> tuple[dict, dict]:
    """Initial state ``i`` of the task: its base layout with ±2 cm jitter per object and a
    small cube yaw (the same for every place task), re-checked for validity; (dict name ->
    xy, dict colour -> yaw). Each state has its own generator, so a reset computes only its
    own."""
    task, base = TASKS[name], _base(name)
    objs = list(COLOURS) + list(CONTAINERS)
    r = _rng("init", "place", i) if task.skill == "place" else _rng("init", name, i)
    for _ in range(10000):
        pos = {o: base[o] + r.uniform(-0.02, 0.02, 2) for o in objs}
        if _valid(task, pos):
            break
    else:  # pragma: no cover
        pos = base
    yaw = {c: float(r.uniform(-0.25, 0.25)) for c in COLOURS}
    return pos, yaw


def _init_states(name: str) -> tuple:
    """The task's N_INIT fixed initial states (``_init_state`` 0 to N_INIT − 1)."""
    return tuple(_init_state(name, i) for i in range(N_INIT))


# ----------------------------------------------------------------------------- environment

def _parse_perturbation(p: dict | None) -> dict:
    """Validates the perturbation dict and normalises it to
    ``{"camera": (d_azimuth_deg, d_elevation_deg, d_distance_m), "lighting": scale,
    "base": (dx, dy, dz)}``."""
    p = dict(p or {})
    bad = [k for k in p if k not in PERTURBATION_KEYS]
    if bad:
        raise ValueError(f"unknown perturbation key(s) {bad}; valid keys: {', '.join(PERTURBATION_KEYS)}")
    cam = p.get("camera", 0.0)
    if isinstance(cam, dict):
        cam = (cam.get("azimuth", 0.0), cam.get("elevation", 0.0), cam.get("distance", 0.0))
    cam = np.atleast_1d(np.asarray(cam, float))
    cam = np.concatenate([cam, np.zeros(3 - len(cam))])[:3]
    base = np.atleast_1d(np.asarray(p.get("base", 0.0), float))
    base = np.concatenate([base, np.zeros(3 - len(base))])[:3]
    return {"camera": tuple(cam), "lighting": float(p.get("lighting", 1.0)), "base": tuple(base)}


class TabletopEnv:
    """One MuJoCo scene running one tabletop task (see the module docstring for the
    observation and action spaces)."""

    def __init__(self, task: str, image_size: int = 64, horizon: int = 0,
                 perturbation: dict | None = None, render: bool = True):
        """Compiles the scene (~3 ms) and applies the perturbations; the first frame joins the
        process's shared frames (``_Frames``)."""
        if task not in TASKS:
            raise KeyError(f"unknown task {task!r} in suite 'tabletop'; it has: {', '.join(sorted(TASKS))}")
        self.task = task
        self.spec = TASKS[task]
        self.instruction = self.spec.instruction
        self.horizon = int(horizon) or HORIZON[self.spec.skill]
        self.image_size = int(image_size)
        self.render_enabled = bool(render)
        self.perturbation = _parse_perturbation(perturbation)
        self.model = mujoco.MjModel.from_xml_string(_model_xml())
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._mocap = {n: int(m.body_mocapid[m.body(n).id]) for n in ("hand", "bowl", "plate")}
        self._cube_body = {c: m.body(f"cube_{c}").id for c in COLOURS}
        self._cube_qadr = {c: int(m.jnt_qposadr[m.joint(f"cube_{c}").id]) for c in COLOURS}
        self._cube_vadr = {c: int(m.jnt_dofadr[m.joint(f"cube_{c}").id]) for c in COLOURS}
        self._weld = {c: m.equality(f"grab_{c}").id for c in COLOURS}
        self._finger_q = [int(m.jnt_qposadr[m.joint(n).id]) for n in ("finger_l", "finger_r")]
        # lighting perturbation: scale every light source, the headlight included
        s = self.perturbation["lighting"]
        m.light_diffuse[:] *= s
        m.light_specular[:] *= s
        m.vis.headlight.ambient[:] = np.asarray(m.vis.headlight.ambient) * s
        m.vis.headlight.diffuse[:] = np.asarray(m.vis.headlight.diffuse) * s
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        da, de, dd = self.perturbation["camera"]
        self._camera.lookat[:] = CAMERA["lookat"]
        self._camera.distance = CAMERA["distance"] + dd
        self._camera.azimuth = CAMERA["azimuth"] + da
        self._camera.elevation = CAMERA["elevation"] + de
        # a framebuffer of the image's size only (the default is 640x480 per env)
        m.vis.global_.offwidth = m.vis.global_.offheight = self.image_size
        self._frames: _Frames | None = None
        self._blank = np.zeros((self.image_size, self.image_size, 3), np.uint8)
        self._start = HAND_START + np.asarray(self.perturbation["base"])
        self._t = 0
        self._closed = False
        self._attached: str | None = None
        self._goal = np.zeros(2)
        _LIVE.add(self)

    # -- state helpers
    def _hand(self) -> np.ndarray:
        """Gripper centre (between the fingertips), world xyz."""
        return self.data.mocap_pos[self._mocap["hand"]].copy()

    def _cube(self, c: str) -> np.ndarray:
        """Centre of the ``c`` cube, world xyz."""
        return self.data.qpos[self._cube_qadr[c]:self._cube_qadr[c] + 3].copy()

    def _target_xy(self) -> np.ndarray:
        """Where the task's cube must end: a container's centre, or the push goal."""
        if self.spec.skill == "place":
            return self.data.mocap_pos[self._mocap[self.spec.target], :2].copy()
        return self._goal.copy()

    def _obs(self) -> dict:
        """The observation dict of the protocol."""
        opening = float(self.data.qpos[self._finger_q[0]] + self.data.qpos[self._finger_q[1]])
        proprio = np.array([*self._hand(), opening], np.float32)
        return {"rgb": self.render(), "proprio": proprio, "instruction": self.instruction}

    def render(self) -> np.ndarray:
        """The agent-view frame, uint8 [S, S, 3] (zeros when built with ``render=False``)."""
        if not self.render_enabled:
            return self._blank.copy()
        if self._frames is None:
            self._frames = _Frames.acquire(self.model, self.image_size)
        return self._frames.draw(self.model, self.data, self._camera)

    # -- protocol
    def reset(self, seed: int = 0, init_state: int = 0) -> dict:
        """Puts the scene in initial state ``init_state`` (mod 50). The simulation has no
        noise, so ``seed`` does not change the episode; it is accepted for the protocol."""
        self._seed = int(seed)
        pos, yaw = _init_state(self.task, int(init_state) % N_INIT)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        for c in COLOURS:
            a = self._cube_qadr[c]
            d.qpos[a:a + 3] = (*pos[c], CUBE_H)
            d.qpos[a + 3:a + 7] = (np.cos(yaw[c] / 2), 0, 0, np.sin(yaw[c] / 2))
        for n in CONTAINERS:
            d.mocap_pos[self._mocap[n]] = (*pos[n], 0.0)
        d.mocap_pos[self._mocap["hand"]] = np.clip(self._start, WORKSPACE[0], WORKSPACE[1])
        d.ctrl[:] = OPEN_W
        d.qpos[self._finger_q] = OPEN_W
        d.eq_active[:] = 0
        self._goal = _push_goal(self.spec, np.asarray(pos["plate"]))
        self._t = 0
        self._closed = False
        self._attached = None
        mujoco.mj_forward(m, d)
        return self._obs()

    def _try_attach(self) -> None:
        """On the step the gripper closes, welds the cube that lies between the fingers."""
        hand = self._hand()
        for c in COLOURS:
            p = self._cube(c)
            if np.linalg.norm(p[:2] - hand[:2]) < 0.02 and abs(p[2] - hand[2]) < 0.02:
                m, d = self.model, self.data
                e = self._weld[c]
                # relpose: the cube's current pose in the hand's frame (the hand never rotates)
                m.eq_data[e, :3] = 0.0
                m.eq_data[e, 3:6] = p - hand
                m.eq_data[e, 6:10] = d.qpos[self._cube_qadr[c] + 3:self._cube_qadr[c] + 7]
                m.eq_data[e, 10] = 1.0
                d.eq_active[e] = 1
                self._attached = c
                return

    def _success(self) -> bool:
        """The task's cube released and at rest in the bowl / on the plate / in the push
        goal region (within 3.5 cm of the point 11 cm beside the plate's centre)."""
        c = self.spec.colour
        p = self._cube(c)
        v = np.linalg.norm(self.data.qvel[self._cube_vadr[c]:self._cube_vadr[c] + 3])
        if self._attached is not None or v > 0.05:
            return False
        dist = np.linalg.norm(p[:2] - self._target_xy())
        if self.spec.skill == "place":
            if self.spec.target == "bowl":
                return bool(dist < BOWL_R - 0.012 and p[2] < 0.045)
            return bool(dist < PLATE_R - 0.005 and 0.015 < p[2] < 0.04)
        return bool(dist < PUSH_TOL and p[2] < CUBE_H + 0.005)

    def step(self, action) -> tuple[dict, float, bool, dict]:
        """Moves the gripper by ``action[:3] * 2.5 cm`` (interpolated over 20 substeps),
        opens/closes it, attaches or releases a cube, and checks success."""
        a = np.clip(np.asarray(action, np.float32).reshape(ACTION_DIM), -1, 1)
        m, d = self.model, self.data
        close = bool(a[6] > 0)
        if close and not self._closed:
            self._try_attach()
        elif not close and self._attached is not None:
            d.eq_active[self._weld[self._attached]] = 0
            self._attached = None
        self._closed = close
        d.ctrl[:] = 0.0 if close else OPEN_W
        h = self._mocap["hand"]
        start = d.mocap_pos[h].copy()
        goal = np.clip(start + a[:3].astype(np.float64) * STEP_M, WORKSPACE[0], WORKSPACE[1])
        for k in range(SUBSTEPS):
            d.mocap_pos[h] = start + (goal - start) * (k + 1) / SUBSTEPS
            mujoco.mj_step(m, d)
        self._t += 1
        success = self._success()
        done = success or self._t >= self.horizon
        return self._obs(), float(success), done, {"success": success}

    # -- scripted expert
    def expert_action(self) -> np.ndarray:
        """A waypoint controller on privileged state, a function of the current state only
        (so it also corrects states a learner reached): proportional moves capped at one
        action unit, no randomness."""
        if self.spec.skill == "place":
            move, grip = self._expert_place()
        else:
            move, grip = self._expert_push()
        a = np.zeros(ACTION_DIM, np.float32)
        a[:3] = np.clip(move / STEP_M, -1, 1)
        a[6] = 1.0 if grip else -1.0
        return a

    @staticmethod
    def _travel(hand: np.ndarray, xy: np.ndarray, z: float, tol: float = 0.008) -> np.ndarray:
        """Displacement towards (xy, z) that first rises to z when far off in xy."""
        dxy = xy - hand[:2]
        if np.linalg.norm(dxy) > tol and hand[2] < z - 0.01:
            return np.array([0.3 * dxy[0], 0.3 * dxy[1], z - hand[2]])
        return np.array([dxy[0], dxy[1], z - hand[2]])

    def _expert_place(self) -> tuple[np.ndarray, bool]:
        """Above the cube, descend, close, lift to carry height, above the target, descend,
        open; returns (displacement in metres, close gripper)."""
        hand, c = self._hand(), self.spec.colour
        cube = self._cube(c)
        target = self._target_xy()
        place_z = 0.075 if self.spec.target == "bowl" else 0.05
        if self._attached != c:
            if self._attached is not None:           # holding the wrong cube: let go
                return np.zeros(3), False
            if np.linalg.norm(cube[:2] - target) < 0.03 and cube[2] > 0.03:
                return np.array([0, 0, HOVER_Z - hand[2]]), False  # released, falling: back off
            if np.linalg.norm(cube[:2] - hand[:2]) > 0.008 or hand[2] > cube[2] + 0.006 + 0.05:
                if np.linalg.norm(cube[:2] - hand[:2]) > 0.008:
                    return self._travel(hand, cube[:2], HOVER_Z), False
            if hand[2] > cube[2] + 0.004:
                return np.array([*(cube[:2] - hand[:2]), cube[2] - hand[2]]), False
            if self._closed:                           # closed on nothing: reopen first
                return np.zeros(3), False
            return np.zeros(3), True
        # holding the right cube
        dxy = target - hand[:2]
        if np.linalg.norm(dxy) > 0.006:
            if hand[2] < CARRY_Z - 0.01 and np.linalg.norm(dxy) > 0.02:
                return np.array([0.0, 0.0, CARRY_Z - hand[2]]), True
            return np.array([dxy[0], dxy[1], CARRY_Z - hand[2]]), True
        if hand[2] > place_z + 0.004:
            return np.array([dxy[0], dxy[1], place_z - hand[2]]), True
        return np.zeros(3), False

    def _expert_push(self) -> tuple[np.ndarray, bool]:
        """Two axis-aligned pushing legs with a closed gripper: descend behind the cube,
        push at <= 1.5 cm/step keeping the pusher centred on the cube, lift and re-approach
        for the second leg (or when the cube slipped away)."""
        hand, c = self._hand(), self.spec.colour
        if self._attached is not None:
            return np.zeros(3), False
        cube = self._cube(c)
        e = self._goal - cube[:2]
        push_z = 0.024
        if np.linalg.norm(e) < PUSH_TOL - 0.01:   # there: hold still while the cube settles
            return np.zeros(3), True
        rel = hand[:2] - cube[:2]
        low = hand[2] < push_z + 0.004
        # the leg under way (pusher low, behind the cube on that axis), else the planned one
        leg = None
        for k in (0, 1):
            s = np.sign(e[k])
            if low and abs(e[k]) > 0.006 and rel[k] * s < -0.014 and abs(rel[1 - k]) < 0.025:
                leg = k
        if leg is None:
            corner = _push_corner(cube[:2], self._goal, self.data.mocap_pos[self._mocap["plate"], :2])
            first = 0 if abs(corner[1] - cube[1]) < 1e-9 else 1   # x-first corner keeps y
            leg = first if abs(e[first]) > 0.008 else 1 - first
        u = np.zeros(2)
        u[leg] = np.sign(e[leg]) or 1.0
        dist = abs(e[leg])
        contact = CUBE_H + 0.006 + 0.004       # hand centre to cube centre when touching
        pre = cube[:2] - u * (contact + 0.02)  # where to descend, clear of the cube
        along = float(rel @ u)
        lateral = abs(rel[1 - leg])
        if low:
            if lateral > 0.025 or along > -0.014:
                # beside or ahead of the cube: lift, then re-approach from above
                return np.array([0, 0, HOVER_Z - hand[2]]), True
            tgt = cube[:2] - u * contact + u * min(0.015, dist)
            mv = tgt - hand[:2]
            n = np.linalg.norm(mv)
            if n > 0.015:                      # gentle contact: at most 1.5 cm per step
                mv *= 0.015 / n
            return np.array([*mv, push_z - hand[2]]), True
        if np.linalg.norm(hand[:2] - pre) > 0.008:
            return self._travel(hand, pre, HOVER_Z), True
        return np.array([*(pre - hand[:2]), push_z - hand[2]]), True

    def close(self) -> None:
        """Stops drawing with the shared frames (the last env to close frees them)."""
        if self._frames is not None:
            self._frames.release()
            self._frames = None


def make(task: str, image_size: int = 64, horizon: int = 0, perturbation: dict | None = None,
         render: bool = True) -> TabletopEnv:
    """Builds one env. ``perturbation`` keys (any subset):

    * ``camera``: azimuth offset in degrees, or ``(d_azimuth, d_elevation[, d_distance_m])``,
      or ``{"azimuth":, "elevation":, "distance":}``;
    * ``lighting``: intensity scale of every light (1 = unchanged);
    * ``base``: offset of the gripper's start position in metres, x or ``(dx, dy, dz)``.

    ``render=False`` skips rendering (``rgb`` is zeros): for fast expert rollouts.
    """
    return TabletopEnv(task, image_size=image_size, horizon=horizon, perturbation=perturbation,
                       render=render)


def suite() -> Suite:
    """The tabletop suite: 10 training tasks, 4 held-out ones."""
    tasks = {n: TaskSpec(n, t.instruction, N_INIT, HORIZON[t.skill]) for n, t in TASKS.items()}
    return Suite(
        name="tabletop",
        tasks=tasks,
        train=list(TRAIN),
        held_out=list(HELD_OUT),
        make=make,
        description="MuJoCo tabletop: pick-and-place into bowl/plate and pushing beside the plate; "
                    "4 coloured cubes, mocap two-finger gripper, weld-on-close grasp",
        extra={"proprio": ["x", "y", "z", "opening"], "action_scale_m": STEP_M,
               "control_hz": 1.0 / (SUBSTEPS * TIMESTEP), "perturbations": list(PERTURBATION_KEYS)},
    )
