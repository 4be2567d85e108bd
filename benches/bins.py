"""Where the benchmarks find crl's binaries: ``$CRL_BIN_DIR`` (``make bench`` sets
target/release; a relative path is from the repository root), else target/debug. One rule for
every benchmark, so that the build ``results.py`` records beside a figure is the one that ran."""
from __future__ import annotations

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN_DIR = ROOT / (os.environ.get("CRL_BIN_DIR") or "target/debug")


def crl_bin(name: str) -> str:
    """The path of crl binary ``name`` (actor, learner, coordinator)."""
    return str(BIN_DIR / name)
