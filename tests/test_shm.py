"""Adapter frames through shared memory on one host: a learner SIGKILLed while it holds
shared-memory segments leaves them in /dev/shm, and the next learner to put a large frame
removes them (the segments of a live process stay). A process that exits cleanly unlinks its
pool; Zenoh's own bookkeeping segments (about 1.3 MB a process) are reclaimed by the next one."""
import json
import signal
import subprocess
import time
from pathlib import Path

import pytest

import harness as h
from harness import BIN, env, free_port

SHM = Path("/dev/shm")


def zenoh_segments() -> set[Path]:
    return set(SHM.glob("*.zenoh"))


def mapped_by(pid: int | str) -> set[Path]:
    """The Zenoh segments process `pid` has mapped: another crl process on this host (a study,
    a second test run) has its own, and they are neither this test's orphans nor its leftovers."""
    try:
        lines = Path(f"/proc/{pid}/maps").read_text().splitlines()
    except OSError:  # the process has gone, or is not ours to read
        return set()
    fields = (line.split(maxsplit=5) for line in lines)  # address perms offset dev inode [path]
    return {Path(f[5]) for f in fields if len(f) == 6 and f[5].startswith("/dev/shm/") and f[5].endswith(".zenoh")}


def size(files: set[Path]) -> int:
    """Their bytes; a segment another process unlinks meanwhile counts nothing."""
    return sum(f.stat().st_size for f in files if f.exists())


def mapped_by_live_processes() -> set[Path]:
    return set().union(*(mapped_by(d.name) for d in Path("/proc").iterdir() if d.name.isdigit()))


def broadcast(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([str(BIN / "crl-bench"), "broadcast", "--port", str(free_port()), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env(), **kw)


@pytest.mark.skipif(not SHM.is_dir(), reason="no /dev/shm on this host")
def test_a_killed_learners_shared_memory_is_reclaimed_by_the_next(tmp_path):
    before = zenoh_segments()
    # A learner's session putting 20 MB adapter frames to 2 actor sessions, killed mid-run.
    p = broadcast("--receivers", "2", "--sizes-mb", "20", "--repeats", "200")
    seen = 0
    deadline = time.time() + 120
    while seen < 3 and time.time() < deadline:
        line = p.stderr.readline()
        assert line or p.poll() is None, f"the broadcast ended early: {p.stderr.read()[-2000:]}"
        seen += "repeat" in line
    assert seen >= 3, "the broadcast never got going"
    held = mapped_by(p.pid)
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=30)
    orphans = (zenoh_segments() - before) & held
    assert orphans, "a learner putting 20 MB frames should hold shared-memory segments"
    assert size(orphans) >= 3 * 20_000_000, "its pool holds three frames"

    # The next learner to put a large frame clears them, then exits cleanly with its own gone.
    q = broadcast("--receivers", "1", "--sizes-mb", "2", "--repeats", "2")
    out, err = q.communicate(timeout=120)
    assert q.returncode == 0, err[-2000:]
    row = json.loads(out.strip().splitlines()[-1])["sizes"][0]
    assert row["crl_route"] == "Shm", row
    left = zenoh_segments() & orphans
    assert not left, f"segments of the killed learner still in /dev/shm: {sorted(map(str, left))}"
    kept = size(zenoh_segments() - before - mapped_by_live_processes())
    assert kept < 4_000_000, f"the second learner left {kept} bytes in /dev/shm: its pool outlived it"


def test_a_run_with_every_adapter_in_shared_memory_gives_the_same_matrix(tmp_path):
    """The fixture run twice: every adapter frame put from shared memory (`zenoh.shm_min_kb =
    0`), and as bytes (its frames are below the default 1 MiB); both local actors apply every
    version, and the runs' matrices are the same."""
    matrices = {}
    for name, sets in (("shm", ["--set", "zenoh.shm_min_kb=0"]), ("bytes", [])):
        run = tmp_path / name
        p = h.coordinator(h.CONFIGS / "fixture.toml", run, h.free_port(), "--actors", "2", *sets)
        assert h.wait(p, 300, run.parent / f"{name}.coordinator.log") == 0, h.logs(run)
        through_shm = "go through shared memory" in h.plain_log(run / "logs" / "learner.log")
        assert through_shm == (name == "shm"), f"{name}: the learner's log says shared memory: {through_shm}"
        events = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
        applied = {}
        for e in events:
            if e.get("event") == "adapter_applied":
                applied[e["actor"]] = max(applied.get(e["actor"], -1), e["version"])
        assert sorted(applied) == ["local-0", "local-1"] and min(applied.values()) >= 1, applied
        matrices[name] = {k: v for k, v in h.matrix(run).items() if k != "metrics"}
    assert matrices["shm"] == matrices["bytes"]
