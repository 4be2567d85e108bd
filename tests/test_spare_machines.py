"""Spare machines, on one box: network namespaces joined by veth links are the hosts. The
coordinator (with its router and learner) runs in one; each actor runs in another, from its
own copy of the built checkout at another path, with an empty cache and the coordinator's
checkout hidden, so that everything it needs beyond `git clone` + `make build` (the base
checkpoint) must come over Zenoh. Then the faults that happen to such a fleet, one after
another in one run: a cut link, a SIGKILLed actor, a SIGKILLed learner, a SIGKILLed
coordinator resumed while the spare actors live on."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
import uuid
from pathlib import Path

import pytest

import harness as h

pytestmark = pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None or shutil.which("unshare") is None,
                                reason="network namespaces need root, iproute2 and unshare (CI runs as root)")

FIXTURE = h.CONFIGS / "fixture.toml"
# Three stages, each slow enough (delayed steps) that a fault lands inside it; gain 0.2 makes
# the base fall short of some goals, so every update changes the adapter.
SETS = ["--set", 'suite.train=["reach-left","reach-right","reach-up"]',
        "--set", "suite.perturbations={reach-left={gain=0.2, delay=0.02}, reach-right={gain=0.2, delay=0.02}, reach-up={gain=0.2, delay=0.02}}"]


def sh(*args: str) -> None:
    subprocess.run(list(args), check=True, capture_output=True, text=True)


class Hosts:
    """A coordinator host and `n` spare hosts, each spare linked to the coordinator by its own
    veth pair on its own /24 (`10.231.{k}.1` the coordinator's end, `.2` the spare's)."""

    def __init__(self, n: int):
        tag = uuid.uuid4().hex[:6]
        self.coord = f"crlc-{tag}"
        self.spares = [f"crls{k}-{tag}" for k in range(n)]
        self.links = []
        sh("ip", "netns", "add", self.coord)
        sh("ip", "-n", self.coord, "link", "set", "lo", "up")
        for k, ns in enumerate(self.spares, start=1):
            sh("ip", "netns", "add", ns)
            sh("ip", "-n", ns, "link", "set", "lo", "up")
            a, b = f"vc{k}-{tag}", f"vs{k}-{tag}"
            sh("ip", "link", "add", a, "netns", self.coord, "type", "veth", "peer", "name", b, "netns", ns)
            sh("ip", "-n", self.coord, "addr", "add", f"10.231.{k}.1/24", "dev", a)
            sh("ip", "-n", ns, "addr", "add", f"10.231.{k}.2/24", "dev", b)
            sh("ip", "-n", self.coord, "link", "set", a, "up")
            sh("ip", "-n", ns, "link", "set", b, "up")
            self.links.append(a)

    def route(self) -> None:
        """Makes the hub a router between the spares' subnets, as on a lab network where every
        host reaches every other: Zenoh peers connect to each other directly."""
        sh("ip", "netns", "exec", self.coord, "sysctl", "-qw", "net.ipv4.ip_forward=1")
        for k, ns in enumerate(self.spares, start=1):
            sh("ip", "-n", ns, "route", "add", "default", "via", f"10.231.{k}.1")

    def router(self, k: int, port: int) -> str:
        """The coordinator's endpoint as spare host k (1-based) reaches it."""
        return f"tcp/10.231.{k}.1:{port}"

    def cut(self, k: int, down: bool) -> None:
        """Takes spare host k's link down (or back up)."""
        sh("ip", "-n", self.coord, "link", "set", self.links[k - 1], "down" if down else "up")

    def close(self) -> None:
        for ns in [self.coord, *self.spares]:
            subprocess.run(["ip", "netns", "pids", ns], capture_output=True)
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def spare_checkout(dest: Path, bins: tuple[str, ...] = ("actor",)) -> Path:
    """What `git clone` + `make build` give a spare machine, at another path: the checkout's files
    and the built binaries `bins`. The venv is bind-mounted in when a process starts (it is the
    same pinned `requirements.txt` install); the cache starts empty."""
    files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=h.ROOT,
                           check=True, capture_output=True).stdout.split(b"\0")
    for f in filter(None, files):
        src, dst = h.ROOT / f.decode(), dest / f.decode()
        if src.is_file():
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst)
    (dest / "target" / "debug").mkdir(parents=True)
    for b in bins:
        shutil.copy2(h.BIN / b, dest / "target" / "debug" / b)
    (dest / ".venv").mkdir()
    assert not (dest / ".cache").exists()
    return dest


def in_namespace(ns: str, checkout: Path, argv: list[str], log: Path, extra_env: dict | None = None,
                 hide: tuple[Path, ...] = ()) -> subprocess.Popen:
    """Runs `checkout/target/debug/ARGV` (or ARGV, when its program is an absolute path) in
    network namespace `ns` and a mount namespace of its own where the coordinator's checkout
    (and every directory in `hide`: other hosts' disks) is hidden under an empty tmpfs."""
    program = argv[0] if argv[0].startswith("/") else f"{checkout / 'target' / 'debug'}/{argv[0]}"
    hidden = "".join(f"mount -t tmpfs crl-hidden {d}; " for d in (h.ROOT, *hide))
    script = (f"set -e; mount --make-rprivate /; mount --bind {h.ROOT / '.venv'} {checkout / '.venv'}; "
              f"{hidden}cd {checkout}; exec {program} "
              + " ".join(f"'{a}'" for a in argv[1:]))
    env = {k: v for k, v in h.env().items() if not k.startswith("CRL_") and k != "PYTHONPATH"}
    env.update(extra_env or {})
    f = open(log, "ab")
    return subprocess.Popen(["ip", "netns", "exec", ns, "unshare", "-m", "sh", "-c", script], stdout=f,
                            stderr=subprocess.STDOUT, env=env, cwd="/")


@pytest.fixture
def hosts():
    hs = Hosts(2)
    yield hs
    hs.close()


def coordinator_in(hosts: Hosts, run: Path, port: int, *extra: str, resume: bool = False) -> subprocess.Popen:
    log = run.parent / f"{run.name}.coordinator.log"
    f = open(log, "ab")
    what = ["--resume", str(run)] if resume else [str(FIXTURE), "--run-dir", str(run), "--actors", "0", *extra]
    argv = [str(h.BIN / "coordinator"), "start", *what, "--listen", f"tcp/0.0.0.0:{port}"]
    return subprocess.Popen(["ip", "netns", "exec", hosts.coord, *argv], stdout=f, stderr=subprocess.STDOUT,
                            env=h.env(), cwd=h.ROOT)


def test_spare_hosts_fetch_the_base_and_the_run_survives_a_cut_link_and_killed_processes(tmp_path, hosts):
    run = tmp_path / "run"
    coord_log = run.parent / "run.coordinator.log"
    port = h.free_port()
    coord = coordinator_in(hosts, run, port, *SETS)
    actors, logs = {}, []

    def start_actor(k: int, checkout: Path, log: Path) -> None:
        actors[k] = in_namespace(hosts.spares[k - 1], checkout,
                                 ["actor", "--connect", hosts.router(k, port), "--id", f"spare{k}", "--envs", "4"], log)

    for k in (1, 2):
        checkout = spare_checkout(tmp_path / f"spare{k}" / "crl")
        log = tmp_path / f"spare{k}.log"
        logs.append((log, checkout))
        start_actor(k, checkout, log)

    def applied(k: int, epoch: int) -> bool:
        """Whether spare k has applied an adapter of incarnation `epoch` (its adapter_applied
        events reach metrics.jsonl through the coordinator)."""
        events = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
        return any(e.get("event") == "adapter_applied" and e.get("actor") == f"spare{k}" and e.get("epoch") == epoch
                   for e in events)

    def stage(k: int) -> bool:
        state = run / "state.json"
        return state.exists() and json.loads(state.read_text())["stages_done"] >= k

    try:
        # Training has begun.
        h.wait_for(lambda: (run / "learner" / "episodes.log").exists() and len(h.accepted_episodes(run)) >= 4,
                   300, "training to start on the spare hosts")
        # The learner listens on every interface: each spare has a TCP link to it of its own, so
        # trajectories and adapters do not hop through the router.
        learner = h.pid_of(coord_log, "learner")

        def direct_links() -> set[str]:
            out = subprocess.run(["ip", "netns", "exec", hosts.coord, "ss", "-tnp"], capture_output=True, text=True).stdout
            return {l.split()[4].rsplit(":", 1)[0] for l in out.splitlines()
                    if l.startswith("ESTAB") and f"pid={learner}," in l and "10.231." in l}

        h.wait_for(lambda: direct_links() >= {"10.231.1.2", "10.231.2.2"}, 30, "direct links from the spares to the learner")
        # Spare 1's actor is SIGKILLed; its user starts it again.
        actors[1].send_signal(signal.SIGKILL)
        actors[1].wait()
        start_actor(1, logs[0][1], logs[0][0])
        # The learner is SIGKILLed as stage 2 begins: the coordinator starts it again from
        # stage 1's checkpoint and runs stage 2 again.
        h.wait_for(lambda: stage(1), 300, "stage 1's row")
        os.kill(h.pid_of(coord_log, "learner"), signal.SIGKILL)
        # The coordinator is SIGKILLed after stage 2 and resumed; the spare actors live on and
        # must switch to the resumed learner's adapters (a new incarnation, lower versions).
        h.wait_for(lambda: stage(2), 300, "stage 2's row")
        coord.send_signal(signal.SIGKILL)
        coord.wait()
        time.sleep(2.0)  # its learner stops on its own (PDEATHSIG)
        coord = coordinator_in(hosts, run, port, resume=True)
        # Once spare 2 acts for the resumed run, its link is cut for 30 s, then comes back.
        h.wait_for(lambda: applied(2, epoch=3), 300, "spare 2 to take the resumed learner's adapter")
        hosts.cut(2, True)
        time.sleep(30)
        hosts.cut(2, False)
        assert h.wait(coord, 600, coord_log) == 0, h.logs(run)
    finally:
        h.stop_all([*actors.values(), coord])
    plain = h.plain_log(coord_log)
    assert "the learner exited; starting it again" in plain and "resuming" in plain, plain[-3000:]
    ids = h.accepted_episodes(run)
    assert len(set(ids)) == len(ids), "no training episode id accepted twice"
    m = h.matrix(run)
    assert len(m["S"]) == 3 and all(len(r) == 3 for r in m["S"]) and len(m["H"]) == 3
    # Both spares acted with the last incarnation's adapters (epoch 3: start, learner
    # restart, resume).
    for k in (1, 2):
        assert applied(k, epoch=3), f"spare{k} never switched to the resumed learner's adapters"
    # The same run undisturbed, on loopback, gives the same matrix.
    whole = tmp_path / "whole"
    p = h.coordinator(FIXTURE, whole, h.free_port(), "--actors", "2", *SETS)
    assert h.wait(p, 400, tmp_path / "whole.coordinator.log") == 0, h.logs(whole)
    a = h.matrix(whole)
    assert (a["S0"], a["S"], a["H"]) == (m["S0"], m["S"], m["H"]), "the faults changed the matrix"
    last = "adapters/stage-3/adapter_model.safetensors"
    assert (whole / last).read_bytes() == (run / last).read_bytes(), "the faults changed the last adapter"
    base = h.ROOT / ".cache" / "base"
    bases = {sha256(p) for p in base.glob("*.pt")}
    for log, checkout in logs:
        text = log.read_text()
        assert "artefact fetched and verified" in text, text[-3000:]
        fetched = list((checkout / ".cache" / "artefacts").iterdir())
        assert len(fetched) == 1 and fetched[0].name in bases, "the spare's own cache holds the coordinator's base, by hash"
        assert sha256(fetched[0]) == fetched[0].name


def sha256(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()
