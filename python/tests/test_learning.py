"""Real learning: GRPO from the base checkpoint raises greedy success on one task's fixed
initial states (the same 16 of its 50 states for training and evaluation). On tabletop with
the quickstart's base this test prints place-green-plate greedy 0.500 → 0.812 after 8
updates (512 rollouts, the simulators in two worker processes beside the trainer's).

Setup (the quickstart's base: 32² camera, width 96 / depth 2 VLA; see configs/quickstart.toml):
lr 1e-3, the quickstart's, instead of the paper's 2e-5 — the paper's rate is for LoRA on a 7B model with
8192-step batches; for a ~1 M-parameter policy with LoRA rank 32 (B initialised to 0) and
batches of ~1–2 k steps, 2e-5 moves the policy by far less than the clip range per update.
Minibatches of 256 steps give several optimizer steps per update. Rollouts sample at
temperature 0.3: the sampled actions stay near the greedy path that is evaluated, so what
GRPO reinforces is what greedy does (at higher temperatures sampled success can rise while
greedy success does not). G = 8 and the clip 0.20/0.28 are the paper's. At 2e-3 the same
test went 0.500 → 0.812 on one 2-core machine of this project and 0.500 → 0.000 on another
(an AMD EPYC: torch's CPU kernels differ by processor, and so do the sampled episodes); 1e-3
gave 0.500 → 0.812 on the latter.
"""
import os

import pytest
import torch

from crl.config import default_config
from crl.envs import get_suite

# policy.head: `make test` learns with the parallel head, `make test-heads` with each other
# one (their tabletop bases are built on first use, 15–20 minutes each here).
HEAD = os.environ.get("CRL_LEARNING_HEAD", "parallel")
# What a head changes in the setup. The flow base already succeeds on 15 of
# place-green-plate's 16 states: nothing to raise there, so it learns on place-red-bowl. The
# chunked head decides once per 8 env steps: a minibatch of 64 decisions holds about as many
# env steps as the parallel head's 256, and at temperature 0.3 most of its groups sample the
# same chunks (equal returns, no gradient), so it samples at 0.6 and steps at 6e-3
# (place-green-plate at 0.3 / 2e-3 / 256: 0.688 -> 0.812; place-blue-bowl at 0.6 / 2e-3 / 64:
# 0.562 -> 0.562; place-blue-bowl at 0.6 / 6e-3 / 64: 0.562 -> 0.750). The ar base also
# starts high on place-green-plate (0.812 -> 0.688 at 2e-3); on place-yellow-bowl 2e-3 put
# every sampled episode at 0 after two updates (one token off sends the rest of the chain
# elsewhere), 1e-3 learns (0.438 -> 0.688).
HEAD_SETUP = {"parallel": {"lr": "1e-3"},
              "flow": {"task": "place-red-bowl"},
              "ar": {"task": "place-yellow-bowl", "lr": "1e-3"},
              "chunked": {"task": "place-blue-bowl", "temperature": "0.6", "minibatch": "64", "lr": "6e-3"}}.get(HEAD, {})
SUITE = os.environ.get("CRL_LEARNING_SUITE", "tabletop")
TASK = os.environ.get("CRL_LEARNING_TASK", "")
LR = float(os.environ.get("CRL_LEARNING_LR", HEAD_SETUP.get("lr", "2e-3")))
ITERS = int(os.environ.get("CRL_LEARNING_ITERS", "8"))
TEMPERATURE = float(os.environ.get("CRL_LEARNING_TEMPERATURE", HEAD_SETUP.get("temperature", "0.3")))
STATES = list(range(int(os.environ.get("CRL_LEARNING_STATES", "16"))))
MINIBATCH = int(os.environ.get("CRL_LEARNING_MINIBATCH", HEAD_SETUP.get("minibatch", "256")))
QUICKSTART_TASKS = dict(train=["push-red-left", "place-green-plate", "push-green-right"],
                        held_out=["place-red-plate", "place-green-bowl"])


def test_grpo_raises_greedy_success_on_fixed_states(tmp_path):
    from crl.pretrain import ensure_base
    from crl.rl_loop import train_task

    torch.set_num_threads(2)
    name = SUITE
    get_suite(name)  # a suite that cannot load fails the test, never falls back to another
    task = TASK or {"tabletop": HEAD_SETUP.get("task", "place-green-plate"), "fixture": "reach-left"}[name]
    extra = {}
    if name == "tabletop":
        extra = dict(suite__train=QUICKSTART_TASKS["train"], suite__held_out=QUICKSTART_TASKS["held_out"],
                     policy__options={"width": 96, "depth": 2, "heads": 4})
    cfg = default_config(run__seed=0, suite__name=name, suite__image_size=32 if name == "tabletop" else 16,
                         grpo__lr=LR, grpo__group_size=8, grpo__groups_per_update=8, grpo__epochs=2,
                         grpo__minibatch=MINIBATCH, grpo__temperature=TEMPERATURE, policy__head=HEAD, **extra)
    if name == "tabletop" and HEAD == "parallel":
        from crl.policies.checkpoint import base_path, shipped_base
        assert shipped_base(base_path(cfg)), ("the quickstart's base ships with the checkout: build it with "
                                              "CRL_BUILD_BASE=1 and copy it into assets/base/")
    ensure_base(cfg)
    torch.manual_seed(0)
    # The budget is ITERS updates, not seconds: a loaded machine takes longer, never learns less.
    hist = train_task(cfg, task, STATES, ITERS, eval_every=0, time_limit_s=0, run_dir=str(tmp_path), processes=2)
    print(f"{name}/{task} ({HEAD} head): greedy success {hist['before']:.3f} -> {hist['after']:.3f} "
          f"in {hist['wall_s']:.0f} s")
    assert hist["after"] - hist["before"] >= 0.15 - 1e-9, hist
