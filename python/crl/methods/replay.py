"""Replay-based methods: expert replay (Rolnick et al., 2019) and dark experience replay
(Buzzega et al., 2020). Both add a weighted replay loss drawn **only from earlier tasks**:

    ER:   L_replay = λ · CE(π_θ(· | s, ℓ), a_expert)          on expert demonstrations
    DER:  L_replay = λ · ‖log π_θ(· | s, ℓ) − z‖²              on stored interactions, z the
                                                               stored log-probabilities

λ = ``methods.{er,der}.weight`` (paper 0.03), ``trajectories`` per task kept (paper 10),
``batch`` replayed steps per minibatch (paper 8192; capped by what is stored).

DER stores, at each task's end, the last ``trajectories`` episodes that task trained on and
the full action distributions of the model at that moment (log-softmax over the 256 bins of
each token; the paper's logits up to a per-token constant, which softmax ignores).
"""
from __future__ import annotations

import numpy as np
import torch

from ..policies.base import batch_obs, obs_rows
from ..rollout import collect_demos
from .base import Method, demo_nll


def _cat(stores: list[dict]) -> dict:
    out = {k: np.concatenate([s[k] for s in stores]) for k in stores[0] if k != "instruction"}
    out["instruction"] = [x for s in stores for x in s["instruction"]]
    return out


class _Replay(Method):
    section = ""

    def __init__(self, config: dict):
        super().__init__(config)
        c = config["methods"][self.section]
        self.weight = float(c["weight"])
        self.per_task = int(c["trajectories"])
        self.batch = int(c["batch"])
        self.buffers: dict[str, dict] = {}   # earlier task -> stored steps
        self.rng = np.random.default_rng(config["run"]["seed"])

    def replay_tasks(self) -> list[str]:
        return sorted(self.buffers)

    def sample(self) -> dict | None:
        if not self.buffers:
            return None
        store = _cat([self.buffers[t] for t in self.replay_tasks()])
        n = len(store["tokens"])
        idx = self.rng.choice(n, size=min(self.batch, n), replace=False)
        return {**obs_rows(store, idx), **{k: store[k][idx] for k in store if k not in ("rgb", "proprio", "instruction")}}

    def state_dict(self) -> dict:
        """The stored steps, as tensors (a checkpoint loads with ``weights_only=True``)."""
        return {"buffers": {t: {k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in b.items()}
                            for t, b in self.buffers.items()}}

    def load_state_dict(self, state: dict) -> None:
        """Takes back the stored steps as numpy arrays."""
        self.buffers = {t: {k: v.numpy() if isinstance(v, torch.Tensor) else v for k, v in b.items()}
                        for t, b in state["buffers"].items()}


class ExpertReplay(_Replay):
    """ER: behaviour cloning on expert demonstrations of the tasks trained before."""
    name = "er"
    section = "er"

    def __init__(self, config: dict):
        super().__init__(config)
        self.trained: list[str] = []

    def begin_stage(self, trainer, stage: int, tasks: list[str]) -> None:
        """Collects ``trajectories`` demonstrations of each trained task not stored yet."""
        for t in self.trained:
            if t not in self.buffers:
                d = collect_demos(self.config, [t], self.per_task, 0.0, self.config["run"]["seed"] + stage,
                                  progress=lambda *_: None)
                self.buffers[t] = {"rgb": d["rgb"], "proprio": d["proprio"].astype(np.float32),
                                   "instruction": list(d["instruction"]),
                                   "tokens": trainer.policy.demo_targets(d)}

    def end_stage(self, trainer, stage: int, out_dir: str) -> None:
        """Marks the stage's tasks as trained: the next stage replays them."""
        for t in trainer.tasks:
            if t not in self.trained:
                self.trained.append(t)

    def state_dict(self) -> dict:
        """The stored demonstrations and the tasks trained so far (a run resumed after a
        stage's end collects that stage's demonstrations at the next stage's start)."""
        return {**super().state_dict(), "trained": list(self.trained)}

    def load_state_dict(self, state: dict) -> None:
        """Takes back the demonstrations and the tasks trained."""
        super().load_state_dict(state)
        self.trained = list(state["trained"])

    def loss(self, trainer, mb: dict):
        """λ · behaviour cloning of the stored expert targets (cross-entropy of their tokens), on
        one replay sample."""
        r = self.sample()
        if r is None:
            return None
        ce = demo_nll(trainer.policy, r, r["tokens"])
        return self.weight * ce, {"replay_bc": float(ce.detach())}


class DarkExperienceReplay(_Replay):
    """DER: matching the stored action distributions on earlier tasks' own episodes."""
    name = "der"
    section = "der"

    def __init__(self, config: dict):
        super().__init__(config)
        if config["policy"]["head"] == "flow":
            raise ValueError("run.method = \"der\" matches the stored action-token distributions, which the "
                             "flow head (policy.head = \"flow\") does not have: use a token head or run.method = \"er\"")
        self._episodes: list[dict] = []   # the current task's most recent episodes

    def observe(self, trainer, batch: dict) -> None:
        """Keeps the task's ``trajectories`` most recent episodes of the update batches."""
        ep = np.asarray(batch["episode"])
        obs = batch_obs(batch)
        for e in np.unique(ep):
            idx = np.nonzero(ep == e)[0]
            self._episodes.append({**obs_rows(obs, idx), "tokens": np.asarray(batch["tokens"])[idx],
                                   "task": batch["task"][idx[0]]})
        self._episodes = self._episodes[-self.per_task:]

    def end_stage(self, trainer, stage: int, out_dir: str) -> None:
        """Stores the kept episodes with the model's log-probabilities at the task's end."""
        if not self._episodes:
            return
        store = _cat([{k: v for k, v in e.items() if k != "task"} for e in self._episodes])
        with torch.no_grad():   # the ar head's distributions follow the tokens it decoded
            z = trainer.policy.dist_log_probs(store, store["tokens"]).detach().cpu().numpy()   # [N, L, bins]
        store["z"] = z.astype(np.float32)
        self.buffers[f"stage-{stage}"] = store
        self._episodes = []

    def loss(self, trainer, mb: dict):
        """λ · squared distance of the current log-probabilities to the stored ones."""
        r = self.sample()
        if r is None:
            return None
        cur = trainer.policy.dist_log_probs(r, r["tokens"])
        mse = ((cur - torch.as_tensor(r["z"])) ** 2).mean()
        return self.weight * mse, {"replay_logit_mse": float(mse.detach())}
