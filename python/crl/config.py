"""The resolved run config as the Python side receives it (JSON of proto's ``RunConfig``).

The Rust side (``proto/src/config/``) owns the config and its defaults; this module only
mirrors them so that what runs without Rust can build one: the Python tests and the command
lines of ``crl.rl_loop`` and ``crl.pretrain``. ``default_config(**overrides)`` takes
``section__key=value`` or ``section={...}``.
"""
from __future__ import annotations

import copy

_DEFAULTS: dict = {
    "run": {"name": "crl", "seed": 0, "method": "seqft", "variant": ""},
    "suite": {"name": "tabletop", "train": [], "held_out": [], "order_seed": None,
              "image_size": 64, "horizon": 0, "perturbations": {}, "demos": ""},
    "policy": {"entry": "crl.policies.vla:make", "base": "", "base_sha256": "", "lora_rank": 32,
               "lora_alpha": 32, "lora_targets": [], "full_finetune": False, "pretrain_steps": 0, "device": "cpu",
               "options": {}, "head": "parallel", "chunk": 0, "flow": {"steps": 4, "noise_level": 0.5}},
    "grpo": {"group_size": 8, "groups_per_update": 8, "clip_low": 0.20, "clip_high": 0.28,
             "lr": 2e-5, "betas": [0.9, 0.999], "eps": 1e-5, "weight_decay": 0.0,
             "grad_clip": 1.0, "epochs": 1, "minibatch": 0, "minibatches": 0, "micro_batch": 0, "loss_agg": "episode_mean",
             "kl": 0.0, "entropy": 0.0,
             "temperature": 1.0, "max_policy_lag": 0},
    "stage": {"episodes_per_task": 10240, "extra_episodes": {}, "eval_init_states": 0,
              "train_init_states": 0, "eval_chunk": 8},
    "actors": {"count": None, "envs_per_actor": 8, "python": "", "lease_timeout_s": 300, "max_leases_per_actor": 2, "fill_tail": True,
               "record": False, "videos_per_eval": 0, "wait_timeout_s": 0, "threads": 0, "cpus": []},
    "zenoh": {"listen": ["tcp/127.0.0.1:7447"], "connect": [], "multicast_scouting": False, "max_frame_mb": 256, "shm_min_kb": 1024, "insecure": False, "join_slots": 16,
              "security": "none", "certs": "certs"},
    "learner": {"remote": False, "threads": 0, "cpus": "", "inbox_mb": 512},
    "logging": {"backends": [], "wandb_project": "crl"},
    "methods": {"ewc": {"lambda": 1e6, "fisher_samples": 65536},
                "er": {"weight": 0.03, "trajectories": 10, "batch": 8192},
                "der": {"weight": 0.03, "trajectories": 10, "batch": 8192},
                "slca": {"slow_lr": 4e-6, "fast_lr": 4e-5},
                "retain": {"merge": 0.5},
                "sft": {"demos_per_task": 86, "steps": 600, "batch": 256, "noise": 0.1}},
}


def default_config(**overrides) -> dict:
    """A fresh config dict with the defaults of ``proto``'s RunConfig (for Python-only runs).

    ``default_config(suite__name="fixture", grpo__lr=1e-3)`` sets single keys;
    ``default_config(grpo={"lr": 1e-3})`` merges a section. Unknown keys raise KeyError.
    """
    cfg = copy.deepcopy(_DEFAULTS)
    for key, value in overrides.items():
        if "__" in key:
            section, name = key.split("__", 1)
            if section not in cfg or name not in cfg[section]:
                raise KeyError(f"unknown config key {section}.{name}")
            cfg[section][name] = copy.deepcopy(value)
        else:
            if key not in cfg or not isinstance(value, dict):
                raise KeyError(f"unknown config section {key!r} (or value is not a dict)")
            for name, v in value.items():
                if name not in cfg[key]:
                    raise KeyError(f"unknown config key {key}.{name}")
                cfg[key][name] = copy.deepcopy(v)
    return cfg
