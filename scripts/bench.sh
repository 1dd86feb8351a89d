#!/usr/bin/env bash
# Every benchmark of BENCHMARKS.md, in one run (not part of CI: speed is measured, never
# asserted). Results go to ${BENCH_DIR:-target/bench}/.
#   criterion: the encoder (burn vs fast path, batch 1/32/256/1024) and the whole scoring
#              path (decode → activity → graph → encoder → reward), core/benches, server/benches
#   load:      gordon bench-load against `gordon serve` over loopback, several streams × batch
#   baselines: scripts/bench-baselines.sh (PyTorch in-process, PyTorch behind grpcio, gordon)
#   memory:    scripts/bench_memory.py (RSS with 10k live episodes)
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"
cd "$ROOT"
OUT="${BENCH_DIR:-target/bench}"
mkdir -p "$OUT"
bash scripts/build-server.sh
bash scripts/setup-python.sh

cargo bench --locked -p gordon-core --bench encoder -- --warm-up-time 1 --measurement-time 4 | tee "$OUT/encoder.txt"
cargo bench --locked -p gordon --bench scoring -- --warm-up-time 1 --measurement-time 4 | tee "$OUT/scoring.txt"

coproc SERVER { exec "$GORDON" serve --listen 127.0.0.1:0 --metrics-listen 127.0.0.1:0 2>"$OUT/server.log"; }
trap 'kill "$SERVER_PID" 2>/dev/null || true' EXIT
server_target "${SERVER[0]}" || { echo "gordon did not start:" >&2; cat "$OUT/server.log" >&2; exit 1; }
TARGET="$SERVER_TARGET"
"$PY" -c "from gordon_client.client import wait_for_serving; wait_for_serving('$TARGET')"
: >"$OUT/load.jsonl"
for setting in ${LOAD_SETTINGS:-1x1 1x32 2x256 8x1 8x32 8x256 32x32}; do
  "$GORDON" bench-load --target "$TARGET" --task stub-place1 --streams "${setting%x*}" --batch "${setting#*x}" --seconds "${LOAD_SECONDS:-8}" | tail -1 | tee -a "$OUT/load.jsonl"
done
kill "$SERVER_PID"; wait "$SERVER_PID" 2>/dev/null || true; trap - EXIT

BENCH_OUT="$OUT/baselines.jsonl" bash scripts/bench-baselines.sh | tee "$OUT/baselines.txt"
"$PY" scripts/bench_memory.py --episodes 10000 | tee "$OUT/memory.json"
