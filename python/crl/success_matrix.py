"""The success matrix as a table and as a heatmap, for both places that draw it: a run
directory's plots (:mod:`crl.plots`, from ``success_matrix.json``) and the live client
(:mod:`crl.client`, from what a running coordinator publishes).

A matrix is a dict ``{"tasks", "held_out", "S0", "H0", "S", "H", ...}``: ``S0``/``H0`` the
base model's success on the training/held-out tasks, ``S[i]``/``H[i]`` the success after
stage i + 1. ``"stage_labels"`` (what each stage trains: a task, or "all tasks"), when the
coordinator writes it, names the rows; :func:`stage_labels` computes the same names otherwise.

numpy and matplotlib are imported where they are used, so that importing :mod:`crl.client`
stays light.
"""
from __future__ import annotations

import math


def _num(v) -> float:
    return math.nan if v is None else float(v)


def stage_labels(matrix: dict, stages: int | None = None) -> list[str]:
    """The row labels of stages 1..n (``n = stages``, default the rows of ``S``): "after X"
    where X is what the stage trained, ``matrix["stage_labels"][i]`` where the coordinator
    wrote it (a task, or "all tasks"), else the same computed from the tasks: the task for a
    sequential run (tasks in training order), "all tasks" for a single stage over several
    (multitask), and "stage k" when there are more stages than tasks."""
    tasks = list(matrix.get("tasks") or [])
    n = len(matrix.get("S") or []) if stages is None else int(stages)
    if n == 1 and len(tasks) != 1:
        computed = ["all tasks"]
    elif n <= len(tasks):
        computed = tasks[:n]
    else:
        computed = [f"stage {i + 1}" for i in range(n)]
    given = [str(label) for label in (matrix.get("stage_labels") or [])][:n]
    return [f"after {label}" for label in given + computed[len(given):]]


def matrix_from_rows(rows: list[dict]) -> dict | None:
    """A ``success_matrix``-shaped dict from ``metrics/row`` events (stage 0 = base); stages
    not heard are left out from the end, and gaps are filled with NaN rows."""
    if not rows:
        return None
    by_stage = {int(r["stage"]): r for r in rows}
    last = rows[-1]
    tasks, held = list(last.get("tasks", [])), list(last.get("held_out", []))
    nan_s, nan_h = [math.nan] * len(tasks), [math.nan] * len(held)
    base = by_stage.get(0, {})
    n = max(by_stage)
    return {
        "tasks": tasks, "held_out": held,
        "S0": list(base.get("success", nan_s)), "H0": list(base.get("held_out_success", nan_h)),
        "S": [list(by_stage.get(i, {}).get("success", nan_s)) for i in range(1, n + 1)],
        "H": [list(by_stage.get(i, {}).get("held_out_success", nan_h)) for i in range(1, n + 1)],
        "metrics": dict(by_stage[n].get("metrics") or {}),
    }


def matrix_array(matrix: dict, stages: int | None = None):
    """The matrix as a ``(1 + stages) × (tasks + held_out)`` float array with its labels:
    ``(data, row_labels, col_labels)``. Row 0 is the base model, row i the model after stage
    i; columns are the training tasks then the held-out tasks. Rows not done yet (and values
    that are null) are NaN. ``stages`` defaults to the number of training tasks (sequential
    training) or the rows present, whichever is larger."""
    import numpy as np

    tasks, held = list(matrix.get("tasks", [])), list(matrix.get("held_out", []))
    S, H = list(matrix.get("S") or []), list(matrix.get("H") or [])
    n_stages = max(stages if stages is not None else len(tasks), len(S), len(H))
    ncol = len(tasks) + len(held)
    data = np.full((1 + n_stages, ncol), np.nan)

    def put(i, s_row, h_row):
        for j, v in enumerate(list(s_row or [])[: len(tasks)]):
            data[i, j] = _num(v)
        for j, v in enumerate(list(h_row or [])[: len(held)]):
            data[i, len(tasks) + j] = _num(v)

    put(0, matrix.get("S0"), matrix.get("H0"))
    for i in range(n_stages):
        put(i + 1, S[i] if i < len(S) else None, H[i] if i < len(H) else None)
    rows = ["base"] + stage_labels(matrix, n_stages)
    cols = tasks + [f"{h} (held-out)" for h in held]
    return data, rows, cols


def draw_heatmap(ax, matrix: dict, data, rows: list[str], cols: list[str], rotation: float = 30):
    """Draws ``data`` (from :func:`matrix_array`) on ``ax``: success in [0, 1] as colour and
    as a percentage per cell, NaN cells blank, held-out columns behind a white line, tick
    labels turned by ``rotation`` degrees, and one colorbar per axes (none added on a redraw).
    Returns the image."""
    import matplotlib.pyplot as plt
    import numpy as np

    cmap = plt.get_cmap("viridis").with_extremes(bad="#eeeeee")
    shown = np.ma.masked_invalid(data) if data.size else np.ma.masked_all((1, 1))
    im = ax.imshow(shown, vmin=0, vmax=1, cmap=cmap, aspect="auto")
    ax.set_xticks(range(len(cols)), cols, rotation=rotation, ha="right", fontsize=8)
    ax.set_yticks(range(len(rows)), rows, fontsize=8)
    n_train = len(matrix.get("tasks", []))
    if matrix.get("held_out") and n_train:
        ax.axvline(n_train - 0.5, color="white", lw=2)
    for (i, j), v in np.ndenumerate(data):
        if not math.isnan(v):
            ax.text(j, i, f"{100 * v:.0f}", ha="center", va="center", fontsize=8,
                    color="white" if v < 0.6 else "black")
    if not getattr(ax, "_crl_colorbar", False):
        ax.figure.colorbar(im, ax=ax, label="success rate")
        ax._crl_colorbar = True
    return im


def heatmap_figure(matrix: dict, title: str, stages: int | None = None):
    """A figure of the heatmap alone, sized to the matrix (the run's plot and the loggers'
    image per stage); the caller saves or logs it and closes it."""
    import matplotlib.pyplot as plt

    data, rows, cols = matrix_array(matrix, stages)
    fig, ax = plt.subplots(figsize=(1.1 * max(4, len(cols)) + 2, 0.6 * len(rows) + 2))
    draw_heatmap(ax, matrix, data, rows, cols, rotation=35)
    ax.set_title(title)
    fig.tight_layout()
    return fig
