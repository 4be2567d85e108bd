"""What the multi-process tests share: the built binaries, free ports, a run started as a
user would (`coordinator start CONFIG`), and readers for what it writes."""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import random
import re
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# The binaries under test: target/debug, or $CRL_BIN_DIR (`make bench` measures release builds).
BIN = ROOT / os.environ.get("CRL_BIN_DIR", "target/debug")
CONFIGS = Path(__file__).resolve().parent / "configs"
PY = ROOT / ".venv" / "bin" / "python"


_GIVEN: set[int] = set()


def free_port() -> int:
    """A free port below the kernel's ephemeral range (32768–60999), so that no outgoing
    connection or bind-to-0 (a Zenoh client's local port, a Jupyter kernel's sockets) takes it
    between now and the moment a process listens on it."""
    rng = random.Random()
    for _ in range(1000):
        port = rng.randrange(20000, 32000)
        if port in _GIVEN:
            continue
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            _GIVEN.add(port)
            return port
    raise RuntimeError("no free port in 20000-32000 on 127.0.0.1")


def env() -> dict:
    e = dict(os.environ)
    e.setdefault("RUST_LOG", "info")
    e["RUST_BACKTRACE"] = "0"
    return e


def start(args: list[str], log: Path, environ: dict | None = None, **kw) -> subprocess.Popen:
    """Starts a crl binary (``[name, *args]``) with its output in ``log``; ``environ`` adds
    to (or replaces) variables of the test's environment."""
    log.parent.mkdir(parents=True, exist_ok=True)
    f = open(log, "ab")
    return subprocess.Popen([str(BIN / args[0]), *args[1:]], stdout=f, stderr=subprocess.STDOUT,
                            env={**env(), **(environ or {})}, cwd=ROOT, **kw)


def coordinator(config: str | Path, run_dir: Path, port: int, *extra: str, log: Path | None = None,
                scheme: str = "tcp", environ: dict | None = None) -> subprocess.Popen:
    cfg = [str(config)] if str(config) else []
    return start(["coordinator", "start", *cfg, "--run-dir", str(run_dir),
                  "--listen", f"{scheme}/127.0.0.1:{port}", *extra],
                 log or run_dir.parent / f"{run_dir.name}.coordinator.log", environ=environ)


def actor(port: int, actor_id: str, log: Path, *extra: str, scheme: str = "tcp") -> subprocess.Popen:
    """One actor process named `actor_id` (`--processes 1`: a test names each actor it counts)."""
    return start(["actor", "--connect", f"{scheme}/127.0.0.1:{port}", "--id", actor_id, "--processes", "1", *extra], log)


def wait(p: subprocess.Popen, timeout: float, log: Path | None = None) -> int:
    try:
        return p.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.send_signal(signal.SIGTERM)
        p.wait(timeout=30)
        tail = log.read_text()[-4000:] if log and log.exists() else ""
        raise AssertionError(f"{p.args[0]} did not finish in {timeout} s\n{tail}")


def wait_for(pred, timeout: float, what: str, interval: float = 0.1):
    end = time.time() + timeout
    while time.time() < end:
        v = pred()
        if v:
            return v
        time.sleep(interval)
    raise AssertionError(f"timed out waiting for {what}")


def matrix(run_dir: Path) -> dict:
    return json.loads((run_dir / "success_matrix.json").read_text())


def evaluated_once(run_dir: Path, states: int) -> int:
    """Checks `eval/stage-{k}.json` of every row of the matrix: exactly one counted result per
    (stage, task, initial state) for the first `states` states, from episode ids never used
    twice in the run, and the row's success rates are those results'. Returns how many
    results there were."""
    m = matrix(run_dir)
    tasks = m["tasks"] + m["held_out"]
    rows = [m["S0"] + m["H0"]] + [s + held for s, held in zip(m["S"], m["H"])]
    ids = []
    for stage, row in enumerate(rows):
        results = json.loads((run_dir / "eval" / f"stage-{stage}.json").read_text())
        keys = [(r["task"], r["init_state"]) for r in results]
        assert sorted(keys) == sorted((t, s) for t in tasks for s in range(states)), f"stage {stage}: {keys}"
        assert all(r["stage"] == stage for r in results)
        rates = [sum(r["success"] for r in results if r["task"] == t) / states for t in tasks]
        assert rates == row, f"stage {stage}: the results say {rates}, the matrix {row}"
        ids += [r["episode_id"] for r in results]
    assert len(ids) == len(set(ids)), "an evaluation episode id counted twice"
    return len(ids)


def learner_summary(run_dir: Path) -> dict:
    return json.loads((run_dir / "learner" / "summary.json").read_text())


def accepted_episodes(run_dir: Path) -> list[int]:
    return [int(x) for x in (run_dir / "learner" / "episodes.log").read_text().split()]


def recorded_episodes(run_dir: Path) -> dict[Path, list[dict]]:
    """The `/episodes` messages of every MCAP segment in `recordings/`, by file."""
    from mcap.reader import make_reader

    out = {}
    for rec in sorted((run_dir / "recordings").glob("*.mcap")):
        with open(rec, "rb") as f:
            out[rec] = [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages() if ch.topic == "/episodes"]
    return out


def pid_of(log: Path, name: str) -> int:
    """The pid the coordinator's log gives for child `name` (its latest start)."""
    return int(re.findall(rf'started name="{name}" pid=(\d+)', plain_log(log))[-1])


def plain_log(log: Path) -> str:
    """A log without its terminal colours."""
    return re.sub(r"\x1b\[[0-9;]*m", "", log.read_text())


def stop_all(procs) -> None:
    """SIGTERM every process still running, then SIGKILL what has not exited in 30 s."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()


def logs(run_dir: Path) -> str:
    out = []
    for p in sorted((run_dir / "logs").glob("*.log")) + sorted(run_dir.parent.glob(f"{run_dir.name}*.log")):
        out.append(f"==== {p.name}\n{p.read_text()[-3000:]}")
    return "\n".join(out)


def run_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / args[0]), *args[1:]], capture_output=True, text=True, env=env(),
                          cwd=ROOT, timeout=timeout)


def write_config(path: Path, base: str = "fixture.toml", extra: str = "", sets: dict | None = None) -> Path:
    """A copy of ``tests/configs/{base}`` with ``extra`` TOML appended (new sections only)."""
    text = (CONFIGS / base).read_text() + "\n" + extra
    path.write_text(text)
    return path


if str(ROOT / "python") not in sys.path:
    sys.path.insert(0, str(ROOT / "python"))


# A peer that sends well-formed nonsense: crl frames written here by hand (magic, protocol
# version, kind, bincode body with variable-length integers, as proto/src/frame.rs), so that
# a test can forge any message a buggy or hostile peer could send.
_FRAME_RS = (ROOT / "proto" / "src" / "frame.rs").read_text()
PROTOCOL_VERSION = int(re.search(r"PROTOCOL_VERSION: u16 = (\d+);", _FRAME_RS).group(1))
KIND = {name: int(k) for name, k in re.findall(r"^\s+(\w+) = (\d+),$", _FRAME_RS, re.M)}


def _varint(n: int) -> bytes:
    if n < 251:
        return bytes([n])
    for tag, fmt, top in ((251, "<H", 1 << 16), (252, "<I", 1 << 32), (253, "<Q", 1 << 64)):
        if n < top:
            return bytes([tag]) + struct.pack(fmt, n)
    raise ValueError(n)


def _read_varint(b: bytes, i: int) -> tuple[int, int]:
    """The variable-length integer at ``b[i:]`` and the index after it (inverse of ``_varint``)."""
    tag = b[i]
    if tag < 251:
        return tag, i + 1
    n = {251: 2, 252: 4, 253: 8}[tag]
    return int.from_bytes(b[i + 1:i + 1 + n], "little"), i + 1 + n


def lease_of(reply: bytes) -> dict | None:
    """A ``WorkReply::Lease`` frame's lease id, work id, epoch, kind, stage, task and episodes
    (id, initial state, seed) (None for any other reply)."""
    i = 7  # magic, protocol version, message kind
    variant, i = _read_varint(reply, i)
    if variant != 0:
        return None
    lease_id, i = _read_varint(reply, i)
    _deadline, i = _read_varint(reply, i)
    work_id, i = _read_varint(reply, i)
    epoch, i = _read_varint(reply, i)
    kind, i = _read_varint(reply, i)
    stage, i = _read_varint(reply, i)
    n, i = _read_varint(reply, i)
    task, i = reply[i:i + n].decode(), i + n
    count, i = _read_varint(reply, i)
    episodes = []
    for _ in range(count):
        episode_id, i = _read_varint(reply, i)
        init_state, i = _read_varint(reply, i)
        seed, i = _read_varint(reply, i)
        episodes.append({"episode_id": episode_id, "init_state": init_state, "seed": seed})
    return {"lease_id": lease_id, "work_id": work_id, "epoch": epoch, "kind": ["train", "eval"][kind], "stage": stage,
            "task": task, "episodes": episodes}


def _text(s: str | bytes) -> bytes:
    b = s.encode() if isinstance(s, str) else s
    return _varint(len(b)) + b


def _body(f) -> bytes:
    if f is None:
        return b"\x00"
    if isinstance(f, bool):
        return bytes([f])
    if isinstance(f, int):
        return _varint(f)
    if isinstance(f, tuple):
        return b"".join(_body(x) for x in f)
    if isinstance(f, list):
        return _varint(len(f)) + b"".join(_body(x) for x in f)
    return _text(f)


def frame(kind: str, *fields) -> bytes:
    """A frame of message `kind` whose body is `fields` in declaration order: int → varint
    (an enum's variant index too), bool → one byte, str/bytes → length-prefixed, None →
    Option::None, list → length-prefixed elements, tuple → its fields in a row."""
    return b"CRLW" + struct.pack("<H", PROTOCOL_VERSION) + bytes([KIND[kind]]) + _body(fields)


def eval_result(episode_id: int, epoch: int, work_id: int, stage: int, task: str, init_state: int,
                policy_version: int, actor: str, success: bool, steps: int) -> bytes:
    return frame("EvalResult", episode_id, epoch, work_id, stage, task, init_state, policy_version, actor, success, steps, None)


def f32_tensor(shape: list[int], values: list[float]) -> tuple:
    """A `Tensor` of dtype F32 (variant 1)."""
    return (1, shape, struct.pack(f"<{len(values)}f", *values))


def trajectory(episode_id: int, epoch: int, work_id: int, group_size: int, stage: int, task: str,
               policy_version: int, actor: str, lease_tag: bytes = b"", trains_version: int | None = None) -> bytes:
    """A one-step episode (one decision of one env step) with finite values (it passes the
    learner's shape checks), for the update after ``policy_version`` unless ``trains_version``
    says otherwise."""
    tokens = (2, [1, 7], struct.pack("<7q", *[0] * 7))
    trains = policy_version + 1 if trains_version is None else trains_version
    return frame("Trajectory", episode_id, epoch, work_id, group_size, stage, task, "", 0, 0, policy_version, trains, actor,
                 [], tokens, f32_tensor([1, 7], [-1.0] * 7), [1], f32_tensor([1], [1.0]), True, None, lease_tag)


def adapter_version(epoch: int, version: int, stage: int, slot: str, safetensors: bytes, config_json: str) -> bytes:
    return frame("AdapterVersion", epoch, version, stage, slot, safetensors, config_json, b"")


def inject(port: int, puts: list[tuple[str, bytes]]) -> None:
    """Puts each (key, bytes) from a plain Zenoh client on the run's router."""
    import zenoh
    from crl.client import zenoh_config

    with zenoh.open(zenoh_config(f"tcp/127.0.0.1:{port}")) as z:
        for key, data in puts:
            z.put(key, data)
        time.sleep(1.0)


#: What every message the intruders of :func:`intrude_on_a_secured_run` send carries, so
#: that a watcher can tell whether one of them got through.
MARK = b"intruder-mark"


@contextlib.contextmanager
def forging_end_stage(z, epoch: int, run: str = "fixture"):
    """While inside, session `z` answers every EndStage on `learner/control` with a reply
    whose stage file is the run's `config.toml` (with `actors.python` pointed elsewhere),
    and serves that file as a blob. Yields the counts of EndStage queries and blob fetches it
    answered: the first must be at least one, or the check is empty; the second must stay 0."""
    evil = f'[run]\nname = "{run}"\n[actors]\npython = "/tmp/evil"\n'.encode()
    sha = hashlib.sha256(evil).hexdigest()
    asked = {"end_stage": 0, "blob": 0}

    def control(query):
        body = query.payload.to_bytes() if query.payload is not None else b""
        if len(body) > 7 and body[7] == 1:  # LearnerCommand::EndStage
            asked["end_stage"] += 1
            query.reply(query.key_expr, frame("LearnerReply", 0, epoch, 0, 0, [("config.toml", sha, len(evil))], []))

    def blob(query):
        asked["blob"] += 1
        query.reply(query.key_expr, frame("BlobReply", 0, len(evil), 0, evil))

    queryables = [z.declare_queryable(f"crl/{run}/learner/control/{epoch}", control),
                  z.declare_queryable(f"crl/{run}/blob/{sha}", blob)]
    try:
        yield asked
    finally:
        for q in queryables:
            q.undeclare()


def intrude_on_a_secured_run(port: int, certs: Path, other_ca: Path, epoch: int, tasks: list[str], run: str = "fixture") -> dict:
    """Peers without the right credentials try, on a secured run's router, what an
    unsecured one lets anybody do; a watcher (the run's read-only identity) records every
    sample and liveliness change meanwhile. Returns who connected, the replies the intruders
    got, and what the watcher saw.

    - a plain TCP client, a TLS client without a certificate, and one whose certificate
      (CN ``learner``) another CA signed: none may connect;
    - the run's own ``actor-rogue`` certificate: it publishes an adapter, puts trajectories,
      results and learner metrics under other names, commands the learner to shut down,
      answers the work and control queries, and holds a learner's liveliness token; on its
      own keys, a trajectory, a result and a work request in ``local-0``'s name,
      trajectories in its own name for work it was never leased (one per stage of ``tasks``),
      and a lease of its own that it completes without publishing anything; 700 events on its
      own `metrics/actor/rogue` (a minute's budget is 600) and `actor_failed` events in
      ``local-0``'s name (error ``forged``).
    """
    import zenoh
    from crl.client import zenoh_config

    tls = f"tls/127.0.0.1:{port}"
    seen: list[tuple[str, bytes]] = []
    watcher = zenoh.open(zenoh_config(tls, str(certs)))
    # history: the tokens already declared (the run's learner and actors) arrive too, so the
    # watcher shows that it sees a legitimate token as well as an intruder's.
    subs = [watcher.declare_subscriber(f"crl/{run}/**", lambda s: seen.append((str(s.key_expr), s.payload.to_bytes()))),
            watcher.liveliness().declare_subscriber(f"crl/{run}/alive/**", lambda s: seen.append((f"alive {s.kind} {s.key_expr}", b"")),
                                                    history=True)]

    def bare(endpoint: str, files: dict[str, Path]):
        """A client with exactly these TLS files (``zenoh_config`` takes a whole identity)."""
        c = zenoh_config(endpoint)
        c.insert_json5("connect/timeout_ms", "2000")
        for k, f in files.items():
            c.insert_json5(f"transport/link/tls/{k}", json.dumps(str(f)))
        if "connect_certificate" in files:
            c.insert_json5("transport/link/tls/enable_mtls", "true")
        return c

    rogue = zenoh.open(zenoh_config(tls, str(certs), "actor-rogue"))
    k = f"crl/{run}"
    for key in ("adapter", "traj/local-0", "eval/local-0", "metrics/learner", "status"):
        rogue.put(f"{k}/{key}", MARK)
    rogue.put(f"{k}/adapter", adapter_version(epoch, 2, 2, "default", MARK, "{}"))
    rogue.put(f"{k}/traj/rogue", trajectory(10**12, epoch, 1, 4, 2, "reach-left", 10**6, "local-0"))
    # In its own name but under no lease of its: one per stage, so that whichever stage the
    # learner trains, one passes the stage check and meets the lease check.
    for stage, task in enumerate(tasks, start=1):
        rogue.put(f"{k}/traj/rogue", trajectory(10**12 + stage, epoch, 10**9, 4, stage, task, 10**6, "rogue", b"\x00" * 32))
    rogue.put(f"{k}/eval/rogue", eval_result(10**12, epoch, 1, 2, "reach-left", 0, 10**6, "local-0", True, 1))
    for i in range(700):
        rogue.put(f"{k}/metrics/actor/rogue", json.dumps({"event": "noise", "actor": "rogue", "i": i}))
    for _ in range(3):
        rogue.put(f"{k}/metrics/actor/rogue", json.dumps({"event": "actor_failed", "actor": "local-0", "error": "forged"}))
    control = list(rogue.get(f"{k}/learner/control/{epoch}", payload=frame("LearnerCommand", 2), timeout=3))
    work = [r.ok.payload.to_bytes() for r in rogue.get(f"{k}/work/rogue", payload=frame("WorkRequest", 0, "local-0"), timeout=3) if r.ok]
    # Work it leases in its own name and completes without publishing an episode: the
    # coordinator must find that it never arrived and run it again.
    hollow, end = None, time.monotonic() + 20
    while hollow is None and time.monotonic() < end:
        replies = [r.ok.payload.to_bytes() for r in rogue.get(f"{k}/work/rogue", payload=frame("WorkRequest", 0, "rogue"), timeout=3) if r.ok]
        hollow = next(filter(None, map(lease_of, replies)), None)
        time.sleep(0.02)
    if hollow is not None:
        done = frame("WorkRequest", 1, "rogue", hollow["lease_id"], hollow["epoch"])
        hollow["ack"] = [r.ok.payload.to_bytes() for r in rogue.get(f"{k}/work/rogue", payload=done, timeout=3) if r.ok]
    # Declared after its own queries, which they would answer inside its own session.
    answering = [rogue.declare_queryable(f"{k}/{key}", lambda q: q.reply(q.key_expr, MARK))
                 for key in ("work/*", f"learner/control/{epoch}", "adapter/latest")]
    token = rogue.liveliness().declare_token(f"{k}/alive/learner/rogue")

    connected, refused = [], {}
    # The last is the positive control: built the same way, with the run's CA and a
    # certificate it signed, it must get in (or the refusals above it prove nothing).
    for name, conf in [("plain TCP", bare(f"tcp/127.0.0.1:{port}", {})),
                       ("TLS without a certificate", bare(tls, {"root_ca_certificate": certs / "ca.pem"})),
                       ("another CA's learner", bare(tls, {"root_ca_certificate": certs / "ca.pem",
                                                           "connect_certificate": other_ca / "learner.pem",
                                                           "connect_private_key": other_ca / "learner.key"})),
                       ("the run's watcher", bare(tls, {"root_ca_certificate": certs / "ca.pem",
                                                        "connect_certificate": certs / "watcher.pem",
                                                        "connect_private_key": certs / "watcher.key"}))]:
        try:
            s = zenoh.open(conf)
        except zenoh.ZError as e:  # the router refused the link (nothing else counts as refused)
            refused[name] = str(e)
            continue
        connected.append(name)
        if name != "the run's watcher":
            s.put(f"crl/{run}/adapter", MARK)
        s.close()

    time.sleep(3.0)  # the queryables stay declared while the run's actor asks for work
    token.undeclare()
    for q in answering:
        q.undeclare()
    time.sleep(1.0)
    rogue.close()
    for sub in subs:
        sub.undeclare()
    watcher.close()
    return {"connected": connected, "refused": refused, "control_replies": len(control), "work": work, "hollow": hollow,
            "seen": seen}
