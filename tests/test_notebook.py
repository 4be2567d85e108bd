"""examples/live_metrics.ipynb executed with nbclient against a real miniature run: it
connects to the coordinator's router, follows the run to its end, leaves a figure (matrix,
returns, learning curves) and shows the newest stage's evaluation videos."""
from __future__ import annotations

import json
import os
import subprocess

import pytest

import harness as h

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOK = h.ROOT / "examples" / "live_metrics.ipynb"
SLOW = ["--set", "suite.perturbations={reach-left={delay=0.02}, reach-right={delay=0.02}}"]


@pytest.fixture(scope="module")
def kernel():
    """The venv's ``python3`` kernelspec, installed into the venv if it is missing."""
    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel

    try:
        KernelSpecManager().get_kernel_spec("python3")
    except NoSuchKernel:
        subprocess.run([str(h.PY), "-m", "ipykernel", "install", "--sys-prefix"], check=True)
    return "python3"


def test_the_notebook_follows_a_live_run(tmp_path, kernel, monkeypatch):
    run = tmp_path / "run"
    port = h.free_port()
    out = tmp_path / "received.json"
    log = run.parent / "run.coordinator.log"
    p = h.coordinator(h.CONFIGS / "fixture.toml", run, port, "--actors", "1", "--set", "actors.videos_per_eval=1", *SLOW)
    try:
        # The kernel inherits these; the notebook reads them in its parameters cell.
        monkeypatch.setenv("CRL_ENDPOINT", f"tcp/127.0.0.1:{port}")
        monkeypatch.setenv("WATCH_SECONDS", "180")
        monkeypatch.setenv("CRL_NOTEBOOK_OUT", str(out))
        monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
        nb = nbformat.read(NOTEBOOK, as_version=4)
        nbclient.NotebookClient(nb, kernel_name=kernel, timeout=240,
                                resources={"metadata": {"path": str(NOTEBOOK.parent)}}).execute()
        assert h.wait(p, 120, log) == 0, h.logs(run)
    finally:
        if p.poll() is None:
            p.terminate()
            p.wait(30)

    got = json.loads(out.read_text())
    assert got["runs"] == ["fixture"]
    assert got["counts"]["status"] > 0 and got["status"]["run"] == "fixture"
    assert got["status"]["phase"] == "done", "the notebook followed the run to its end"
    assert got["counts"]["metrics/row"] >= 1 and got["rows"][0]["stage"] == 0
    assert got["counts"]["metrics/success_matrix"] >= 1
    m = got["matrix"]
    assert m["tasks"] == ["reach-left", "reach-right"] and m["held_out"] == ["reach-up-left"]
    assert len(m["S0"]) == 2 and len(m["H0"]) == 1
    # What the run wrote to disk agrees with what the notebook heard last.
    assert m == h.matrix(run)
    assert got["counts"]["metrics/learner"] >= 1 and all("mean_return" in u for u in got["updates"])

    # The watching cell ends with the status line and the last figure.
    loop = next(c for c in nb.cells if c.cell_type == "code" and "while True" in c.source)
    kinds = [o.get("output_type") for o in loop.outputs]
    assert "error" not in kinds, loop.outputs
    images = [o for o in loop.outputs if o.get("output_type") == "display_data" and "image/png" in o.get("data", {})]
    assert len(images) == 1, loop.outputs
    text = "".join(o.get("text", "") for o in loop.outputs if o.get("output_type") == "stream")
    assert "[fixture] done" in text and "run finished" in text, text

    # Then the newest stage's evaluation videos, one per task, embedded.
    cell = next(c for c in nb.cells if c.cell_type == "code" and "latest_videos(" in c.source)
    html = [o["data"]["text/html"] for o in cell.outputs if o.get("output_type") == "display_data" and "text/html" in o.get("data", {})]
    videos = [x for x in html if "<video" in x]
    assert len(videos) == len(m["tasks"]) + len(m["held_out"]), cell.outputs
    assert all("data:video/mp4;base64," in v for v in videos)
    assert any(f"stage-{len(m['tasks'])}" in x for x in html)
