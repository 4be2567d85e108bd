"""Benchmark: latency from the learner publishing an adapter version to every local actor
having applied it, against a bare Zenoh transfer of the same bytes, in one command.

    make bench-adapter    # or: .venv/bin/python benches/adapter_latency.py

It runs a miniature fixture run with two actors and reads the learner's `update` events
(publish time) and the actors' `adapter_applied` events from `metrics.jsonl`. Actors swap
adapters between episodes, when they lease the next work item, so the figure includes
waiting for that lease. The baseline puts a payload of the adapter's size from one Zenoh
session to another on loopback and times its arrival.
"""
from __future__ import annotations

import json
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
import harness as h  # noqa: E402


def crl_latencies(tmp: Path) -> tuple[list[float], int]:
    run = tmp / "run"
    p = h.coordinator(h.CONFIGS / "fixture.toml", run, h.free_port(), "--actors", "2",
                      "--set", "stage.episodes_per_task=64")
    assert h.wait(p, 600, tmp / "run.coordinator.log") == 0, h.logs(run)
    events = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
    published = {e["version"]: e["time_ms"] for e in events if e.get("event") == "update"}
    applied: dict[int, dict[str, int]] = {}
    for e in events:
        if e.get("event") == "adapter_applied":
            applied.setdefault(e["version"], {})[e["actor"]] = e["time_ms"]
    lat = [max(applied[v].values()) - published[v] for v in published if len(applied.get(v, {})) == 2]
    size = (run / "adapters" / "stage-1" / "adapter_model.safetensors").stat().st_size
    return lat, size


def zenoh_latency(size: int, n: int = 30) -> list[float]:
    import zenoh

    port = h.free_port()
    a = zenoh.Config()
    a.insert_json5("mode", '"peer"')
    a.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    a.insert_json5("scouting/multicast/enabled", "false")
    b = zenoh.Config()
    b.insert_json5("mode", '"peer"')
    b.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    b.insert_json5("scouting/multicast/enabled", "false")
    out = []
    with zenoh.open(a) as za, zenoh.open(b) as zb:
        got = threading.Event()
        zb.declare_subscriber("bench/adapter", lambda s: got.set())
        time.sleep(0.5)
        payload = bytes(size)
        for _ in range(n):
            got.clear()
            t0 = time.perf_counter()
            za.put("bench/adapter", payload)
            got.wait(5)
            out.append((time.perf_counter() - t0) * 1000)
    return out


def main() -> None:
    with tempfile.TemporaryDirectory() as d:
        lat, size = crl_latencies(Path(d))
    base = zenoh_latency(size)
    c50, b50 = statistics.median(lat), statistics.median(base)
    print(f"adapter {size} bytes: publish → all 2 actors applied p50 {c50:.1f} ms, max {max(lat):.1f} ms "
          f"({len(lat)} versions); bare Zenoh transfer p50 {b50:.2f} ms; ratio {c50 / b50:.1f}")
    print(json.dumps({"bench": "adapter_latency", "adapter_bytes": size, "crl_p50_ms": c50, "crl_max_ms": max(lat),
                      "zenoh_p50_ms": b50, "ratio": c50 / b50, "versions": len(lat)}))


if __name__ == "__main__":
    main()
