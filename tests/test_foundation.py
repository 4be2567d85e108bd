"""The distributed machinery with real processes over real Zenoh on loopback: a coordinator,
a learner and actors on the numpy fixture suite."""
from __future__ import annotations

import json
import os
import re
import signal
import time

import pytest

import harness as h

FIXTURE = h.CONFIGS / "fixture.toml"
# Every stage trains ceil(16 / (4 × 2)) = 2 rounds of 2 groups of 4 episodes.
EPISODES_PER_STAGE = 16
STAGES = 2
# Leases of evaluation work: (stages + the base) × 3 tasks × ceil(8 states / 4 a chunk).
EVAL_CHUNKS = (STAGES + 1) * 3 * -(-8 // 4)


def slow_run_with_an_extra_actor(tmp_path, actor_id, *sets: str, envs: int = 4, local: int = 1):
    """A run whose steps are slow (so an actor is caught mid-lease), `local` local actors, and
    one more started by the test with `envs` envs, every actor logging the leases it takes;
    returns (run, coordinator, extra actor, its log, port) once the extra actor holds a
    training lease."""
    run = tmp_path / "run"
    port = h.free_port()
    # One stage of reach-left at 0.2 s a step: a lease (4 episodes stepped together) takes
    # ~1 s, long enough to be caught holding it.
    slow = ["--set", "suite.perturbations={reach-left={delay=0.2}}", "--set", 'suite.train=["reach-left"]', *sets]
    p = h.coordinator(FIXTURE, run, port, "--actors", str(local), *slow, environ=LEASES_LOGGED)
    log = tmp_path / f"{actor_id}.log"
    extra = h.start(["actor", "--connect", f"tcp/127.0.0.1:{port}", "--id", actor_id, "--processes", "1", "--envs", str(envs)],
                    log, environ=LEASES_LOGGED)
    # Polled often: a training lease lasts about a second, and it must be caught while held.
    h.wait_for(lambda: leased_work(log) and leased_work(log)[-1][2] == "Train", 240, f"{actor_id} to hold a training lease",
               interval=0.02)
    return run, p, extra, log, port


def leases_completed(log, line):
    """The count of acknowledged leases an actor's ``line`` ("run finished", "stopped
    serving") reports."""

    m = re.search(rf"{line} actor=\S+ leases_completed=(\d+)", h.plain_log(log))
    assert m, f"no {line!r} line with leases_completed in {log}"
    return int(m.group(1))


def leased_work(log):
    """(lease id, work id, kind) of each lease an actor's debug log says it took."""

    found = re.findall(r"leased actor=\S+ lease=(\d+) work=(\d+) task=\S+ kind=(\w+)", h.plain_log(log))
    return [(int(a), int(b), k) for a, b, k in found]


def _tail_leases(log, after_last_lease: bool = True) -> list[int]:
    """The leases an actor's debug log says it took to fill a tail (after its last lease, or
    in the whole run)."""
    text = h.plain_log(log)
    if after_last_lease:
        text = text[text.rfind(" leased actor="):]
    return [int(x) for x in re.findall(r"leased at a tail lease=(\d+) work=\d+ joined=true", text)]


# Actors log each lease they take at debug level: the tests that need to know what an actor
# held read it from there.
LEASES_LOGGED = {"RUST_LOG": "info,actor=debug"}


def cpu_list(text):
    """The CPUs of a list such as "0-2,5"."""
    out = set()
    for part in text.split(","):
        a, _, b = part.partition("-")
        out.update(range(int(a), int(b or a) + 1))
    return out


def test_two_actors_deliver_every_episode_exactly_once_on_disjoint_cores(tmp_path):
    run = tmp_path / "run"
    port = h.free_port()
    p = h.coordinator(FIXTURE, run, port, "--actors", "2")
    assert h.wait(p, 240, run.parent / "run.coordinator.log") == 0, h.logs(run)
    # Each local actor was pinned to its own share of the CPUs and sized torch to it; the
    # learner (its updates take turns with the rollouts at max_policy_lag 0) has them all.
    cpus = sorted(os.sched_getaffinity(0))
    each = max(1, len(cpus) // 2)
    shares = []
    for i in range(2):
        line = next(ln for ln in h.plain_log(run / "logs" / f"actor-{i}.log").splitlines() if "simulators and policy ready" in ln)
        fields = dict(f.split("=", 1) for f in line.split() if "=" in f)
        shares.append(cpu_list(fields["cpus"]))
        assert len(shares[i]) == each and int(fields["torch_threads"]) == each, line
    assert len(cpus) < 2 or not shares[0] & shares[1], f"actors share CPUs: {shares}"
    learner = next(ln for ln in h.plain_log(run / "logs" / "learner.log").splitlines() if "embedded python ready" in ln)
    assert f"threads={len(cpus)}" in learner, learner
    ids = h.accepted_episodes(run)
    assert len(ids) == STAGES * EPISODES_PER_STAGE
    assert len(set(ids)) == len(ids), "an episode was accepted twice"
    s = h.learner_summary(run)
    assert s["episodes_accepted"] == len(ids) and s["duplicates"] == 0 and s["bad_frames"] == 0
    m = h.matrix(run)
    assert len(m["S"]) == STAGES and len(m["S0"]) == 2
    # Both actors did work: each completed leases the coordinator acknowledged, and the
    # acknowledged leases add up to the run's work (2 rounds of 2 groups a stage, and the
    # evaluations' chunks).
    done = [leases_completed(run / "logs" / f"actor-{i}.log", "run finished") for i in range(2)]
    assert all(n > 0 for n in done), done
    assert sum(done) == STAGES * 4 + EVAL_CHUNKS, done


def test_an_actor_that_fills_its_tail_from_a_second_lease_delivers_every_episode_exactly_once(tmp_path):
    """`actors.fill_tail` (the default): one actor with 8 envs, every work item 4 episodes (a
    GRPO group, an evaluation chunk). Its envs left idle by the first item run the next one,
    leased at once and published under its own lease: the actor says how often it filled a
    tail, and each lease it took is completed once (the acknowledged leases add up to the
    run's work), every training episode is accepted once and every evaluation state counted
    once. The same run with `fill_tail` off, beside it, gives the same matrix and the same
    last adapter, byte for byte: each episode samples from its own stream, so what shared its
    policy calls changes nothing."""
    # Actions turned by 80°: the base reaches the goal from some states and not others, so
    # groups have mixed rewards and the updates change the adapter (with nothing learned,
    # equal adapters would show nothing).
    sets = ["--actors", "1", "--set", "actors.envs_per_actor=8",
            "--set", "suite.perturbations={reach-left={rotate=80}, reach-right={rotate=80}}"]
    run, alone = tmp_path / "run", tmp_path / "alone"
    p = h.coordinator(FIXTURE, run, h.free_port(), *sets, environ=LEASES_LOGGED)
    q = h.coordinator(FIXTURE, alone, h.free_port(), *sets, "--set", "actors.fill_tail=false")
    assert h.wait(p, 240, run.parent / "run.coordinator.log") == 0, h.logs(run)
    assert h.wait(q, 240, alone.parent / "alone.coordinator.log") == 0, h.logs(alone)
    a, b = h.matrix(run), h.matrix(alone)
    assert a["S0"] != [1.0] * len(a["S0"]), "the base must fail somewhere, or nothing is learned and the check is empty"
    assert (a["S0"], a["S"], a["H"]) == (b["S0"], b["S"], b["H"])
    last = lambda r: (r / "adapters" / f"stage-{STAGES}" / "adapter_model.safetensors").read_bytes()  # noqa: E731
    first = (run / "adapters" / "stage-1" / "adapter_model.safetensors").read_bytes()
    assert last(run) != first, "the adapter must change from stage to stage, or equal adapters show nothing"
    assert last(run) == last(alone), "filling tails changed what the run learned"
    assert re.search(r"run finished .*tails_filled=0\b", h.plain_log(alone / "logs" / "actor-0.log"))
    log = run / "logs" / "actor-0.log"
    completed = leases_completed(log, "run finished")
    tails = int(re.search(r"run finished .*tails_filled=(\d+)", h.plain_log(log)).group(1))
    assert completed == STAGES * 4 + EVAL_CHUNKS, (completed, tails)
    # Each evaluation's two chunks of a task fill each other's envs: at least once a task.
    assert tails >= STAGES + 1, (completed, tails)
    assert len(_tail_leases(log, after_last_lease=False)) == tails
    ids = h.accepted_episodes(run)
    assert len(ids) == STAGES * EPISODES_PER_STAGE and len(set(ids)) == len(ids), ids
    s = h.learner_summary(run)
    assert s["duplicates"] == 0 and s["refused"] == 0 and s["bad_frames"] == 0, s
    h.evaluated_once(run, 8)


def test_at_policy_lag_one_actors_roll_out_the_next_round_while_the_learner_updates(tmp_path):
    """grpo.max_policy_lag = 1: round r + 1 is leased before round r's update, so an update
    trains on episodes acted with the previous adapter (policy_lag 1, never more); nothing is
    dropped as stale and every episode is trained on once.

    A multitask stage makes that certain rather than a matter of timing: each round has a
    reach-left group and a reach-right group, and reach-right's steps are slow (a group takes
    longer than an idle actor's retry), so while one actor rolls out round 0's reach-right
    group (holding round 0's update back), the other finishes its quick group and leases round
    1's reach-left group, which it acts with the adapter round 0's update has not yet replaced.
    Each update still trains its own round's two groups, not the first two to complete."""
    run = tmp_path / "run"
    p = h.coordinator(FIXTURE, run, h.free_port(), "--actors", "2", "--set", "grpo.max_policy_lag=1",
                      "--set", 'run.method="multitask"', "--set", "suite.perturbations={reach-right={delay=0.15}}")
    assert h.wait(p, 240, run.parent / "run.coordinator.log") == 0, h.logs(run)
    ids = h.accepted_episodes(run)
    # The one multitask stage trains both tasks' episodes (what the sequential stages train one by one).
    assert sorted(ids) == sorted(set(ids)) and len(ids) == 2 * EPISODES_PER_STAGE
    updates = [json.loads(line) for line in (run / "learner" / "metrics.jsonl").read_text().splitlines()]
    lags = [u["policy_lag"] for u in updates if u["event"] == "update"]
    # One stage of 2 × 16 episodes in rounds of 2 groups of 4: 4 updates; the second trains round 1.
    assert len(lags) == 4 and lags[1] == 1 and max(lags) == 1, lags
    assert all(sorted(u["tasks"]) == ["reach-left", "reach-right"] for u in updates), updates
    assert "stale episode dropped" not in h.plain_log(run / "logs" / "learner.log")
    assert "episodes never arrived" not in (run.parent / "run.coordinator.log").read_text()


def test_a_killed_actor_loses_nothing(tmp_path):
    """SIGKILL an actor while it holds a lease: the lease goes back to the queue, the other
    actor reruns it, the learner drops the duplicates and still gets every episode once."""

    run, p, victim, log, _ = slow_run_with_an_extra_actor(tmp_path, "victim")
    coord_log = run.parent / "run.coordinator.log"
    victim.send_signal(signal.SIGKILL)
    victim.wait()
    held = leased_work(log)[-1]
    assert h.wait(p, 300, coord_log) == 0, h.logs(run)
    ids = h.accepted_episodes(run)
    assert sorted(ids) == sorted(set(ids)) and len(ids) == EPISODES_PER_STAGE
    # The coordinator put the victim's lease back in the queue, and the other actor ran it.
    back = re.search(r"actor left; its leases go back to the queue actor=victim requeued=(\d+)", h.plain_log(coord_log))
    assert back and int(back.group(1)) >= 1, h.plain_log(coord_log)[-3000:]
    # It ran it as its next item, or in the tail of the item it was running.
    local = run / "logs" / "actor-0.log"
    rerun = [w for _, w, _ in leased_work(local)]
    rerun += [int(w) for w in re.findall(r"leased at a tail lease=\d+ work=(\d+) joined=true", h.plain_log(local))]
    assert held[1] in rerun, f"work {held[1]}, which the victim held, never ran again: {rerun}"


def test_an_episode_with_a_nan_reward_is_refused_and_its_group_still_trains(tmp_path):
    """A simulator that returns NaN for some episodes: the learner refuses those episodes
    (counted, logged with the reason), their groups complete without them, and no update is
    skipped for a non-finite loss."""
    run = tmp_path / "run"
    p = h.coordinator(FIXTURE, run, h.free_port(), "--actors", "1",
                      "--set", "suite.perturbations={reach-left={nan_every=3}, reach-right={nan_every=3}}")
    assert h.wait(p, 300, run.parent / "run.coordinator.log") == 0, h.logs(run)
    s = h.learner_summary(run)
    assert s["refused"] > 0 and s["episodes_accepted"] == STAGES * EPISODES_PER_STAGE, s
    log = h.plain_log(run / "logs" / "learner.log")
    assert "refused a malformed episode: a reward is not finite" in log
    assert "non-finite loss" not in log
    updates = [json.loads(line) for line in (run / "learner" / "metrics.jsonl").read_text().splitlines()]
    assert updates and all(not u["stats"].get("skipped") or "equal rewards" in u["stats"].get("reason", "") for u in updates), updates


def test_an_actor_started_before_the_coordinator_waits_and_joins(tmp_path):
    run = tmp_path / "run"
    port = h.free_port()
    early_log = tmp_path / "early.log"
    early = h.actor(port, "early", early_log, "--envs", "4")
    time.sleep(2.0)
    assert early.poll() is None, early_log.read_text()
    p = h.coordinator(FIXTURE, run, port, "--actors", "0")
    assert h.wait(p, 240, run.parent / "run.coordinator.log") == 0, h.logs(run)
    assert h.wait(early, 30) == 0
    assert len(h.accepted_episodes(run)) == STAGES * EPISODES_PER_STAGE
    assert "run finished" in early_log.read_text()


def test_a_simulator_that_raises_is_reported_and_the_run_goes_on(tmp_path):
    run = tmp_path / "run"
    port = h.free_port()
    p = h.coordinator(FIXTURE, run, port, "--actors", "1", "--set", 'suite.train=["flaky"]')
    assert h.wait(p, 240, run.parent / "run.coordinator.log") == 0, h.logs(run)
    s = h.learner_summary(run)
    assert s["episode_errors"] > 0
    assert "simulator raised in step" in (run / "logs" / "actor-0.log").read_text()
    assert len(h.matrix(run)["S"]) == 1


def test_an_unknown_config_key_is_named(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(FIXTURE.read_text().replace("group_size = 4", "group_sise = 4"))
    r = h.run_cli("coordinator", "check", str(cfg))
    assert r.returncode != 0
    assert "group_sise" in r.stderr and "bad.toml" in r.stderr, r.stderr
    r = h.run_cli("coordinator", "check", str(FIXTURE), "--set", "stage.epsiodes=3")
    assert r.returncode != 0 and "epsiodes" in r.stderr


@pytest.mark.parametrize("override,name", [('suite.train=["reach-sideways"]', "reach-sideways"),
                                           ('suite.name="nosuch"', "nosuch")])
def test_an_unknown_task_or_suite_fails_before_anything_starts(tmp_path, override, name):
    run = tmp_path / "run"
    r = h.run_cli("coordinator", "start", str(FIXTURE), "--run-dir", str(run), "--set", override)
    assert r.returncode != 0
    assert name in r.stderr, r.stderr
    assert ("reach-left" in r.stderr) or ("tabletop" in r.stderr), "lists what exists: " + r.stderr
    assert not (run / "logs").exists(), "nothing was started"


@pytest.mark.parametrize("fill", [False, True], ids=["one-lease", "tail-filled"])
def test_sigterm_hands_the_lease_back_and_exits_cleanly(tmp_path, fill):
    """SIGTERM mid-item: the lease the actor holds goes back to the queue at once. With
    `actors.fill_tail`, 8 envs and no other actor it holds two (a round's two groups: its item
    and the one filling its idle envs), and both go back; the run, left without actors, is
    given one that finishes it."""
    sets = ["--set", f"actors.fill_tail={str(fill).lower()}"]
    run, p, polite, log, port = slow_run_with_an_extra_actor(tmp_path, "polite", *sets, envs=8 if fill else 4,
                                                             local=0 if fill else 1)
    if fill:
        h.wait_for(lambda: _tail_leases(log), 60, "polite to fill its tail from a second lease")
    coord_log = run.parent / "run.coordinator.log"
    polite.send_signal(signal.SIGTERM)
    assert h.wait(polite, 30) == 0, log.read_text()
    held = [leased_work(log)[-1][0], *_tail_leases(log)]
    assert len(held) == 1 + fill, held
    assert "actor stopped" in log.read_text()
    # The leases it held are back in the queue as it stops (a Release), not once their 60 s
    # timeout runs out: the coordinator says so before the actor has even left.
    for lease in held:
        assert f"lease handed back actor=polite lease={lease}" in h.plain_log(coord_log), h.plain_log(coord_log)[-3000:]
    if fill:
        h.actor(port, "finisher", tmp_path / "finisher.log")
    assert h.wait(p, 300, coord_log) == 0, h.logs(run)
    assert "lease expired" not in h.plain_log(coord_log)
    ids = h.accepted_episodes(run)
    assert len(ids) == len(set(ids)) == EPISODES_PER_STAGE


def test_the_only_local_actor_killed_comes_back_and_the_run_completes(tmp_path):
    """SIGKILL the run's only actor mid-training: the coordinator starts it again (after a
    back-off, counted in the status) and the run completes with every episode once."""

    run = tmp_path / "run"
    port = h.free_port()
    slow = ["--set", "suite.perturbations={reach-left={delay=0.05}, reach-right={delay=0.05}}"]
    p = h.coordinator(FIXTURE, run, port, "--actors", "1", *slow)
    coord_log = run.parent / "run.coordinator.log"
    h.wait_for(lambda: (run / "learner" / "episodes.log").exists() and len(h.accepted_episodes(run)) >= 4,
               180, "training to start")
    plain = re.sub(r"\x1b\[[0-9;]*m", "", coord_log.read_text())
    pid = int(re.search(r'started name="actor-0" pid=(\d+)', plain).group(1))
    os.kill(pid, signal.SIGKILL)
    assert h.wait(p, 300, coord_log) == 0, h.logs(run)
    ids = h.accepted_episodes(run)
    assert len(ids) == len(set(ids)) == STAGES * EPISODES_PER_STAGE
    plain = re.sub(r"\x1b\[[0-9;]*m", "", coord_log.read_text())
    assert "local actor exited; starting it again" in plain and "local actor started again" in plain, plain[-3000:]
    assert len(h.matrix(run)["S"]) == STAGES


def test_an_actor_that_cannot_start_says_why_and_a_run_without_actors_fails_after_its_wait(tmp_path):
    """The only actor cannot build its policy (its options do not fit the base): it tells the
    coordinator why before it exits; with no actor alive for `actors.wait_timeout_s` the run
    fails, naming that reason."""
    run = tmp_path / "run"
    port = h.free_port()
    p = h.coordinator(FIXTURE, run, port, "--actors", "0", "--set", "actors.wait_timeout_s=20")
    coord_log = run.parent / "run.coordinator.log"
    h.wait_for(lambda: (run / "logs" / "learner.log").exists(), 120, "the learner to start")
    log = tmp_path / "broken.log"
    a = h.actor(port, "broken", log, "--config", str(FIXTURE), "--set", "policy.options={width=48, depth=1, heads=2}")
    assert h.wait(a, 120, log) != 0
    assert h.wait(p, 120, coord_log) != 0
    text = coord_log.read_text()
    assert "an actor could not start" in text and "broken" in text, text[-3000:]
    assert "no actor alive for 20 s" in text, text[-3000:]


def test_work_longer_than_its_lease_renews_it_instead_of_running_again(tmp_path):
    """Leases of 2 s and items of ~3 s (12 steps of 0.25 s): the actor renews its lease while
    it works, so nothing expires and nothing runs twice."""

    run = tmp_path / "run"
    port = h.free_port()
    slow = ["--set", "suite.perturbations={reach-left={delay=0.25}, reach-right={delay=0.25}, reach-up-left={delay=0.25}}",
            "--set", "actors.lease_timeout_s=2", "--set", "stage.episodes_per_task=8", "--set", "suite.train=[\"reach-left\"]",
            "--set", "stage.eval_init_states=4"]
    p = h.coordinator(FIXTURE, run, port, "--actors", "1", *slow)
    coord_log = run.parent / "run.coordinator.log"
    assert h.wait(p, 400, coord_log) == 0, h.logs(run)
    plain = re.sub(r"\x1b\[[0-9;]*m", "", coord_log.read_text())
    assert "lease expired" not in plain, plain[-3000:]
    ids = h.accepted_episodes(run)
    assert len(ids) == len(set(ids)) == 8
    assert h.learner_summary(run)["duplicates"] == 0
