"""Spare machines on one box: network namespaces joined by veth links are the hosts, each
process in a mount namespace of its own where the other hosts' disks are hidden. Used by the
spare-machine and deploy tests and by the fleet benchmark (benches/fleet.py)."""
from __future__ import annotations

import shutil
import subprocess
import uuid
from pathlib import Path

import harness as h


def sh(*args: str) -> None:
    r = subprocess.run(list(args), capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} exited {r.returncode}: {r.stderr[-2000:]}")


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


def spare_checkout(dest: Path, bins: tuple[str, ...] = ("actor",), venv: bool = True) -> Path:
    """What `git clone` + `make build` give a spare machine, at another path: the checkout's files,
    the built binaries `bins`, and (unless `venv` is false: a host that only routes) a venv of
    its own from the pinned `requirements.txt`, installed by uv from its package cache as it
    would be on any host that has fetched those wheels (under a second: uv links the files;
    bytecode is compiled by the host's first imports). The crl cache starts empty."""
    files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=h.ROOT,
                           check=True, capture_output=True).stdout.split(b"\0")
    for f in filter(None, files):
        src, dst = h.ROOT / f.decode(), dest / f.decode()
        if src.is_file():
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst)
    (dest / "target" / h.BIN.name).mkdir(parents=True)
    for b in bins:
        shutil.copy2(h.BIN / b, dest / "target" / h.BIN.name / b)
    if venv:
        uv, python = h.ROOT / ".venv" / "bin" / "uv", (h.ROOT / ".venv" / "bin" / "python").resolve()
        sh(str(uv), "venv", "-q", "-p", str(python), str(dest / ".venv"))
        sh(str(uv), "pip", "install", "-q", "--offline", "--python", str(dest / ".venv" / "bin" / "python"),
           "-r", str(dest / "requirements.txt"))
    assert not (dest / ".cache").exists()
    return dest


def in_namespace(ns: str, checkout: Path, argv: list[str], log: Path, extra_env: dict | None = None,
                 hide: tuple[Path, ...] = ()) -> subprocess.Popen:
    """Runs `checkout/target/{PROFILE}/ARGV` (the profile under test; or ARGV, when its program
    is an absolute path) in network namespace `ns` and a mount namespace of its own where the
    coordinator's checkout (and every directory in `hide`: other hosts' disks) is hidden under
    an empty tmpfs."""
    program = argv[0] if argv[0].startswith("/") else f"{checkout / 'target' / h.BIN.name}/{argv[0]}"
    hidden = "".join(f"mount -t tmpfs crl-hidden {d}; " for d in (h.ROOT, *hide))
    script = (f"set -e; mount --make-rprivate /; {hidden}cd {checkout}; exec {program} "
              + " ".join(f"'{a}'" for a in argv[1:]))
    env = {k: v for k, v in h.env().items()
           if not k.startswith("CRL_") and k not in ("PYTHONPATH", "PYTHONDONTWRITEBYTECODE")}
    env.update(extra_env or {})
    f = open(log, "ab")
    return subprocess.Popen(["ip", "netns", "exec", ns, "unshare", "-m", "sh", "-c", script], stdout=f,
                            stderr=subprocess.STDOUT, env=env, cwd="/")
