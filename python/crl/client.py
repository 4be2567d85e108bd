"""A thin client for watching a crl run live from Python (a notebook, a script) over Zenoh.

The coordinator embeds a Zenoh router and publishes JSON under ``crl/{run}/``:

- ``status``: the latest phase, stage, episodes, actors, ... (about every 100 ms)
- ``metrics/row``: one row of the success matrix after each evaluation (stage 0 = base)
- ``metrics/success_matrix``: the whole matrix so far, after each evaluation
- ``metrics/learner``: one line per learner update (``mean_return``, ``stats``, ...)

Usage::

    from crl.client import connect, plot_matrix

    with connect("tcp/127.0.0.1:7447") as c:
        print(c.runs(timeout=2))               # e.g. ["fixture"]
        c.watch("fixture")                     # or watch() for every run
        c.wait_for(lambda c: c.matrix() is not None, timeout=60)
        plot_matrix(c.matrix(), stages=c.status()["stages"])

Everything that handles data (:class:`RunState`, :func:`parse_key`, :func:`decode`,
:func:`matrix_array`, :func:`stage_labels`, :func:`matrix_from_rows`, :func:`status_line`,
:func:`plot_matrix`, :func:`plot_returns`) is a pure function or a plain object, testable
without a network; :class:`Client` only wires Zenoh callbacks to a :class:`RunState` behind a
lock. The matrix's table and heatmap are :mod:`crl.success_matrix`'s, shared with
:mod:`crl.plots`; Zenoh is imported by :func:`connect` only.
"""
from __future__ import annotations

import copy
import json
import threading
import time
from pathlib import Path
from typing import Any, Callable

from .success_matrix import draw_heatmap, matrix_array, matrix_from_rows, stage_labels  # noqa: F401 (re-exported)
from .topics import LEARNER, MATRIX, METRICS_ALL, ROOT, ROW, STATUS

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

#: The topics (relative to ``crl/{run}/``) a :class:`RunState` keeps, as proto/src/keys.rs names them.
TOPICS = (STATUS, ROW, MATRIX, LEARNER)

#: Phases after which a run publishes nothing more.
FINAL_PHASES = ("done", "stopped")


# --------------------------------------------------------------------------- data handling

#: The first chunk of every run's keys (``crl`` of ``crl/{run}``).
_PREFIX = ROOT.split("/")[0]


def parse_key(key: str) -> tuple[str, str] | None:
    """``"crl/{run}/{topic...}"`` -> ``(run, topic)``; ``None`` for any other key."""
    parts = str(key).split("/", 2)
    if len(parts) != 3 or parts[0] != _PREFIX or not parts[1] or not parts[2]:
        return None
    return parts[1], parts[2]


def decode(payload: bytes | bytearray | memoryview | str) -> dict | None:
    """A payload's JSON object, or ``None`` if it is not UTF-8 JSON with an object at the top."""
    try:
        if not isinstance(payload, str):
            payload = bytes(payload).decode("utf-8")
        v = json.loads(payload)
    except (UnicodeDecodeError, ValueError):
        return None
    return v if isinstance(v, dict) else None


class RunState:
    """What has been heard from runs: per run, the latest status, every row (by stage), the
    latest matrix and every learner update (by version). Not thread-safe by itself (the
    :class:`Client` holds a lock around it); every method is pure data handling.

    ``run`` restricts it to one run name; ``"*"`` keeps every run apart.
    """

    def __init__(self, run: str = "*"):
        self.run = run
        self._runs: dict[str, dict[str, Any]] = {}
        self.last_run: str | None = None   # the run heard from most recently
        self.dropped = 0                   # messages that were not JSON objects

    def _slot(self, run: str) -> dict[str, Any]:
        if run not in self._runs:
            self._runs[run] = {"status": None, "rows": {}, "matrix": None, "updates": {},
                               "counts": {t: 0 for t in TOPICS}}
        return self._runs[run]

    def apply(self, key: str, payload: bytes | str) -> str | None:
        """Takes in one message; returns the topic it updated, or ``None`` if it was ignored
        (another run, another topic, not JSON)."""
        parsed = parse_key(key)
        if parsed is None:
            return None
        run, topic = parsed
        if topic not in TOPICS or (self.run != "*" and run != self.run):
            return None
        msg = decode(payload)
        if msg is None:
            self.dropped += 1
            return None
        slot = self._slot(run)
        slot["counts"][topic] += 1
        self.last_run = run
        if topic == STATUS:
            slot["status"] = msg
        elif topic == ROW:
            # A row is keyed by its stage: a re-evaluated stage (after --resume) replaces it.
            slot["rows"][int(msg.get("stage", len(slot["rows"])))] = msg
        elif topic == MATRIX:
            slot["matrix"] = msg
        elif topic == LEARNER:
            slot["updates"][int(msg.get("version", len(slot["updates"]) + 1))] = msg
        return topic

    def runs(self) -> list[str]:
        """Names of the runs heard from, sorted."""
        return sorted(self._runs)

    def _pick(self, run: str | None) -> dict[str, Any] | None:
        if run is None:
            run = self.run if self.run != "*" else self.last_run
        return self._runs.get(run) if run is not None else None

    def status(self, run: str | None = None) -> dict | None:
        """The latest status of ``run`` (default: the watched run, else the last one heard)."""
        s = self._pick(run)
        return s["status"] if s else None

    def rows(self, run: str | None = None) -> list[dict]:
        """Every row heard, in stage order."""
        s = self._pick(run)
        return [s["rows"][k] for k in sorted(s["rows"])] if s else []

    def matrix(self, run: str | None = None) -> dict | None:
        """The latest ``success_matrix`` message, or one rebuilt from the rows heard if no
        matrix message came (``None`` if neither did)."""
        s = self._pick(run)
        if not s:
            return None
        if s["matrix"] is not None:
            return s["matrix"]
        return matrix_from_rows(self.rows(run))

    def updates(self, run: str | None = None) -> list[dict]:
        """Every learner update heard, in version order."""
        s = self._pick(run)
        return [s["updates"][k] for k in sorted(s["updates"])] if s else []

    def counts(self, run: str | None = None) -> dict[str, int]:
        """How many messages of each topic were taken in."""
        s = self._pick(run)
        return dict(s["counts"]) if s else {t: 0 for t in TOPICS}


def _fmt(v, spec: str = ".2f") -> str:
    return "-" if v is None else format(v, spec)


def status_line(status: dict | None) -> str:
    """One human-readable line for a status message."""
    if not status:
        return "no status yet"
    rs = status.get("recent_success")
    return (f"[{status.get('run', '?')}] {status.get('phase', '?')} "
            f"stage {status.get('stage', '?')}/{status.get('stages', '?')}"
            + (f" {status['task']}" if status.get("task") else "")
            + f" | episodes {status.get('episodes_done', 0)}/{status.get('episodes_total', 0)}"
            f" | recent success {_fmt(rs)} | policy v{status.get('policy_version', 0)}"
            f" | actors {status.get('actors_alive', 0)} | leases {status.get('leases_out', 0)}"
            f" pending {status.get('pending', 0)} | bad frames {status.get('bad_frames', 0)}")


def plot_matrix(matrix: dict | None, ax=None, stages: int | None = None, title: str | None = None):
    """Draws the success-matrix heatmap on ``ax`` (a new figure if ``None``) and returns
    ``ax``. Rows: base, then after each stage (NaN, drawn blank, for stages not done yet);
    columns: training tasks, then held-out tasks behind a white line. ``stages``: the total
    number of stages (a status message's ``stages``), so that the matrix fills as it goes."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(6, 3.5))
    if not matrix:
        ax.set_axis_off()
        ax.text(0.5, 0.5, "no success matrix yet", ha="center", va="center", transform=ax.transAxes)
        return ax
    data, rows, cols = matrix_array(matrix, stages)
    draw_heatmap(ax, matrix, data, rows, cols, rotation=30)
    m = matrix.get("metrics") or {}
    shown_metrics = "  ".join(f"{k} {_fmt(m.get(k))}" for k in ("AVG", "NBT", "FWT", "ZS") if k in m)
    ax.set_title(title or ("success matrix" + (f"\n{shown_metrics}" if shown_metrics else "")), fontsize=9)
    return ax


def plot_returns(updates: list[dict], ax=None):
    """The learner's mean return over updates (x: policy version), coloured by stage."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(5, 3))
    xs = [u.get("version") for u in updates if u.get("mean_return") is not None]
    ys = [u["mean_return"] for u in updates if u.get("mean_return") is not None]
    stages = [u.get("stage") or 0 for u in updates if u.get("mean_return") is not None]
    ax.plot(xs, ys, color="gray", lw=0.8)
    if xs:
        ax.scatter(xs, ys, c=stages, cmap="tab10", vmin=0, vmax=9, s=18, zorder=3)
    ax.set_xlabel("learner update (policy version)")
    ax.set_ylabel("mean return")
    ax.set_title("learner mean return", fontsize=9)
    if not xs:
        ax.text(0.5, 0.5, "no updates yet", ha="center", va="center", transform=ax.transAxes)
    return ax


def plot_learning(updates: list[dict], ax=None):
    """Learning curves: each task's success rate in the learner's training rollouts over
    updates (x: policy version), from the update events' per-task figures."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(5, 3))
    curves: dict[str, tuple[list, list]] = {}
    for u in updates:
        for task, t in (u.get("tasks") or {}).items():
            xs, ys = curves.setdefault(task, ([], []))
            xs.append(u.get("version"))
            ys.append(t.get("success_rate"))
    for task, (xs, ys) in sorted(curves.items()):
        ax.plot(xs, ys, marker="o", ms=3, lw=1, label=task)
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel("learner update (policy version)")
    ax.set_ylabel("training success rate")
    ax.set_title("learning curves", fontsize=9)
    if curves:
        ax.legend(fontsize=7)
    else:
        ax.text(0.5, 0.5, "no updates yet", ha="center", va="center", transform=ax.transAxes)
    return ax


def latest_videos(status: dict | None) -> list[Path]:
    """The newest stage's evaluation videos of a run (``actors.videos_per_eval``), when its
    run directory (``status["dir"]``) is on this host; empty otherwise."""
    d = Path((status or {}).get("dir") or "") / "videos"
    stages = sorted(d.glob("stage-*"), key=lambda p: int(p.name.split("-")[1])) if d.is_dir() else []
    return sorted(stages[-1].glob("*.mp4")) if stages else []


# --------------------------------------------------------------------------- network

class Client:
    """A Zenoh client session on a coordinator's router, and what :meth:`watch` has heard.

    Callbacks run on Zenoh's threads and update a :class:`RunState` under a lock; the
    accessors return copies, safe to keep and mutate.
    """

    def __init__(self, session):
        self._z = session
        self._lock = threading.Condition(threading.RLock())
        self._state = RunState("*")
        self._gen = 0
        self._subs: list = []
        self._closed = False

    # -- subscriptions
    def _on_sample(self, sample) -> None:
        try:
            key, payload = str(sample.key_expr), sample.payload.to_bytes()
        except Exception:  # a sample we cannot read is dropped, never raised on Zenoh's thread
            return
        with self._lock:
            if self._state.apply(key, payload) is not None:
                self._gen += 1
                self._lock.notify_all()

    def watch(self, run: str = "*") -> "Client":
        """Starts keeping the latest status, every row, the latest matrix and every learner
        update of ``run`` (``"*"``: every run, kept apart). Calling it again replaces the
        previous watch and forgets what it heard. Returns ``self``."""
        self._unwatch()
        with self._lock:
            self._state = RunState(run)
            self._gen += 1
        root = ROOT.format(run=run)
        for key in (f"{root}/{STATUS}", f"{root}/{METRICS_ALL}"):
            self._subs.append(self._z.declare_subscriber(key, self._on_sample))
        return self

    def _unwatch(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        self._subs = []

    def runs(self, timeout: float = 1.0) -> list[str]:
        """Names of the runs whose status is heard within ``timeout`` seconds (plus any the
        watch has heard already), sorted. Status comes about every 100 ms while a run runs."""
        seen: set[str] = set()
        lock = threading.Lock()

        def cb(sample):
            p = parse_key(str(sample.key_expr))
            if p:
                with lock:
                    seen.add(p[0])

        sub = self._z.declare_subscriber(f"{ROOT.format(run='*')}/{STATUS}", cb)
        try:
            time.sleep(timeout)
        finally:
            sub.undeclare()
        with self._lock:
            seen.update(self._state.runs())
        return sorted(seen)

    # -- what was heard
    def status(self, run: str | None = None) -> dict | None:
        """The latest status message (``run``: default the watched run, else the last heard)."""
        with self._lock:
            return copy.deepcopy(self._state.status(run))

    def rows(self, run: str | None = None) -> list[dict]:
        """Every ``metrics/row`` event heard, in stage order."""
        with self._lock:
            return copy.deepcopy(self._state.rows(run))

    def matrix(self, run: str | None = None) -> dict | None:
        """The latest success matrix (rebuilt from rows if no matrix message was heard)."""
        with self._lock:
            return copy.deepcopy(self._state.matrix(run))

    def updates(self, run: str | None = None) -> list[dict]:
        """Every learner update heard, in version order."""
        with self._lock:
            return copy.deepcopy(self._state.updates(run))

    def counts(self, run: str | None = None) -> dict[str, int]:
        """How many messages of each topic were heard."""
        with self._lock:
            return self._state.counts(run)

    def finished(self, run: str | None = None) -> bool:
        """Whether the run's latest status says it is done or stopped."""
        s = self.status(run)
        return bool(s) and s.get("phase") in FINAL_PHASES

    def wait_for(self, predicate: Callable[["Client"], Any], timeout: float) -> Any:
        """Waits until ``predicate(self)`` is truthy (checked now and after each message) and
        returns its value, or returns ``None`` after ``timeout`` seconds."""
        end = time.monotonic() + timeout
        while True:
            with self._lock:
                gen = self._gen
            v = predicate(self)
            if v:
                return v
            with self._lock:
                while self._gen == gen:
                    left = end - time.monotonic()
                    if left <= 0:
                        return None
                    self._lock.wait(left)

    # -- lifetime
    def close(self) -> None:
        """Undeclares the subscriptions and closes the session (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._unwatch()
        try:
            self._z.close()
        except Exception:
            pass

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def zenoh_config(endpoint: str, certs: str | None = None, identity: str = "watcher"):
    """The Zenoh config of a client of the router at ``endpoint``, multicast scouting off.
    With ``certs`` (a secured run's directory from ``coordinator gen-certs``, holding
    ``ca.pem`` and ``{identity}.pem``/``.key``) the link is mutual TLS and the router grants
    the identity's role: a ``watcher`` reads the run's topics and says nothing."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if certs is not None:
        d = Path(certs)
        for f in ("ca.pem", f"{identity}.pem", f"{identity}.key"):
            if not (d / f).is_file():
                raise FileNotFoundError(f"{d / f} is missing: copy it from the coordinator's "
                                        f"`coordinator gen-certs` directory")
        conf.insert_json5("transport/link/protocols", '["tls"]')
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(d / "ca.pem")))
        conf.insert_json5("transport/link/tls/connect_certificate", json.dumps(str(d / f"{identity}.pem")))
        conf.insert_json5("transport/link/tls/connect_private_key", json.dumps(str(d / f"{identity}.key")))
        conf.insert_json5("transport/link/tls/enable_mtls", "true")
    return conf


def connect(endpoint: str = DEFAULT_ENDPOINT, timeout: float = 10.0, certs: str | None = None) -> Client:
    """A :class:`Client` connected as a Zenoh client to the router at ``endpoint`` (the
    coordinator's ``--listen``; ``tls/HOST:7447`` with ``certs`` for a secured run, see
    :func:`zenoh_config`). Retries for up to ``timeout`` seconds, so a notebook may be
    started just before the coordinator; multicast scouting is off."""
    import zenoh

    conf = zenoh_config(endpoint, certs)
    end = time.monotonic() + timeout
    while True:
        try:
            return Client(zenoh.open(conf))
        except Exception as e:  # zenoh.ZError: no router there (yet)
            if time.monotonic() >= end:
                raise ConnectionError(f"no Zenoh router at {endpoint} after {timeout} s: {e}") from e
            time.sleep(0.25)
