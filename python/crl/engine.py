"""The objects the Rust processes embed: the narrow, array-shaped boundary.

Rust owns the loop (leases, episodes, trajectories); these classes own what only Python can
do: build simulators, step them, and run the policy. Every call takes or returns numpy
arrays, lists and plain values.
"""
from __future__ import annotations

import json
import logging

import numpy as np

from . import envs
from .policies import load_policy
from .policies.base import ACTION_DIM, N_BINS, actions_to_tokens, as_chunks, obs_rows, stack_obs

log = logging.getLogger("crl.engine")


class ActorEngine:
    """K simulator slots and one policy (``kind`` = "model", "expert" or "random")."""

    def __init__(self, config_json: str, kind: str = "model"):
        self.config = json.loads(config_json)
        self.kind = kind
        s = self.config["suite"]
        self.suite = envs.get_suite(s["name"])
        self.env_opts = {"image_size": s["image_size"], "horizon": s["horizon"]}
        self.perturbations = s.get("perturbations") or {}
        self._envs: dict[tuple[int, str], object] = {}
        self._slot_env: dict[int, object] = {}
        self._slots: dict[str, tuple[bytes, str]] = {}
        self._active: str | None = None
        self._orig_base: dict = {}
        self.policy = None
        if kind == "model":
            self.policy = load_policy(self.config, acting_only=True)
            # The untrained adapter acts as the base policy ("base" slot): LoRA starts at ΔW = 0.
            self._base_adapter = self.policy.adapter_state()
        elif kind not in ("expert", "random"):
            raise ValueError(f"unknown policy kind {kind!r}: use model, expert or random")
        self._rng = np.random.default_rng(self.config["run"]["seed"])
        # Whether a row's decision is the same at every position of a full batch (None until
        # the first policy call shows the observations' shapes): see rows_independent.
        self._rows_independent: bool | None = {"expert": True, "random": False}.get(kind)

    def torch_threads(self) -> int:
        """Threads of torch's intra-op pool (0 when this engine's policy does not use torch): what
        the actor's share of the cores sized (``OMP_NUM_THREADS``)."""
        import sys

        torch = sys.modules.get("torch")
        return int(torch.get_num_threads()) if torch is not None else 0

    def _env(self, slot: int, task: str):
        key = (slot, task)
        if key not in self._envs:
            self._envs[key] = envs.make(
                self.suite.name, task, perturbation=self.perturbations.get(task), **self.env_opts
            )
        return self._envs[key]

    def instruction(self, task: str) -> str:
        """The task's natural-language instruction (what episodes record)."""
        return self.suite.task(task).instruction

    def horizon(self, task: str) -> int:
        """The episode length limit of ``task`` (``suite.horizon``, else the task's own)."""
        return int(self.env_opts["horizon"] or self.suite.task(task).horizon)

    def n_init_states(self, task: str) -> int:
        """How many fixed initial states ``task`` has (episodes take them in turn)."""
        return int(self.suite.task(task).n_init_states)

    def reset(self, slot: int, task: str, seed: int, init_state: int) -> dict:
        """Starts an episode of ``task`` in ``slot`` (one env per slot and task, reused)."""
        env = self._env(slot, task)
        self._slot_env[slot] = env
        return env.reset(int(seed), int(init_state))

    def step(self, slot: int, action: np.ndarray):
        """(obs, reward, done, success) of one action in ``slot``'s current env."""
        obs, reward, done, info = self._slot_env[slot].step(action)
        return obs, float(reward), bool(done), bool(info.get("success", False))

    def act(self, slots: list[int], obs_list: list[dict], greedy: bool, seeds: list[int], rows: int = 0):
        """(sample [B, ...], logp float32 [B, L], actions float32 [B, H, 7]) for the batch: the
        policy protocol's :meth:`~crl.policies.base.Policy.act`, the sample int64 tokens or a
        float32 denoising chain; H actions per decision, executed one env step at a time.

        A row is one episode's decision, sampled from that episode's own stream (``seeds``,
        one per row), in a batch padded to ``rows`` (the actor's slot count) with copies of
        its last observation: the forward pass has one shape whichever episodes share the
        call, and its kernels round a batch of few rows differently from a full one, so an
        episode's samples do not depend on what else ran beside it (``actors.fill_tail``)."""
        if self.kind == "model":
            n, pad = len(obs_list), max(0, rows - len(obs_list))
            obs = stack_obs(list(obs_list) + [obs_list[-1]] * pad)
            if self._rows_independent is None:
                self._rows_independent = self._probe_rows(obs)
            sample, logp, actions = self.policy.act(obs, greedy=greedy, seed=list(seeds) + [seeds[-1]] * pad)
            sample = np.asarray(sample)[:n]
            sample = np.ascontiguousarray(sample, np.float32 if sample.dtype.kind == "f" else np.int64)
            return sample, np.ascontiguousarray(np.asarray(logp)[:n], np.float32), as_chunks(np.asarray(actions)[:n])
        if self.kind == "expert":
            actions = np.stack([self._slot_env[s].expert_action() for s in slots]).astype(np.float32)
        else:
            actions = self._rng.uniform(-1, 1, size=(len(slots), ACTION_DIM)).astype(np.float32)
        tokens = actions_to_tokens(actions, N_BINS)
        return tokens, np.zeros(tokens.shape, np.float32), as_chunks(actions)

    def rows_independent(self) -> bool | None:
        """Whether an episode's decisions are the same whichever slot, and so batch row, it
        runs in: what lets this actor fill a work item's tail from the next lease and still
        give the episodes a seeded run gives (``actors.fill_tail``). The expert's are (each
        env's own), the random policy's are not (one generator for the actor); a model's are
        probed at its first call (None before)."""
        return self._rows_independent

    def _probe_rows(self, obs: dict) -> bool:
        """The policy's rows tried at every position of a batch the size of ``obs``: its rows
        made distinct (each observation shifted by its row), seeded per row, then rotated by
        one row at a time. True when every row's sample and log-probs come out bitwise the
        same wherever it sits; False where the CPU's kernels round a row by its place (as
        inputs whose rows are not 16-byte multiples can be)."""
        rows = len(obs["proprio"])
        rgb = np.asarray(obs["rgb"])
        shift = np.arange(rows).reshape((rows,) + (1,) * (rgb.ndim - 1))
        probe = {"rgb": ((rgb.astype(np.int64) + 37 * shift) % 256).astype(rgb.dtype) if rgb.dtype.kind in "iu"
                 else rgb + 0.01 * shift.astype(rgb.dtype),
                 "proprio": np.asarray(obs["proprio"], np.float32) + 0.01 * np.arange(rows, dtype=np.float32)[:, None],
                 "instruction": list(obs["instruction"])}
        seeds = list(range(rows))
        ref = self.policy.act(probe, greedy=False, seed=seeds)
        for k in range(1, rows):
            order = np.roll(np.arange(rows), k)
            out = self.policy.act(obs_rows(probe, order), greedy=False, seed=[seeds[i] for i in order])
            if not all(np.array_equal(np.asarray(a), np.asarray(r)[order]) for a, r in zip(out, ref)):
                return False
        return True

    def set_adapter(self, safetensors: bytes, config_json: str, slot: str = "default",
                    base_delta: bytes = b"") -> None:
        """Stores adapter slot ``slot`` (DWE keeps one per task) and loads it if it is the one
        acting; ``base_delta`` (RETAIN) holds what was merged into the base weights so far."""
        if self.policy is None:
            return
        if base_delta:
            self._apply_base_delta(bytes(base_delta))
        self._slots[slot] = (bytes(safetensors), config_json)
        if self._active in (None, slot):
            self._load(slot)

    def use_slot(self, slot: str) -> None:
        """Acts with adapter ``slot`` from now on; "base" (or a slot not trained yet) is the
        base policy without adapter."""
        if self.policy is not None and slot != self._active:
            self._load(slot)

    def _load(self, slot: str) -> None:
        st, cfg = self._slots.get(slot) or self._base_adapter
        self.policy.load_adapter_state(st, cfg)
        self._active = slot

    def _apply_base_delta(self, data: bytes) -> None:
        from safetensors.torch import load as load_safetensors
        import torch

        params = dict(self.policy.model.named_parameters())
        with torch.no_grad():
            for name, delta in load_safetensors(data).items():
                if name not in params:
                    raise KeyError(f"base_delta names {name!r}, which the policy does not have")
                orig = self._orig_base.setdefault(name, params[name].detach().clone())
                params[name].copy_(orig + delta.to(orig.dtype))

    def close(self) -> None:
        """Frees every simulator of this engine."""
        for env in self._envs.values():
            env.close()
        self._envs.clear()


def suites_json(extra: list[str] | None = None) -> str:
    """``{"SUITE": {"train": [...], "held_out": [...], "tasks": {name: {instruction, n_init_states, horizon}}}}`` of every
    suite that imports here (a suite whose simulator is not installed reports its error)."""
    out = {}
    for name in envs.suite_names() + list(extra or []):
        try:
            s = envs.get_suite(name)
            out[name] = {"train": list(s.train), "held_out": list(s.held_out),
                         "tasks": {t: {"instruction": s.tasks[t].instruction,
                                       "n_init_states": s.tasks[t].n_init_states,
                                       "horizon": s.tasks[t].horizon} for t in s.tasks}}
        except Exception as e:  # a suite whose simulator is missing in this venv
            out[name] = {"error": f"{type(e).__name__}: {e}"}
    return json.dumps(out)


def main(argv=None) -> None:
    """``python -m crl.engine suites --out FILE [--include module:function ...]``: the suite
    catalogue as JSON in FILE (a file of its own, since simulators may print while they
    import), for the coordinator to check a config against before anything starts."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m crl.engine", description=main.__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("suites", help="write the suite catalogue as JSON")
    s.add_argument("--out", required=True, help="file to write the JSON to")
    s.add_argument("--include", action="append", default=[], help="a suite named by entry point")
    a = ap.parse_args(argv)
    text = suites_json(a.include)
    with open(a.out, "w") as f:
        f.write(text)


if __name__ == "__main__":
    main()
