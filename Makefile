# crl: `make quickstart` runs the main job; `make test` runs every test. Both set up what
# they need first (scripts/setup.sh: apt GL libraries, .venv, cargo build) and skip what is done.
SHELL := /bin/bash
PY := .venv/bin/python
export PYTHONPATH := $(CURDIR)/python
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup build test paper mutants test-rust test-python test-integration test-fleet test-heads test-studies quickstart bench bench-broadcast bench-policy-server bench-ray bench-actor bench-cores bench-fisher bench-scale bench-rows bench-fill bench-fleet bench-adapter bench-learner bench-leases bench-quickstart fuzz release clean

include mk/sims.mk

setup:
	@scripts/setup.sh

build: setup

# --durations: the slowest tests' times in the log, to see where make test's time goes
test:
	@scripts/setup.sh --tests
	cargo fmt --all --check
	cargo test --workspace
	$(PY) -m pytest -q --durations=8 python/tests --ignore=python/tests/test_learning.py
	$(PY) -m pytest -q --durations=12 tests

test-rust:
	@scripts/setup.sh --tests
	cargo fmt --all --check
	cargo test --workspace

test-python: setup
	$(PY) -m pytest -q python/tests

test-integration: setup
	$(PY) -m pytest -q tests

# The spare-machines test on the quickstart itself (as root: network namespaces): the full
# quickstart across four namespaces undisturbed, then again through a killed actor, learner
# and coordinator and a cut link; `make test` runs the same test on the fixture config.
test-fleet: setup
	CRL_FLEET=quickstart $(PY) -m pytest -q tests/test_spare_machines.py -k survives

# The tabletop learning test (crl.rl_loop, no processes) with each head: GRPO from that
# head's tabletop base (built on first use) raises greedy success on one task. make test's
# learning test runs through the real processes instead (tests/test_grpo_learns.py).
# The paper's study files: a miniature of one row of each, end to end (tests/test_study_files.py;
# every row of every file resolves in make test), and the study of every method and ablation
# on the fixture suite. About 8 min on 2 cores, in .ci/run.
test-studies: setup
	CRL_STUDY_MINIATURES=1 $(PY) -m pytest -q --durations=8 tests/test_study_files.py \
		tests/test_coordinator.py::test_a_study_runs_every_method_and_ablation_and_writes_a_table_row_for_each

test-heads: setup
	for head in parallel ar chunked flow; do CRL_LEARNING_HEAD=$$head $(PY) -m pytest -q -s python/tests/test_learning.py || exit 1; done

# Mutation testing of the core (scripts/mutants.py): the share of mutants the tests kill, per
# module, in docs/testing.md. Hours on 2 cores; MUTANTS_ONLY=queue runs the modules so named.
mutants: setup
	command -v cargo-mutants >/dev/null || cargo install --locked cargo-mutants@27.1.0
	$(PY) -c "import mutmut" 2>/dev/null || .venv/bin/uv pip install -q --python $(PY) "mutmut==3.10.0"
	$(PY) scripts/mutants.py --only "$(MUTANTS_ONLY)"

quickstart: setup
	target/debug/coordinator start configs/quickstart.toml

# The paper's whole study on tabletop, every study file in turn (Table 1's methods first),
# each resuming where it stopped (hours on 2 cores), then docs/claims.md from the runs.
# Each finished run's record goes to results/ (commit it): a run recorded there is restored,
# not run again, so the study resumes on any checkout that has the commit. Sequential
# fine-tuning's row runs at 12 seeds: its NBT at 3 could not tell, 7 were run, and counting
# both looks (coordinator/src/claims/verdict.rs) 7 could not tell either. SLCA's runs at 7: its
# 3-seed lead over sequential fine-tuning (8.6 ± 3.6 AVG) could not tell against 5. Each into
# a directory of its own, so that its report does not replace Table 1's.
PAPER_STUDIES = paper-table1 paper-table3 paper-order paper-perturbations paper-extra paper-long paper-scale
paper: release
	for s in $(PAPER_STUDIES); do target/release/coordinator study configs/study/$$s.toml --out runs/$$s --record results || exit 1; done
	target/release/coordinator study configs/study/paper-table1.toml --rows seqft --seeds 0,1,2,3,4,5,6,7,8,9,10,11 --out runs/paper-table1-seqft --record results
	target/release/coordinator study configs/study/paper-table1.toml --rows slca --seeds 0,1,2,3,4,5,6 --out runs/paper-table1-slca --record results
	target/release/coordinator claims --runs results

# Every benchmark on release binaries, one after another: benches/RESULTS.md (one row each,
# with its command, build, core count and commit). The bench-* targets run one on debug ones.
bench: setup
	cargo build --release --bins
	$(PY) -c "import ray" 2>/dev/null || $(PY) -m pip install -q "ray==2.60.1"
	CRL_BIN_DIR=target/release $(PY) benches/results.py

bench-broadcast: setup
	target/debug/crl-bench broadcast

bench-policy-server: setup
	$(PY) benches/policy_server.py

# Ray only for this comparison: installed into the project's venv on first use.
bench-ray: setup
	$(PY) -c "import ray" 2>/dev/null || $(PY) -m pip install -q "ray==2.60.1"
	$(PY) benches/ray_rollout.py

bench-leases: setup
	target/debug/crl-bench leases

bench-learner: setup
	target/debug/crl-bench update --config configs/quickstart.toml

bench-adapter: setup
	$(PY) benches/adapter_latency.py

bench-actor: setup
	$(PY) benches/actor_steps.py

bench-quickstart: setup
	$(PY) benches/quickstart.py --seeds 0,1,2

bench-fill: setup
	$(PY) benches/fill.py

# Root: the spare hosts are network namespaces (benches/fleet.py).
bench-fleet: setup
	cargo build --release --bins
	CRL_BIN_DIR=target/release $(PY) benches/fleet.py

bench-cores: setup
	$(PY) benches/cores.py

# EWC's Fisher estimate: one backward pass per chunk of steps vs one per step.
bench-fisher: setup
	$(PY) benches/fisher.py

bench-scale: setup
	$(PY) benches/scale_cost.py

# Whether a row of the policy's forward depends on its batch (what filling a work item's tail would need).
bench-rows: setup
	$(PY) benches/batch_rows.py

# The frame decoder, the config loader and the network-name validators against 10^6 arbitrary inputs each (make test runs
# proptest's default 256).
fuzz: setup
	PROPTEST_CASES=1000000 cargo test --release -p crl-proto --test decode_fuzz
	PROPTEST_CASES=1000000 cargo test --release -p crl-proto arbitrary_configs_and_overrides_never_panic
	PROPTEST_CASES=1000000 cargo test --release -p crl-proto names::

release: setup
	cargo build --release --workspace

clean:
	rm -rf target runs .cache
