"""What the method tests share: the fixture suite's config for a method (a small LoRA policy on
its base, built once), a synthetic rollout batch and a stage of updates."""
from __future__ import annotations

import numpy as np

from crl.config import default_config
from crl.pretrain import ensure_base
from crl.trainer import Trainer


def config(method: str, **sections):
    cfg = default_config(run={"name": "t", "seed": 0, "method": method},
                         suite={"name": "fixture", "train": ["reach-left", "reach-right"],
                                "held_out": ["reach-up-left"], "image_size": 16},
                         policy={"lora_rank": 4, "lora_alpha": 8, "options": {"width": 32, "depth": 1, "heads": 2}},
                         grpo={"group_size": 4, "groups_per_update": 1, "lr": 1e-2})
    for k, v in sections.items():
        cfg[k].update(v)
    ensure_base(cfg)
    return cfg


def batch(task: str = "reach-left", n_ep: int = 4, steps: int = 5, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    n = n_ep * steps
    return {"rgb": rng.integers(0, 255, (n, 16, 16, 3), dtype=np.uint8),
            "proprio": rng.normal(size=(n, 4)).astype(np.float32),
            "instruction": ["move the dot to the left"] * n,
            "tokens": rng.integers(0, 256, (n, 7)).astype(np.int64),
            "logp": np.full((n, 7), -np.log(256), np.float32),
            "advantages": np.repeat(np.array([1.0, -1.0] * (n_ep // 2), np.float32), steps),
            "episode": np.repeat(np.arange(n_ep), steps).astype(np.int64),
            "task": [task] * n}


def stage(t: Trainer, k: int, task: str, updates: int = 2, out=None):
    t.begin_stage(k, [task])
    for i in range(updates):
        s = t.update(batch(task, seed=10 * k + i))
        assert not s["skipped"], s
    t.end_stage(k, str(out / f"stage-{k}"))
