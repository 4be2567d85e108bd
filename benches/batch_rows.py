"""Whether a row of the policy's forward depends on the batch it is in: the quickstart's
base on 8 tabletop observations, each batch of the first b rows (b = 1..7) against the same
rows of the batch of 8, one thread. Prints, per b, the largest difference in log-probability
and whether the rows are bitwise equal, as a JSON line. Filling a work item's tail from the
next lease (docs/architecture.md) would put an item's episodes in batches whose size depends
on when that lease arrived: reproducible only where every row is bitwise equal.

    make bench-rows     # or: .venv/bin/python benches/batch_rows.py
"""
from __future__ import annotations

import json
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "python"))

import torch  # noqa: E402

from crl.config import default_config  # noqa: E402
from crl.policies import vla  # noqa: E402
from crl.rollout import make_envs, stack_obs  # noqa: E402


def main() -> None:
    torch.set_num_threads(1)
    quick = tomllib.loads((ROOT / "configs" / "quickstart.toml").read_text())
    cfg = default_config(suite__name="tabletop", suite__image_size=quick["suite"]["image_size"],
                         policy__options=quick["policy"]["options"])
    policy = vla.make(cfg)
    envs = make_envs(cfg, quick["suite"]["train"][0], 8)
    obs = envs.reset([(i, i, i) for i in range(8)])
    with torch.no_grad():
        full = policy.dist_log_probs(stack_obs(obs))
        rows = {}
        for b in range(1, 8):
            part = policy.dist_log_probs(stack_obs(obs[:b]))
            rows[b] = {"max_abs_diff": (part - full[:b]).abs().max().item(), "bitwise_equal": torch.equal(part, full[:b]),
                       "greedy_equal": torch.equal(part.argmax(-1), full[:b].argmax(-1))}
    envs.close()
    print(json.dumps({"torch": torch.__version__, "threads": 1, "batch_of_8_vs_first_b_rows": rows}))


if __name__ == "__main__":
    main()
