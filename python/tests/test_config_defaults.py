"""The Python mirror of the run config's defaults (``crl.config``) equals the Rust config's
(``proto/src/config/``, printed by ``coordinator defaults --json``) key by key, so that the
plain loop and the tests build exactly the config a real run resolves."""
from __future__ import annotations

import json
import subprocess
from pathlib import Path

from crl.config import default_config

ROOT = Path(__file__).resolve().parents[2]


def flatten(d: dict, prefix: str = "") -> dict:
    """``{"grpo.lr": 2e-05, ...}``: every leaf key of a nested config dict."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v and k not in ("perturbations", "extra_episodes", "options"):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def rust_defaults() -> dict:
    """``coordinator defaults --json``, flattened."""
    exe = ROOT / "target" / "debug" / "coordinator"
    assert exe.exists(), f"{exe} is missing: build it with `make build`"
    return flatten(json.loads(subprocess.run([str(exe), "defaults", "--json"], check=True,
                                             capture_output=True, text=True).stdout))


def compare(rust: dict, py: dict) -> tuple[list, list, list]:
    """Keys only Rust has, keys only Python has, and keys whose defaults differ."""
    common = set(rust) & set(py)
    return sorted(set(rust) - set(py)), sorted(set(py) - set(rust)), sorted(k for k in common if rust[k] != py[k])


def test_the_python_defaults_equal_the_rust_defaults_key_by_key():
    rust, py = rust_defaults(), flatten(default_config())
    missing, extra, differ = compare(rust, py)
    assert not missing, f"keys the Rust config has and crl.config lacks: {missing}"
    assert not extra, f"keys crl.config has and the Rust config does not: {extra}"
    assert not differ, "defaults that differ: " + ", ".join(f"{k}: rust {rust[k]!r} python {py[k]!r}" for k in differ)


def test_the_comparison_sees_a_changed_a_missing_and_an_extra_default():
    rust = rust_defaults()
    changed = flatten(default_config(grpo__lr=1.0))
    assert compare(rust, changed) == ([], [], ["grpo.lr"])
    lacking = {k: v for k, v in flatten(default_config()).items() if k != "methods.ewc.lambda"}
    assert compare(rust, lacking) == (["methods.ewc.lambda"], [], [])
    assert compare(rust, {**flatten(default_config()), "grpo.momentum": 0.9}) == ([], ["grpo.momentum"], [])
