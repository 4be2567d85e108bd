"""Demonstrations from files (``suite.demos = PATH``) in place of a suite's scripted expert:
a LeRobotDataset v3.0 directory (:mod:`crl.lerobot`), or LIBERO's HDF5 demonstration files
(one ``*_demo.hdf5`` file or a directory of them). Everything that learns from demonstrations
takes them from here when the config names a path: the base's pretraining, ER, the sft
ablation and the Fisher energy of the analysis (all through :func:`crl.rollout.collect_demos`;
DER replays the run's own episodes).

An episode belongs to a task of the suite by ``crl/task`` (datasets crl exported) or else by
its instruction, which must equal the task's (:class:`crl.envs.base.TaskSpec`). Frames are
resized to ``suite.image_size`` (PIL's box filter); the state must have the suite's proprio
size; actions in [-1, 1] become tokens (:func:`crl.policies.base.actions_to_tokens`). Only
successful episodes are used, the first ``per_task`` of each task in file order.

LIBERO's files (robomimic layout, written by LIBERO's ``create_dataset.py``): the instruction
is ``data.attrs["problem_info"]["language_instruction"]``; ``data/demo_{i}/actions`` [T, 7];
``obs/agentview_rgb`` [T, 128, 128, 3] stored upside down (OpenGL's convention, flipped here
as crl's LIBERO suite flips its renders); the proprio crl's LIBERO suite observes
(end-effector xyz, quaternion xyzw, two finger joints) is ``obs/ee_pos``, the quaternion of the
axis-angle ``obs/ee_ori`` (LIBERO stores ``quat2axisangle(robot0_eef_quat)``) and
``obs/gripper_states``.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from . import lerobot
from .envs import get_suite
from .lerobot import Episode
from .policies.base import actions_to_tokens
from .policies.checkpoint import demos_source


def load(config: dict, tasks: list[str], per_task: int) -> dict:
    """Demonstrations of ``tasks`` from ``suite.demos``, in :func:`crl.rollout.collect_demos`'s
    columns: {"rgb", "proprio", "instruction", "tokens", "task", "episode", "episodes"}. Prints one line
    (in the log of whichever process learns from them) saying how many came from where."""
    path = demos_source(config)
    suite = get_suite(config["suite"]["name"])
    size = int(config["suite"].get("image_size") or 64)
    episodes = lerobot.read(path) if lerobot.is_dataset(path) else read_libero(path)
    by_instruction: dict[str, list[str]] = {}
    for name, spec in suite.tasks.items():
        by_instruction.setdefault(spec.instruction, []).append(name)
    chosen: dict[str, list[Episode]] = {t: [] for t in tasks}
    for e in episodes:
        owners = [e.meta["task"]] if e.meta.get("task") in suite.tasks else by_instruction.get(e.instruction, [])
        for t in owners:
            if t in chosen and e.success and len(chosen[t]) < per_task:
                chosen[t].append(e)
    missing = [t for t in tasks if not chosen[t]]
    if missing:
        have = sorted({e.instruction for e in episodes})
        raise ValueError(f"suite.demos = {str(path)!r} has no successful demonstration of {', '.join(missing)} "
                         f"(instructions {[suite.task(t).instruction for t in missing]}); it has: {have}")
    cols = {"rgb": [], "proprio": [], "instruction": [], "tokens": [], "task": [], "episode": []}
    index = 0
    for task, eps in chosen.items():
        for e in eps:
            cols["episode"] += [index] * len(e)
            index += 1
            cam = e.cameras.get("rgb", next(iter(e.cameras.values())))
            cols["rgb"].append(_resize(cam, size))
            cols["proprio"].append(e.state)
            cols["tokens"].append(actions_to_tokens(np.clip(e.action, -1.0, 1.0)))
            cols["instruction"] += [suite.task(task).instruction] * len(e)
            cols["task"] += [task] * len(e)
    n = sum(len(v) for v in chosen.values())
    print(f"[demos] {n} demonstrations of {', '.join(tasks)} from {path} ({len(cols['task'])} steps)", flush=True)
    return {"rgb": np.concatenate(cols["rgb"]), "proprio": np.concatenate(cols["proprio"]).astype(np.float32),
            "instruction": cols["instruction"], "tokens": np.concatenate(cols["tokens"]).astype(np.int64),
            "task": cols["task"], "episode": np.asarray(cols["episode"], np.int64), "episodes": n}


def check_proprio(data: dict, env_proprio: int, path) -> None:
    """A clear error when the demonstrations' state size is not the suite's proprio size."""
    got = data["proprio"].shape[1]
    if got != env_proprio:
        raise ValueError(f"suite.demos = {str(path)!r}: its state has {got} values per step, the suite's observations "
                         f"have {env_proprio} (a dataset of another robot or suite)")


def _resize(frames: np.ndarray, size: int) -> np.ndarray:
    """uint8 [T, H, W, 3] -> [T, size, size, 3] (unchanged when already that size)."""
    if frames.shape[1:3] == (size, size):
        return frames
    from PIL import Image

    return np.stack([np.asarray(Image.fromarray(f).resize((size, size), Image.BOX)) for f in frames])


def read_libero(path: Path) -> list[Episode]:
    """The demonstrations of LIBERO HDF5 file ``path`` (or of every ``*.hdf5`` under it)."""
    import h5py

    path = Path(path)
    files = [path] if path.is_file() else sorted(path.rglob("*.hdf5"))
    if not files:
        raise ValueError(f"suite.demos = {str(path)!r}: neither a LeRobotDataset (no meta/info.json) nor LIBERO .hdf5 files")
    out = []
    for f in files:
        with h5py.File(f, "r") as h:
            data = h["data"]
            instruction = _instruction(data.attrs, f)
            flip = str(_attr(data.attrs, "macros_image_convention", "opengl")) == "opengl"
            for name in sorted(data, key=lambda k: int(k.split("_")[-1])):
                d = data[name]
                o = d["obs"]
                rgb = np.asarray(o["agentview_rgb"], np.uint8)
                pos = np.asarray(o["ee_pos"] if "ee_pos" in o else o["ee_states"][:, :3], np.float32)
                ori = np.asarray(o["ee_ori"] if "ee_ori" in o else o["ee_states"][:, 3:6], np.float64)
                state = np.concatenate([pos, axisangle_to_quat(ori).astype(np.float32),
                                        np.asarray(o["gripper_states"], np.float32)], 1)
                out.append(Episode(instruction=instruction, state=state, action=np.asarray(d["actions"], np.float32),
                                   cameras={"rgb": rgb[:, ::-1].copy() if flip else rgb},
                                   reward=np.asarray(d["rewards"], np.float32) if "rewards" in d else None,
                                   success=True, meta={"file": f.name, "demo": name}))
    return out


def _attr(attrs, key: str, default=None):
    v = attrs.get(key, default)
    return v.decode() if isinstance(v, bytes) else v


def _instruction(attrs, f: Path) -> str:
    """The task's language instruction: ``problem_info``'s, else the file name's words after
    ``SCENE{n}_`` (LIBERO's own fallback), without ``_demo``."""
    info = _attr(attrs, "problem_info")
    if info:
        lang = json.loads(info).get("language_instruction", "")
        lang = "".join(lang) if isinstance(lang, list) else str(lang)
        if lang.strip('"'):
            return lang.strip('"')
    stem = f.stem.removesuffix("_demo")
    words = stem.split("SCENE", 1)[-1].split("_", 1)[-1] if "SCENE" in stem else stem
    return words.replace("_", " ")


def axisangle_to_quat(v: np.ndarray) -> np.ndarray:
    """Axis-angle [N, 3] -> quaternion xyzw [N, 4]: the inverse of robosuite's
    ``quat2axisangle`` (angle |v| in [0, 2π), so the quaternion's sign comes back too)."""
    v = np.asarray(v, np.float64)
    angle = np.linalg.norm(v, axis=1, keepdims=True)
    axis = np.divide(v, angle, out=np.zeros_like(v), where=angle > 1e-12)
    return np.concatenate([axis * np.sin(angle / 2), np.cos(angle / 2)], 1)
