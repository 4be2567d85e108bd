"""A run's metrics stream into TensorBoard and W&B (offline), read back with TensorBoard's own
reader and from W&B's offline run file; a second start (a resumed run) continues the same
steps and the same W&B run and logs nothing twice."""
import glob
import json

import pytest

from crl.config import default_config
from crl.loggers import Loggers, follow

pytest.importorskip("tensorboard")
pytest.importorskip("wandb")


def _update(version, loss, task="reach-left"):
    return {"event": "update", "version": version, "stage": 1, "mean_return": 0.5, "success_rate": 0.5,
            "policy_lag": 0, "samples_per_s": 100.0, "tasks": {task: {"mean_return": 0.5, "success_rate": 0.25}},
            "stats": {"loss": loss, "clip_frac": 0.1, "ratio": 1.01, "approx_kl": 0.02, "grad_norm": 0.3, "skipped": False}}


def _row(stage, success, metrics):
    return {"event": "row", "stage": stage, "tasks": ["reach-left", "reach-right"], "held_out": ["reach-up"],
            "success": success, "held_out_success": [0.5], "metrics": metrics}


def _append(run, events):
    with open(run / "metrics.jsonl", "a") as f:
        for e in events:
            f.write(json.dumps(e) + "\n")


def _log(run, config):
    loggers = Loggers(run, config)
    try:
        return follow(run, loggers, stop=lambda: True)
    finally:
        loggers.close()


def _tensorboard(run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run / "tb"), size_guidance={"images": 0, "scalars": 0})
    acc.Reload()
    return acc


def _wandb_records(run):
    """The records of each W&B offline run file (a LevelDB-style log of protobuf records)."""
    from wandb.proto import wandb_internal_pb2

    runs = {}
    for path in sorted(glob.glob(str(run / "wandb" / "offline-run-*" / "run-*.wandb"))):
        data, pos, out, buf, block = open(path, "rb").read(), 7, [], b"", 32768
        assert data[:4] == b":W&B"
        while pos + 7 <= len(data):
            left = block - pos % block
            length, kind = int.from_bytes(data[pos + 4:pos + 6], "little"), data[pos + 6]
            if left < 7 or (length == 0 and kind == 0):
                pos += left
                continue
            chunk, pos = data[pos + 7:pos + 7 + length], pos + 7 + length
            buf = chunk if kind in (1, 2) else buf + chunk
            if kind in (1, 4):
                r = wandb_internal_pb2.Record()
                r.ParseFromString(buf)
                out.append(r)
        runs[path] = out
    return runs


def _history(records):
    return [{i.key or "/".join(i.nested_key): json.loads(i.value_json) for i in r.history.item}
            for r in records if r.WhichOneof("record_type") == "history"]


def test_updates_and_rows_reach_tensorboard_and_wandb_and_a_resume_continues_them(tmp_path, monkeypatch):
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    monkeypatch.delenv("WANDB_MODE", raising=False)
    monkeypatch.setenv("WANDB_SILENT", "true")
    run = tmp_path / "run"
    run.mkdir()
    config = default_config(run__name="fixture", logging__backends=["tensorboard", "wandb"])
    _append(run, [_row(0, [0.25, 0.5], {"AVG": 0.375}), _update(1, 0.5), {"event": "adapter_applied"},
                  _update(2, 0.25), _row(1, [0.75, 0.5], {"AVG": 0.625, "NBT": None})])
    torn = json.dumps(_update(3, 0.125)) + "\n"
    (run / "metrics.jsonl").open("a").write(torn[:30])  # a line being written
    assert _log(run, config) == 5

    acc = _tensorboard(run)
    assert [(s.step, s.value) for s in acc.Scalars("learner/loss")] == [(1, 0.5), (2, 0.25)]
    assert [s.value for s in acc.Scalars("learner/ratio")] == pytest.approx([1.01, 1.01])
    assert [s.value for s in acc.Scalars("train/reach-left/success_rate")] == [0.25, 0.25]
    assert [(s.step, s.value) for s in acc.Scalars("metrics/AVG")] == [(0, 0.375), (1, 0.625)]
    assert "metrics/NBT" not in acc.Tags()["scalars"]  # null until a later stage
    assert [s.value for s in acc.Scalars("eval/reach-up (held-out)")] == [0.5, 0.5]
    assert [i.step for i in acc.Images("success_matrix")] == [0, 1]

    (wandb_id,) = {json.loads((run / "logs" / "loggers.json").read_text())["wandb_id"]}
    (records,) = _wandb_records(run).values()
    runs = [r.run for r in records if r.WhichOneof("record_type") == "run"]
    assert runs and runs[0].run_id == wandb_id and runs[0].project == "crl"
    assert any(i.key == "grpo" for i in runs[0].config.update)  # the run config is W&B's config
    history = _history(records)
    assert [h["learner/loss"] for h in history if "learner/loss" in h] == [0.5, 0.25]
    assert [h["update"] for h in history if "learner/loss" in h] == [1, 2]
    assert [h["metrics/AVG"] for h in history if "metrics/AVG" in h] == [0.375, 0.625]
    assert len(glob.glob(str(run / "wandb" / "offline-run-*" / "files" / "media" / "images" / "success_matrix_*.png"))) == 2

    # Resumed: the torn line completes, one more stage follows, a line that is not JSON is
    # skipped; nothing is logged twice.
    (run / "metrics.jsonl").open("a").write(torn[30:] + "not json\n")
    _append(run, [_update(1, 0.0625, task="reach-right"), _row(2, [0.75, 1.0], {"AVG": 0.875, "NBT": 0.0})])
    assert _log(run, config) == 3

    acc = _tensorboard(run)
    assert [(s.step, s.value) for s in acc.Scalars("learner/loss")] == [(1, 0.5), (2, 0.25), (3, 0.125), (4, 0.0625)]
    assert [s.step for s in acc.Scalars("train/reach-right/success_rate")] == [4]
    assert [(s.step, s.value) for s in acc.Scalars("metrics/NBT")] == [(2, 0.0)]
    assert [i.step for i in acc.Images("success_matrix")] == [0, 1, 2]
    both = _wandb_records(run)
    assert len(both) == 2
    assert {r.run.run_id for recs in both.values() for r in recs if r.WhichOneof("record_type") == "run"} == {wandb_id}
    assert [h["update"] for h in _history(both[sorted(both)[-1]]) if "learner/loss" in h] == [3, 4]


def test_an_unknown_backend_is_named():
    with pytest.raises(ValueError, match=r"logging.backends names \['mlflow'\]; known: \['tensorboard', 'wandb'\]"):
        Loggers("/nonexistent", default_config(logging__backends=["mlflow"]))
