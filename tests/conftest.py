"""Integration tests start real processes: make sure the binaries exist, and build the
fixture suite's base policy once (cached in .cache/base) so that no test's time limit has to
include it."""
import os
import subprocess
import sys

sys.path.insert(0, os.path.dirname(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "python"))

from harness import BIN, CONFIGS, ROOT, env  # noqa: E402


def pytest_sessionstart(session):
    for b in ("coordinator", "actor", "learner", "crl-bench"):
        if not (BIN / b).exists():
            raise SystemExit(f"{BIN / b} is missing: run `make build` (or `make test`, which builds first)")
    r = subprocess.run([str(BIN / "learner"), "pretrain", "--config", str(CONFIGS / "fixture.toml")],
                       cwd=ROOT, env=env(), capture_output=True, text=True, timeout=1800)
    if r.returncode != 0:
        raise SystemExit(f"building the fixture base policy failed:\n{r.stderr[-3000:]}")
