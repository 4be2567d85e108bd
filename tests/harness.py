"""What the multi-process tests share: the built binaries, free ports, a run started as a
user would (`coordinator start CONFIG`), and readers for what it writes."""
from __future__ import annotations

import json
import re
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = ROOT / "target" / "debug"
CONFIGS = Path(__file__).resolve().parent / "configs"
PY = ROOT / ".venv" / "bin" / "python"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def env() -> dict:
    e = dict(os.environ)
    e.setdefault("RUST_LOG", "info")
    e["RUST_BACKTRACE"] = "0"
    return e


def start(args: list[str], log: Path, **kw) -> subprocess.Popen:
    """Starts a crl binary (``[name, *args]``) with its output in ``log``."""
    log.parent.mkdir(parents=True, exist_ok=True)
    f = open(log, "ab")
    return subprocess.Popen([str(BIN / args[0]), *args[1:]], stdout=f, stderr=subprocess.STDOUT,
                            env=env(), cwd=ROOT, **kw)


def coordinator(config: str | Path, run_dir: Path, port: int, *extra: str, log: Path | None = None) -> subprocess.Popen:
    cfg = [str(config)] if str(config) else []
    return start(["coordinator", "start", *cfg, "--run-dir", str(run_dir),
                  "--listen", f"tcp/127.0.0.1:{port}", *extra], log or run_dir.parent / f"{run_dir.name}.coordinator.log")


def actor(port: int, actor_id: str, log: Path, *extra: str) -> subprocess.Popen:
    return start(["actor", "--connect", f"tcp/127.0.0.1:{port}", "--id", actor_id, *extra], log)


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
    plain = re.sub(r"\x1b\[[0-9;]*m", "", log.read_text())
    return int(re.findall(rf'started name="{name}" pid=(\d+)', plain)[-1])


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
