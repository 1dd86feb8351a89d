#!/usr/bin/env bash
# Regenerates the bundled default model models/stub-place1/<next version>/ from fresh
# stub demos, with the DESIGN's default configuration (models/stub-place1.train.json).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/lib.sh
setup_rust
setup_python
demos=work/demos/stub-place1
rm -rf "$demos"
"$PY" -m gordon_client.collect --env gordon/StubPlace1-v0 --episodes 30 --failures 12 --seed 0 --out "$demos"
"$GORDON" train --demos "$demos" --task stub-place1 --out models/stub-place1 --config models/stub-place1.train.json --progress
