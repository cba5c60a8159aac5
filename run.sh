#!/usr/bin/env bash
# One-command entry points (see README):
#   bash run.sh demo   install, then collect -> train FUSION and Safe-BC -> evaluate -> report (cpu-safe, 720 episodes)
#   bash run.sh test   install, then run the whole test suite
# Installs into ./.venv with Python 3.11. TORCH_SPEC overrides the torch requirement
# (default: the CPU build torch==2.13.0; for a GPU use e.g. TORCH_SPEC="torch==2.13.0" with
# PIP_INDEX_URL pointing at a CUDA wheel index, see README).
set -euo pipefail
cd "$(dirname "$0")"
export SDL_AUDIODRIVER=dummy

PYTHON=${PYTHON:-python3.11}
command -v "$PYTHON" >/dev/null 2>&1 || PYTHON=python3
TORCH_SPEC=${TORCH_SPEC:-torch==2.13.0}

install() {
  local extras=$1
  if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
  fi
  local stamp=".venv/.installed-$extras"
  if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    .venv/bin/python -m pip install -q --upgrade pip
    .venv/bin/python -m pip install -q "$TORCH_SPEC"
    .venv/bin/python -m pip install -q -e ".[$extras]"
    touch "$stamp"
  fi
}

case "${1:-}" in
  demo)
    shift
    install ray
    exec .venv/bin/fusiondrive demo "$@"
    ;;
  test)
    shift
    install dev,ray,minari
    # One pytest worker per core; tests that share a Ray instance stay on one worker (tests/conftest.py).
    exec .venv/bin/python -m pytest -q -n auto --dist loadgroup "$@"
    ;;
  *)
    echo "usage: bash run.sh {demo|test} [args...]" >&2
    exit 2
    ;;
esac
