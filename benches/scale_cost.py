"""What the scale study's bases cost against the quickstart's: for each row of
configs/study/paper-scale.toml (a width and depth of the tabletop VLA), on one thread, the
time of the three computations a run repeats, each against the first row's (the baseline,
measured in the same command):

- an actor's greedy step: one forward pass of `actors.envs_per_actor` observations;
- a learner's minibatch: forward and backward over `grpo.minibatch` decisions (every weight's
  gradient: an upper bound on a LoRA update's, which skips the frozen weights' gradients);
- a base's behaviour-cloning step: forward and backward over `learner pretrain`'s batch of 64.

Each round times every row in turn; a row's ratio is the median over rounds of its ratio to
the baseline in the same round. Prints a line per row and, last, the figures as a JSON line.

    .venv/bin/python benches/scale_cost.py [--repeats 5]
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "python"))

import torch  # noqa: E402

from crl.policies.checkpoint import DEFAULT_OPTIONS  # noqa: E402
from crl.policies.vla_net import MAX_WORDS, VLANet  # noqa: E402

STUDY = ROOT / "configs" / "study" / "paper-scale.toml"
PROPRIO = 4  # tabletop's proprioception: gripper x, y, z and opening
PRETRAIN_BATCH = 64  # crl.pretrain.pretrain's batch_size


def rows() -> dict[str, dict]:
    """Row label → its policy.options, read from the study file."""
    variants = tomllib.loads(STUDY.read_text())["study"]["variants"]
    out = {}
    for label, sets in variants.items():
        (opt,) = [s for s in sets if s.startswith("policy.options=")]
        out[label] = tomllib.loads("o = " + opt.split("=", 1)[1])["o"]
    return out


def inputs(b: int, size: int) -> tuple:
    """A batch of `b` synthetic observations as VLANet.forward takes them."""
    g = torch.Generator().manual_seed(0)
    return (torch.randint(0, 255, (b, size, size, 3), dtype=torch.uint8, generator=g), torch.randn(b, PROPRIO, generator=g),
            torch.zeros(b * MAX_WORDS, dtype=torch.long), torch.arange(b * MAX_WORDS),
            torch.ones(b, MAX_WORDS, dtype=torch.bool))


def timed(f, n: int) -> float:
    """Seconds per call of `f`, over `n` calls after one warm-up call."""
    f()
    t = time.perf_counter()
    for _ in range(n):
        f()
    return (time.perf_counter() - t) / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="rounds; each times every row in turn")
    args = ap.parse_args()
    torch.set_num_threads(1)
    quick = tomllib.loads((ROOT / "configs" / "quickstart.toml").read_text())
    size, envs, minibatch = quick["suite"]["image_size"], quick["actors"]["envs_per_actor"], quick["grpo"]["minibatch"]
    step, mb, bc = inputs(envs, size), inputs(minibatch, size), inputs(PRETRAIN_BATCH, size)
    nets = {label: VLANet(size, PROPRIO, **{**DEFAULT_OPTIONS, **opts}) for label, opts in rows().items()}

    def act(net):
        with torch.no_grad():
            net(*step)

    def update(net, x):
        net.zero_grad(set_to_none=True)
        net(*x).sum().backward()

    work = {"act_ms": (act, 50), "minibatch_ms": (lambda n: update(n, mb), 3), "bc_step_ms": (lambda n: update(n, bc), 5)}
    # Every row in turn within a round, so that the machine's drift (other work, clocks) falls
    # on all of them alike; a row's ratio is the median over rounds of its ratio in the round.
    times = {label: {k: [] for k in work} for label in nets}
    for r in range(args.repeats):
        for label, net in nets.items():
            for k, (f, n) in work.items():
                times[label][k].append(1e3 * timed(lambda: f(net), n))
        print(f"round {r + 1}/{args.repeats}: " + ", ".join(
            f"{label} minibatch {times[label]['minibatch_ms'][-1]:.0f} ms" for label in nets), flush=True)
    baseline = next(iter(nets))
    out = {}
    for label, net in nets.items():
        t = times[label]
        out[label] = {"params": sum(p.numel() for p in net.parameters()),
                      **{k: round(statistics.median(v), 2) for k, v in t.items()},
                      "ratio": {k: round(statistics.median(a / b for a, b in zip(v, times[baseline][k])), 2)
                                for k, v in t.items()}}
        print(f"{label}: {out[label]['params'] / 1e6:.2f} M parameters, greedy step of {envs} envs "
              f"{out[label]['act_ms']:.1f} ms ({out[label]['ratio']['act_ms']}×), learner minibatch of {minibatch} "
              f"{out[label]['minibatch_ms']:.0f} ms ({out[label]['ratio']['minibatch_ms']}×), behaviour-cloning step "
              f"of {PRETRAIN_BATCH} {out[label]['bc_step_ms']:.0f} ms ({out[label]['ratio']['bc_step_ms']}×)", flush=True)
    print(json.dumps({"baseline": baseline, "threads": 1, "repeats": args.repeats, "rows": out}))


if __name__ == "__main__":
    main()
