"""`deploy/` as a user installs it: the systemd units pass `systemd-analyze verify`, and their
command lines, with the standalone router's config, run a fleet in network namespaces (the
router on one host, the coordinator with its learner on another, an actor on a third, each
from its own copy of the checkout with an empty cache); the coordinator SIGKILLed and started
again by its unit's command resumes the run. The Slurm, container and Kubernetes files'
command lines run: each coordinator line starts a run its actor lines join."""
from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest

import harness as h
from netns import Hosts, in_namespace, spare_checkout

DEPLOY = h.ROOT / "deploy"
UNITS = sorted((DEPLOY / "systemd").glob("*.service"))
IN_NAMESPACES = pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None or shutil.which("unshare") is None,
                                   reason="network namespaces need root, iproute2 and unshare (CI runs as root)")


def unit(path: Path) -> dict[str, str]:
    """The [Service] keys of a unit file."""
    keys, section = {}, None
    for line in path.read_text().splitlines():
        line = line.strip()
        if line.startswith("["):
            section = line
        elif section == "[Service]" and "=" in line and not line.startswith("#"):
            k, v = line.split("=", 1)
            keys[k] = v
    return keys


def env_file(path: Path) -> dict[str, str]:
    return dict(l.split("=", 1) for l in path.read_text().splitlines() if l and not l.startswith("#"))


def installed(text: str, home: Path, env: Path) -> str:
    """A deploy file as installed with crl at `home` and its environment file at `env`. The
    files run the release build; the checkout under test has the debug build of the same
    code, which runs in its place."""
    text = text.replace("target/release/", "target/debug/")
    return text.replace("/etc/crl/crl.env", str(env)).replace("/opt/crl", str(home))


def exec_start(path: Path, home: Path, env: dict[str, str], instance: str = "0") -> list[str]:
    """The unit's ExecStart as systemd runs it: installed at `home`, ${VAR}s from `env`,
    %i the instance, %H the host name."""
    line = installed(unit(path)["ExecStart"], home, Path("/unused"))
    line = re.sub(r"\$\{(\w+)\}|\$(\w+)", lambda m: env[m.group(1) or m.group(2)], line)
    return shlex.split(line.replace("%i", instance).replace("%H", socket.gethostname()))


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_the_systemd_units_pass_systemd_analyze_verify(tmp_path):
    env = tmp_path / "crl.env"
    env.write_text(installed((DEPLOY / "crl.env").read_text(), h.ROOT, env))
    names = []
    for u in UNITS:
        (tmp_path / u.name).write_text(installed(u.read_text(), h.ROOT, env))
        names.append(str(tmp_path / u.name.replace("@.service", "@0.service")))
    assert {u.name for u in UNITS} == {"crl-router.service", "crl-coordinator.service", "crl-learner.service", "crl-actor@.service"}
    r = subprocess.run(["systemd-analyze", "verify", "--man=no", *names], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


@IN_NAMESPACES
def test_the_units_run_a_fleet_through_the_standalone_router_and_the_coordinator_unit_resumes(tmp_path):
    hosts = Hosts(2)  # the hub is the router's host; spare 1 the coordinator's; spare 2 an actor's
    procs = []
    try:
        hosts.route()
        env = env_file(DEPLOY / "crl.env")
        # Each host's disk: its checkout; the coordinator's also holds the config and the run.
        disks = {k: tmp_path / k for k in ("router", "head", "spare")}
        config = disks["head"] / "run.toml"
        run = disks["head"] / "run"
        text = (h.CONFIGS / "fixture.toml").read_text()
        text = text.replace('train = ["reach-left", "reach-right"]', 'train = ["reach-left"]')
        text = text.replace("image_size = 16", "image_size = 16\nperturbations = { reach-left = { delay = 0.03 } }")
        text = text.replace("eval_init_states = 8", "eval_init_states = 4")
        config.parent.mkdir(parents=True)
        config.write_text(text)
        router_home = spare_checkout(disks["router"] / "crl", ("coordinator",), venv=False)
        coord_home = spare_checkout(disks["head"] / "crl", ("coordinator", "learner", "actor"))
        actor_home = spare_checkout(disks["spare"] / "crl")
        others = lambda me: tuple(d for k, d in disks.items() if k != me)  # noqa: E731
        units = {u.name: u for u in UNITS}

        router = exec_start(units["crl-router.service"], router_home, env)
        procs.append(in_namespace(hosts.coord, router_home, router, tmp_path / "router.log", hide=others("router")))
        coord_env = {**env, "CRL_ROUTER": "tcp/10.231.1.1:7447", "CRL_CONFIG": str(config), "CRL_RUN_DIR": str(run)}
        coordinator = exec_start(units["crl-coordinator.service"], coord_home, coord_env)
        coord_log = tmp_path / "coordinator.log"
        coord = in_namespace(hosts.spares[0], coord_home, coordinator, coord_log, hide=others("head"))
        procs.append(coord)
        actor_env = {**env, "CRL_ROUTER": "tcp/10.231.2.1:7447"}
        actor = exec_start(units["crl-actor@.service"], actor_home, actor_env, "0")
        # The unit's EnvironmentFile, as systemd hands it to the process.
        procs.append(in_namespace(hosts.spares[1], actor_home, actor, tmp_path / "actor.log",
                                  dict(actor_env), hide=others("spare")))

        # Training has begun: SIGKILL the coordinator; systemd (Restart=on-failure) runs the
        # same command again, and --continue resumes the run.
        h.wait_for(lambda: (run / "learner" / "episodes.log").exists() and len(h.accepted_episodes(run)) >= 4,
                   300, "training to start through the router")
        coord.send_signal(signal.SIGKILL)
        coord.wait()
        time.sleep(2.0)
        coord = in_namespace(hosts.spares[0], coord_home, coordinator, coord_log, hide=others("head"))
        procs.append(coord)
        assert h.wait(coord, 400, coord_log) == 0, coord_log.read_text()[-3000:] + h.logs(run)
        plain = h.plain_log(coord_log)
        assert "resuming" in plain, plain[-3000:]
        m = h.matrix(run)
        assert len(m["S"]) == 1 and len(m["S0"]) == 1 and len(m["H"]) == 1
        assert json.loads((run / "state.json").read_text())["epoch"] == 2
        assert "router up" in h.plain_log(tmp_path / "router.log")
        actor_log = (tmp_path / "actor.log").read_text()
        assert "artefact fetched and verified" in actor_log, actor_log[-3000:]
        assert any((coord_home / ".cache" / "base").glob("*.pt")), "the coordinator's host built its own base"
    finally:
        h.stop_all(reversed(procs))
        hosts.close()


def command_lines() -> list[tuple[str, list[str]]]:
    """Every crl command line in deploy/'s Slurm, container and Kubernetes files."""
    import yaml

    out = []
    for doc in yaml.safe_load_all((DEPLOY / "k8s" / "coordinator.yaml").read_text() + "\n---\n" +
                                  (DEPLOY / "k8s" / "actors.yaml").read_text()):
        if doc and doc["kind"] == "Deployment":
            for c in doc["spec"]["template"]["spec"]["containers"]:
                out.append((f"k8s {doc['metadata']['name']}", [*c["command"], *c["args"]]))
    slurm = (DEPLOY / "slurm" / "crl.sbatch").read_text()
    for m in re.finditer(r"target/release/(coordinator|actor) ([^&\n]+)", slurm):
        out.append(("slurm", [f"/opt/crl/target/release/{m.group(1)}", *shlex.split(m.group(2).replace("\\", ""))]))
    container = (DEPLOY / "container" / "Containerfile").read_text()
    entry = json.loads(re.search(r"^ENTRYPOINT (\[.*\])$", container, re.M).group(1))
    out.append(("container entry point", [*entry, "--connect", "tcp/HOST:7447", "--insecure"]))
    return out


def runnable(argv: list[str], port: int, run_dir: Path) -> list[str]:
    """A deploy file's command line as it runs on a host of the cluster, as ``[binary name,
    *args]``: its variables and names filled in (the router's host, the port, the run
    directory, a pod's or a host's name); the coordinator runs the fixture config."""
    fill = {"$CONFIG": str(h.CONFIGS / "fixture.toml"), "configs/quickstart.toml": str(h.CONFIGS / "fixture.toml"),
            "$RUN_DIR": str(run_dir), "/data/runs/quickstart": str(run_dir), "$(POD_NAME)": "pod-0",
            "$(hostname)-$i": "node-0", "$node": "node-0", "$CRL_HEAD": "127.0.0.1", "$HEAD": "127.0.0.1", "crl-router": "127.0.0.1", "HOST": "127.0.0.1",
            "$CRL_PORT": str(port), "$PORT": str(port), "7447": str(port)}
    out = [Path(argv[0]).name]
    for arg in argv[1:]:
        for k, v in fill.items():
            arg = arg.replace(k, v)
        out.append(arg)
    leftover = [arg for arg in out if "$" in arg]
    assert not leftover, f"a variable this test does not fill in: {leftover}"
    return out


def test_the_slurm_container_and_kubernetes_command_lines_run_a_coordinator_that_their_actors_join(tmp_path):
    """Each file's coordinator line starts a run; each actor line (the file's own, and the
    container's entry point beside the first) joins it under the id the file gives it (the
    entry point: this host's name and its pid)."""
    lines = command_lines()
    assert {what.split()[0] for what, _ in lines} == {"k8s", "slurm", "container"}
    coordinators = [(w, a) for w, a in lines if Path(a[0]).name == "coordinator"]
    actors = [(w, a) for w, a in lines if Path(a[0]).name == "actor"]
    assert len(coordinators) == 2 and len(actors) == 3, lines
    for k, (what, argv) in enumerate(coordinators):
        port, run = h.free_port(), tmp_path / f"run{k}"
        log = tmp_path / f"coordinator{k}.log"
        procs = [h.start(runnable(argv, port, run), log)]
        try:
            h.wait_for(lambda: 'started name="learner"' in h.plain_log(log) or procs[0].poll() is not None, 120,
                       f"{what} to start its run")
            assert procs[0].poll() is None, f"{what}: {' '.join(argv)}\n{h.plain_log(log)[-3000:]}"
            mine = [(w, a) for w, a in actors if w.split()[0] == what.split()[0] or (k == 0 and w.startswith("container"))]
            for j, (who, a) in enumerate(mine):
                cmd = runnable(a, port, run)
                procs.append(h.start(cmd, tmp_path / f"actor{k}-{j}.log"))
                name = cmd[cmd.index("--id") + 1] if "--id" in cmd else f"{socket.gethostname()}-{procs[-1].pid}"
                # One actor of that id, or (a line that fills its host) that id's processes.
                joined = re.compile(rf"actor joined actor={re.escape(name)}(-\d+)? ")
                h.wait_for(lambda: joined.search(h.plain_log(log)), 120,
                           f"{who}'s actor ({name}) to join the run of {what}")
        finally:
            h.stop_all(reversed(procs))


def test_every_deploy_file_runs_the_release_build():
    """A cluster runs the optimised binaries: every command line of the systemd units, the
    Kubernetes manifests, the Slurm script and the container names target/release, and no
    deploy file runs a binary of the debug build."""
    lines = [argv[0] for _, argv in command_lines()]
    lines += [unit(u)["ExecStart"].split()[0] for u in sorted((DEPLOY / "systemd").glob("*.service"))]
    assert lines and all("/target/release/" in b for b in lines), lines
    for f in DEPLOY.rglob("*"):
        if f.is_file():
            assert "target/debug/" not in f.read_text(), f
