"""The actor binary on its own: `actor suites`, `actor rollout`, and MCAP recordings."""
from __future__ import annotations

import json
import os

import pytest

from mcap.reader import make_reader

import harness as h


def test_suites_lists_train_and_held_out_tasks():
    r = h.run_cli("actor", "suites", "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert set(s["tabletop"]) >= {"train", "held_out"}
    assert len(s["tabletop"]["train"]) >= 8 and len(s["tabletop"]["held_out"]) >= 4
    assert not set(s["tabletop"]["train"]) & set(s["tabletop"]["held_out"])


def test_rollout_reports_success_and_speed_as_json():
    r = h.run_cli("actor", "rollout", "--suite", "tabletop", "--task", "place-red-bowl", "--policy", "expert",
                  "--episodes", "4", "--envs", "4", "--json", timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) >= {"suite", "task", "policy", "episodes", "success_rate", "steps_per_s"}
    assert out["success_rate"] == 1.0 and out["steps_per_s"] > 0
    r = h.run_cli("actor", "rollout", "--suite", "tabletop", "--task", "place-red-bowl", "--policy", "random",
                  "--episodes", "4", "--json", timeout=300)
    assert json.loads(r.stdout)["success_rate"] <= 0.25


def test_rollout_records_an_mcap_that_foxglove_can_play(tmp_path):
    path = tmp_path / "ep.mcap"
    r = h.run_cli("actor", "rollout", "--suite", "tabletop", "--task", "push-red-left", "--policy", "expert",
                  "--episodes", "2", "--envs", "2", "--record", str(path), timeout=300)
    assert r.returncode == 0, r.stderr
    counts: dict[str, int] = {}
    schemas: dict[str, str] = {}
    frames = []
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            schemas[channel.topic] = schema.name
            if schema.name == "foxglove.RawImage" and len(frames) < 3:
                frames.append(json.loads(message.data))
    assert schemas == {"/push-red-left/camera/rgb": "foxglove.RawImage", "/push-red-left/step": "crl.Step",
                       "/episodes": "crl.Episode"}
    assert counts["/episodes"] == 2
    assert counts["/push-red-left/camera/rgb"] == counts["/push-red-left/step"] > 10
    img = frames[0]
    assert (img["width"], img["height"], img["encoding"], img["step"]) == (64, 64, "rgb8", 192)
    import base64

    assert len(base64.b64decode(img["data"])) == 64 * 64 * 3


def _schedule(steps: list[int], slots: int, refill: bool) -> tuple[list[int], int]:
    """The order in which episodes of these lengths (one env step per decision) finish on
    ``slots`` slots, and the decisions it takes: refilled (a slot starts the next episode as
    soon as its own ends) or in waves of ``slots`` episodes started together. Within a
    decision, slots finish in index order."""
    if not refill:
        waves = [range(w, min(w + slots, len(steps))) for w in range(0, len(steps), slots)]
        return [e for wave in waves for e in sorted(wave, key=lambda e: (steps[e], e))], sum(max(steps[e] for e in w) for w in waves)
    pending = iter(range(len(steps)))
    held = [next(pending, None) for _ in range(slots)]   # slot -> its episode
    began = [0] * slots                                   # slot -> the decision its episode began at
    order, end = [], 0
    while any(e is not None for e in held):
        end, slot = min((began[s] + steps[held[s]], s) for s in range(slots) if held[s] is not None)
        order.append(held[slot])
        held[slot], began[slot] = next(pending, None), end
    return order, end


def test_a_slot_whose_episode_ended_starts_the_next_one_at_once(tmp_path):
    """The policy's batch stays full: with episodes of different lengths on 3 slots, each slot
    takes the next pending episode the moment its own ends, so episodes finish in the order that
    schedule gives rather than wave by wave, and the slot occupancy the rollout reports is that
    schedule's (its slots empty only at the tail)."""
    path = tmp_path / "ep.mcap"
    r = h.run_cli("actor", "rollout", "--suite", "crl.envs.fixture:suite", "--task", "reach-right", "--policy", "expert",
                  "--episodes", "8", "--envs", "3", "--image-size", "16", "--record", str(path), "--json", timeout=300)
    assert r.returncode == 0, r.stderr
    with open(path, "rb") as f:
        done = [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages() if ch.topic == "/episodes"]
    steps = {e["episode_id"]: e["steps"] for e in done}
    assert sorted(steps) == list(range(8)) and all(e["success"] for e in done)
    lengths = [steps[e] for e in range(8)]
    (refilled, decisions), (waves, _) = _schedule(lengths, 3, True), _schedule(lengths, 3, False)
    assert refilled != waves, f"episode lengths {lengths} do not tell the two schedules apart"
    assert [e["episode_id"] for e in done] == refilled
    report = json.loads(r.stdout.strip().splitlines()[-1])
    assert report["slot_occupancy"] == pytest.approx(sum(lengths) / (decisions * 3)), (lengths, decisions)
    assert report["slot_occupancy"] < 1.0


@pytest.mark.skipif(not (h.ROOT / ".venv-robosuite" / "bin" / "python").exists(),
                    reason="robosuite lives in its own venv: `make setup-robosuite`")
def test_the_actor_embeds_a_suites_own_venv():
    """robosuite pins numpy 1.26 and mujoco 3.3.7: the actor embeds .venv-robosuite."""
    r = h.run_cli("actor", "--python", str(h.ROOT / ".venv-robosuite"), "rollout", "--suite", "robosuite",
                  "--task", "Lift", "--policy", "expert", "--episodes", "2", "--envs", "2", "--json", timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads(r.stdout.strip().splitlines()[-1])["success_rate"] == 1.0


def test_a_suite_loads_by_entry_point_from_the_config():
    r = h.run_cli("actor", "rollout", "--suite", "crl.envs.fixture:suite", "--task", "reach-up", "--policy", "expert",
                  "--episodes", "3", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["success_rate"] == 1.0
    r = h.run_cli("actor", "rollout", "--suite", "crl.envs.nowhere:suite", "--task", "x", "--episodes", "1")
    assert r.returncode != 0 and "does not load" in r.stderr


def _allowed(pid: int) -> str:
    """The CPUs the kernel lets process ``pid`` run on (``Cpus_allowed_list``)."""
    return next(ln.split(":", 1)[1].strip() for ln in open(f"/proc/{pid}/status") if ln.startswith("Cpus_allowed_list"))


def test_actors_started_apart_on_one_host_take_a_cpu_each(tmp_path):
    """Actors started by hand with no thread settings (as systemd instances are) divide the
    host: each claims a CPU no other holds and pins itself to it; one more than there are
    CPUs runs unpinned on one thread; a SIGKILLed actor's CPU is free for the next."""
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        pytest.skip("one CPU: nothing to divide")
    env = {"CRL_CPU_CLAIMS": str(tmp_path / "claims"), "OMP_NUM_THREADS": ""}  # no thread settings
    port = h.free_port()
    procs = []

    def start(name):
        log = tmp_path / f"{name}.log"
        p = h.start(["actor", "--connect", f"tcp/127.0.0.1:{port}", "--id", name, "--processes", "1"], log, environ=env)
        procs.append(p)
        h.wait_for(lambda: "CPU" in log.read_text(), 60, f"{name} to say which CPU it holds")
        return p, log

    try:
        held = []
        for k in range(len(cpus)):
            p, log = start(f"a{k}")
            assert "holds CPU" in log.read_text(), log.read_text()
            held.append(_allowed(p.pid))
        assert sorted(held) == [str(c) for c in cpus], f"one CPU each, all different: {held}"
        extra, log = start("extra")
        assert "every CPU this actor may use is held" in log.read_text(), log.read_text()
        assert _allowed(extra.pid) == _allowed(os.getpid()), "unpinned"
        procs[0].kill()
        procs[0].wait(10)
        late, log = start("late")
        assert _allowed(late.pid) == held[0], (held, _allowed(late.pid), log.read_text())
    finally:
        h.stop_all(procs)


def _members(log) -> dict[str, int]:
    """{member id: pid} of the latest start of each member in a host actor's log."""
    import re

    return {m.group(1): int(m.group(2)) for m in re.finditer(r"actor process started actor=(\S+) pid=(\d+)", h.plain_log(log))}


def test_one_actor_command_fills_the_host_with_a_pinned_supervised_process_per_cpu(tmp_path):
    """`actor --connect` and nothing else on this host starts an actor process per CPU, each
    pinned to its own; one SIGKILLed mid-run is started again; together they run the whole run,
    and the command exits 0 when it ends."""
    import signal

    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        pytest.skip("one CPU: one process is the whole host")
    run, port = tmp_path / "run", h.free_port()
    claims = {"CRL_CPU_CLAIMS": str(tmp_path / "claims")}
    # Slowed episodes: the run lasts long enough to kill a process in it.
    slow = ["--set", "suite.perturbations={reach-left={delay=0.1}}", "--set", 'suite.train=["reach-left"]']
    coord = h.coordinator(h.CONFIGS / "fixture.toml", run, port, "--actors", "0", *slow, environ=claims)
    log = tmp_path / "host.log"
    host = h.start(["actor", "--connect", f"tcp/127.0.0.1:{port}", "--id", "box"], log,
                   environ={**claims, "OMP_NUM_THREADS": ""})
    try:
        h.wait_for(lambda: len(_members(log)) == len(cpus), 60, "a process per CPU")
        first = _members(log)
        assert sorted(first) == [f"box-{k}" for k in range(len(cpus))], first
        assert sorted(_allowed(pid) for pid in first.values()) == [str(c) for c in cpus], "each pinned to its own CPU"
        h.wait_for(lambda: (run / "learner" / "episodes.log").exists() and len(h.accepted_episodes(run)) >= 4,
                   180, "training to start")
        os.kill(first["box-0"], signal.SIGKILL)
        h.wait_for(lambda: _members(log).get("box-0") not in (None, first["box-0"]), 60, "box-0 to start again")
        assert "starting it again" in h.plain_log(log)
        assert h.wait(coord, 600, run.parent / "run.coordinator.log") == 0, h.logs(run)
        assert h.wait(host, 90, log) == 0, h.plain_log(log)[-3000:]
    finally:
        h.stop_all([host, coord])
    text = h.plain_log(run.parent / "run.coordinator.log")
    for k in range(len(cpus)):
        assert f"actor joined actor=box-{k}" in text, text[-3000:]
    assert "every actor process of this host finished" in h.plain_log(log)
    m = h.matrix(run)
    assert len(m["S"]) == len(m["tasks"]), "the whole run"
