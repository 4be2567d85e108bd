"""The Python side installs as a package (pyproject.toml): in a fresh venv without the
checkout on its path, `pip install` of the repository gives a working crl.client — Zenoh,
numpy and matplotlib, and no torch."""
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
UV = ROOT / ".venv" / "bin" / "uv"


def test_the_client_installs_and_runs_without_torch_or_the_checkout(tmp_path):
    venv = tmp_path / "notebook"
    subprocess.run([str(UV), "venv", "-q", "-p", sys.executable, str(venv)], check=True)
    py = venv / "bin" / "python"
    r = subprocess.run([str(UV), "pip", "install", "-q", "--python", str(py), str(ROOT)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    probe = (
        "import importlib.util, sys\n"
        "import crl.client as c\n"
        f"assert not c.__file__.startswith({str(ROOT)!r}), c.__file__\n"
        "assert importlib.util.find_spec('torch') is None, 'torch came with the client'\n"
        "s = c.RunState()\n"
        "s.apply('crl/demo/metrics/row', b'{\"stage\": 0, \"success\": [0.5], \"held_out_success\": [], \"tasks\": [\"t\"], \"held_out\": []}')\n"
        "print(c.parse_key('crl/demo/status'), s.runs())\n"
        "import zenoh, matplotlib\n"
    )
    out = subprocess.run([str(py), "-c", probe], capture_output=True, text=True, cwd=tmp_path, env={"PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr[-3000:]
    assert "('demo', 'status')" in out.stdout, out.stdout
