#!/usr/bin/env bash
# Release build of the `gordon` binary (target/release/gordon): lib.sh's setup_rust, the
# same build CI runs (scripts/test.sh), so docker/server.Dockerfile builds exactly what CI
# tests (`cargo build --release --locked -p gordon`).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"
setup_rust
