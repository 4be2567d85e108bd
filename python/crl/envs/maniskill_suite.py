"""The ``maniskill`` suite: ManiSkill3 table-top tasks with a Panda arm (SAPIEN).

Lives in a venv of its own: ``make setup-maniskill`` creates ``.venv-maniskill`` with
``mani-skill==3.0.1`` and ``sapien==3.0.3``. SAPIEN renders with Vulkan; on a machine without
a GPU that is Mesa's lavapipe, which must be Mesa >= 25 (Debian 12's Mesa 22 exposes no usable
device, not even for state observations): bookworm-backports ``mesa-vulkan-drivers``, found
through ``VK_ICD_FILENAMES`` (set here to the lavapipe json when unset).

Tasks: ManiSkill's built-in ones that need no asset download (their scenes are primitives).
The paper's ManiSkill tasks (PutOnPlateInScene25: carrot, bread, ... on a plate) are not in
mani-skill 3.0.1 and their assets come from a model hub, see docs/simulators.md. Split (ours):
held out are new objects or motions of trained skills -- PullCube (PushCube trains),
PokeCube (push with a tool) and PlaceSphere (pick-and-place of a new object).

Observation: ``rgb`` uint8 [S, S, 3] from ``base_camera`` (``image_size``), ``proprio``
float32 [5] (TCP xyz in metres, the two finger joints), ``instruction``. Action: float32 [7]
in [-1, 1] through ``pd_ee_delta_pose``: delta position (1.0 = 10 cm), delta rotation
(1.0 = 0.1 rad), gripper (> 0 closes; ManiSkill's own gripper action is the opposite sign,
converted here). Reward is sparse (1.0 on the step ``info["success"]`` turns true).

Initial states: state k is ManiSkill's reset with seed ``crc32(task/k)``: the task's own
randomisation, made deterministic by the seed.
"""
from __future__ import annotations

import glob
import os
import zlib

import numpy as np

from .base import ACTION_DIM, NoExpertError, SimulatorEnv, Suite, TaskSpec


def _vulkan() -> None:
    """Points Vulkan at Mesa's lavapipe when no ICD is chosen and one is installed."""
    if "VK_ICD_FILENAMES" in os.environ or "VK_DRIVER_FILES" in os.environ:
        return
    for pat in ("/usr/share/vulkan/icd.d/lvp_icd*.json", "/etc/vulkan/icd.d/lvp_icd*.json"):
        hits = sorted(glob.glob(pat))
        if hits:
            os.environ["VK_ICD_FILENAMES"] = hits[0]
            return


_vulkan()
try:
    import gymnasium as gym  # noqa: E402
    import mani_skill  # noqa: E402
    import mani_skill.envs  # noqa: E402,F401  (registers the tasks)
except ImportError as e:  # pragma: no cover - depends on the venv
    raise ImportError(
        "the 'maniskill' suite needs mani-skill 3.0.1 and sapien 3.0.3 in this interpreter; "
        "run `make setup-maniskill` and use .venv-maniskill/bin/python"
    ) from e

N_INIT = 50
CONTROL_MODE = "pd_ee_delta_pose"
CAMERA = "base_camera"
PERTURBATION_KEYS: tuple[str, ...] = ()

# task -> (instruction, horizon in control steps)
TASKS: dict[str, tuple[str, int]] = {
    "PickCube-v1": ("pick up the red cube and move it to the goal position", 100),
    "StackCube-v1": ("stack the red cube on top of the green cube", 100),
    "PushCube-v1": ("push the blue cube onto the red and white target", 80),
    "PegInsertionSide-v1": ("insert the peg into the hole in the side of the box", 200),
    "LiftPegUpright-v1": ("lift the peg and stand it upright", 100),
    "PullCube-v1": ("pull the blue cube back onto the red and white target", 80),
    "PokeCube-v1": ("use the peg to push the cube onto the goal", 100),
    "PlaceSphere-v1": ("pick up the blue ball and place it in the bin", 100),
}
TRAIN = ["PickCube-v1", "StackCube-v1", "PushCube-v1", "PegInsertionSide-v1", "LiftPegUpright-v1"]
HELD_OUT = ["PullCube-v1", "PokeCube-v1", "PlaceSphere-v1"]


def _seed(*parts) -> int:
    return zlib.crc32("/".join(map(str, parts)).encode()) % (2**31)


def _np(x) -> np.ndarray:
    """A torch tensor (or array) of batch 1 -> numpy without the batch dimension."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    x = np.asarray(x)
    return x[0] if x.ndim and x.shape[0] == 1 else x


class ManiSkillEnv(SimulatorEnv):
    """One ManiSkill3 environment (one parallel copy, CPU physics) running one task."""

    def __init__(self, task: str, image_size: int = 64, horizon: int = 0,
                 perturbation: dict | None = None, render: bool = True):
        if task not in TASKS:
            raise KeyError(f"unknown task {task!r} in suite 'maniskill'; it has: {', '.join(sorted(TASKS))}")
        if perturbation:
            raise ValueError(f"the maniskill suite supports no perturbations (got {sorted(perturbation)})")
        self.task = task
        self.instruction, default_h = TASKS[task]
        self.horizon = int(horizon) or default_h
        self.image_size = int(image_size)
        self.render_enabled = bool(render)
        self.env = gym.make(
            task,
            num_envs=1,
            obs_mode="rgb" if self.render_enabled else "state_dict",
            control_mode=CONTROL_MODE,
            render_mode=None,
            sensor_configs=dict(width=self.image_size, height=self.image_size),
            max_episode_steps=self.horizon + 10,
        )
        self.u = self.env.unwrapped
        shape = self.env.action_space.shape
        if shape[-1] != ACTION_DIM:
            raise RuntimeError(f"{task} with {CONTROL_MODE}: action shape {shape}, expected {ACTION_DIM}")
        self._t = 0

    def _obs(self, o: dict) -> dict:
        S = self.image_size
        if self.render_enabled:
            rgb = _np(o["sensor_data"][CAMERA]["rgb"])[..., :3]
        else:
            rgb = np.zeros((S, S, 3), np.uint8)
        agent = self.u.agent
        proprio = np.concatenate([_np(agent.tcp.pose.p), _np(agent.robot.get_qpos())[-2:]])
        return {"rgb": np.ascontiguousarray(rgb, dtype=np.uint8),
                "proprio": proprio.astype(np.float32), "instruction": self.instruction}

    def reset(self, seed: int = 0, init_state: int = 0) -> dict:
        """Initial state ``init_state`` (mod N_INIT); ``seed`` only names the episode."""
        k = int(init_state) % N_INIT
        o, _ = self.env.reset(seed=_seed("maniskill", self.task, k))
        self._t = 0
        return self._obs(o)

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, dict]:
        """One action: (obs, reward, done, info) as :class:`crl.envs.base.Env` says."""
        a = self.clipped(action, np.float32)
        a[6] = -a[6]  # ManiSkill: +1 opens the gripper
        o, _, _, _, info = self.env.step(a[None])
        return self._stepped(o, bool(_np(info.get("success", False))))

    def expert_action(self) -> np.ndarray:
        """Raises NoExpertError: ManiSkill's demonstrations are not scripted here."""
        raise NoExpertError(
            "no scripted expert for ManiSkill tasks here (ManiSkill's motion-planning "
            "solutions need mplib); use its demonstrations or a pretrained policy")


def make(task: str, image_size: int = 64, horizon: int = 0, perturbation: dict | None = None,
         render: bool = True) -> ManiSkillEnv:
    """One ManiSkill env; ``render=False`` uses state observations (``rgb`` zeros)."""
    return ManiSkillEnv(task, image_size=image_size, horizon=horizon, perturbation=perturbation,
                        render=render)


def suite() -> Suite:
    """The ManiSkill suite (its registry entry)."""
    tasks = {n: TaskSpec(n, i, N_INIT, h) for n, (i, h) in TASKS.items()}
    return Suite(
        name="maniskill",
        tasks=tasks,
        train=list(TRAIN),
        held_out=list(HELD_OUT),
        make=make,
        description="ManiSkill3 3.0.1 (SAPIEN 3.0.3), Panda + pd_ee_delta_pose, base camera; "
                    "primitive-shape tasks that need no asset download",
        extra={"proprio": ["tcp_x", "tcp_y", "tcp_z", "finger_l", "finger_r"],
               "action_scale_m": 0.1, "action_scale_rad": 0.1, "control_mode": CONTROL_MODE,
               "camera": CAMERA, "mani_skill_version": getattr(mani_skill, "__version__", "?"),
               "perturbations": list(PERTURBATION_KEYS)},
    )
