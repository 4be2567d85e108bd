"""The environment protocol every simulator adapter implements, and the suite description.

An observation is a dict::

    {"rgb": uint8 [H, W, 3],          # the agent-view camera (extra cameras: "wrist_rgb", ...)
     "proprio": float32 [P],          # end-effector position, gripper opening, ...
     "instruction": str}              # the task's natural-language instruction

An action is the paper's: float32 [7] in [-1, 1], an end-effector delta pose (xyz, rpy) and a
gripper command (> 0 closes). Reward is sparse: 1.0 on the step the task succeeds, else 0.
"""
from __future__ import annotations

import ctypes.util
import os
import sys
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import numpy as np

ACTION_DIM = 7


class NoExpertError(RuntimeError):
    """A task without a scripted expert (LIBERO, ManiSkill, most robosuite tasks): the
    message says where demonstrations come from instead."""


def default_gl() -> None:
    """Chooses a headless GL backend before MuJoCo is imported: EGL when its library is
    present, else OSMesa. Does nothing if ``MUJOCO_GL`` is already set or mujoco is loaded."""
    if "MUJOCO_GL" in os.environ or "mujoco" in sys.modules:
        return
    gl = "egl" if ctypes.util.find_library("EGL") else "osmesa"
    os.environ["MUJOCO_GL"] = gl
    os.environ.setdefault("PYOPENGL_PLATFORM", gl)


class Env(Protocol):
    """One simulator instance of one task."""

    task: str
    instruction: str
    horizon: int

    def reset(self, seed: int, init_state: int) -> dict:
        """Puts the scene in the task's initial state number ``init_state`` (same state and
        seed → same episode, byte for byte) and returns the first observation."""

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, dict]:
        """Applies one action; returns (obs, reward, done, info) with ``info["success"]``."""

    def expert_action(self) -> np.ndarray:
        """The scripted expert's action in the current state (privileged; for demonstrations)."""

    def close(self) -> None:
        """Frees the simulator."""


class SimulatorEnv:
    """What the adapters of external simulators (robosuite, LIBERO, ManiSkill) share: the
    action clipped to the paper's range, the end of a step (its counter, success, the
    horizon), and closing the wrapped simulator ``self.env`` once."""

    env: Any
    horizon: int
    _t: int
    _obs: Callable[[Any], dict]   # each adapter's: the simulator's observation as crl's

    @staticmethod
    def clipped(action: np.ndarray, dtype=np.float64) -> np.ndarray:
        """The action as ``ACTION_DIM`` values of ``dtype`` in [-1, 1] (a new array)."""
        return np.clip(np.asarray(action, dtype).reshape(ACTION_DIM), -1.0, 1.0)

    def _stepped(self, raw: Any, success: bool) -> tuple[dict, float, bool, dict]:
        """Ends a step whose simulator observation is ``raw``: (obs, reward, done, info) as
        :class:`Env` says, done on success or at the horizon."""
        self._t += 1
        done = success or self._t >= self.horizon
        return self._obs(raw), float(success), done, {"success": success}

    def close(self) -> None:
        """Frees the simulator (a second call does nothing)."""
        if self.env is not None:
            self.env.close()
            self.env = None


@dataclass(frozen=True)
class TaskSpec:
    """A task of a suite: its name, instruction and fixed set of initial states."""

    name: str
    instruction: str
    n_init_states: int
    horizon: int


@dataclass
class Suite:
    """A named set of tasks split into training and held-out tasks."""

    name: str
    tasks: dict[str, TaskSpec]
    train: list[str]
    held_out: list[str]
    make: Callable[..., Env]  # make(task, image_size=..., horizon=..., perturbation={...}) -> Env
    description: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def task(self, name: str) -> TaskSpec:
        """The task called ``name`` (an error that lists the suite's tasks otherwise)."""
        if name not in self.tasks:
            raise KeyError(
                f"unknown task {name!r} in suite {self.name!r}; it has: {', '.join(sorted(self.tasks))}"
            )
        return self.tasks[name]
