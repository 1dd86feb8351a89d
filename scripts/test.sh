#!/usr/bin/env bash
# Sets up (release build, Python client in .venv) and runs every test: hadolint on the
# Dockerfiles, Rust unit and integration tests, ruff, and the pytest suite over the real
# server on loopback.
#
#   scripts/test.sh [--fast] [PYTEST ARGS...]
#
# --fast: the same set-up, lint and Rust tests, then only the unit and fast integration
# tests of the pytest suite (-m "not slow": no ManiSkill3 simulator runs, SAC or subtask
# trainings; see tests/conftest.py). Without it (CI) pytest runs everything.
set -euo pipefail
pytest_filter=()
if [[ "${1:-}" == "--fast" ]]; then
    shift
    pytest_filter=(-m "not slow")
fi
cd "$(dirname "$0")/.."
source scripts/lib.sh
# The same scripts the Docker images run (docker/*.Dockerfile).
bash scripts/build-server.sh
# The Python client with the ManiSkill3 extra and the Vulkan driver SAPIEN needs.
bash scripts/setup-maniskill.sh
bash scripts/lint-docker.sh
cargo test --release --locked --workspace
"$PY" -m ruff check client-py tests
"$PY" -m ruff format --check client-py tests
"$PY" -m pytest tests -q -p no:cacheprovider "${pytest_filter[@]}" "$@"
