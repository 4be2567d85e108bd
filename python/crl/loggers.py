"""A run's metrics in the field's tools: TensorBoard event files and Weights & Biases.

``python -m crl.loggers RUN_DIR`` follows ``RUN_DIR/metrics.jsonl`` (the stream every process
of the run writes through the coordinator, the one the notebook watches) and writes each event
into the backends of ``[logging] backends`` in ``RUN_DIR/config.toml``:

- each learner ``update``: ``learner/*`` (loss, clip fraction, mean ratio, approximate KL,
  gradient norm, entropy and KL to the base — the loss's when ``grpo.entropy`` / ``grpo.kl``
  use them, else measured by the trainer after the update, for the loggers — mean return,
  success rate, policy lag, samples/s) and ``train/{task}/success_rate`` and
  ``train/{task}/mean_return``, at step = the run's update count;
- each stage's ``row``: ``metrics/{AVG,NBT,FWT,ZS,dAVG,dZS}``, ``eval/{task}`` (success of
  every training and held-out task) and the success matrix so far as an image
  (``success_matrix``), at step = the stage.

TensorBoard writes under ``RUN_DIR/tb/``; W&B under ``RUN_DIR/wandb/``, offline unless
``WANDB_API_KEY`` is set (``WANDB_MODE`` decides when given; ``wandb sync RUN_DIR/wandb``
uploads an offline run later), with the run config as the W&B config. How far the stream was
read, the update count and the W&B run id are kept in ``RUN_DIR/logs/loggers.json``, so a
resumed run continues the same event files' steps and the same W&B run, logging nothing twice
after a stop; after a SIGKILL, the events read since the last save (one poll) are logged again
at the same steps, and none is lost.

The coordinator starts this beside the run when ``logging.backends`` is not empty and sends it
SIGTERM at the end: it then reads the stream to its end, flushes and exits.
"""
from __future__ import annotations

import argparse
import json
import os
import secrets
import signal
import sys
import time
import tomllib
from pathlib import Path

BACKENDS = ("tensorboard", "wandb")
UPDATE_STATS = ("loss", "clip_frac", "ratio", "approx_kl", "grad_norm", "entropy", "kl_ref")
UPDATE_FIELDS = ("mean_return", "success_rate", "policy_lag", "samples_per_s")
ROW_METRICS = ("AVG", "NBT", "FWT", "ZS", "dAVG", "dZS")


class Loggers:
    """The configured backends of one run directory, fed one metrics event at a time."""

    def __init__(self, run_dir: str | Path, config: dict):
        self.run_dir = Path(run_dir)
        backends = list((config.get("logging") or {}).get("backends") or [])
        unknown = [b for b in backends if b not in BACKENDS]
        if unknown:
            raise ValueError(f"logging.backends names {unknown}; known: {list(BACKENDS)}")
        self.progress_path = self.run_dir / "logs" / "loggers.json"
        self.progress = {"offset": 0, "updates": 0, "wandb_id": ""}
        if self.progress_path.exists():
            self.progress.update(json.loads(self.progress_path.read_text()))
        self.rows: dict[int, dict] = {}  # stage -> its row event (for the matrix image)
        self.tb = None
        self.wandb = None
        if "tensorboard" in backends:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(log_dir=str(self.run_dir / "tb"))
        if "wandb" in backends:
            import wandb

            if not self.progress["wandb_id"]:
                self.progress["wandb_id"] = f"{config['run']['name']}-{secrets.token_hex(4)}"
            mode = os.environ.get("WANDB_MODE") or ("online" if os.environ.get("WANDB_API_KEY") else "offline")
            (self.run_dir / "wandb").mkdir(parents=True, exist_ok=True)
            self.wandb = wandb.init(project=(config.get("logging") or {}).get("wandb_project") or "crl",
                                    name=config["run"]["name"], id=self.progress["wandb_id"], resume="allow",
                                    dir=str(self.run_dir), mode=mode, config=config)
            # Two x-axes, as in TensorBoard: the update count and the stage.
            self.wandb.define_metric("update")
            self.wandb.define_metric("stage")
            for prefix in ("learner", "train"):
                self.wandb.define_metric(f"{prefix}/*", step_metric="update")
            for name in ("metrics/*", "eval/*", "success_matrix"):
                self.wandb.define_metric(name, step_metric="stage")

    def scalars(self, values: dict[str, float], axis: str, step: int) -> None:
        """Writes ``{tag: value}`` at ``step`` of ``axis`` ("update" or "stage") to every
        backend; None and non-numbers are skipped."""
        values = {k: float(v) for k, v in values.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
        if self.tb is not None:
            for k, v in values.items():
                self.tb.add_scalar(k, v, step)
        if self.wandb is not None and values:
            self.wandb.log({**values, axis: step})

    def event(self, e: dict) -> None:
        """One metrics event: updates and rows are logged, every other event is skipped."""
        if e.get("event") == "update":
            self.progress["updates"] += 1
            stats = e.get("stats") or {}
            values = {f"learner/{k}": stats.get(k) for k in UPDATE_STATS if not stats.get("skipped")}
            values.update({f"learner/{k}": e.get(k) for k in UPDATE_FIELDS})
            for task, t in (e.get("tasks") or {}).items():
                values[f"train/{task}/success_rate"] = t.get("success_rate")
                values[f"train/{task}/mean_return"] = t.get("mean_return")
            self.scalars(values, "update", self.progress["updates"])
        elif e.get("event") == "row":
            stage = int(e["stage"])
            self.rows[stage] = e
            values = {f"metrics/{k}": v for k, v in (e.get("metrics") or {}).items() if k in ROW_METRICS}
            for task, v in zip(e.get("tasks") or [], e.get("success") or []):
                values[f"eval/{task}"] = v
            for task, v in zip(e.get("held_out") or [], e.get("held_out_success") or []):
                values[f"eval/{task} (held-out)"] = v
            self.scalars(values, "stage", stage)
            self.matrix_image(stage)

    def matrix_image(self, stage: int) -> None:
        """The success matrix of the rows seen so far, drawn as the run's plots draw it."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from .success_matrix import heatmap_figure, matrix_from_rows

        m = matrix_from_rows([self.rows[i] for i in sorted(self.rows) if i <= stage])
        fig = heatmap_figure(m, f"success after stage {stage}")
        if self.tb is not None:
            self.tb.add_figure("success_matrix", fig, stage, close=False)
        if self.wandb is not None:
            import wandb

            self.wandb.log({"success_matrix": wandb.Image(fig), "stage": stage})
        plt.close(fig)

    def save_progress(self) -> None:
        """Flushes the backends, then records how far the stream was read (temp + rename)."""
        if self.tb is not None:
            self.tb.flush()
        self.progress_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.progress_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.progress))
        os.replace(tmp, self.progress_path)

    def close(self) -> None:
        """Flushes and closes every backend."""
        self.save_progress()
        if self.tb is not None:
            self.tb.close()
        if self.wandb is not None:
            self.wandb.finish()


def replay_rows(loggers: Loggers, stream: Path, upto: int) -> None:
    """Reads the rows before ``upto`` (already logged by an earlier start) so that the matrix
    image of the next stage still shows them."""
    with open(stream, "rb") as f:
        for line in f.read(upto).splitlines():
            try:
                e = json.loads(line)
            except ValueError:
                continue
            if e.get("event") == "row":
                loggers.rows[int(e["stage"])] = e


def follow(run_dir: Path, loggers: Loggers, stop, poll_s: float = 0.5) -> int:
    """Feeds ``metrics.jsonl`` from the saved offset to ``loggers`` until ``stop()`` is true
    at the end of the stream; returns the number of events read. A torn last line (being
    written) waits for its end; a line that is not JSON is reported and skipped."""
    stream = run_dir / "metrics.jsonl"
    n = 0
    while not stream.exists():
        if stop():
            return 0
        time.sleep(poll_s)
    replay_rows(loggers, stream, loggers.progress["offset"])
    with open(stream, "rb") as f:
        f.seek(loggers.progress["offset"])
        pending = b""
        while True:
            chunk = f.read()
            if chunk:
                pending += chunk
                *lines, pending = pending.split(b"\n")
                for line in lines:
                    loggers.progress["offset"] += len(line) + 1
                    if not line.strip():
                        continue
                    try:
                        e = json.loads(line)
                    except ValueError:
                        print(f"[loggers] skipped a metrics line that is not JSON: {line[:120]!r}", file=sys.stderr)
                        continue
                    loggers.event(e)
                    n += 1
                loggers.save_progress()
            elif stop():
                return n
            else:
                time.sleep(poll_s)


def main(argv=None) -> None:
    """``python -m crl.loggers RUN_DIR``: follows the run's metrics until SIGTERM (or, with
    ``--once``, to the end of what is written now)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--once", action="store_true", help="log what the stream holds now, then exit")
    a = ap.parse_args(argv)
    run_dir = Path(a.run_dir)
    with open(run_dir / "config.toml", "rb") as f:
        config = tomllib.load(f)
    stopping = {"now": a.once}
    signal.signal(signal.SIGTERM, lambda *_: stopping.update(now=True))
    loggers = Loggers(run_dir, config)
    try:
        n = follow(run_dir, loggers, lambda: stopping["now"])
    finally:
        loggers.close()
    print(f"[loggers] {n} events logged to {', '.join(config['logging']['backends'])} in {run_dir}")


if __name__ == "__main__":
    main()
