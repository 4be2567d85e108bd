"""Spare machines, on one box: network namespaces joined by veth links are the hosts. The
coordinator and its router run in one; the learner in another, with a standby learner in a
third; each actor in another, every one from its own copy of the built checkout at another
path, with an empty cache and the coordinator's checkout hidden, so that everything beyond
`git clone` + `make build` (the config, the base checkpoint, a stage's checkpoint) must come
over Zenoh. The fleet runs undisturbed and, at the same time on hosts of its own, through the
faults that happen to such a fleet, one after another in one run: a SIGKILLed actor, a
SIGKILLed learner (the standby takes over), a SIGKILLed coordinator resumed while the spare
processes live on, and the serving learner's link cut for 20 s, each at a random moment after
its mark. `make test` runs it on the fixture config; `make test-fleet` (CRL_FLEET=quickstart)
on the quickstart."""
from __future__ import annotations

import json
import os
import random
import re
import shutil
import signal
import subprocess
import threading
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest

import harness as h
from netns import Hosts, in_namespace, spare_checkout

pytestmark = pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None or shutil.which("unshare") is None,
                                reason="network namespaces need root, iproute2 and unshare (CI runs as root)")

FIXTURE = h.CONFIGS / "fixture.toml"
# Three stages, each slow enough (delayed steps) that a fault lands inside it; gain 0.2 makes
# the base fall short of some goals, so every update changes the adapter.
SETS = ["--set", 'suite.train=["reach-left","reach-right","reach-up"]',
        "--set", "suite.perturbations={reach-left={gain=0.2, delay=0.02}, reach-right={gain=0.2, delay=0.02}, reach-up={gain=0.2, delay=0.02}}"]


class Supervised:
    """A process its host's supervisor keeps alive (systemd's `Restart=always`): started again
    `delay` seconds after it exits (`RestartSec=`), until the test stops it."""

    def __init__(self, start, delay: float = 1.0):
        self.start, self.delay, self.proc, self.stopped = start, delay, start(), False
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _loop(self) -> None:
        while True:
            self.proc.wait()
            time.sleep(self.delay)
            if self.stopped:
                return
            self.proc = self.start()

    def stop(self) -> None:
        self.stopped = True
        h.stop_all([self.proc])
        self.thread.join(timeout=10)


@dataclass
class Fleet:
    """What the faulted fleet runs: a config, its overrides, and how far after its mark a
    fault may land (uniformly at random, up to about half of one stage)."""
    name: str
    config: Path
    sets: list[str]
    envs: int
    spread: float
    timeout: float


FLEETS = {
    "fixture": Fleet("fixture", FIXTURE, SETS, envs=4, spread=4.0, timeout=600),
    # `make test-fleet`: the quickstart itself, full budget (~20 min on 2 cores alone; the two
    # fleets share them).
    "quickstart": Fleet("quickstart", h.ROOT / "configs" / "quickstart.toml", [], envs=8, spread=40.0, timeout=3600),
}


@pytest.fixture
def hosts():
    hs = Hosts(4)
    yield hs
    hs.close()


def coordinator_in(hosts: Hosts, run: Path, port: int, fleet: Fleet | None = None, resume: bool = False) -> subprocess.Popen:
    log = run.parent / f"{run.name}.coordinator.log"
    f = open(log, "ab")
    what = ["--resume", str(run)] if resume else [str(fleet.config), "--run-dir", str(run), "--actors", "0", *fleet.sets,
                                                   "--set", "learner.remote=true"]
    # A plain run beyond loopback says so (protected mode refuses it otherwise).
    argv = [str(h.BIN / "coordinator"), "start", *what, "--listen", f"tcp/0.0.0.0:{port}", "--insecure"]
    return subprocess.Popen(["ip", "netns", "exec", hosts.coord, *argv], stdout=f, stderr=subprocess.STDOUT,
                            env=h.env(), cwd=h.ROOT)


def events(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


class FleetRun:
    """One run of `fleet` on `hosts`: the coordinator and its router on the hub, an actor on
    each of spares 1 and 2 and a supervised learner on each of spares 3 and 4
    (crl-learner.service: RestartSec=5, longer than a standby's 2 s between asks: one takes
    the run's turn, the other stands by), every spare from its own checkout under `root`."""

    def __init__(self, hosts: Hosts, root: Path, fleet: Fleet):
        self.hosts, self.root, self.fleet = hosts, root, fleet
        self.run, self.port = root / "run", h.free_port()
        self.coord_log = root / "run.coordinator.log"
        root.mkdir(parents=True)
        self.coord = coordinator_in(hosts, self.run, self.port, fleet)
        self.actors, self.checkouts, self.learners = {}, {}, {}
        for k in (1, 2):
            self.checkouts[k] = spare_checkout(root / f"spare{k}" / "crl")
            self.start_actor(k)
        for k in (3, 4):
            self.checkouts[k] = spare_checkout(root / f"learner{k}" / "crl", bins=("learner",))
            self.learners[k] = Supervised(lambda k=k: in_namespace(hosts.spares[k - 1], self.checkouts[k],
                                                                   ["learner", "--connect", hosts.router(k, self.port), "--insecure"], self.log(k)),
                                          delay=5.0)

    def log(self, k: int) -> Path:
        return self.root / (f"spare{k}.log" if k < 3 else f"learner{k}.log")

    def start_actor(self, k: int) -> None:
        self.actors[k] = in_namespace(self.hosts.spares[k - 1], self.checkouts[k],
                                      ["actor", "--connect", self.hosts.router(k, self.port), "--insecure", "--id", f"spare{k}",
                                       "--envs", str(self.fleet.envs)], self.log(k), extra_env={"OMP_NUM_THREADS": "1"})

    def resume(self) -> None:
        """SIGKILLs the coordinator and starts it again with `--resume`."""
        self.coord.send_signal(signal.SIGKILL)
        self.coord.wait()
        self.coord = coordinator_in(self.hosts, self.run, self.port, resume=True)

    def applied(self, k: int, epoch: int) -> bool:
        """Whether spare k has applied an adapter of incarnation `epoch` (its adapter_applied
        events reach metrics.jsonl through the coordinator)."""
        return any(e.get("event") == "adapter_applied" and e.get("actor") == f"spare{k}" and e.get("epoch") == epoch
                   for e in events(self.run))

    def stage(self, k: int) -> bool:
        state = self.run / "state.json"
        return state.exists() and json.loads(state.read_text())["stages_done"] >= k

    def serving(self) -> int:
        """The learner host (3 or 4) assigned the newest incarnation so far."""
        def newest(k: int) -> int:
            return max(map(int, re.findall(r"assigned by the coordinator epoch=(\d+)", h.plain_log(self.log(k)))), default=0)
        return max((3, 4), key=newest)

    def finish(self) -> None:
        try:
            assert h.wait(self.coord, self.fleet.timeout, self.coord_log) == 0, h.logs(self.run)
        finally:
            self.stop()

    def stop(self) -> None:
        for s in self.learners.values():
            s.stop()
        h.stop_all([*self.actors.values(), self.coord])

    def accepted(self) -> list[int]:
        """Every training episode id a learner of the run accepted, whichever host served."""
        logs = [self.checkouts[k] / ".cache" / "runs" / self.fleet.name / "learner" / "episodes.log" for k in (3, 4)]
        return [int(x) for log in logs if log.exists() for x in log.read_text().split()]

    def check_accounting(self) -> None:
        """A full matrix; every training episode id trained on once; one counted evaluation
        result per (stage, task, initial state)."""
        cfg = tomllib.loads((self.run / "config.toml").read_text())
        tasks = len(cfg["suite"]["train"])
        m = h.matrix(self.run)
        assert len(m["S"]) == tasks and all(len(r) == tasks for r in m["S"]) and len(m["H"]) == tasks
        ids = self.accepted()
        assert ids and len(set(ids)) == len(ids), "a training episode id was accepted twice"
        assert len(ids) >= tasks * cfg["stage"]["episodes_per_task"]
        h.evaluated_once(self.run, cfg["stage"]["eval_init_states"])


def test_spare_hosts_fetch_what_they_lack_and_the_run_survives_killed_processes_and_a_cut_link(tmp_path, hosts):
    """The fleet of `CRL_FLEET` (the fixture by default; `make test-fleet` runs the quickstart)
    undisturbed and, beside it on hosts of its own, with a fault at a random moment after each
    mark (the seed is printed; CRL_FAULT_SEED replays it): an actor SIGKILLed and started again
    by its user, the serving learner SIGKILLed (the standby takes over from the last stage's
    checkpoint), the coordinator SIGKILLed and resumed while the spares live on, the serving
    learner's link cut for 20 s. Both runs account for every episode exactly; the faulted one's
    matrix and last adapter equal the undisturbed one's."""
    fleet = FLEETS[os.environ.get("CRL_FLEET", "fixture")]
    hosts.route()  # actors send trajectories to the learner's host directly
    # The undisturbed fleet runs at the same time as the faulted one, on hosts of its own.
    calm = Hosts(4)
    try:
        calm.route()
        whole = FleetRun(calm, tmp_path / "whole", fleet)
        try:
            faulted = faulted_run(hosts, tmp_path, fleet)
        except BaseException:
            whole.stop()
            raise
        whole.finish()
    finally:
        calm.close()
    whole.check_accounting()
    assert len(whole.accepted()) == len(h.matrix(whole.run)["tasks"]) * tomllib.loads(
        (whole.run / "config.toml").read_text())["stage"]["episodes_per_task"], "undisturbed: each episode once, none redone"
    check_faulted(faulted, whole)


def faulted_run(hosts: Hosts, tmp_path: Path, fleet: Fleet) -> FleetRun:
    """The fleet run with a fault at a random moment after each mark, to its end."""
    seed = int(os.environ.get("CRL_FAULT_SEED", random.randrange(1 << 30)))
    print(f"fault moments: CRL_FAULT_SEED={seed}")
    rng = random.Random(seed)

    def pause(most: float = fleet.spread) -> None:
        time.sleep(rng.uniform(0.0, most))

    f = FleetRun(hosts, tmp_path / "faulted", fleet)
    run = f.run
    try:
        h.wait_for(lambda: (run / "metrics.jsonl").exists() and any(e.get("event") == "update" for e in events(run)),
                   300, "the learner's first update")
        first = f.serving()
        # Each spare has a TCP link of its own to the learner's host: trajectories and
        # adapters do not hop through the router.

        def direct_links() -> set[str]:
            out = subprocess.run(["ip", "netns", "exec", hosts.spares[first - 1], "ss", "-tnp"], capture_output=True, text=True).stdout
            return {line.split()[4].rsplit(":", 1)[0] for line in out.splitlines()
                    if line.startswith("ESTAB") and '(("learner",' in line}

        h.wait_for(lambda: direct_links() >= {"10.231.1.2", "10.231.2.2"}, 30, "direct links from the spares to the learner")
        # Spare 1's actor is SIGKILLed; its user starts it again.
        pause()
        f.actors[1].send_signal(signal.SIGKILL)
        f.actors[1].wait()
        f.start_actor(1)
        # The serving learner is SIGKILLed after stage 1: the standby takes the new
        # incarnation's turn, fetching stage 1's checkpoint from the coordinator.
        h.wait_for(lambda: f.stage(1), fleet.timeout, "stage 1's row")
        pause()
        f.learners[first].proc.send_signal(signal.SIGKILL)
        h.wait_for(lambda: f.serving() != first, 120, "the standby learner to take over")
        # The coordinator is SIGKILLed after stage 2 and resumed: the learner and the actors
        # live on, learn that their incarnation is over, and join the next one.
        h.wait_for(lambda: f.stage(2), fleet.timeout, "stage 2's row")
        pause()
        f.resume()
        h.wait_for(lambda: f.applied(2, epoch=3), 300, "spare 2 to take the resumed learner's adapter")
        pause(fleet.spread / 4)  # while stage 3 still trains
        # The serving learner's link is cut for 20 s, twice Zenoh's 10 s link lease: it is
        # presumed dead, the other host's learner takes over, and once the link is back the
        # cut-off one stops.
        cut = f.serving()
        hosts.cut(cut, True)
        time.sleep(20)
        hosts.cut(cut, False)
    except BaseException:
        f.stop()
        raise
    f.finish()
    return f


def check_faulted(f: FleetRun, whole: FleetRun) -> None:
    """The faulted run went through each fault and ends where the undisturbed one did."""
    run = f.run
    plain = h.plain_log(f.coord_log)
    assert "resuming" in plain and "the learner on" in plain and "is gone" in plain, plain[-3000:]
    epoch = json.loads((run / "state.json").read_text())["epoch"]
    assert epoch >= 4, "start, learner killed, resume, link cut: an incarnation each"
    f.check_accounting()
    for k in (1, 2):
        assert f.applied(k, epoch=epoch), f"spare{k} never switched to the last incarnation's adapters"
    logs = {k: f.log(k).read_text() for k in (3, 4)}
    assert any(re.search(r"assigned by the coordinator.*resume_stage=\d .*fetched=[1-9]", h.plain_log(f.log(k)))
               for k in (3, 4)), "no learner fetched a stage's checkpoint from the coordinator"
    assert any("the run moved on to incarnation" in t for t in logs.values()), "no superseded learner stopped"
    a, m = h.matrix(whole.run), h.matrix(run)
    assert a["S0"] != [1.0] * len(a["S0"]), "the base must fail somewhere, or nothing is learned and the check is empty"
    assert (a["S0"], a["S"], a["H"]) == (m["S0"], m["S"], m["H"]), "the faults changed the matrix"
    last = f"adapters/stage-{len(m['S'])}/adapter_model.safetensors"
    assert (whole.run / last).read_bytes() == (run / last).read_bytes(), "the faults changed the last adapter"
    bases = {sha256(p) for p in (h.ROOT / ".cache" / "base").glob("*.pt")}
    for k, checkout in f.checkouts.items():
        text = f.log(k).read_text()
        assert "artefact fetched and verified" in text, text[-3000:]
        fetched = [p for p in (checkout / ".cache" / "artefacts").iterdir()]
        assert len(fetched) == 1 and fetched[0].name in bases, "the host's own cache holds the coordinator's base, by hash"
        assert sha256(fetched[0]) == fetched[0].name


def sha256(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_a_secured_run_across_hosts_needs_only_each_hosts_own_certificate(tmp_path):
    """`zenoh.security = "tls"` across hosts: the coordinator's host makes the certificates
    (`coordinator gen-certs --host ADDR --actor ID`); a learner on a host of its own and an
    actor on another get nothing but `ca.pem` and their own pair, copied into their own
    checkouts (the coordinator's directory hidden). Both join over mutual TLS, the actor as
    the id its certificate names, the learner with the lease key from its assignment, and the
    run completes with every trajectory's lease tag verified."""
    hosts = Hosts(2)
    try:
        certs = tmp_path / "coordinator-certs"
        made = h.run_cli("coordinator", "gen-certs", str(certs), "--host", "10.231.1.1", "--host", "10.231.2.1", "--actor", "spare1")
        assert made.returncode == 0, made.stdout + made.stderr
        run, port = tmp_path / "run", h.free_port()
        log = tmp_path / "run.coordinator.log"
        argv = [str(h.BIN / "coordinator"), "start", str(FIXTURE), "--run-dir", str(run), "--actors", "0",
                "--set", "learner.remote=true", "--set", "zenoh.security=tls", "--set", f"zenoh.certs={certs}",
                "--listen", f"tls/0.0.0.0:{port}"]
        coord = subprocess.Popen(["ip", "netns", "exec", hosts.coord, *argv], stdout=open(log, "ab"), stderr=subprocess.STDOUT,
                                 env=h.env(), cwd=h.ROOT)
        procs, checkouts = [coord], {}
        for k, (binary, cn) in {1: ("actor", "actor-spare1"), 2: ("learner", "learner")}.items():
            checkouts[k] = spare_checkout(tmp_path / f"host{k}" / "crl", bins=(binary,))
            (checkouts[k] / "certs").mkdir()
            for f in ("ca.pem", f"{cn}.pem", f"{cn}.key"):
                shutil.copy2(certs / f, checkouts[k] / "certs" / f)
            argv = [binary, "--connect", f"tls/10.231.{k}.1:{port}", "--certs", "certs", *(["--envs", "4"] if k == 1 else [])]
            procs.append(in_namespace(hosts.spares[k - 1], checkouts[k], argv, tmp_path / f"host{k}.log", hide=(certs,)))
        try:
            assert h.wait(coord, 400, log) == 0, h.logs(run) + "".join((tmp_path / f"host{k}.log").read_text()[-2000:] for k in (1, 2))
        finally:
            h.stop_all(procs)
    finally:
        hosts.close()
    m = h.matrix(run)
    assert len(m["S"]) == 2 and all(len(r) == 2 for r in m["S"]) and len(m["H"]) == 2
    assert "secured run: mutual TLS" in h.plain_log(log)
    actor = h.plain_log(tmp_path / "host1.log")
    assert "actor joined" in actor and "actor=spare1" in actor and "artefact fetched and verified" in actor, actor[-3000:]
    learner = h.plain_log(tmp_path / "host2.log")
    assert "assigned by the coordinator" in learner and "no lease key" not in learner, learner[-3000:]
    summary = json.loads((checkouts[2] / ".cache" / "runs" / "fixture" / "learner" / "summary.json").read_text())
    assert (summary["episodes_accepted"], summary["refused"], summary["bad_frames"]) == (32, 0, 0), summary
