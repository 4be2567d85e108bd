"""Whether a row of the policy's forward depends on the batch it is in: the quickstart's
base on 8 tabletop observations, one thread. Each batch of the first b rows (b = 1..7)
against the same rows of the batch of 8 (the size), and the batch of 8 rotated by k = 1..7
rows against itself (the place). Prints, per b and per k, the largest difference in
log-probability and whether the rows are bitwise equal, as a JSON line. Filling a work item's
tail from the next lease (docs/architecture.md) puts an episode in batches whose other rows,
and its own place, depend on when that lease arrived: the actor pads every call to its slot
count (so the size is fixed), and fills tails only where every place gives a row bitwise
equal, which its engine probes at the first call (`crl.engine.ActorEngine.rows_independent`).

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
        places = {}
        for k in range(1, 8):
            order = [(i + k) % 8 for i in range(8)]
            moved = policy.dist_log_probs(stack_obs([obs[i] for i in order]))
            places[k] = {"max_abs_diff": (moved - full[order]).abs().max().item(), "bitwise_equal": torch.equal(moved, full[order])}
    envs.close()
    print(json.dumps({"torch": torch.__version__, "threads": 1, "batch_of_8_vs_first_b_rows": rows,
                      "batch_of_8_rotated_by_k_rows": places}))


if __name__ == "__main__":
    main()
