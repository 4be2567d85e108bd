#!/usr/bin/env bash
# One-time setup of a fresh Debian machine for crl, idempotent: system GL libraries and openssl (apt, as
# root; otherwise it prints the command), the project venv with pinned packages, the Rust
# build. Run again, it skips what is done.
#
#   scripts/setup.sh           the binaries
#   scripts/setup.sh --tests   the binaries and every test target (what `make test` runs): one
#                              build, since the tests' dependencies (proptest) change the
#                              features of crates Zenoh shares, and a plain build followed by
#                              `cargo test` would compile Zenoh twice
set -euo pipefail
cd "$(dirname "$0")/.."
targets=""
case "${1:-}" in
  "") ;;
  --tests) targets="--all-targets" ;;
  *) echo "scripts/setup.sh: unknown argument $1 (the one it takes: --tests)" >&2; exit 2 ;;
esac

# Headless rendering for MuJoCo (EGL / OSMesa; see docs/measurements.md), and openssl for a
# secured run's certificates (`coordinator gen-certs`).
APT_PKGS="libegl1 libgl1-mesa-dri libosmesa6 libglib2.0-0 openssl"
# With --tests: FFmpeg's libraries, which torchcodec (lerobot's video decoder, in the dataset
# read-back test) loads.
[ -z "$targets" ] || APT_PKGS="$APT_PKGS libavcodec59 libavformat59 libavutil57 libswscale6 libavdevice59 libavfilter8 libswresample4"
missing=""
for p in $APT_PKGS; do dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"; done
if [ -n "$missing" ]; then
  if [ "$(id -u)" = 0 ]; then
    echo "[setup] apt-get install$missing"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $missing >/dev/null
  else
    echo "[setup] missing system packages; run: sudo apt-get install -y$missing" >&2
    exit 1
  fi
fi

# The project venv (python 3.10+), pinned by requirements.txt.
PY=${PYTHON:-python3}
stamp=.venv/.crl-requirements
if [ ! -f "$stamp" ] || ! cmp -s requirements.txt "$stamp"; then
  [ -x .venv/bin/python ] || { echo "[setup] creating .venv with $($PY --version)"; $PY -m venv .venv; }
  echo "[setup] installing Python packages (torch is large: about 2 minutes the first time)"
  # uv installs the same pinned wheels as pip, downloading and unpacking in parallel: 92 s
  # from an empty cache here against pip's 198 s. Bytecode is compiled at install, as pip
  # does: without it, and with PYTHONDONTWRITEBYTECODE set, every process start compiles
  # torch and transformers from source (a learner took 35 s to be ready instead of 14).
  .venv/bin/pip install -q uv
  .venv/bin/uv pip install -q --compile-bytecode --python .venv/bin/python -r requirements.txt
  cp requirements.txt "$stamp"
fi

# With --tests: the lerobot package in a venv of its own, to read exported datasets back
# (requirements-lerobot.txt says why --no-deps); its wheels mostly come from uv's cache.
if [ -n "$targets" ]; then
  lstamp=.venv-lerobot/.crl-requirements
  if [ ! -f "$lstamp" ] || ! cmp -s requirements-lerobot.txt "$lstamp"; then
    echo "[setup] .venv-lerobot (lerobot 0.4.4, for the dataset readback test)"
    [ -x .venv-lerobot/bin/python ] || .venv/bin/uv venv -q -p .venv/bin/python .venv-lerobot
    .venv/bin/uv pip install -q --compile-bytecode --python .venv-lerobot/bin/python -r requirements-lerobot.txt
    .venv/bin/uv pip install -q --compile-bytecode --python .venv-lerobot/bin/python --no-deps lerobot==0.4.4
    cp requirements-lerobot.txt "$lstamp"
  fi
fi

# Rust (debug build; `make release` for measurements).
if ! command -v cargo >/dev/null; then
  echo "[setup] cargo not found: install Rust from https://rustup.rs" >&2
  exit 1
fi
echo "[setup] cargo build $targets"
cargo build --quiet --workspace $targets
