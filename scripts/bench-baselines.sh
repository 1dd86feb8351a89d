#!/usr/bin/env bash
# The gordon server against PyTorch baselines ("what a research user would write") on the
# bundled model, back to back for a few (streams, batch) settings, then a table with the
# ours/baseline ratios:
#   torch       the PyTorch port of the model in-process (no RPC)
#   torch-grpc  a grpcio RewardService around it (python -m gordon_client.bench.torch_server)
#   gordon      `gordon serve`, started here on 127.0.0.1:0
#
#   scripts/bench-baselines.sh                      # 1x1, 4x32, 8x256, 10 s each
#   BENCH_SETTINGS="1x1 8x256" BENCH_SECONDS=5 scripts/bench-baselines.sh
#
# Env: GORDON_BIN (default target/release/gordon; build it with scripts/build-server.sh),
# BENCH_MODEL (default models/stub-place1/1), BENCH_SETTINGS (STREAMSxBATCH ...),
# BENCH_SECONDS (per run), BENCH_OUT (JSON lines, default a temp file).
#
# Needs torch (CPU) and safetensors in the venv; installed here when missing with
#   .venv/bin/pip install torch --index-url https://download.pytorch.org/whl/cpu && .venv/bin/pip install safetensors
# falling back to PyPI's torch wheel (which also pulls the CUDA runtime wheels, ~3 GB)
# where that index cannot be reached.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"
cd "$ROOT"

BIN="${GORDON_BIN:-$GORDON}"
MODEL="${BENCH_MODEL:-models/stub-place1/1}"
SETTINGS="${BENCH_SETTINGS:-1x1 4x32 8x256}"
SECS="${BENCH_SECONDS:-10}"
OUT="${BENCH_OUT:-$(mktemp -t gordon-bench.XXXXXX.jsonl)}"

[ -x "$BIN" ] || { echo "no gordon binary at $BIN: run scripts/build-server.sh (or set GORDON_BIN)" >&2; exit 1; }
[ -x "$PY" ] || bash scripts/setup-python.sh
if ! "$PY" -c 'import torch' 2>/dev/null; then
  echo "installing torch (CPU) into $VENV" >&2
  "$PY" -m pip install --quiet torch --index-url https://download.pytorch.org/whl/cpu || "$PY" -m pip install --quiet torch
fi
"$PY" -c 'import safetensors' 2>/dev/null || "$PY" -m pip install --quiet safetensors

# One gordon server for every setting (episodes are per stream slot and reset on reuse).
SERVER_LOG="$(mktemp -t gordon-bench-server.XXXXXX.log)"
coproc SERVER { exec "$BIN" serve --models-dir "$(dirname "$(dirname "$MODEL")")" --listen 127.0.0.1:0 --metrics-listen 127.0.0.1:0 2>"$SERVER_LOG"; }
GPID=$SERVER_PID
trap 'kill "$GPID" 2>/dev/null || true; wait "$GPID" 2>/dev/null || true' EXIT
server_target "${SERVER[0]}" || { echo "gordon did not start:" >&2; cat "$SERVER_LOG" >&2; exit 1; }
TARGET="$SERVER_TARGET"
"$PY" -c "from gordon_client.client import wait_for_serving; wait_for_serving('$TARGET', timeout=120)"
echo "gordon serving at $TARGET; results in $OUT ($(nproc) cores)" >&2

: >"$OUT"
for setting in $SETTINGS; do
  streams="${setting%x*}" batch="${setting#*x}"
  for baseline in torch torch-grpc gordon; do
    extra=()
    [ "$baseline" = gordon ] && extra=(--target "$TARGET")
    echo "== $baseline streams=$streams batch=$batch ${SECS}s" >&2
    "$PY" -m gordon_client.bench --baseline "$baseline" --model "$MODEL" --streams "$streams" --batch "$batch" \
      --seconds "$SECS" --seed 0 "${extra[@]}" 2>/dev/null | tail -n 1 >>"$OUT"
  done
done

"$PY" - "$OUT" "$(nproc)" <<'EOF'
import json, sys

rows = [json.loads(line) for line in open(sys.argv[1]) if line.strip()]
print(f"machine: {sys.argv[2]} cores; torch.set_num_threads(1); ratios: ours (gordon) / baseline, > 1 means gordon is better")
head = f"{'streams x batch':>15} {'baseline':>10} {'frames/s':>10} {'p50 ms':>9} {'p99 ms':>9} {'p99.9 ms':>9} {'errors':>6} {'thr ratio':>9} {'p50 ratio':>9}"
print(head)
print("-" * len(head))
for key in dict.fromkeys((r["streams"], r["batch"]) for r in rows):
    group = {r["baseline"]: r for r in rows if (r["streams"], r["batch"]) == key}
    ours = group.get("gordon")
    for name in ("torch", "torch-grpc", "gordon"):
        r = group.get(name)
        if r is None:
            continue
        thr = p50 = ""
        if ours and name != "gordon" and r["frames_per_s"] and ours["p50_us"]:
            thr = f"{ours['frames_per_s'] / r['frames_per_s']:.2f}x"
            p50 = f"{r['p50_us'] / ours['p50_us']:.2f}x"
        print(
            f"{f'{key[0]} x {key[1]}':>15} {name:>10} {r['frames_per_s']:>10.0f} {r['p50_us'] / 1e3:>9.2f} {r['p99_us'] / 1e3:>9.2f}"
            f" {r['p999_us'] / 1e3:>9.2f} {r['errors']:>6} {thr:>9} {p50:>9}"
        )
EOF
