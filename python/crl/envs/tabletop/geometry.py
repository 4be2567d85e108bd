"""The tabletop scene's dimensions and its tasks: what every other part of the suite reads."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
