#!/usr/bin/env bash
# Regenerates the bundled models from fresh stub demos with the committed configs:
#   models/stub-place1/<next version>/  (gordon/StubPlace1-v0, models/stub-place1.train.json)
#   models/stub-place3/<next version>/  (gordon/StubPlace3-v0 with discovered subtasks,
#                                        models/stub-place3.train.json)
# Usage: scripts/train-default-models.sh [stub-place1|stub-place3]...   (default: both)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/lib.sh
setup_rust
setup_python
tasks=("$@")
[ ${#tasks[@]} -gt 0 ] || tasks=(stub-place1 stub-place3)
for task in "${tasks[@]}"; do
  case "$task" in
    stub-place1) env=gordon/StubPlace1-v0; episodes=30; failures=12 ;;
    stub-place3) env=gordon/StubPlace3-v0; episodes=30; failures=9 ;;
    *) echo "unknown task $task" >&2; exit 2 ;;
  esac
  demos="work/demos/$task"
  rm -rf "$demos"
  "$PY" -m gordon_client.collect --env "$env" --episodes "$episodes" --failures "$failures" --seed 0 --out "$demos"
  "$GORDON" train --demos "$demos" --task "$task" --out "models/$task" --config "models/$task.train.json" --progress
done
