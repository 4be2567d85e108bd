#!/usr/bin/env bash
# Runs python/tests/test_sims.py inside each simulator venv that exists (.venv-robosuite,
# .venv-libero, .venv-maniskill; made by `make setup-robosuite|setup-libero|setup-maniskill`).
# Extra arguments go to pytest (e.g. -x, -k PickCube). CRL_SIMS_QUICK=1: two tasks per suite.
# Exit status: non-zero if any venv's run failed; 0 with a note if no venv exists.
set -uo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD/python${PYTHONPATH:+:$PYTHONPATH}"
export MUJOCO_GL="${MUJOCO_GL:-egl}" PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-${MUJOCO_GL:-egl}}"
export HF_HUB_OFFLINE=1
status=0 ran=0
for v in .venv-robosuite .venv-libero .venv-maniskill; do
  if [ ! -x "$v/bin/python" ]; then echo "[test-sims] $v: absent, skipped (make setup-${v#.venv-})"; continue; fi
  if ! "$v/bin/python" -c 'import pytest' 2>/dev/null; then "$v/bin/pip" install -q pytest; fi
  echo "[test-sims] $v"
  ran=1
  "$v/bin/python" -m pytest -q -rs python/tests/test_sims.py "$@"
  rc=$?
  [ $rc -eq 0 ] || { echo "[test-sims] $v: pytest exit $rc"; status=1; }
done
[ $ran = 1 ] || echo "[test-sims] no simulator venv exists: nothing to test"
exit $status
