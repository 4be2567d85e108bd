"""A tiny numpy-only test suite: a point moves on a plane towards a goal.

It exists so that the integration tests of the distributed machinery (leases, trajectories,
adapters, the success matrix) run in seconds, without MuJoCo. It follows the same protocol as
the real suites, including a camera image. The ``flaky`` task raises inside ``step`` on
purpose (every episode whose seed is divisible by 3, at step 2) to test error handling.
"""
from __future__ import annotations

import time
import zlib

import numpy as np

from .base import ACTION_DIM, Suite, TaskSpec

_GOALS = {
    "reach-left": ((-0.7, 0.0), "move the dot to the left"),
    "reach-right": ((0.7, 0.0), "move the dot to the right"),
    "reach-up": ((0.0, 0.7), "move the dot up"),
    "reach-down": ((0.0, -0.7), "move the dot down"),
    "reach-up-left": ((-0.5, 0.5), "move the dot up and to the left"),
    "flaky": ((0.7, 0.0), "move the dot to the right"),
}
N_INIT = 16
HORIZON = 12


class FixtureEnv:
    """Point mass in [-1, 1]²; success within 0.2 of the goal."""

    def __init__(self, task: str, image_size: int = 16, horizon: int = 0, perturbation=None):
        self.task = task
        self.goal = np.array(_GOALS[task][0], np.float32)
        self.instruction = _GOALS[task][1]
        self.horizon = horizon or HORIZON
        self.image_size = image_size
        perturbation = dict(perturbation or {})
        unknown = set(perturbation) - {"camera", "delay", "gain", "nan_every", "rotate"}
        if unknown:
            raise ValueError(f"unknown fixture perturbation {sorted(unknown)}; valid: camera, delay, gain, nan_every, rotate")
        self.offset = float(perturbation.get("camera", 0.0))
        # Seconds each step sleeps: lets tests catch an actor in the middle of its work.
        self.delay = float(perturbation.get("delay", 0.0))
        # How far an action moves the dot, relative to the expert's world: below 1 the base
        # falls short of some goals within the horizon, so GRPO groups have mixed rewards.
        self.gain = float(perturbation.get("gain", 1.0))
        # Episodes whose seed is a multiple of this get a NaN reward on their first step: a
        # simulator gone numerically bad, whose episode the learner must refuse (0: never).
        self.nan_every = int(perturbation.get("nan_every", 0))
        # Degrees the actuator turns each action by (counter-clockwise): the base, which never
        # saw it, reaches the goal from some states within the horizon and not from others, and
        # a policy can learn to turn its actions back, so RL has something to learn here that
        # the base does not already do.
        turn = np.deg2rad(float(perturbation.get("rotate", 0.0)))
        self.turn = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]], np.float32)
        self._t = 0
        self._seed = 0
        self.pos = np.zeros(2, np.float32)

    def _init_positions(self) -> np.ndarray:
        # crc32, not hash(): Python salts str hashes per process, and every process must agree.
        rng = np.random.default_rng(zlib.crc32(self.task.encode()))
        return rng.uniform(-0.3, 0.3, size=(N_INIT, 2)).astype(np.float32)

    def _obs(self) -> dict:
        s = self.image_size
        img = np.zeros((s, s, 3), np.uint8)
        ij = np.clip(((self.pos + 1 + self.offset) / 2 * (s - 1)).round().astype(int), 0, s - 1)
        img[s - 1 - ij[1], ij[0]] = (255, 255, 255)
        g = np.clip(((self.goal + 1) / 2 * (s - 1)).round().astype(int), 0, s - 1)
        img[s - 1 - g[1], g[0], 1] = 200
        return {"rgb": img, "proprio": np.concatenate([self.pos, self.goal]).astype(np.float32),
                "instruction": self.instruction}

    def reset(self, seed: int, init_state: int) -> dict:
        """The fixed initial state ``init_state``; the first observation."""
        self._t = 0
        self._seed = int(seed)
        self.pos = self._init_positions()[int(init_state) % N_INIT].copy()
        return self._obs()

    def step(self, action):
        """One action: (obs, reward, done, info) as :class:`crl.envs.base.Env` says."""
        action = np.asarray(action, np.float32).reshape(ACTION_DIM)
        self._t += 1
        if self.delay:
            time.sleep(self.delay)
        if self.task == "flaky" and self._seed % 3 == 0 and self._t == 2:
            raise RuntimeError(f"fixture simulator fault (task flaky, seed {self._seed}, step 2)")
        move = self.turn @ np.clip(action[:2], -1, 1)
        self.pos = np.clip(self.pos + 0.25 * self.gain * move, -1, 1).astype(np.float32)
        success = bool(np.linalg.norm(self.pos - self.goal) < 0.2)
        done = success or self._t >= self.horizon
        reward = float(success)
        if self.nan_every and self._seed % self.nan_every == 0 and self._t == 1:
            reward = float("nan")
        return self._obs(), reward, done, {"success": success}

    def expert_action(self) -> np.ndarray:
        """The scripted expert: straight towards the goal (clipped to the action range)."""
        a = np.zeros(ACTION_DIM, np.float32)
        d = (self.goal - self.pos) / 0.25
        a[:2] = np.clip(d, -1, 1)
        return a

    def close(self) -> None:
        """Frees the simulator (nothing to free here)."""


def suite() -> Suite:
    """The fixture suite (its registry entry)."""
    tasks = {n: TaskSpec(n, g[1], N_INIT, HORIZON) for n, g in _GOALS.items()}
    return Suite(
        name="fixture",
        tasks=tasks,
        train=["reach-left", "reach-right", "reach-up", "reach-down", "flaky"],
        held_out=["reach-up-left"],
        make=lambda task, **opts: FixtureEnv(task, **opts),
        description="numpy point-mass test suite (integration tests)",
    )
