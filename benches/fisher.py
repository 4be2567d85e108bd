"""EWC's Fisher estimate on the quickstart's policy: one backward pass per chunk of steps
(crl.methods.fisher) against one backward pass per step (the baseline), on the same
synthetic steps, one thread; prints the times, their ratio and the largest relative
difference of the two estimates as a JSON line.

    .venv/bin/python benches/fisher.py [--steps 2000]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "python"))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from crl.config import default_config  # noqa: E402
from crl.trainer import Trainer  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    n = ap.parse_args().steps
    torch.set_num_threads(1)
    cfg = default_config()
    for section, values in tomllib.loads((ROOT / "configs" / "quickstart.toml").read_text()).items():
        if isinstance(values, dict):
            cfg.setdefault(section, {}).update(values)
    cfg["run"]["method"] = "ewc"
    cfg["methods"]["ewc"]["fisher_samples"] = n
    t = Trainer(cfg, str(ROOT / ".cache" / "bench-fisher"))
    size, rng = cfg["suite"].get("image_size", 64), np.random.default_rng(0)
    proprio = t.policy.net.proprio_mean.shape[0]
    t.method.observe(t, {"rgb": rng.integers(0, 255, (n, size, size, 3), dtype=np.uint8),
                         "proprio": rng.normal(size=(n, proprio)).astype(np.float32),
                         "instruction": ["push the red block to the left"] * n,
                         "tokens": rng.integers(0, 256, (n, 7)).astype(np.int64),
                         "advantages": np.zeros(n, np.float32)})
    params = dict(t.policy.trainable_parameters())
    steps = [(b, i) for b in t.method._recent for i in range(len(b["tokens"]))][-n:]
    t0 = time.perf_counter()
    slow = t.method.estimate_fisher_per_step(t, params, steps)
    per_step = time.perf_counter() - t0
    t0 = time.perf_counter()
    fast = t.method.estimate_fisher(t)
    chunked = time.perf_counter() - t0
    diff = max(float((fast[k] - slow[k]).abs().max() / slow[k].abs().max().clamp_min(1e-30)) for k in slow)
    print(json.dumps({"steps": n, "per_step_s": round(per_step, 2), "chunked_s": round(chunked, 2),
                      "ratio": round(per_step / chunked, 2), "max_relative_difference": diff}))


if __name__ == "__main__":
    main()
