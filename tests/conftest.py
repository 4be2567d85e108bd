"""Integration tests start real processes: make sure the binaries exist first."""
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "python"))

from harness import BIN  # noqa: E402


def pytest_sessionstart(session):
    for b in ("coordinator", "actor", "learner"):
        if not (BIN / b).exists():
            raise SystemExit(f"{BIN / b} is missing: run `make build` (or `make test`, which builds first)")
