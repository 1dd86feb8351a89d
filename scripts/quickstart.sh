#!/usr/bin/env bash
# Quick start, main job: build the server, install the Python client, serve the bundled
# default model (models/stub-place1) on a free loopback port, and run a stub-env worker
# that prints, per step, the learned reward, the goal probability and the env's success.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/lib.sh
setup_rust
setup_python

log="$(mktemp -t gordon-serve.XXXXXX)"
coproc SERVER { exec "$GORDON" serve --models-dir models --listen 127.0.0.1:0 --metrics-listen 127.0.0.1:0 2>"$log"; }
trap 'kill -TERM "$SERVER_PID" 2>/dev/null || true; wait "$SERVER_PID" 2>/dev/null || true' EXIT
if ! server_target "${SERVER[0]}"; then
  echo "gordon serve did not start:" >&2; cat "$log" >&2; exit 1
fi
target="$SERVER_TARGET"
"$PY" -c "from gordon_client import wait_for_serving; wait_for_serving('$target', timeout=120)"
echo "gordon serve: $target (log: $log)"
"$PY" -m gordon_client.worker --target "$target" --env gordon/StubPlace1-v0 --task stub-place1 --episodes "${EPISODES:-2}" --policy scripted
"$PY" -m gordon_client.worker --target "$target" --env gordon/StubPlace1-v0 --task stub-place1 --episodes 1 --policy failure --every 10
# Long-horizon: the sequential executor on the bundled stub-place3 model, switching
# subpolicies on the service's subtask_done signals.
"$PY" -m gordon_client.worker --target "$target" --env gordon/StubPlace3-v0 --task stub-place3 --episodes 1 --policy executor --every 25
