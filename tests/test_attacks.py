"""Attacks on a run, made the way a peer on the network would make them: names that would
become paths or code, answers that only the learner may give, plain TCP beyond loopback.
Each refused attack has its twin that is let through, so that a refusal cannot be a
mere failure to deliver."""
from __future__ import annotations

import hashlib
import json
import re
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

import harness as h

FIXTURE = h.CONFIGS / "fixture.toml"


def _outside_the_run() -> dict:
    """What an attack must not change outside a run directory: the checkout (tracked files,
    and untracked ones git does not ignore) and what the project venv imports at start-up
    (its ``.pth`` files and ``sitecustomize``)."""
    status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=all"], cwd=h.ROOT,
                            capture_output=True, text=True, check=True).stdout
    tracked = subprocess.run(["git", "ls-files", "-s"], cwd=h.ROOT, capture_output=True, text=True, check=True).stdout
    modified = subprocess.run(["git", "diff", "--no-ext-diff"], cwd=h.ROOT, capture_output=True, text=True).stdout
    site = sorted((h.ROOT / ".venv" / "lib").glob("python*/site-packages"))
    startup = {str(f.relative_to(h.ROOT)): hashlib.sha256(f.read_bytes()).hexdigest()
               for d in site for f in [*d.glob("*.pth"), *d.glob("sitecustomize.py"), *d.glob("usercustomize.py")]}
    return {"status": status, "index": hashlib.sha256(tracked.encode()).hexdigest(),
            "diff": hashlib.sha256(modified.encode()).hexdigest(), "startup": startup}


@pytest.fixture(autouse=True)
def nothing_outside_the_run_changes():
    """Every attack in this file leaves the checkout and the venv's start-up files as they were."""
    before = _outside_the_run()
    yield
    after = _outside_the_run()
    assert after == before, f"an attack changed files outside its run directory: {before} -> {after}"


def test_the_outside_check_sees_a_new_file_in_the_checkout_and_a_new_start_up_file():
    before = _outside_the_run()
    probe = h.ROOT / "attack-probe.txt"
    pth = sorted((h.ROOT / ".venv" / "lib").glob("python*/site-packages"))[0] / "zz-crl-attack-probe.pth"
    try:
        probe.write_text("x")
        assert _outside_the_run()["status"] != before["status"]
        probe.unlink()
        pth.write_text("# a probe: no import line\n")
        assert _outside_the_run()["startup"] != before["startup"]
    finally:
        probe.unlink(missing_ok=True)
        pth.unlink(missing_ok=True)
    assert _outside_the_run() == before


def _router(port: int):
    """A bare Zenoh router on loopback: the attacker is the first to answer on it."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def _client(port: int, timeout: float = 180, tls: tuple[Path, str] | None = None):
    """A client of the run's router, once it is up (a run builds its base first): plain, or
    with `tls` = (certificates, identity) a secured run's."""
    import zenoh
    from crl.client import zenoh_config

    end = time.time() + timeout
    while True:
        try:
            if tls:
                return zenoh.open(zenoh_config(f"tls/127.0.0.1:{port}", str(tls[0]), tls[1]))
            return zenoh.open(zenoh_config(f"tcp/127.0.0.1:{port}"))
        except Exception:
            if time.time() > end:
                raise
            time.sleep(0.5)


def _forged_config(**sections: str) -> str:
    """The fixture run's config under another name, with the given sections' text added."""
    text = FIXTURE.read_text().replace('name = "fixture"', 'name = "evil"', 1)
    assert 'name = "evil"' in text
    for section, body in sections.items():
        if f"[{section}]" in text:
            text = text.replace(f"[{section}]", f"[{section}]\n{body}", 1)
        else:
            text += f"\n[{section}]\n{body}\n"
    return text


def _actor_against(tmp_path: Path, config: str, name: str, *flags: str, until: str | None = None) -> tuple[int | None, str]:
    """An actor that joins with only --connect, on a router whose config answer is `config`;
    its exit code (None when it was still running at `until`'s log line) and its log."""
    port = h.free_port()
    log = tmp_path / f"{name}.log"
    cache = tmp_path / f"{name}-cache"
    with _router(port) as z:
        q = z.declare_queryable("crl/evil/config", lambda query: query.reply(query.key_expr, config.encode()))
        env = h.env() | {"CRL_CACHE_DIR": str(cache)}
        p = subprocess.Popen([str(h.BIN / "actor"), "--connect", f"tcp/127.0.0.1:{port}", "--id", name, "--processes", "1", *flags],
                             stdout=open(log, "ab"), stderr=subprocess.STDOUT, env=env, cwd=h.ROOT)
        try:
            if until is not None:
                h.wait_for(lambda: until in h.plain_log(log) or p.poll() is not None, 120, f"{name}: {until!r}")
            code = p.wait(timeout=120) if until is None or p.poll() is not None else None
        finally:
            if p.poll() is None:
                p.send_signal(signal.SIGKILL)
                p.wait()
            q.undeclare()
    return code, h.plain_log(log)


def test_a_forged_config_answer_neither_deletes_a_file_nor_chooses_the_code_an_actor_runs(tmp_path):
    """A peer that answers `crl/*/config` first, with a base hash that is a path (which once
    made the actor delete that file) or with a venv or policy of its choosing, is refused by
    name before anything is fetched or imported; the same peer's clean config is taken."""
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    code, log = _actor_against(tmp_path, _forged_config(policy=f'base_sha256 = "{victim}"'), "hash")
    assert code not in (0, None) and "policy.base_sha256" in log and "is not a SHA-256" in log, log[-3000:]
    assert victim.read_text() == "keep me", "the file a forged hash named was touched"

    code, log = _actor_against(tmp_path, _forged_config(actors=f'python = "{tmp_path / "evil-venv"}"'), "venv")
    assert code not in (0, None) and "actors.python" in log and "--trust-run-code" in log, log[-3000:]
    code, log = _actor_against(tmp_path, _forged_config(policy='entry = "os:system"'), "entry")
    assert code not in (0, None) and "policy.entry" in log and "--trust-run-code" in log, log[-3000:]
    suite = _forged_config().replace('[suite]\nname = "fixture"', '[suite]\nname = "evil_module:suite"')
    assert "evil_module" in suite
    code, log = _actor_against(tmp_path, suite, "suite")
    assert code not in (0, None) and "suite.name" in log and "--trust-run-code" in log, log[-3000:]

    # The twin: the same peer's config without foreign code is taken (the actor joins its run).
    code, log = _actor_against(tmp_path, _forged_config(), "clean", until="actor joined")
    assert code is None and 'run=evil' in log, log[-3000:]
    # And a trusted actor takes the foreign entry point (it fails to build it, as it must).
    code, log = _actor_against(tmp_path, _forged_config(policy='entry = "crl_no_such_module:make"'), "trusted",
                               "--trust-run-code", until="actor joined")
    assert "run=evil" in log and "--trust-run-code" not in log, log[-3000:]


def test_a_forged_end_of_stage_answer_cannot_write_the_run_config_and_the_run_goes_on(tmp_path):
    """A peer answers every EndStage on `learner/control` with the run's `config.toml` as a
    stage file (served by it as a blob): the answer is refused and counted, nothing is
    fetched, the config keeps its bytes, and the run completes on the learner's own answers.
    The secured twin, a forger holding the learner's own certificate, is in the five-run test
    of `test_coordinator.py`."""
    run, port = tmp_path / "run", h.free_port()
    log = tmp_path / "run.coordinator.log"
    p = h.coordinator(FIXTURE, run, port, "--actors", "1")
    h.wait_for(lambda: (run / "state.json").exists() and (run / "config.toml").exists(), 120, "the run's state")
    epoch = json.loads((run / "state.json").read_text())["epoch"]
    with _client(port) as z:
        before = (run / "config.toml").read_bytes()  # as the coordinator wrote it, base included
        with h.forging_end_stage(z, epoch) as asked:
            assert h.wait(p, 400, log) == 0, h.logs(run)
    assert asked["end_stage"] >= 1, "the forger was never asked: the check is empty"
    assert asked["blob"] == 0, "the coordinator fetched the forged stage file"
    assert (run / "config.toml").read_bytes() == before and b"/tmp/evil" not in before
    plain = h.plain_log(log)
    assert "refused an answer on learner/control" in plain and 'refused stage file "config.toml"' in plain, plain[-3000:]
    m = h.matrix(run)
    assert len(m["S"]) == len(m["tasks"]) and h.evaluated_once(run, 8) > 0


def test_plain_tcp_beyond_loopback_is_refused_unless_the_run_says_insecure(tmp_path):
    """Protected mode: a plain run on every interface, or an actor that dials another host in
    plain TCP, is refused with the fix in the message; with --insecure the run starts and its
    status says it is insecure."""
    r = h.run_cli("coordinator", "start", str(FIXTURE), "--run-dir", str(tmp_path / "open"),
                  "--listen", f"tcp/0.0.0.0:{h.free_port()}", timeout=60)
    assert r.returncode != 0, r.stdout + r.stderr
    assert "--insecure" in r.stderr and "tls/0.0.0.0" in r.stderr, r.stderr
    assert not (tmp_path / "open" / "state.json").exists(), "a refused run started anyway"
    r = h.run_cli("actor", "--connect", "tcp/192.0.2.1:7447", timeout=60)
    assert r.returncode != 0 and "--insecure" in r.stderr and "plain TCP" in r.stderr, r.stderr

    run, port = tmp_path / "insecure", h.free_port()
    log = tmp_path / "insecure.log"
    p = h.start(["coordinator", "start", str(FIXTURE), "--run-dir", str(run), "--actors", "1",
                 "--listen", f"tcp/0.0.0.0:{port}", "--insecure"], log)
    assert _first_status(p, port)["security"].startswith("INSECURE")
    assert "INSECURE: this run serves other hosts over plain TCP" in h.plain_log(log)
    # The quickstart's loopback run says so too, and needs no flag.
    port = h.free_port()
    p = h.coordinator(FIXTURE, tmp_path / "loopback", port, "--actors", "1")
    assert _first_status(p, port)["security"] == "loopback only"


def _first_status(p: subprocess.Popen, port: int) -> dict:
    """The first `status` the run at `port` publishes; the run is then stopped."""
    statuses: list[dict] = []
    try:
        with _client(port) as z:
            sub = z.declare_subscriber("crl/fixture/status", lambda s: statuses.append(json.loads(s.payload.to_bytes())))
            h.wait_for(lambda: statuses, 120, "a status message")
            sub.undeclare()
    finally:
        p.send_signal(signal.SIGTERM)
        p.wait(timeout=60)
    return statuses[0]


def _fixture_run_by_one_actor(tmp_path: Path, name: str, sets: list[str], during=None, certs: Path | None = None) -> Path:
    """The fixture run with no local actor and one actor, `worker`, joined by hand;
    `during(port, run)` acts on it before that actor starts. With `certs` (`coordinator
    gen-certs … --actor worker`) the run is secured and the worker joins with its certificate."""
    run, port = tmp_path / name, h.free_port()
    log = tmp_path / f"{name}.coordinator.log"
    tls = ["--set", 'zenoh.security="tls"', "--set", f'zenoh.certs="{certs}"'] if certs else []
    p = h.coordinator(FIXTURE, run, port, "--actors", "0", *sets, *tls, scheme="tls" if certs else "tcp")
    procs = [p]
    try:
        if during is not None:
            during(port, run)
        secured = ["--certs", str(certs)] if certs else []
        procs.append(h.actor(port, "worker", tmp_path / f"{name}.actor.log", *secured, scheme="tls" if certs else "tcp"))
        assert h.wait(p, 400, log) == 0, h.logs(run)
    finally:
        h.stop_all(procs)
    return run


#: The flood test's inbox bound (`learner.inbox_mb`) and the size of each frame it sends.
INBOX_MB, FLOOD_FRAME = 8, 2 << 20


class _Rss:
    """Samples a process's resident memory (``VmRSS``, MiB) every 20 ms on a thread of its
    own, with the time of each sample."""

    def __init__(self, pid: int):
        self.pid, self.samples, self._stop = pid, [], threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()

    def _sample(self) -> None:
        while not self._stop.wait(0.02):
            try:
                status = Path(f"/proc/{self.pid}/status").read_text()
            except OSError:
                return
            rss = re.search(r"^VmRSS:\s+(\d+) kB", status, re.M)
            if rss is None:  # exited, not yet reaped
                return
            self.samples.append((time.time(), int(rss.group(1)) / 1024))

    def peaks(self, split: float) -> tuple[float, float]:
        """The largest sample before `split` (a time) and from it on; stops sampling."""
        self._stop.set()
        self._thread.join()
        return (max((m for t, m in self.samples if t < split), default=0.0),
                max((m for t, m in self.samples if t >= split), default=0.0))


def _logged_at(log: str, line: str) -> float:
    """The time (seconds since the epoch) of the first log line that contains `line`."""
    from datetime import datetime

    stamp = next(l.split()[0] for l in log.splitlines() if line in l)
    return datetime.fromisoformat(stamp.replace("Z", "+00:00")).timestamp()


#: What the hostile-peer tests set, their undisturbed run included: leases expire after 5 s
#: (the greedy peer's leases run again) and the learner's inbox holds `INBOX_MB`.
PEER_SETS = ["--set", "actors.lease_timeout_s=5", "--set", f"learner.inbox_mb={INBOX_MB}"]


@pytest.fixture(scope="module")
def undisturbed(tmp_path_factory) -> tuple[dict, tuple[float, float]]:
    """The fixture run by one actor with no other peer on the fabric, which the hostile-peer
    tests compare their runs with: its matrix, and its learner's peak resident memory while
    starting and while training (`_Rss.peaks`)."""
    tmp = tmp_path_factory.mktemp("undisturbed")
    watch: list[_Rss] = []

    def during(port: int, run: Path) -> None:
        log = tmp / "whole.coordinator.log"
        h.wait_for(lambda: 'started name="learner"' in h.plain_log(log), 120, "the learner's start")
        watch.append(_Rss(h.pid_of(log, "learner")))

    run = _fixture_run_by_one_actor(tmp, "whole", PEER_SETS, during)
    learner = h.plain_log(run / "logs" / "learner.log")
    return h.matrix(run), watch[0].peaks(_logged_at(learner, "learner ready"))


def test_a_greedy_or_flooding_peer_is_held_to_its_bounds_and_the_matrix_is_unchanged(tmp_path, undisturbed):
    """A peer asks the base evaluation's queue for five leases at once (it gets
    `actors.max_leases_per_actor`, then is told to wait; the leases it never completes expire
    and run again), and floods `metrics/actor/` with events of its own and of another
    actor's name (its own are cut at the per-minute budget, the others refused): the run's
    matrix is the undisturbed run's. A second peer posts, in its own name, results for the
    episodes the first one holds: refused, as its actor does not hold their lease. The same
    in a secured run, from peers that hold valid actor certificates (`actor-rogue`,
    `actor-thief`): the bounds are their identities'."""
    sets = PEER_SETS
    certs = tmp_path / "certs"
    made = h.run_cli("coordinator", "gen-certs", str(certs), "--actor", "rogue", "--actor", "thief", "--actor", "worker")
    assert made.returncode == 0, made.stdout + made.stderr
    a = undisturbed[0]
    thief = "thief"
    for name, me, connect in [("plain", "greedy", lambda port, who: _client(port)),
                              ("secured", "rogue", lambda port, who: _client(port, tls=(certs, f"actor-{who}")))]:
        got: dict = {}

        def attack(port: int, run: Path) -> None:
            with connect(port, me) as z, connect(port, thief) as other:
                h.wait_for(lambda: (run / "state.json").exists(), 120, "the run's state")
                ask = h.frame("WorkRequest", 0, me)
                leases, end = [], time.time() + 60
                while not leases and time.time() < end:  # until the base evaluation is queued
                    leases = [l for r in z.get(f"crl/fixture/work/{me}", payload=ask, timeout=3) if r.ok
                              for l in [h.lease_of(r.ok.payload.to_bytes())] if l]
                    time.sleep(0.05)
                for _ in range(4):
                    leases += [l for r in z.get(f"crl/fixture/work/{me}", payload=ask, timeout=3) if r.ok
                               for l in [h.lease_of(r.ok.payload.to_bytes())] if l]
                got["leases"] = leases
                for l in leases:   # the thief's results, each for an episode the greedy peer holds
                    e = l["episodes"][0]
                    other.put(f"crl/fixture/eval/{thief}",
                              h.eval_result(e["episode_id"], l["epoch"], l["work_id"], l["stage"], l["task"], e["init_state"], 0,
                                            thief, True, 1))
                for i in range(700):
                    z.put(f"crl/fixture/metrics/actor/{me}", json.dumps({"event": "noise", "actor": me, "i": i}))
                for i in range(5):
                    z.put(f"crl/fixture/metrics/actor/{me}", json.dumps({"event": "actor_failed", "actor": "worker", "error": "forged"}))
                z.put(f"crl/fixture/metrics/actor/{me}", json.dumps({"event": "big", "actor": me, "pad": "x" * 20000}))
                time.sleep(1.0)

        run = _fixture_run_by_one_actor(tmp_path, name, sets, attack, certs if name == "secured" else None)
        # The base evaluation queues 8 episodes and no other actor has joined yet: a cap of
        # 2 is what stops the peer, not an empty queue.
        assert len(got["leases"]) == 2 and all(l["kind"] == "eval" for l in got["leases"]), (name, got["leases"])
        plain = h.plain_log(tmp_path / f"{name}.coordinator.log")
        assert "lease expired; work goes back to the queue" in plain, (name, plain[-3000:])
        assert "refused an actor event" in plain, (name, plain[-3000:])
        assert plain.count("refused an evaluation result: its actor does not hold that episode's lease") == 2, (name, plain[-3000:])
        if name == "secured":
            assert "secured run: mutual TLS" in plain, plain[-3000:]
        events = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
        assert sum(e.get("actor") == me for e in events) == 600, (name, "the budget of one actor a minute")
        assert not any(e.get("error") == "forged" for e in events), (name, "an event in another actor's name was kept")
        b = h.matrix(run)
        assert (a["S0"], a["S"], a["H0"], a["H"]) == (b["S0"], b["S"], b["H0"], b["H"]), name
        h.evaluated_once(run, 8)


def test_a_peer_flooding_the_learner_with_large_frames_is_held_to_its_inbox_bytes_and_the_matrix_is_unchanged(tmp_path, undisturbed):
    """A peer puts 2 MiB frames on `traj/` as fast as the run takes them, with
    `CongestionControl.BLOCK` (its puts wait, rather than drop, when queues are full): bytes that decode to nothing, and
    well-formed trajectories under a forged lease tag of 2 MiB. The learner's inbox holds
    `learner.inbox_mb` = 8 MiB of them and Zenoh's queue two more frames; then the peer
    waits. While the learner starts (its trainer thread loads the policy for seconds and
    takes nothing) and while it trains, its resident memory stays within a few frames of
    the undisturbed run's at the same phase, although far more was sent; the frames did
    arrive (counted as bad frames and refused episodes), the inbox did fill (the learner
    logs that it waited), and the matrix is the undisturbed run's. The same in a secured
    run, from a peer with a valid actor certificate (`actor-rogue`)."""
    sets = PEER_SETS
    certs = tmp_path / "certs"
    made = h.run_cli("coordinator", "gen-certs", str(certs), "--actor", "rogue", "--actor", "worker")
    assert made.returncode == 0, made.stdout + made.stderr
    a, whole = undisturbed
    peaks: dict[str, tuple[float, float]] = {"whole": whole}
    sent: dict[str, int] = {}
    for name, connect in [("plain", lambda port: _client(port)),
                          ("secured", lambda port: _client(port, tls=(certs, "actor-rogue")))]:
        me = "greedy" if name == "plain" else "rogue"
        watch: list[_Rss] = []
        stop = threading.Event()
        flooders: list[threading.Thread] = []

        def flood(z, epoch: int) -> None:
            """Frames for as long as the learner is subscribed, up to 1000 (2 GiB)."""
            import zenoh

            pub = z.declare_publisher(f"crl/fixture/traj/{me}", congestion_control=zenoh.CongestionControl.BLOCK)
            junk = bytes(FLOOD_FRAME)
            forged = h.trajectory(1 << 40, epoch, 1 << 40, 4, 0, "reach-left", 0, me, lease_tag=bytes(FLOOD_FRAME))
            n = 0
            while not stop.is_set() and n < 1000:
                if not pub.matching_status.matching:
                    time.sleep(0.01)
                    continue
                pub.put(junk if n % 2 else forged)
                n += 1
            sent[name] = n

        def during(port: int, run: Path, name=name, connect=connect) -> None:
            log = tmp_path / f"{name}.coordinator.log"
            h.wait_for(lambda: 'started name="learner"' in h.plain_log(log), 120, "the learner's start")
            watch.append(_Rss(h.pid_of(log, "learner")))
            z = connect(port)
            h.wait_for(lambda: (run / "state.json").exists(), 120, "the run's state")
            epoch = json.loads((run / "state.json").read_text())["epoch"]
            t = threading.Thread(target=lambda: (flood(z, epoch), z.close()), daemon=True)
            t.start()
            flooders.append(t)

        try:
            run = _fixture_run_by_one_actor(tmp_path, name, sets, during, certs if name == "secured" else None)
        finally:
            stop.set()
            for t in flooders:
                t.join(timeout=60)
        learner = h.plain_log(run / "logs" / "learner.log")
        peaks[name] = watch[0].peaks(_logged_at(learner, "learner ready"))
        summary = h.learner_summary(run)
        assert summary["bad_frames"] >= 1 and summary["refused"] >= 1, (name, summary)
        assert "the learner's inbox is full" in learner, (name, learner[-3000:])
        assert sent[name] * FLOOD_FRAME > 16 * (INBOX_MB << 20), (name, sent, "the flood outweighs the bound")
        for phase, grew in zip(["starting", "training"], [f - w for f, w in zip(peaks[name], peaks["whole"])]):
            # The bound, Zenoh's two frames, and room for the allocator's own slack (frames are
            # copied on the way in); without the byte bound this grows by ~150 MiB while the
            # learner starts, and with Zenoh's default queue of 256 samples by ~480 MiB.
            assert grew < INBOX_MB + 2 * 2 + 64, (name, phase, peaks, sent, "the learner held more than its inbox bound")
        b = h.matrix(run)
        assert (a["S0"], a["S"], a["H0"], a["H"]) == (b["S0"], b["S"], b["H0"], b["H"]), name
