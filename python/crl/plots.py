"""Plots of a run directory (or of several, aggregated): the success-matrix heatmap and the
per-task retention curves of the paper's Fig. 3.

``python -m crl.plots RUN_DIR [RUN_DIR ...] [--out DIR]`` reads ``success_matrix.json`` and
writes ``plots/success_matrix.png`` and ``plots/retention.png``, and for runs that evaluate
states they did not train on ``plots/states.png`` (into ``RUN_DIR`` for one run, into
``--out`` for several, where the matrices are averaged).
"""
from __future__ import annotations

import argparse
import json
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .success_matrix import heatmap_figure  # noqa: E402


def load(run_dir: str) -> dict:
    """The run directory's ``success_matrix.json``."""
    with open(os.path.join(run_dir, "success_matrix.json")) as f:
        return json.load(f)


def heatmap(m: dict, path: str, title: str) -> None:
    """Rows: base, then after each stage; columns: training tasks, then held-out tasks."""
    fig = heatmap_figure(m, title, len(m["S"]))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def retention(m: dict, path: str, title: str) -> None:
    """Each training task's success, normalised to 100% right after it was trained (its
    stage), over the stages that follow: a flat line at 100% means no forgetting."""
    fig, ax = plt.subplots(figsize=(6, 4))
    S = np.array(m["S"], dtype=float)
    T = len(m["tasks"])
    sequential = S.shape[0] == T and T > 1
    for j, task in enumerate(m["tasks"]):
        if sequential:
            if j >= S.shape[0]:
                continue
            peak = S[j, j]
            ys = S[j:, j] / peak * 100 if peak > 0 else np.zeros(S.shape[0] - j)
            ax.plot(range(j + 1, S.shape[0] + 1), ys, marker="o", label=task)
        elif S.size:
            ax.plot([1], [100.0], marker="o", label=task)
    ax.axhline(100, color="gray", lw=0.8, ls="--")
    ax.set_xlabel("after training stage")
    ax.set_ylabel("success relative to when learned (%)")
    ax.set_title(title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def states(m: dict, path: str, title: str) -> None:
    """Each training task's success after each stage on the initial states trained on (solid)
    and on unseen ones (dashed): whether what a stage learns, and what a later stage takes
    away, holds beyond the states GRPO saw."""
    st = m["states"]
    fig, ax = plt.subplots(figsize=(6, 4))
    stages = list(range(len(st["trained"]["S"]) + 1))
    for j, task in enumerate(m["tasks"]):
        seen = [st["trained"]["S0"][j], *(r[j] for r in st["trained"]["S"])]
        unseen = [st["unseen"]["S0"][j], *(r[j] for r in st["unseen"]["S"])]
        line, = ax.plot(stages, np.array(seen) * 100, marker="o", label=f"{task}: trained on ({st['trained_states'][j]})")
        ax.plot(stages, np.array(unseen) * 100, marker="s", ls="--", color=line.get_color(),
                label=f"{task}: unseen ({st['unseen_states'][j]})")
    ax.set_xticks(stages, ["base", *(m.get("stage_labels") or [str(k) for k in stages[1:]])], rotation=20, fontsize=7)
    ax.set_ylabel("success (%)")
    ax.set_ylim(-2, 102)
    ax.set_title(title)
    ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def mean_matrix(ms: list[dict]) -> dict:
    """Element-wise mean of matrices of the same shape (several seeds)."""
    out = dict(ms[0])
    for k in ("S0", "S", "H0", "H"):
        out[k] = np.mean([np.array(m[k], dtype=float) for m in ms], axis=0).tolist()
    if all("states" in m for m in ms):
        out["states"] = dict(ms[0]["states"])
        for part in ("trained", "unseen"):
            out["states"][part] = {k: np.mean([np.array(m["states"][part][k], dtype=float) for m in ms], axis=0).tolist()
                                   for k in ("S0", "S")}
    else:
        out.pop("states", None)
    return out


def main(argv=None) -> None:
    """``python -m crl.plots RUN_DIR [RUN_DIR ...] [--out DIR]`` (what the coordinator runs)."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    ms = [load(r) for r in a.runs]
    out = a.out or a.runs[0]
    os.makedirs(os.path.join(out, "plots"), exist_ok=True)
    shapes = {(len(m["S"]), len(m["tasks"])) for m in ms}
    m = mean_matrix(ms) if len(shapes) == 1 else ms[0]
    title = os.path.basename(os.path.abspath(out)) + (f" (mean of {len(ms)} runs)" if len(ms) > 1 and len(shapes) == 1 else "")
    heatmap(m, os.path.join(out, "plots", "success_matrix.png"), title)
    retention(m, os.path.join(out, "plots", "retention.png"), title)
    if "states" in m:
        states(m, os.path.join(out, "plots", "states.png"), title)


if __name__ == "__main__":
    main()
