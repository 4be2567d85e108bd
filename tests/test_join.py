"""A secure join in one line: `coordinator start --listen tls/…` makes the run's CA and prints
`actor --connect tls/HOST:PORT --join TOKEN`; a machine with nothing but that line fills
itself with actor processes, each making its own key and getting its own certificate, and
works for the run while it goes; a token used up, a forged secret or a wrong CA pin is
refused; `coordinator revoke` ends an actor's access."""
from __future__ import annotations

import os
import re
import signal
import stat
import subprocess
from pathlib import Path

import harness as h

FIXTURE = h.CONFIGS / "fixture.toml"


def _joiner(tmp_path: Path, name: str, command: str) -> tuple[subprocess.Popen, Path, Path]:
    """An actor on a machine of its own (its own cache, where its key and certificate go),
    started with a printed join command."""
    argv = command.split()
    assert argv[0] == "actor", command
    cache, log = tmp_path / f"{name}-disk", tmp_path / f"{name}.log"
    cache.mkdir()
    p = subprocess.Popen([str(h.BIN / "actor"), *argv[1:]], stdout=open(log, "ab"), stderr=subprocess.STDOUT,
                         env=h.env() | {"CRL_CACHE_DIR": str(cache)}, cwd=h.ROOT)
    return p, cache, log


def _token(command: str) -> str:
    return command.split("--join ")[1].strip()


def test_a_machine_joins_a_running_secured_run_with_the_printed_token_and_a_revoked_one_is_cut_off(tmp_path):
    certs, run, port = tmp_path / "certs", tmp_path / "run", h.free_port()
    log = tmp_path / "run.log"
    # Slow steps and a longer stage: the run is still going when the spare joins and is revoked.
    slow = ["--set", "suite.perturbations={reach-left={delay=0.05}, reach-right={delay=0.05}}",
            "--set", "stage.episodes_per_task=160"]
    p = h.start(["coordinator", "start", str(FIXTURE), "--run-dir", str(run), "--actors", "1",
                 "--listen", f"tls/127.0.0.1:{port}", "--set", f'zenoh.certs="{certs}"', *slow], log)
    procs = [p]
    try:
        printed = h.wait_for(lambda: re.search(r"join: (actor --connect \S+ --join \S+)", h.plain_log(log)), 180,
                             "the printed join command")
        command = printed.group(1)
        assert command.startswith(f"actor --connect tls/127.0.0.1:{port} --join actor."), command
        assert (certs / "ca.pem").exists() and (certs / "coordinator.pem").exists(), "the run made its CA"

        # A forged secret and a wrong CA pin: refused, each saying why; nothing is written.
        kind, tid, secret, pin = _token(command).split(".")
        forged, bad_pin = f"{kind}.{tid}.{'0' * 32}.{pin}", f"{kind}.{tid}.{secret}.{'0' * 64}"
        for name, token, why in [("forged", forged, "not proven"), ("pinned", bad_pin, "not to the token's")]:
            j, disk, jlog = _joiner(tmp_path, name, command.replace(_token(command), token))
            assert j.wait(timeout=120) != 0, jlog.read_text()[-2000:]
            assert why in h.plain_log(jlog), h.plain_log(jlog)[-2000:]
            assert not list(disk.rglob("actor-*.pem")), f"{name}: a certificate was kept"
        assert "refused a join: the request is not proven" in h.plain_log(log)

        # The printed line, on a machine of its own with two CPUs (named, as the coordinator's
        # own actor holds one of this box's): it fills the machine with two actor processes,
        # each with a certificate of its own from the token, and both work for the running run.
        a, disk, alog = _joiner(tmp_path, "spare", command + " --cpus 0,1")
        procs.append(a)
        signed = r"joined: certificate signed by the run's CA, key made here identity=actor-(join-\d+)"
        both = h.wait_for(lambda: (lambda ids: ids if len(ids) == 2 else None)(sorted(set(re.findall(signed, h.plain_log(alog))))),
                          180, "both of the spare's processes joining")
        spare = both[0]
        for member in both:
            keys = list(disk.rglob(f"actor-{member}.key"))
            assert len(keys) == 1 and stat.S_IMODE(keys[0].stat().st_mode) == 0o600, keys
            assert keys[0].parent.name.startswith("member-"), f"{member}: its certificate is not in a slot of its own"
            assert not (certs / f"actor-{member}.key").exists(), "the spare's key left its machine"
            h.wait_for(lambda m=member: f'actor joined actor={m}' in h.plain_log(log), 120, "the coordinator seeing the spare")

        # A one-use token: the second machine that tries it is refused.
        r = h.run_cli("coordinator", "token", str(certs), "--uses", "1", "--connect", f"tls/127.0.0.1:{port}")
        assert r.returncode == 0, r.stderr
        once = r.stdout.strip()
        # Two processes on one use: one joins, the other is refused and the host runs without it.
        b, _, blog = _joiner(tmp_path, "once", once + " --cpus 0,1")
        procs.append(b)
        h.wait_for(lambda: "joined: certificate signed" in h.plain_log(blog)
                   and "got no certificate from the join token" in h.plain_log(blog), 120, "the one-use token's join")
        assert b.poll() is None and h.plain_log(blog).count("joined: certificate signed") == 1, h.plain_log(blog)[-3000:]
        c, _, clog = _joiner(tmp_path, "twice", once)
        assert c.wait(timeout=120) != 0 and "is used up" in h.plain_log(clog), h.plain_log(clog)[-2000:]
        b.send_signal(signal.SIGTERM)

        # Revoked while the run goes: its leases go back and its requests are refused; the run
        # completes with the coordinator's own actor.
        r = h.run_cli("coordinator", "revoke", str(certs), spare)
        assert r.returncode == 0 and f"revoked {spare}" in r.stdout, r.stdout + r.stderr
        h.wait_for(lambda: f"actor revoked: its leases go back to the queue and its work is refused actor={spare}"
                   in h.plain_log(log), 30, "the revocation to take effect")
        h.wait_for(lambda: "access to the run was revoked" in h.plain_log(alog), 60, "the spare to be refused")
        # The learner learns it too, and refuses the revoked actor's episodes from then on.
        learner_log = run / "logs" / "learner.log"
        h.wait_for(lambda: "actors revoked: their episodes are refused from now on" in h.plain_log(learner_log)
                   and spare in h.plain_log(learner_log), 30, "the learner to learn of the revocation")
        assert h.wait(p, 400, log) == 0, h.logs(run)
    finally:
        h.stop_all(procs)
    m = h.matrix(run)
    assert len(m["S"]) == len(m["tasks"]) and h.evaluated_once(run, 8) > 0
    assert "secured run: mutual TLS" in h.plain_log(log)
