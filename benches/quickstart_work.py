"""The quickstart's rollout work, shared by the benchmarks that compare ways of running it:
its tabletop envs at 32², its base VLA sampling (acting only), and process memory."""
from __future__ import annotations

import os
import sys
import time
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


def run_episodes(pol, pool, task: str, episodes: int, seed: int, on_episode=None) -> tuple[int, float, float]:
    """``episodes`` episodes of ``task`` on the envs of ``pool``, the work ``actor rollout
    --sample --seed SEED`` does: episode j from initial state j mod the task's count with seed
    SEED + j, an env starting the next pending episode as soon as its own ends, one batched
    policy call per decision over the envs with an episode live (an episode's decision n
    sampled with seed (its seed) * 1000003 + n; the actor also pads the call to its K rows,
    which this loop does not), each env then executing its decision's chunk until success,
    done or the horizon. ``on_episode`` receives each finished episode's columns (frames, proprio,
    sample, log-probs per decision; rewards per step). Returns (env steps, seconds from the
    first reset to the last step, slot occupancy: the share of slot-decisions with a live
    episode)."""
    import numpy as np

    from crl import envs
    from crl.policies.base import decision_seed, stack_obs

    spec = envs.get_suite("tabletop").task(task)
    horizon, n_init = pool[0].horizon or spec.horizon, spec.n_init_states
    pending = iter(range(episodes))
    t0 = time.perf_counter()

    ep_seed = [0] * min(len(pool), episodes)

    def start(i: int):
        j = next(pending, None)
        if j is None:
            return None
        ep_seed[i] = seed + j
        return pool[i].reset(seed + j, j % n_init)

    obs = [start(i) for i in range(min(len(pool), episodes))]
    t, made = [0] * len(obs), [0] * len(obs)   # env steps and decisions of each slot's episode

    def columns() -> dict:
        return dict(rgb=[], proprio=[], tokens=[], logp=[], rewards=[])

    bufs = [columns() for _ in obs]
    steps = decisions = live_slots = 0
    while live := [i for i, o in enumerate(obs) if o is not None]:
        o = stack_obs([obs[i] for i in live])
        tokens, logp, actions = pol.act(o, greedy=False, seed=[decision_seed(ep_seed[i], made[i]) for i in live])
        decisions, live_slots = decisions + 1, live_slots + len(live)
        for row, i in enumerate(live):
            made[i] += 1
            if on_episode is not None:
                for key, v in (("rgb", o["rgb"][row]), ("proprio", o["proprio"][row]), ("tokens", tokens[row]), ("logp", logp[row])):
                    bufs[i][key].append(v)
            for h in range(actions.shape[1]):
                obs[i], r, done, info = pool[i].step(actions[row, h])
                steps, t[i] = steps + 1, t[i] + 1
                bufs[i]["rewards"].append(float(r))
                if done or info.get("success") or t[i] >= horizon:
                    if on_episode is not None:
                        on_episode({key: np.asarray(v) for key, v in bufs[i].items()})
                    bufs[i] = columns()
                    obs[i], t[i], made[i] = start(i), 0, 0
                    break
    return steps, time.perf_counter() - t0, live_slots / max(1, decisions * len(pool))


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


