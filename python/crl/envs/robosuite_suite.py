"""The ``robosuite`` suite: robosuite 1.5 manipulation tasks with a Panda arm.

Lives in a venv of its own (robosuite 1.5.2 needs ``mujoco==3.3.7`` and numpy 1.26):
``make setup-robosuite`` creates ``.venv-robosuite``; see docs/simulators.md.

Tasks are robosuite environments with one natural-language instruction each: Lift, Stack,
PickPlace{Can,Milk,Bread,Cereal} (one object, its own bin), NutAssembly{Square,Round} and
Door. Split (ours, the paper has no robosuite split): held out are *new objects for a skill
that trains* -- PickPlaceBread and PickPlaceCereal (PickPlaceCan/Milk train) and
NutAssemblyRound (NutAssemblySquare trains); Lift, Stack and Door only train.

Observation: ``rgb`` uint8 [S, S, 3] from the ``agentview`` camera (``image_size``, flipped to
image convention: row 0 is the top), ``proprio`` float32 [5] (end-effector xyz in metres,
the two finger joint positions), ``instruction`` str.

Action: float32 [7] in [-1, 1], the OSC_POSE controller's own input: delta position
(1.0 = 5 cm), delta axis-angle rotation (1.0 = 0.5 rad) and the gripper (> 0 closes), at
20 Hz. Reward is sparse (1.0 on the step ``env._check_success()`` turns true).

Initial states: each task has ``N_INIT`` fixed ones; state k comes from a reset with all of
robosuite's random sources seeded from (task, k), and its MuJoCo state vector
(``sim.get_state().flatten()``) is kept and restored with ``set_state_from_flattened``, so
``reset(seed, k)`` gives the same scene byte for byte. Object placements that robosuite writes
into the model (the Door's frame) follow the same seeded reset.
"""
from __future__ import annotations

import zlib

import numpy as np

from .base import ACTION_DIM, NoExpertError, SimulatorEnv, Suite, TaskSpec


from .base import default_gl  # noqa: E402

default_gl()

_NEED = ("the 'robosuite' suite needs robosuite 1.5 (with mujoco 3.3.7) in this interpreter; "
         "run `make setup-robosuite` and use .venv-robosuite/bin/python")
try:
    import robosuite  # noqa: E402
    from robosuite.controllers import load_composite_controller_config  # noqa: E402
except ImportError as e:  # pragma: no cover - depends on the venv (LIBERO's venv has robosuite 1.4)
    raise ImportError(_NEED) from e
from robosuite.utils.log_utils import ROBOSUITE_DEFAULT_LOGGER  # noqa: E402

# robosuite warns on every reset that Panda has no head/base/legs/torso controllers
ROBOSUITE_DEFAULT_LOGGER.setLevel("ERROR")

N_INIT = 50
CONTROL_HZ = 20
CAMERA = "agentview"
PERTURBATION_KEYS: tuple[str, ...] = ()

# task -> (robosuite env name, env kwargs, instruction, horizon in control steps)
TASKS: dict[str, tuple[str, dict, str, int]] = {
    "Lift": ("Lift", {}, "pick up the red cube and lift it", 150),
    "Stack": ("Stack", {}, "stack the red cube on top of the green cube", 250),
    "PickPlaceCan": ("PickPlaceCan", {}, "pick up the coke can and place it in its bin", 300),
    "PickPlaceMilk": ("PickPlaceMilk", {}, "pick up the milk carton and place it in its bin", 300),
    "PickPlaceBread": ("PickPlaceBread", {}, "pick up the bread and place it in its bin", 300),
    "PickPlaceCereal": ("PickPlaceCereal", {}, "pick up the cereal box and place it in its bin", 300),
    "NutAssemblySquare": ("NutAssemblySquare", {}, "fit the square nut onto the square peg", 300),
    "NutAssemblyRound": ("NutAssemblyRound", {}, "fit the round nut onto the round peg", 300),
    "Door": ("Door", {}, "open the door", 200),
}
TRAIN = ["Lift", "Stack", "PickPlaceCan", "PickPlaceMilk", "NutAssemblySquare", "Door"]
HELD_OUT = ["PickPlaceBread", "PickPlaceCereal", "NutAssemblyRound"]

# what the scripted expert picks up, and where it goes: (object attribute, target kind)
_EXPERT = {
    "Lift": ("cube", "lift"),
    "Stack": ("cubeA", "onto:cubeB"),
}  # PickPlace* with ("Can", "bin") etc. runs but succeeded 0/3 (objects slip): not offered


def _seed(*parts) -> int:
    """A seed from strings/ints, stable across processes."""
    return zlib.crc32("/".join(map(str, parts)).encode())


def _seed_everything(env, seed: int) -> None:
    """Seeds every random source a robosuite reset draws from: numpy's global generator
    (robot joint noise, older samplers) and any ``rng`` generator on the env, its placement
    initializer and the samplers inside it (robosuite 1.5)."""
    np.random.seed(seed % (2**32))  # callers restore the global state afterwards
    seen = set()
    stack = [env, getattr(env, "placement_initializer", None)]
    while stack:
        o = stack.pop()
        if o is None or id(o) in seen:
            continue
        seen.add(id(o))
        if isinstance(getattr(o, "rng", None), np.random.Generator):
            o.rng = np.random.default_rng(seed)
        samplers = getattr(o, "samplers", None)
        if isinstance(samplers, dict):
            stack.extend(samplers.values())
    for r in getattr(env, "robots", []):
        if isinstance(getattr(r, "rng", None), np.random.Generator):
            r.rng = np.random.default_rng(seed + 1)


class RobosuiteEnv(SimulatorEnv):
    """One robosuite environment running one task (see the module docstring)."""

    def __init__(self, task: str, image_size: int = 64, horizon: int = 0,
                 perturbation: dict | None = None, render: bool = True, robot: str = "Panda"):
        if task not in TASKS:
            raise KeyError(f"unknown task {task!r} in suite 'robosuite'; it has: {', '.join(sorted(TASKS))}")
        if perturbation:
            raise ValueError(f"the robosuite suite supports no perturbations (got {sorted(perturbation)})")
        env_name, kwargs, instruction, default_h = TASKS[task]
        self.task = task
        self.instruction = instruction
        self.horizon = int(horizon) or default_h
        self.image_size = int(image_size)
        self.render_enabled = bool(render)
        controller = load_composite_controller_config(controller="BASIC", robot=robot)
        arm = controller["body_parts"]["right"]
        assert arm["type"] == "OSC_POSE", arm["type"]
        # the model itself is random (e.g. Lift's cube size comes from numpy's global
        # generator at build time): build it under a seed from the task name
        g = np.random.get_state()
        np.random.seed(_seed("robosuite-model", task))
        try:
            self.env = self._build(env_name, robot, controller, kwargs)
        finally:
            np.random.set_state(g)
        lo, hi = self.env.action_spec
        if lo.shape != (ACTION_DIM,):
            raise RuntimeError(f"{env_name} with {robot}: action dim {lo.shape}, expected ({ACTION_DIM},)")
        self._states: dict[int, np.ndarray] = {}
        self._t = 0
        self._obs_raw: dict | None = None
        self._grip_closed = False
        self._stage, self._close_t = 0, 0

    def _build(self, env_name: str, robot: str, controller: dict, kwargs: dict):
        return robosuite.make(
            env_name,
            robots=robot,
            controller_configs=controller,
            has_renderer=False,
            has_offscreen_renderer=self.render_enabled,
            use_camera_obs=self.render_enabled,
            camera_names=CAMERA,
            camera_heights=self.image_size,
            camera_widths=self.image_size,
            reward_shaping=False,
            control_freq=CONTROL_HZ,
            horizon=self.horizon + 10,
            ignore_done=True,
            hard_reset=False,
            seed=_seed("robosuite-env", self.task),
            **kwargs,
        )

    # -- initial states
    def init_state(self, k: int) -> np.ndarray:
        """The flattened MuJoCo state of initial state ``k`` (made on first use)."""
        k = int(k) % N_INIT
        if k not in self._states:
            self._seeded_reset(k)
            self._states[k] = np.array(self.env.sim.get_state().flatten())
        return self._states[k]

    def _seeded_reset(self, k: int) -> None:
        """``env.reset()`` with every random source seeded from (task, k); numpy's global
        generator is left as it was."""
        g = np.random.get_state()
        try:
            _seed_everything(self.env, _seed("robosuite", self.task, k))
            self.env.reset()
        finally:
            np.random.set_state(g)

    def reset(self, seed: int = 0, init_state: int = 0) -> dict:
        """Initial state ``init_state`` (mod N_INIT); ``seed`` only names the episode (the
        simulator has no noise of its own)."""
        k = int(init_state) % N_INIT
        state = self.init_state(k)
        # a seeded reset re-creates the model-side placements (the Door's frame) and clears
        # the controllers; then the kept state vector makes it exact
        self._seeded_reset(k)
        self.env.sim.set_state_from_flattened(state)
        self.env.sim.forward()
        for r in self.env.robots:  # controllers take their goal from the restored pose
            cc = getattr(r, "composite_controller", None)
            if cc is not None:
                cc.update_state()
                cc.reset()
            grippers = r.gripper.values() if isinstance(r.gripper, dict) else [r.gripper]
            for g in grippers:  # the gripper command integrates over steps: start it at rest
                if hasattr(g, "current_action"):
                    g.current_action = np.zeros(g.dof)
        self._t = 0
        self._grip_closed = False
        self._stage, self._close_t = 0, 0
        self._obs_raw = self.env._get_observations(force_update=True)
        return self._obs(self._obs_raw)

    def _obs(self, o: dict) -> dict:
        if self.render_enabled:
            rgb = np.ascontiguousarray(o[f"{CAMERA}_image"][::-1])
        else:
            rgb = np.zeros((self.image_size, self.image_size, 3), np.uint8)
        proprio = np.concatenate([o["robot0_eef_pos"], o["robot0_gripper_qpos"]]).astype(np.float32)
        return {"rgb": rgb.astype(np.uint8, copy=False), "proprio": proprio,
                "instruction": self.instruction}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, dict]:
        """One action: (obs, reward, done, info) as :class:`crl.envs.base.Env` says."""
        a = self.clipped(action)
        o, _, _, _ = self.env.step(a)
        self._obs_raw = o
        self._grip_closed = bool(a[6] > 0)
        return self._stepped(o, bool(self.env._check_success()))

    # -- scripted expert (pick-and-place tasks only)
    def _body_pos(self, name: str) -> np.ndarray:
        sim = self.env.sim
        return np.array(sim.data.body_xpos[sim.model.body_name2id(name)])

    def _object_body(self, key: str) -> str:
        """The root body of the model object named like ``key`` (Lift's ``cube``,
        PickPlace's ``Can``...)."""
        env = self.env
        for attr in (key, key.lower()):
            obj = getattr(env, attr, None)
            if obj is not None and hasattr(obj, "root_body"):
                return obj.root_body
        for obj in getattr(env, "objects", []):
            if obj.name.lower().startswith(key.lower()):
                return obj.root_body
        raise KeyError(key)

    def _goal(self, target: str, obj_pos: np.ndarray) -> np.ndarray:
        env = self.env
        if target == "lift":
            return np.array([obj_pos[0], obj_pos[1], env.model.mujoco_arena.table_offset[2] + 0.15])
        if target.startswith("onto:"):
            other = self._body_pos(self._object_body(target[5:]))
            return np.array([other[0], other[1], other[2] + 0.05])
        # PickPlace: the bin of the (single) object, env.target_bin_placements[object id]
        idx = env.object_to_id[env.obj_to_use.lower()] if hasattr(env, "obj_to_use") else 0
        xy = env.target_bin_placements[idx]
        return np.array([xy[0], xy[1], xy[2] + 0.15])

    def expert_action(self) -> np.ndarray:
        """A waypoint grasp-and-place controller on privileged state for Lift, Stack and
        PickPlace*: above the object, descend, close, lift, over the goal, lower, open (a
        phase machine, so it depends on the episode so far, not only the state). No
        orientation control. Lift and Stack only (3/3 initial states each succeeded, in
        27-53 steps); other tasks raise NoExpertError."""
        if self.task not in _EXPERT:
            raise NoExpertError(f"no scripted expert for robosuite task {self.task!r}")
        key, target = _EXPERT[self.task]
        eef = np.asarray(self._obs_raw["robot0_eef_pos"])
        obj = self._body_pos(self._object_body(key))
        goal = np.asarray(self._goal(target, obj), float)
        # phases: 0 above the object, 1 down to it, 2 close (CLOSE_STEPS), 3 carry over the
        # goal, 4 lower, 5 open; a phase ends when its waypoint is reached
        st = self._stage
        if st >= 3 and st < 5 and np.linalg.norm(eef - obj) > 0.06:
            st = 0                                   # dropped it: start over
        if st == 0:
            d, grip = obj + np.array([0, 0, 0.08]) - eef, False
            if np.linalg.norm(d) < 0.01:
                st = 1
        if st == 1:
            d, grip = obj + np.array([0, 0, -0.005]) - eef, False
            if np.linalg.norm(d) < 0.008:
                st, self._close_t = 2, 0
        if st == 2:
            d, grip = np.zeros(3), True
            self._close_t += 1
            if self._close_t >= 8:
                st = 3
        if st == 3:
            over = np.array([goal[0], goal[1], max(goal[2], eef[2])])
            d = (np.array([eef[0], eef[1], goal[2]]) - eef) if eef[2] < goal[2] - 0.03 else over - eef
            grip = True
            if np.linalg.norm(over - eef) < 0.015:
                st = 5 if target == "lift" else 4
        if st == 4:
            low = goal - np.array([0, 0, 0.1 if target == "bin" else 0.0])
            d, grip = low - eef, True
            if np.linalg.norm(d) < 0.015:
                st = 5
        if st == 5:
            d, grip = np.zeros(3), target == "lift"
        self._stage = st
        a = np.zeros(ACTION_DIM, np.float32)
        a[:3] = np.clip(d / 0.05 * 2.0, -1, 1)
        a[6] = 1.0 if grip else -1.0
        return a


def make(task: str, image_size: int = 64, horizon: int = 0, perturbation: dict | None = None,
         render: bool = True, robot: str = "Panda") -> RobosuiteEnv:
    """Builds one robosuite env (about a second). ``render=False`` skips the camera."""
    return RobosuiteEnv(task, image_size=image_size, horizon=horizon, perturbation=perturbation,
                        render=render, robot=robot)


def suite() -> Suite:
    """robosuite 1.5: 6 training tasks, 3 held-out ones (new objects of trained skills)."""
    tasks = {n: TaskSpec(n, t[2], N_INIT, t[3]) for n, t in TASKS.items()}
    return Suite(
        name="robosuite",
        tasks=tasks,
        train=list(TRAIN),
        held_out=list(HELD_OUT),
        make=make,
        description="robosuite 1.5.2, Panda + OSC_POSE, agentview camera; Lift, Stack, "
                    "PickPlace (single object), NutAssembly (single nut), Door",
        extra={"proprio": ["eef_x", "eef_y", "eef_z", "finger_l", "finger_r"],
               "action_scale_m": 0.05, "action_scale_rad": 0.5, "control_hz": CONTROL_HZ,
               "camera": CAMERA, "robosuite_version": robosuite.__version__,
               "perturbations": list(PERTURBATION_KEYS)},
    )
