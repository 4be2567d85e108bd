"""The coordinator's run directory, metrics and resume, with real processes."""
from __future__ import annotations

import json
import struct
import os
import signal
import time
from pathlib import Path

import pytest

import harness as h

FIXTURE = h.CONFIGS / "fixture.toml"


def mean(v):
    return sum(v) / len(v)


def test_a_miniature_run_writes_the_run_directory_as_designed(tmp_path):
    run = tmp_path / "run"
    port = h.free_port()
    p = h.coordinator(FIXTURE, run, port, "--actors", "2", "--set", 'suite.train=["reach-left","reach-right","reach-up"]',
                      "--set", "actors.record=true", "--set", "stage.train_init_states=3")
    assert h.wait(p, 300, run.parent / "run.coordinator.log") == 0, h.logs(run)
    m = h.matrix(run)
    assert set(m) == {"tasks", "held_out", "S0", "S", "H0", "H", "metrics", "stage_labels", "states"}
    T, nh = len(m["tasks"]), len(m["held_out"])
    assert m["stage_labels"] == m["tasks"], "one stage per task, named by it"
    assert T == 3 and nh == 1 and len(m["S0"]) == T and len(m["H0"]) == nh
    assert len(m["S"]) == T and all(len(r) == T for r in m["S"]) and all(len(r) == nh for r in m["H"])
    assert all(0 <= x <= 1 for r in [m["S0"], m["H0"], *m["S"], *m["H"]] for x in r)
    # The metrics agree with the matrices (paper appendix, 1-based S_{i,j} = S[i-1][j-1]).
    S = lambda i, j: m["S0"][j - 1] if i == 0 else m["S"][i - 1][j - 1]  # noqa: E731
    mt = m["metrics"]
    assert abs(mt["AVG"] - mean(m["S"][-1])) < 1e-9
    assert abs(mt["dAVG"] - (mean(m["S"][-1]) - mean(m["S0"]))) < 1e-9
    assert abs(mt["NBT"] - sum(S(j, j) - S(T, j) for j in range(1, T)) / (T - 1)) < 1e-9
    assert abs(mt["FWT"] - sum(S(j - 1, j) - S(0, j) for j in range(2, T + 1)) / (T - 1)) < 1e-9
    assert abs(mt["ZS"] - mean(m["H"][-1])) < 1e-9
    assert abs(mt["dZS"] - (mean(m["H"][-1]) - mean(m["H0"]))) < 1e-9
    for png in ("success_matrix.png", "retention.png"):
        data = (run / "plots" / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 2000
        from PIL import Image

        assert Image.open(run / "plots" / png).size[0] > 100
    # Training draws from states 0-2 of the 8 evaluated: the split's rows are the episodes of
    # eval/stage-{i}.json on those states and on the other five.
    st = m["states"]
    assert st["trained_states"] == [3] * T and st["unseen_states"] == [5] * T
    for i in range(T + 1):
        results = json.loads((run / "eval" / f"stage-{i}.json").read_text())
        for part, keep in (("trained", lambda k: k < 3), ("unseen", lambda k: k >= 3)):
            row = st[part]["S0"] if i == 0 else st[part]["S"][i - 1]
            for j, task in enumerate(m["tasks"]):
                ok = [r["success"] for r in results if r["task"] == task and keep(r["init_state"])]
                assert row[j] == sum(ok) / len(ok), (i, part, task, row, ok)
        whole = [m["S0"], *m["S"]][i]
        seen, unseen = [st["trained"]["S0"], *st["trained"]["S"]][i], [st["unseen"]["S0"], *st["unseen"]["S"]][i]
        assert all(abs(w - (3 * a + 5 * b) / 8) < 1e-12 for w, a, b in zip(whole, seen, unseen)), (whole, seen, unseen)
    report = (run / "report.md").read_text()
    assert "AVG" in report and "reach-up" in report
    assert "| trained on (3) |" in report and "| unseen (5) |" in report, report
    for k in range(1, T + 1):
        d = run / "adapters" / f"stage-{k}"
        assert (d / "adapter_config.json").exists() and (d / "adapter_model.safetensors").exists()
    events = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
    assert sum(e["event"] == "row" for e in events) == T + 1
    assert any(e["event"] == "update" for e in events)
    assert json.loads((run / "state.json").read_text())["finished"] is True
    assert (run / "config.toml").exists()
    from mcap.reader import make_reader

    episodes = 0
    for rec in sorted((run / "recordings").glob("*.mcap")):
        with open(rec, "rb") as f:
            episodes += sum(1 for _, ch, _ in make_reader(f).iter_messages() if ch.topic == "/episodes")
    assert episodes > 0, "recordings/*.mcap hold the episodes the actors ran"


def test_a_multitask_run_has_one_stage_and_null_nbt_fwt(tmp_path):
    run = tmp_path / "run"
    p = h.coordinator(FIXTURE, run, h.free_port(), "--actors", "1", "--set", 'run.method="multitask"')
    assert h.wait(p, 300, run.parent / "run.coordinator.log") == 0, h.logs(run)
    m = h.matrix(run)
    assert len(m["S"]) == 1 and len(m["S"][0]) == 2
    assert m["stage_labels"] == ["all tasks"]
    assert m["metrics"]["NBT"] is None and m["metrics"]["FWT"] is None
    assert m["metrics"]["AVG"] is not None


def forged_adapters(run: Path, epoch: int) -> list[tuple[str, bytes]]:
    """Stage 1's adapter of `run`, whose weights load, as version 1 of the next incarnation
    (were it taken, the actors would act with stage 1's weights and refuse the learner's own
    as older), and adapters of 300 new slots, each beyond any version a lease names (so each
    waits aside whatever the actor is doing when it arrives): past 256 slots an actor refuses
    them."""
    stage_1 = run / "adapters" / "stage-1"
    weights, config = (stage_1 / "adapter_model.safetensors").read_bytes(), (stage_1 / "adapter_config.json").read_text()
    return [("crl/fixture/adapter", h.adapter_version(epoch + 1, 1, 2, "default", weights, config)),
            *[("crl/fixture/adapter", h.adapter_version(epoch, 10**6, 2, f"forged-{i}", b"not safetensors", "{}"))
              for i in range(300)]]


def test_a_killed_coordinator_or_learner_or_a_forging_peer_or_an_intruder_changes_nothing_in_the_matrix(tmp_path):
    """The same deterministic run five times: undisturbed; with the coordinator SIGKILLed in
    stage 2 and `--resume`d; with the learner SIGKILLed in stage 2 (the coordinator starts it
    again from stage 1's checkpoint in a new incarnation and runs stage 2 again); with a peer
    that sends garbage and well-formed nonsense in stage 2; secured (`zenoh.security = "tls"`)
    with intruders in stage 2 that the router or the checks refuse. All five matrices are
    equal, no episode id is accepted twice or names two episodes, and the resumed run's
    recordings continue in new segments."""
    import collections
    import concurrent.futures

    # gain 0.2: the base falls short of some goals, so groups have mixed rewards and every
    # update changes the adapter; the matrices and the last adapter's bytes must still agree.
    sets = ["--actors", "1", "--set", 'suite.train=["reach-left","reach-right","reach-up"]', "--set", "actors.record=true",
            "--set", "suite.perturbations={reach-left={gain=0.2}, reach-right={gain=0.2, delay=0.01}, reach-up={gain=0.2, delay=0.01}}"]
    # Two runs at a time (each pins its actor to a CPU of its own): the undisturbed one beside
    # the resumed one, the killed learner's beside the forging peer's, the secured one alone.
    whole = tmp_path / "whole"
    calm = h.coordinator(FIXTURE, whole, h.free_port(), *sets)

    def in_stage_2(run):
        state = run / "state.json"
        h.wait_for(lambda: state.exists() and json.loads(state.read_text())["stages_done"] >= 1, 300, "stage 1's row")
        h.wait_for(lambda: len(h.accepted_episodes(run)) >= 20, 120, "stage 2's training")

    cut = tmp_path / "cut"
    p = h.coordinator(FIXTURE, cut, h.free_port(), *sets)
    in_stage_2(cut)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert json.loads((cut / "state.json").read_text())["finished"] is False
    time.sleep(2.0)  # children stop on their own (PDEATHSIG)
    r = h.coordinator("", cut, h.free_port(), "--resume", str(cut), log=tmp_path / "resume.log")
    # `coordinator start --resume DIR` takes no config argument: drop the empty one.
    assert h.wait(r, 400, tmp_path / "resume.log") == 0, h.logs(cut) + (tmp_path / "resume.log").read_text()[-3000:]
    assert "resuming" in (tmp_path / "resume.log").read_text()
    assert json.loads((cut / "state.json").read_text())["epoch"] == 2
    assert h.wait(calm, 400, tmp_path / "whole.coordinator.log") == 0, h.logs(whole)

    killed = tmp_path / "killed"
    killed_log = tmp_path / "killed.coordinator.log"
    k = h.coordinator(FIXTURE, killed, h.free_port(), *sets)

    # A peer on the router that sends garbage, another protocol version, a frame above the
    # limit, and well-formed nonsense: an episode of a task the stage does not train, an
    # evaluation result for no open episode, an adapter of the current incarnation that
    # jumps to version 2⁶⁴−1, adapters of every version from 1 to 40 in turn, each the next
    # one the coordinator expects on the topic, one of the next incarnation and adapters of
    # 300 new slots (all with weights that do not load): the stages still end, and the
    # evaluations act, on the versions the learner itself tells; each actor keeps 256 slots
    # at most.
    forged = tmp_path / "forged"
    port = h.free_port()
    log = tmp_path / "forged.coordinator.log"
    p = h.coordinator(FIXTURE, forged, port, *sets, "--set", "zenoh.max_frame_mb=1")

    def kill_the_learner_in_stage_2() -> None:
        in_stage_2(killed)
        os.kill(h.pid_of(killed_log, "learner"), signal.SIGKILL)

    # Each run's fault lands as that run reaches stage 2, whichever gets there first.
    killing = concurrent.futures.ThreadPoolExecutor(1).submit(kill_the_learner_in_stage_2)
    in_stage_2(forged)
    epoch = json.loads((forged / "state.json").read_text())["epoch"]
    h.inject(port, [
        ("crl/fixture/traj/intruder", b"definitely not a frame"),
        ("crl/fixture/traj/intruder", b"CRLW" + struct.pack("<H", 99) + bytes([3]) + b"\x00" * 32),
        ("crl/fixture/traj/intruder", h.frame("Trajectory", b"\x00" * (3 << 19))),
        ("crl/fixture/traj/intruder", h.trajectory(10**12, epoch, 1, 4, 2, "reach-up", 10**6, "intruder")),
        ("crl/fixture/eval/intruder", h.eval_result(10**12, epoch, 1, 2, "reach-left", 0, 10**6, "intruder", True, 1)),
        ("crl/fixture/adapter", h.adapter_version(epoch, 2**64 - 1, 2, "default", b"not safetensors", "{}")),
        *[("crl/fixture/adapter", h.adapter_version(epoch, v, 2, "default", b"not safetensors", "{}")) for v in range(1, 41)],
        *forged_adapters(forged, epoch),
    ])
    killing.result()
    assert h.wait(p, 400, log) == 0, h.logs(forged)
    assert h.wait(k, 400, killed_log) == 0, h.logs(killed)
    plain = h.plain_log(killed_log)
    assert "the learner exited; starting it again" in plain, plain[-3000:]
    assert h.learner_summary(forged)["bad_frames"] == 3
    learner = h.plain_log(forged / "logs" / "learner.log")
    assert "protocol version mismatch: frame has v99" in learner and "frame too large" in learner, learner[-3000:]
    assert "refused an episode of a stage or task not being trained" in learner, learner[-3000:]
    assert h.learner_summary(forged)["refused"] == 1
    plain = h.plain_log(log)
    assert "refused an evaluation result: no open evaluation episode has this id" in plain, plain[-3000:]
    assert "refused an adapter version that jumps ahead" in plain, plain[-3000:]
    actor = "\n".join(h.plain_log(f) for f in (forged / "logs").glob("actor*.log"))
    assert "refused an adapter that does not load" in actor, actor[-3000:]
    assert "refused an adapter of a new slot: this actor keeps 256 slots at most" in actor, actor[-3000:]

    # Secured: mutual TLS and per-identity access control, with the certificates of
    # `coordinator gen-certs` (a rogue actor's among them) and another CA's.
    secured = tmp_path / "secured"
    certs, other_ca = tmp_path / "certs", tmp_path / "other-ca"
    made = h.run_cli("coordinator", "gen-certs", str(certs), "--actor", "rogue")
    assert made.returncode == 0 and "actor-rogue" in made.stdout, made.stdout + made.stderr
    assert h.run_cli("coordinator", "gen-certs", str(other_ca)).returncode == 0
    port = h.free_port()
    log = tmp_path / "secured.coordinator.log"
    # A lease lasts 20 s here: should a TLS link close (below, it must not), a lease reply lost
    # with it costs the run 20 s, not a minute, before its work runs again.
    p = h.coordinator(FIXTURE, secured, port, *sets, "--set", 'zenoh.security="tls"', "--set", f'zenoh.certs="{certs}"',
                      "--set", "actors.lease_timeout_s=20", scheme="tls")
    in_stage_2(secured)
    epoch = json.loads((secured / "state.json").read_text())["epoch"]
    got = h.intrude_on_a_secured_run(port, certs, other_ca, epoch, ["reach-left", "reach-right", "reach-up"])
    # A compromised learner host: the learner's own certificate answers the end of stage 2
    # with the run's config.toml as a stage file (the plain twin is in test_attacks.py).
    import zenoh
    from crl.client import zenoh_config
    config_before = (secured / "config.toml").read_bytes()
    # It also publishes an adapter of the next incarnation and adapters of 300 slots of its
    # own (an actor keeps 256 at most).
    with zenoh.open(zenoh_config(f"tls/127.0.0.1:{port}", str(certs), "learner")) as z, \
            h.forging_end_stage(z, epoch) as forged_end:
        for key, payload in forged_adapters(secured, epoch):
            z.put(key, payload)
        assert h.wait(p, 400, log) == 0, h.logs(secured)
    assert forged_end["end_stage"] >= 1 and forged_end["blob"] == 0, forged_end
    assert (secured / "config.toml").read_bytes() == config_before
    assert got["connected"] == ["the run's watcher"], f"the router let these in: {got['connected']} (refused: {got['refused']})"
    assert got["control_replies"] == 0, "an actor's certificate reached the learner's control"
    leaked = sorted({key for key, payload in got["seen"] if h.MARK in payload or "alive/learner/rogue" in key})
    assert leaked == [], f"an intruder's messages reached the run: {leaked}"
    assert any(key.endswith("/traj/rogue") for key, _ in got["seen"]), "the watcher saw nothing: the check is empty"
    assert any(key.endswith("/status") for key, payload in got["seen"] if h.MARK not in payload), "no status sample seen"
    alive = [key for key, _ in got["seen"] if key.startswith("alive ")]
    assert any("alive/actor/local-0" in key for key in alive) and any("alive/learner/" in key for key in alive), \
        f"the liveliness watch saw no legitimate token: {alive}"
    assert any(b"speaks for" in w for w in got["work"]), got["work"]
    assert got["hollow"] is not None and got["hollow"]["ack"], f"the rogue never leased work of its own: {got['hollow']}"
    plain = h.plain_log(log)
    assert "secured run: mutual TLS" in plain and "refused an evaluation result in another actor's name" in plain, plain[-3000:]
    assert "completed work whose episodes never arrived" in plain and f"work={got['hollow']['work_id']}" in plain, plain[-3000:]
    assert "the learner exited" not in plain and "learner is gone" not in plain, plain[-3000:]
    assert 'refused stage file "config.toml"' in plain, plain[-3000:]
    # No link of the run's own closed and reopened (vendor/zenoh-link-tls: under load the
    # registry's TLS link did, in three of six such runs, and lost the messages in flight).
    assert "reported gone but is still alive" not in plain and "lease expired" not in plain, plain[-3000:]
    assert "refused an actor event" in plain, plain[-3000:]
    events = [json.loads(line) for line in (secured / "metrics.jsonl").read_text().splitlines()]
    assert sum(e.get("event") == "noise" for e in events) == 600, "the budget of one actor a minute"
    assert not any(e.get("error") == "forged" for e in events), "an event in another actor's name was kept"
    learner = h.plain_log(secured / "logs" / "learner.log")
    assert "refused an episode in another actor's name" in learner, learner[-3000:]
    assert "refused an episode that no lease of its work item to its actor covers" in learner, learner[-3000:]
    actor = "\n".join(h.plain_log(f) for f in (secured / "logs").glob("actor*.log"))
    assert "refused an adapter of a new slot: this actor keeps 256 slots at most" in actor, actor[-3000:]
    assert h.learner_summary(secured)["refused"] == 4 and h.learner_summary(secured)["bad_frames"] == 0
    assert "tls/127.0.0.1" in (secured / "config.toml").read_text() and "BEGIN" not in (secured / "config.toml").read_text()

    a = h.matrix(whole)
    assert a["S0"] != [1.0] * 3, "the base must fail somewhere, or nothing is learned and the check is empty"
    last = lambda run: (run / "adapters" / "stage-3" / "adapter_model.safetensors").read_bytes()  # noqa: E731
    h.evaluated_once(whole, 8)
    for run in (cut, killed, forged, secured):
        h.evaluated_once(run, 8)
        b = h.matrix(run)
        assert (a["S0"], a["S"], a["H"]) == (b["S0"], b["S"], b["H"]), run.name
        assert last(run) == last(whole), f"{run.name}: the last stage's adapter differs from the undisturbed run's"
        ids = h.accepted_episodes(run)
        assert len(ids) == len(set(ids)), f"{run.name}: an episode id was accepted twice"
        named = collections.defaultdict(set)
        for eps in h.recorded_episodes(run).values():
            for e in eps:
                named[e["episode_id"]].add((e["task"], e["init_state"], e["seed"]))
        assert named and all(len(v) == 1 for v in named.values()), f"{run.name}: an episode id names two episodes"
    segments = sorted(p.name for p in h.recorded_episodes(cut))
    assert segments == ["local-0.1.mcap", "local-0.mcap"], segments


def table_row(report: str, label: str) -> list[str]:
    """The cells after the label of the report table's row ``label`` (bold marks removed)."""
    row = next((ln for ln in report.splitlines() if ln.startswith(f"| {label} |")), None)
    assert row is not None, f"no row {label!r} in\n{report}"
    return [c.strip().strip("*") for c in row.strip().strip("|").split("|")][1:]


def test_report_aggregates_seeds_into_a_table(tmp_path):
    # Both seeds at once (each pins its actor to a CPU of its own).
    started = {seed: h.coordinator(FIXTURE, tmp_path / f"s{seed}", h.free_port(), "--actors", "1", "--seed", str(seed))
               for seed in (1, 2)}
    for seed, p in started.items():
        assert h.wait(p, 300, tmp_path / f"s{seed}.coordinator.log") == 0, h.logs(tmp_path / f"s{seed}")
    runs = [str(tmp_path / f"s{seed}") for seed in started]
    r = h.run_cli("coordinator", "report", *runs, "--out", str(tmp_path / "agg"))
    assert r.returncode == 0, r.stderr
    # The row's AVG is the two runs' mean ± standard error (n − 1 in the variance).
    avgs = [h.matrix(Path(d))["metrics"]["AVG"] for d in runs]
    mean, se = sum(avgs) / 2, abs(avgs[0] - avgs[1]) / 2
    assert table_row(r.stdout, "seqft")[:2] == ["2", f"{100 * mean:.1f} ± {100 * se:.1f}"], (r.stdout, avgs)
    assert (tmp_path / "agg" / "plots" / "success_matrix.png").exists()


@pytest.mark.skipif(os.environ.get("CRL_STUDY_MINIATURES") != "1",
                    reason="two minutes of runs, one per method: `make test-studies` (CI) runs it with the study files' miniatures")
def test_a_study_runs_every_method_and_ablation_and_writes_a_table_row_for_each(tmp_path):
    study = h.CONFIGS / "study-fixture.toml"
    log = tmp_path / "study.log"
    p = h.start(["coordinator", "study", str(study), "--listen", f"tcp/127.0.0.1:{h.free_port()}",
                 "--out", str(tmp_path / "study")], log)
    assert h.wait(p, 1500, log) == 0, log.read_text()[-4000:]
    report = (tmp_path / "study" / "report.md").read_text()
    for m in ["seqft", "multitask", "ewc", "er", "der", "dwe", "slca", "retain", "sft",
              "full-finetune", "small-policy"]:
        run = tmp_path / "study" / f"{m}-s0"
        config = (run / "config.toml").read_text()
        assert f'method = "{m}"' in config or f'variant = "{m}"' in config, (m, config)
        # The row's numbers are its own run's metrics (one seed: the mean alone).
        metrics = h.matrix(run)["metrics"]
        cells = table_row(report, f"{m} (oracle)" if m == "multitask" else m)
        expect = [f"{100 * metrics[k]:.1f}" if metrics[k] is not None else "–" for k in ("AVG", "dAVG", "NBT", "FWT", "ZS", "dZS")]
        assert cells[:7] == ["1", *expect], (m, cells, metrics)
        wall = json.loads((run / "state.json").read_text())["wall_s"]
        assert wall > 0 and cells[7] == f"{wall / 60:.1f}", (m, cells, wall)


def test_analyze_reports_delta_geometry_for_lora_and_full_finetuning(tmp_path):
    out = {}
    # Sampling at temperature 3 makes the groups' outcomes differ, so that updates change weights.
    hot = ["--set", "grpo.temperature=3.0"]
    for name, extra in [("lora", []), ("full", ["--set", "policy.full_finetune=true", "--set", "grpo.lr=1e-4"])]:
        run = tmp_path / name
        p = h.coordinator(FIXTURE, run, h.free_port(), "--actors", "1", *hot, *extra)
        assert h.wait(p, 300, tmp_path / f"{name}.coordinator.log") == 0, h.logs(run)
        r = h.run_cli("coordinator", "analyze", str(run), timeout=600)
        assert r.returncode == 0, r.stderr[-3000:]
        out[name] = json.loads((run / "analysis.json").read_text())
        assert "## Analysis" in (run / "report.md").read_text()
    lora, full = out["lora"]["geometry"], out["full"]["geometry"]
    assert lora["layers"] > 0 and full["layers"] >= lora["layers"]
    # Every layer the analysis names moved (ΔW = 0 has no rank and no norm).
    for g in (lora, full):
        assert all(v["effective_rank"] > 0.5 and v["nuclear_norm"] > 0 for v in g["per_layer"].values()), g
    # A rank-4 LoRA update has effective rank at most 4 in every layer; full fine-tuning is not
    # so bound, and goes beyond it in some layer.
    assert all(v["effective_rank"] <= 4 + 1e-6 for v in lora["per_layer"].values())
    assert max(v["effective_rank"] for v in full["per_layer"].values()) > 4, full["per_layer"]
    for a in (out["lora"], out["full"]):
        assert 0.0 <= a["fisher_energy"]["mean"] <= 1.0


def test_a_run_logs_its_updates_and_rows_to_tensorboard_and_wandb_across_a_resume(tmp_path):
    """logging.backends: the coordinator runs crl.loggers beside the run; TensorBoard's own
    reader finds the learner's updates (with entropy and KL to the base, measured for the
    loggers) and every stage's metrics and matrix image, and W&B holds an offline run named in
    logs/loggers.json. The coordinator (and with it the loggers) is SIGKILLed in stage 2 and
    resumed: the same W&B run and the same steps go on, with no step missing."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = tmp_path / "run"
    slow = "suite.perturbations={reach-left={delay=0.02}, reach-right={delay=0.02}}"
    p = h.coordinator(FIXTURE, run, h.free_port(), "--actors", "1", "--set", "grpo.temperature=3.0",
                      "--set", 'logging.backends=["tensorboard","wandb"]', "--set", slow)
    state = run / "state.json"
    h.wait_for(lambda: state.exists() and json.loads(state.read_text())["stages_done"] >= 1, 300, "stage 1's row")
    before = json.loads((run / "logs" / "loggers.json").read_text())
    p.send_signal(signal.SIGKILL)
    p.wait()
    time.sleep(2.0)  # children stop on their own (PDEATHSIG)
    r = h.coordinator("", run, h.free_port(), "--resume", str(run), log=tmp_path / "resume.log")
    assert h.wait(r, 300, tmp_path / "resume.log") == 0, h.logs(run) + (tmp_path / "resume.log").read_text()[-3000:]
    after = json.loads((run / "logs" / "loggers.json").read_text())
    assert after["wandb_id"] == before["wandb_id"] and after["updates"] > before["updates"], (before, after)
    wandb_id = after["wandb_id"]
    runs = sorted((run / "wandb").glob("offline-run-*"))
    assert len(runs) == 2 and all(d.name.endswith(wandb_id) and (d / f"run-{wandb_id}.wandb").exists() for d in runs), runs
    acc = EventAccumulator(str(run / "tb"), size_guidance={"images": 0, "scalars": 0})
    acc.Reload()
    steps = [s.step for s in acc.Scalars("learner/success_rate")]
    assert sorted(set(steps)) == list(range(1, after["updates"] + 1)), steps
    assert acc.Scalars("learner/loss") and acc.Scalars("learner/entropy") and acc.Scalars("learner/kl_ref")
    updates = [json.loads(line) for line in (run / "learner" / "metrics.jsonl").read_text().splitlines()]
    assert {t for u in updates for t in u["tasks"]} == {"reach-left", "reach-right"}
    assert acc.Scalars("train/reach-right/success_rate")
    m = h.matrix(run)
    assert [(s.step, s.value) for s in acc.Scalars("metrics/AVG")][-1] == (2, m["metrics"]["AVG"])
    assert sorted({i.step for i in acc.Images("success_matrix")}) == [0, 1, 2]
    assert "events logged to tensorboard, wandb" in (run / "logs" / "loggers.log").read_text()


def test_evaluation_videos_show_each_task_at_each_stage_and_render_again_from_the_recordings(tmp_path):
    """actors.videos_per_eval = 1: local actors record the evaluation episodes of state 0 with
    their frames; the run ends with one MP4 per task and stage, as long as the episode, linked
    from report.md; `coordinator videos` renders the same from the recordings afterwards."""
    import av
    from mcap.reader import make_reader

    run = tmp_path / "run"
    p = h.coordinator(FIXTURE, run, h.free_port(), "--actors", "1", "--set", "actors.videos_per_eval=1")
    assert h.wait(p, 300, run.parent / "run.coordinator.log") == 0, h.logs(run)
    m = h.matrix(run)
    tasks = m["tasks"] + m["held_out"]
    expected = {f"stage-{s}/{t}-state0.mp4" for s in range(len(m["tasks"]) + 1) for t in tasks}
    made = {str(p.relative_to(run / "videos")) for p in (run / "videos").rglob("*.mp4")}
    assert made == expected
    steps = {}
    for path in (run / "recordings").glob("*.mcap"):
        with open(path, "rb") as f:
            for _, ch, msg in make_reader(f).iter_messages(topics=["/episodes"]):
                e = json.loads(msg.data)
                assert e["kind"] == "eval" and e["init_state"] == 0  # nothing else is recorded
                steps.setdefault((e["stage"], e["task"]), e["steps"])
    for (stage, task), n in steps.items():
        with av.open(str(run / "videos" / f"stage-{stage}" / f"{task}-state0.mp4")) as v:
            frames = [f.to_ndarray(format="rgb24") for f in v.decode(video=0)]
        assert len(frames) == n and frames[0].shape[:2] == (128, 128)
    report = (run / "report.md").read_text()
    section = report[report.index("## Videos"):]
    for t in tasks:
        row = next(l for l in section.splitlines() if l.startswith(f"| {t} |"))
        assert row.count("](videos/stage-") == len(m["tasks"]) + 1, row
    for p in (run / "videos").rglob("*.mp4"):
        p.unlink()
    r = h.run_cli("coordinator", "videos", str(run))
    assert r.returncode == 0, r.stderr[-3000:]
    assert {str(p.relative_to(run / "videos")) for p in (run / "videos").rglob("*.mp4")} == expected
    assert (run / "report.md").read_text().count("## Videos") == 1


def test_bring_your_own_model_runs_through_the_real_learner_and_actors(tmp_path):
    """policy.entry names a transformers model wrapped by PEFT: rollouts, GRPO updates and
    adapter versions over Zenoh, as for crl's own VLA."""
    run = tmp_path / "run"
    p = h.coordinator(FIXTURE, run, h.free_port(), "--actors", "1",
                      "--set", 'policy.entry="crl.policies.hf:make"', "--set", "policy.options={}")
    assert h.wait(p, 300, run.parent / "run.coordinator.log") == 0, h.logs(run)
    s = h.learner_summary(run)
    assert s["version"] >= 1 and s["episodes_accepted"] == 32
    assert (run / "adapters" / "stage-2" / "adapter_model.safetensors").exists()


def test_a_following_remote_actor_serves_every_run_of_a_study(tmp_path):
    """`actor --follow` on a spare machine: it joins each run of a study as the coordinator
    starts it (no local actors here), and waits for more until it is stopped."""
    study = tmp_path / "two.toml"
    study.write_text(f'[study]\nname = "two"\nconfig = "{h.CONFIGS / "fixture.toml"}"\nmethods = ["seqft", "sft"]\n'
                     'set = ["methods.sft.demos_per_task=4", "methods.sft.steps=4", "methods.sft.batch=32"]\n')
    port = h.free_port()
    remote_log = tmp_path / "remote.log"
    remote = h.actor(port, "remote", remote_log, "--follow", "--envs", "4")
    log = tmp_path / "study.log"
    p = h.start(["coordinator", "study", str(study), "--actors", "0", "--listen", f"tcp/127.0.0.1:{port}",
                 "--out", str(tmp_path / "two")], log)
    try:
        assert h.wait(p, 600, log) == 0, log.read_text()[-4000:] + remote_log.read_text()[-3000:]
        assert remote.poll() is None, remote_log.read_text()[-3000:]    # still there for a next run
        text = remote_log.read_text()
        assert text.count("actor joined") == 2 and "two-seqft-s0" in text and "two-sft-s0" in text, text[-3000:]
        report = (tmp_path / "two" / "report.md").read_text()
        assert "| seqft |" in report and "| sft |" in report, report
    finally:
        remote.send_signal(signal.SIGINT)
    assert h.wait(remote, 60) == 0
