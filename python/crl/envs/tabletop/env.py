"""The tabletop env: reset to an initial state, step the gripper, render, the scripted expert."""
from __future__ import annotations


import mujoco
import numpy as np

from ..base import ACTION_DIM, Suite, TaskSpec
from .geometry import *  # noqa: F401,F403
from .layouts import _init_state, _push_corner, _push_goal
from .scene import _LIVE, _Frames, _model_xml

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
        """Puts the scene in initial state ``init_state`` (mod ``N_INIT``, 128). The simulation has no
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
