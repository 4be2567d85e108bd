"""The paper's analysis of why sequential fine-tuning barely forgets (Section "Analysis"),
for one run directory: ``python -m crl.analysis RUN_DIR`` (or ``coordinator analyze RUN_DIR``).

- **Fisher energy** (Eq. E_F): with f_d the diagonal empirical Fisher of the *pre-training*
  tasks, f_d = E[g_d²], normalised by max_d f_d, and g the gradient of the *current* task's loss,

      E_F(g) = Σ_d f_d g_d² / Σ_d g_d²  ∈ [0, 1]         (high: the new task interferes)

  The pre-training tasks' samples are scripted-expert steps of the suite's training tasks
  (what ``learner pretrain`` behaviour-clones); a task's loss is its behaviour-cloning loss on
  its own expert steps (the direction that raises its success). Computed on the base policy's
  trainable parameters (LoRA's A/B with LoRA, every weight with full fine-tuning).
- **ΔW geometry** (Table 4): for every adapted weight matrix, ΔW = W_final − W_0 (the merged
  LoRA delta, or the difference of full fine-tuning), its effective rank
  exp(H(σ / Σσ)) (Roy & Vetterli, 2007) and nuclear norm Σσ; reported as mean and standard
  deviation across layers, with the nuclear norm also relative to ‖W_0‖_*.

Writes ``analysis.json`` and appends a section to ``report.md``.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from .envs import get_suite
from .policies import load_policy
from .policies.base import obs_rows
from .policies.checkpoint import base_path
from .policies.vla_net import load_base_net
from .rollout import collect_demos


def effective_rank(m: np.ndarray | torch.Tensor, eps: float = 1e-12) -> float:
    """exp of the entropy of the normalised singular values (0 for a zero matrix)."""
    s = torch.linalg.svdvals(torch.as_tensor(m, dtype=torch.float64))
    total = float(s.sum())
    if total <= eps:
        return 0.0
    p = s / total
    p = p[p > eps]
    return float(torch.exp(-(p * p.log()).sum()))


def nuclear_norm(m: np.ndarray | torch.Tensor) -> float:
    """Σσ: the sum of the singular values."""
    return float(torch.linalg.svdvals(torch.as_tensor(m, dtype=torch.float64)).sum())


def fisher_energy(f: dict[str, torch.Tensor], g: dict[str, torch.Tensor]) -> float:
    """E_F(g) with f normalised by its maximum over all parameters."""
    fmax = max(float(v.max()) for v in f.values())
    if fmax <= 0:
        return 0.0
    num = sum(float((f[k] / fmax * g[k] ** 2).sum()) for k in g)
    den = sum(float((g[k] ** 2).sum()) for k in g)
    return num / den if den > 0 else 0.0


def _grads(policy, steps: dict, idx) -> dict[str, torch.Tensor]:
    params = dict(policy.trainable_parameters())
    loss = -policy.log_probs(obs_rows(steps, idx), steps["tokens"][idx]).sum(1).mean()
    gs = torch.autograd.grad(loss, list(params.values()), allow_unused=True)
    return {k: (g.detach() if g is not None else torch.zeros_like(p)) for (k, p), g in zip(params.items(), gs)}


def fisher_energies(config: dict, samples: int = 64, demos: int = 4) -> dict:
    """E_F of each training task's gradient against the pre-training tasks' Fisher, on the base."""
    policy = load_policy(config)
    suite = get_suite(config["suite"]["name"])
    pre_tasks = [t for t in suite.train if t != "flaky"]
    data = collect_demos(config, pre_tasks, demos, 0.0, 1, progress=lambda *_: None)
    rng = np.random.default_rng(0)
    n = len(data["tokens"])
    f: dict[str, torch.Tensor] = {}
    for i in rng.choice(n, size=min(samples, n), replace=False):
        for k, g in _grads(policy, data, [int(i)]).items():
            f[k] = f.get(k, torch.zeros_like(g)) + g ** 2 / min(samples, n)
    tasks = list(config["suite"].get("train") or suite.train)
    out = {}
    for t in tasks:
        d = collect_demos(config, [t], demos, 0.0, 2, progress=lambda *_: None)
        out[t] = fisher_energy(f, _grads(policy, d, list(range(len(d["tokens"])))))
    return {"per_task": out, "mean": float(np.mean(list(out.values()))) if out else None}


def delta_weights(config: dict, adapter_dir: Path) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """ΔW of every adapted 2-D weight between the base and the adapter in ``adapter_dir``
    (and the base's weights W_0)."""
    base = load_base_net(base_path(config), config["policy"].get("options"))
    w0 = {k: v.detach().clone() for k, v in base.state_dict().items()}
    if (adapter_dir / "adapter_config.json").exists():
        from peft import PeftModel

        merged = PeftModel.from_pretrained(base, str(adapter_dir)).merge_and_unload()
        w1 = merged.state_dict()
    else:  # full fine-tuning: the whole state dict
        from safetensors.torch import load_file

        w1 = {k.removeprefix("base_model.model."): v for k, v in load_file(str(adapter_dir / "model.safetensors")).items()}
    return {k: (w1[k] - w0[k]) for k in w0 if k in w1 and w0[k].ndim == 2 and not torch.equal(w1[k], w0[k])}, w0


def geometry(deltas: dict[str, torch.Tensor], w0: dict[str, torch.Tensor]) -> dict:
    """Table 4's figures: effective rank and nuclear norm of each ΔW, and their spread."""
    er = [effective_rank(d) for d in deltas.values()]
    nn_ = [nuclear_norm(d) for d in deltas.values()]
    rel = [nuclear_norm(d) / max(nuclear_norm(w0[k]), 1e-12) for k, d in deltas.items()]
    f = lambda v: (float(np.mean(v)), float(np.std(v))) if v else (None, None)  # noqa: E731
    return {"layers": len(deltas), "effective_rank_mean": f(er)[0], "effective_rank_std": f(er)[1],
            "nuclear_norm_mean": f(nn_)[0], "nuclear_norm_rel_mean": f(rel)[0],
            "per_layer": {k: {"effective_rank": e, "nuclear_norm": n} for k, e, n in zip(deltas, er, nn_)}}


def analyze(run_dir: Path) -> dict:
    """Both analyses of one run (its final adapter), written to analysis.json and report.md."""
    import tomllib

    cfg_toml = tomllib.loads((run_dir / "config.toml").read_text())
    config = json.loads(json.dumps(cfg_toml))
    stages = sorted((run_dir / "adapters").glob("stage-*"), key=lambda p: int(p.name.split("-")[1]))
    if not stages:
        raise SystemExit(f"{run_dir}/adapters has no stage-k adapter: run the study first")
    deltas, w0 = delta_weights(config, stages[-1])
    out = {"run": str(run_dir), "adapter": str(stages[-1]),
           "mode": "full fine-tuning" if config["policy"].get("full_finetune") else f"LoRA rank {config['policy']['lora_rank']}",
           "geometry": geometry(deltas, w0), "fisher_energy": fisher_energies(config)}
    (run_dir / "analysis.json").write_text(json.dumps(out, indent=2))
    g, fe = out["geometry"], out["fisher_energy"]
    fmt = lambda v: "–" if v is None else f"{v:.3f}"  # noqa: E731
    md = (f"\n## Analysis (`coordinator analyze`)\n\n| update | layers | effective rank (mean) | effective rank (std) "
          f"| nuclear norm (mean) | nuclear norm / ‖W0‖* | Fisher energy E_F (mean) |\n| --- | --- | --- | --- | --- | --- | --- |\n"
          f"| {out['mode']} | {g['layers']} | {fmt(g['effective_rank_mean'])} | {fmt(g['effective_rank_std'])} | "
          f"{fmt(g['nuclear_norm_mean'])} | {fmt(g['nuclear_norm_rel_mean'])} | {fmt(fe['mean'])} |\n")
    report = run_dir / "report.md"
    text = report.read_text() if report.exists() else ""
    text = text.split("\n## Analysis (`coordinator analyze`)")[0]
    report.write_text(text + md)
    return out


def main(argv=None) -> None:
    """``python -m crl.analysis RUN_DIR`` (what ``coordinator analyze`` runs)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_dir")
    a = ap.parse_args(argv)
    out = analyze(Path(a.run_dir))
    g = out["geometry"]
    if not g["layers"]:
        print(f"{out['mode']}: the final adapter equals the base (no update changed a weight: every group "
              f"had equal rewards?); Fisher energy {out['fisher_energy']['mean']:.4f}")
        return
    print(f"{out['mode']}: {g['layers']} layers, effective rank {g['effective_rank_mean']:.2f} ± {g['effective_rank_std']:.2f}, "
          f"nuclear norm {g['nuclear_norm_mean']:.4f}, Fisher energy {out['fisher_energy']['mean']:.4f}")


if __name__ == "__main__":
    main()
