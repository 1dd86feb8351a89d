#!/usr/bin/env bash
# Sets up (release build, Python client in .venv) and runs every test: Rust unit and
# integration tests, ruff, and the pytest suite over the real server on loopback.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/lib.sh
setup_rust
setup_python
cargo test --release --locked --workspace
"$PY" -m ruff check client-py tests
"$PY" -m ruff format --check client-py tests
"$PY" -m pytest tests -q -p no:cacheprovider "$@"
