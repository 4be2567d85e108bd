"""The quickstart's rollout work, shared by the benchmarks that compare ways of running it:
its tabletop envs at 32², its base VLA sampling (acting only), and process memory."""
from __future__ import annotations

import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "python"))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

QUICKSTART = dict(suite__name="tabletop", suite__image_size=32,
                  suite__train=["push-red-left", "place-green-plate", "push-green-right"],
                  suite__held_out=["place-red-plate", "place-green-bowl"],
                  policy__options={"width": 96, "depth": 2, "heads": 4}, grpo__temperature=0.3)


def rss_mb(pid: int) -> float:
    """The resident set of process ``pid`` in MB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def make_envs(task: str, k: int):
    """K envs of ``task`` and their first observations (initial states 0..K-1)."""
    from crl import envs

    pool = [envs.make("tabletop", task, image_size=32) for _ in range(k)]
    return pool, [e.reset(0, i) for i, e in enumerate(pool)]


def step_envs(pool, obs, actions, episode: list[int]) -> list[tuple[float, bool]]:
    """Steps every env with its action, starting the next episode where one ended; the
    (reward, done) of each."""
    out = []
    for i, e in enumerate(pool):
        o, r, done, info = e.step(actions[i])
        done = done or bool(info.get("success"))   # an actor ends an episode at success too
        if done:
            episode[i] += len(pool)
            o = e.reset(0, episode[i] % 50)
        obs[i] = o
        out.append((float(r), bool(done)))
    return out


def policy(threads: int):
    """The quickstart's base VLA as an actor builds it, on ``threads`` torch threads."""
    import torch

    from crl.config import default_config
    from crl.policies import load_policy

    torch.set_num_threads(threads)
    return load_policy(default_config(**QUICKSTART), acting_only=True)


