#!/usr/bin/env bash
# Sets up (release build, Python client in .venv) and runs every test: hadolint on the
# Dockerfiles, rustfmt and clippy, Rust unit and integration tests, ruff and mypy, and the
# pytest suite over the real server on loopback.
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
# One release build of the workspace's test set, target/release/gordon included (lib.sh).
setup_rust_tests
# The Python client with the ManiSkill3 extra and the Vulkan driver SAPIEN needs.
bash scripts/setup-maniskill.sh
# Ray for the distributed-SAC tests (tests/test_ray.py).
"$PY" -m pip install --quiet -e "client-py[ray]"
bash scripts/lint-docker.sh
cargo fmt --all --check
# --release: clippy reuses the release build's build scripts and proc macros (~40 s).
cargo clippy --release --locked --workspace --all-targets -- -D warnings
cargo test --release --locked --workspace
"$PY" -m ruff check client-py scripts tests
"$PY" -m ruff format --check client-py scripts tests
"$PY" -m mypy --config-file client-py/pyproject.toml client-py/gordon_client
"$PY" -m pytest tests -q -p no:cacheprovider "${pytest_filter[@]}" "$@"
