"""crl.client's data handling and plots on hand-made messages: no network, no Zenoh."""
from __future__ import annotations

import json
import math
import threading
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from crl import client as cc  # noqa: E402

TASKS, HELD = ["reach-left", "reach-right"], ["reach-up-left"]
NULLS = {k: None for k in ("AVG", "dAVG", "NBT", "FWT", "ZS", "dZS")}


def status(phase="train", stage=1, run="fixture", **kw):
    s = {"run": run, "phase": phase, "stage": stage, "stages": 2, "task": "reach-left",
         "episodes_done": 8, "episodes_total": 16, "recent_success": 0.5, "policy_version": 3,
         "actors_alive": 1, "leases_out": 2, "pending": 1, "bad_frames": 0, "time_ms": 1}
    s.update(kw)
    return s


def row(stage, success, held):
    return {"event": "row", "stage": stage, "tasks": TASKS, "held_out": HELD, "success": success,
            "held_out_success": held, "metrics": dict(NULLS), "time_ms": 1}


def matrix(S0=(1.0, 0.5), H0=(0.0,), S=(), H=(), metrics=None):
    return {"tasks": TASKS, "held_out": HELD, "S0": list(S0), "S": [list(r) for r in S],
            "H0": list(H0), "H": [list(r) for r in H], "metrics": metrics or dict(NULLS)}


def update(version, mean_return, stage=1):
    return {"event": "update", "version": version, "stage": stage, "groups": 2, "degenerate_groups": 0,
            "steps": 21, "mean_return": mean_return, "seconds": 0.3, "samples_per_s": 60.0,
            "episodes": 8 * version, "stats": {"loss": 0.1}, "time_ms": 1}


def b(d) -> bytes:
    return json.dumps(d).encode()


# --------------------------------------------------------------------------- parsing

def test_parse_key():
    assert cc.parse_key("crl/fixture/status") == ("fixture", "status")
    assert cc.parse_key("crl/fixture/metrics/success_matrix") == ("fixture", "metrics/success_matrix")
    assert cc.parse_key("other/fixture/status") is None
    assert cc.parse_key("crl/fixture") is None
    assert cc.parse_key("crl//status") is None


def test_decode_takes_json_objects_only():
    assert cc.decode(b'{"a": 1}') == {"a": 1}
    assert cc.decode('{"a": 1}') == {"a": 1}
    assert cc.decode(memoryview(b'{"a": 1}')) == {"a": 1}
    assert cc.decode(b"\xff\xfe") is None
    assert cc.decode(b"not json") is None
    assert cc.decode(b"[1, 2]") is None


# --------------------------------------------------------------------------- RunState

def test_state_keeps_latest_status_rows_matrix_and_updates():
    st = cc.RunState()
    assert st.status() is None and st.rows() == [] and st.matrix() is None and st.updates() == []
    assert st.apply("crl/fixture/status", b(status("starting", 0))) == "status"
    assert st.apply("crl/fixture/status", b(status("eval", 0))) == "status"
    assert st.status()["phase"] == "eval"
    assert st.apply("crl/fixture/metrics/row", b(row(0, [1.0, 0.5], [0.0]))) == "metrics/row"
    m0 = matrix()
    assert st.apply("crl/fixture/metrics/success_matrix", b(m0)) == "metrics/success_matrix"
    # Updates arrive out of order: kept in version order.
    st.apply("crl/fixture/metrics/learner", b(update(2, 0.75)))
    st.apply("crl/fixture/metrics/learner", b(update(1, 0.5)))
    st.apply("crl/fixture/metrics/row", b(row(1, [1.0, 1.0], [0.25])))
    m1 = matrix(S=[[1.0, 1.0]], H=[[0.25]])
    st.apply("crl/fixture/metrics/success_matrix", b(m1))
    assert st.matrix() == m1
    assert [r["stage"] for r in st.rows()] == [0, 1]
    assert [u["version"] for u in st.updates()] == [1, 2]
    assert st.counts() == {"status": 2, "metrics/row": 2, "metrics/success_matrix": 2, "metrics/learner": 2}
    assert st.runs() == ["fixture"]


def test_state_ignores_other_topics_runs_and_garbage():
    st = cc.RunState("fixture")
    assert st.apply("crl/other/status", b(status(run="other"))) is None
    assert st.apply("crl/fixture/traj/actor-0", b"CRLW....") is None
    assert st.apply("crl/fixture/metrics/other", b"{}") is None
    assert st.apply("elsewhere/fixture/status", b(status())) is None
    assert st.apply("crl/fixture/status", b"garbage") is None
    assert st.dropped == 1
    assert st.status() is None and st.runs() == []


def test_state_keeps_runs_apart_under_a_wildcard():
    st = cc.RunState("*")
    st.apply("crl/a/status", b(status(run="a", stage=1)))
    st.apply("crl/b/status", b(status(run="b", stage=2)))
    assert st.runs() == ["a", "b"]
    assert st.status("a")["stage"] == 1 and st.status("b")["stage"] == 2
    assert st.status()["run"] == "b", "default: the run heard from last"
    assert st.status("nosuch") is None


def test_a_re_evaluated_stage_replaces_its_row():
    st = cc.RunState()
    st.apply("crl/f/metrics/row", b(row(0, [0.0, 0.0], [0.0])))
    st.apply("crl/f/metrics/row", b(row(0, [1.0, 1.0], [1.0])))
    assert len(st.rows()) == 1 and st.rows()[0]["success"] == [1.0, 1.0]


def test_matrix_is_rebuilt_from_rows_when_no_matrix_message_came():
    st = cc.RunState()
    st.apply("crl/f/metrics/row", b(row(0, [1.0, 0.5], [0.0])))
    st.apply("crl/f/metrics/row", b(row(2, [0.5, 1.0], [0.25])))   # stage 1 missed
    m = st.matrix()
    assert m["tasks"] == TASKS and m["held_out"] == HELD
    assert m["S0"] == [1.0, 0.5] and m["H0"] == [0.0]
    assert len(m["S"]) == 2 and all(math.isnan(v) for v in m["S"][0]) and m["S"][1] == [0.5, 1.0]
    assert m["H"][1] == [0.25]
    assert cc.matrix_from_rows([]) is None


# --------------------------------------------------------------------------- matrix_array

def test_matrix_array_fills_rows_not_done_with_nan():
    data, rows, cols = cc.matrix_array(matrix(S=[[0.75, 1.0]], H=[[0.5]]), stages=2)
    assert data.shape == (3, 3)
    assert rows == ["base", "after reach-left", "after reach-right"]
    assert cols == ["reach-left", "reach-right", "reach-up-left (held-out)"]
    np.testing.assert_array_equal(data[0], [1.0, 0.5, 0.0])
    np.testing.assert_array_equal(data[1], [0.75, 1.0, 0.5])
    assert np.isnan(data[2]).all()


def test_matrix_array_defaults_and_odd_shapes():
    # Default stages: one per training task.
    assert cc.matrix_array(matrix())[0].shape == (3, 3)
    # Multitask: one stage over every task.
    data, rows, _ = cc.matrix_array(matrix(S=[[1.0, 1.0]], H=[[0.0]]), stages=1)
    assert data.shape == (2, 3) and rows == ["base", "after all tasks"]
    # More rows than announced stages (a resumed run): nothing is cut.
    data, rows, _ = cc.matrix_array(matrix(S=[[1, 1]] * 3, H=[[0]] * 3), stages=2)
    assert data.shape == (4, 3) and rows[1:] == ["after stage 1", "after stage 2", "after stage 3"]
    # Nulls and an empty base (before the base evaluation) are NaN.
    data, _, _ = cc.matrix_array(matrix(S0=(), H0=(), S=[[None, 1.0]], H=[[None]]))
    assert np.isnan(data[0]).all() and np.isnan(data[1, 0]) and data[1, 1] == 1.0
    # No held-out tasks.
    data, _, cols = cc.matrix_array({"tasks": TASKS, "held_out": [], "S0": [1, 1], "S": [], "H0": [], "H": []})
    assert data.shape == (3, 2) and cols == TASKS


def test_stage_labels_prefer_the_matrix_own_and_compute_the_rest():
    seq = matrix(S=[[0.75, 1.0]], H=[[0.5]])
    assert cc.stage_labels(seq) == ["after all tasks"]      # one stage over two tasks: multitask
    assert cc.stage_labels(seq, stages=2) == ["after reach-left", "after reach-right"]
    # The coordinator's labels (one per stage of its plan) win; stages it has no label for
    # are computed.
    assert cc.stage_labels(dict(seq, stage_labels=["reach-right"]), stages=2) == ["after reach-right"] * 2
    assert cc.stage_labels(dict(seq, stage_labels=["all tasks", "x"])) == ["after all tasks"]
    assert cc.stage_labels({"tasks": ["t"], "S": [[1.0]]}) == ["after t"]
    assert cc.stage_labels(matrix(S=[])) == []
    _, rows, _ = cc.matrix_array(dict(seq, stage_labels=["reach-left", "reach-right"]), stages=2)
    assert rows == ["base", "after reach-left", "after reach-right"]


def test_plots_draws_the_labels_of_stage_labels(tmp_path, monkeypatch):
    from crl import plots, success_matrix

    m = matrix(S=[[0.75, 1.0]], H=[[0.5]])
    seen = []
    draw = success_matrix.draw_heatmap
    monkeypatch.setattr(success_matrix, "draw_heatmap", lambda ax, mm, data, rows, cols, rotation:
                        seen.append(rows) or draw(ax, mm, data, rows, cols, rotation))
    plots.heatmap(m, str(tmp_path / "m.png"), "t")
    assert seen == [["base"] + cc.stage_labels(m)] == [["base", "after all tasks"]]
    assert (tmp_path / "m.png").stat().st_size > 0


# --------------------------------------------------------------------------- status line

def test_status_line():
    line = cc.status_line(status())
    for part in ("fixture", "train", "stage 1/2", "reach-left", "episodes 8/16", "0.50", "v3", "actors 1"):
        assert part in line, line
    assert "recent success -" in cc.status_line(status(recent_success=None))
    assert cc.status_line(None) == "no status yet"


# --------------------------------------------------------------------------- plots

def test_plot_matrix_draws_what_is_known_and_leaves_the_rest_blank():
    fig, ax = plt.subplots()
    out = cc.plot_matrix(matrix(S=[[0.75, 1.0]], H=[[0.5]], metrics=dict(NULLS, AVG=0.875)), ax=ax, stages=2)
    assert out is ax
    img = ax.get_images()[0].get_array()
    assert img.shape == (3, 3)
    assert img.mask[2].all() and not img.mask[:2].any(), "the row not done yet is masked (NaN)"
    texts = [t.get_text() for t in ax.texts]
    assert sorted(texts) == sorted(["100", "50", "0", "75", "100", "50"])
    assert [t.get_text() for t in ax.get_yticklabels()] == ["base", "after reach-left", "after reach-right"]
    assert "reach-up-left (held-out)" in [t.get_text() for t in ax.get_xticklabels()]
    assert "AVG 0.88" in ax.get_title()
    assert len(fig.axes) == 2, "a colorbar"
    # Redrawing on the same axes adds no second colorbar.
    cc.plot_matrix(matrix(S=[[1.0, 1.0], [1.0, 1.0]], H=[[0.0], [0.0]]), ax=ax, stages=2)
    assert len(fig.axes) == 2
    plt.close(fig)


def test_plot_matrix_without_a_matrix_and_on_a_new_figure():
    ax = cc.plot_matrix(None)
    assert "no success matrix yet" in [t.get_text() for t in ax.texts]
    plt.close(ax.figure)
    ax = cc.plot_matrix(matrix())                  # only the base row so far
    assert ax.get_images()[0].get_array().mask[1:].all()
    plt.close(ax.figure)


def test_plot_returns():
    fig, ax = plt.subplots()
    cc.plot_returns([update(1, 0.5), update(2, 0.75, stage=2), dict(update(3, 0.0), mean_return=None)], ax=ax)
    xs, ys = ax.lines[0].get_data()
    assert list(xs) == [1, 2] and list(ys) == [0.5, 0.75]
    plt.close(fig)
    ax = cc.plot_returns([])
    assert "no updates yet" in [t.get_text() for t in ax.texts]
    plt.close(ax.figure)


# --------------------------------------------------------------------------- Client, with a fake session

class Sample:
    def __init__(self, key, payload):
        self.key_expr = key
        self.payload = type("P", (), {"to_bytes": lambda _self: payload})()


class FakeSession:
    """Stands in for a zenoh.Session: records subscriptions, delivers samples by hand."""

    def __init__(self):
        self.subs, self.closed = [], False

    def declare_subscriber(self, key, cb):
        session = self

        class Sub:
            def undeclare(self):
                session.subs.remove(entry)

        entry = (key, cb)
        self.subs.append(entry)
        return Sub()

    def put(self, key, payload):
        import re
        for k, cb in list(self.subs):
            pat = "/".join(".*" if c == "**" else "[^/]+" if c == "*" else re.escape(c) for c in k.split("/"))
            if re.fullmatch(pat, key):
                cb(Sample(key, payload))

    def close(self):
        self.closed = True


def test_client_watch_wait_for_and_close():
    z = FakeSession()
    with cc.Client(z) as c:
        c.watch("fixture")
        assert sorted(k for k, _ in z.subs) == ["crl/fixture/metrics/**", "crl/fixture/status"]

        def feed():
            time.sleep(0.1)
            z.put("crl/fixture/status", b(status("eval", 0)))
            z.put("crl/fixture/metrics/row", b(row(0, [1.0, 1.0], [0.0])))
            z.put("crl/fixture/metrics/success_matrix", b(matrix()))
            z.put("crl/fixture/metrics/learner", b(update(1, 1.0)))
            z.put("crl/fixture/status", b(status("done", 2)))

        t = threading.Thread(target=feed)
        t.start()
        assert c.wait_for(lambda c: c.finished(), timeout=5) is True
        t.join()
        assert c.status()["phase"] == "done" and len(c.rows()) == 1 and c.matrix() == matrix()
        assert [u["version"] for u in c.updates()] == [1]
        # Accessors hand out copies.
        c.matrix()["S0"].append(9)
        assert c.matrix() == matrix()
        assert c.wait_for(lambda c: len(c.rows()) > 5, timeout=0.2) is None
        # A sample that cannot be read is dropped without raising.
        c._on_sample(object())
    assert z.closed and z.subs == []


def test_client_runs_lists_runs_heard():
    z = FakeSession()
    c = cc.Client(z)
    t = threading.Timer(0.05, lambda: z.put("crl/b/status", b(status(run="b"))))
    t.start()
    assert c.runs(timeout=0.3) == ["b"]
    assert z.subs == [], "the temporary subscription is gone"
    c.close()
    c.close()  # idempotent


@pytest.mark.parametrize("phase,done", [("train", False), ("done", True), ("stopped", True)])
def test_finished(phase, done):
    z = FakeSession()
    c = cc.Client(z).watch()
    assert c.finished() is False
    z.put("crl/f/status", b(status(phase)))
    assert c.finished() is done


def test_learning_curves_are_one_line_per_task_over_versions():
    updates = [{"version": 1, "tasks": {"a": {"success_rate": 0.25}}},
               {"version": 2, "tasks": {"a": {"success_rate": 0.5}, "b": {"success_rate": 0.0}}},
               {"version": 3, "mean_return": 1.0}]  # no per-task figures: no point
    ax = cc.plot_learning(updates)
    lines = {l.get_label(): (list(l.get_xdata()), list(l.get_ydata())) for l in ax.get_lines()}
    assert lines == {"a": ([1, 2], [0.25, 0.5]), "b": ([2], [0.0])}
    plt.close("all")


def test_latest_videos_are_the_highest_stage_on_this_host(tmp_path):
    assert cc.latest_videos(None) == [] and cc.latest_videos({"dir": str(tmp_path)}) == []
    for stage in (2, 10, 9):
        (tmp_path / "videos" / f"stage-{stage}").mkdir(parents=True)
        for t in ("b", "a"):
            (tmp_path / "videos" / f"stage-{stage}" / f"{t}-state0.mp4").write_bytes(b"")
    assert [p.relative_to(tmp_path).as_posix() for p in cc.latest_videos({"dir": str(tmp_path)})] == \
        ["videos/stage-10/a-state0.mp4", "videos/stage-10/b-state0.mp4"]


def test_the_states_plot_draws_trained_and_unseen_states_per_task_and_seeds_average(tmp_path, monkeypatch):
    """plots/states.png: a solid (trained on) and a dashed (unseen) line per training task over
    base + stages; two seeds average element-wise; a run without the split gets no such plot."""
    import json

    from crl import plots

    def run(k, trained, unseen):
        d = tmp_path / f"r{k}"
        d.mkdir()
        m = {"tasks": ["a", "b"], "held_out": [], "S0": [0.1, 0.2], "S": [[0.5, 0.2], [0.4, 0.6]], "H0": [], "H": [[], []],
             "metrics": {}, "stage_labels": ["a", "b"],
             "states": {"trained_states": [4, 4], "unseen_states": [12, 12],
                        "trained": {"S0": [0.0, 0.0], "S": trained, "metrics": {}},
                        "unseen": {"S0": [0.25, 0.5], "S": unseen, "metrics": {}}}}
        (d / "success_matrix.json").write_text(json.dumps(m))
        return str(d)

    drawn = {}
    real = plots.states
    monkeypatch.setattr(plots, "states", lambda m, path, title: (drawn.update(m=m), real(m, path, title)))
    a = run(0, [[1.0, 0.0], [0.5, 1.0]], [[0.5, 0.5], [0.5, 0.5]])
    b = run(1, [[0.0, 0.0], [0.5, 0.0]], [[0.5, 0.5], [0.5, 0.5]])
    plots.main([a, b, "--out", str(tmp_path / "agg")])
    assert drawn["m"]["states"]["trained"]["S"] == [[0.5, 0.0], [0.5, 0.5]], "the seeds' mean"
    png = tmp_path / "agg" / "plots" / "states.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    drawn.clear()
    m = json.loads((tmp_path / "r0" / "success_matrix.json").read_text())
    del m["states"]
    (tmp_path / "r0" / "success_matrix.json").write_text(json.dumps(m))
    plots.main([a])
    assert "m" not in drawn and not (tmp_path / "r0" / "plots" / "states.png").exists()
