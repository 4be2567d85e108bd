"""Where the objects start: each task's base layout and its fixed initial states."""
from __future__ import annotations

import zlib
from functools import lru_cache

import numpy as np

from .geometry import *  # noqa: F401,F403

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
    loop gives (``test_tabletop`` checks it for every task), in a fraction of its time
    (docs/measurements.md, "Setup and process start")."""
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
