#!/usr/bin/env bash
# Training speed side by side (BENCHMARKS "Training speed"): seconds per encoder step of the
# ManiSkill config with compact training batches (robot nodes left out, the default) and
# with full batches padded to the task's node budget, on the same demos, one after the
# other in one run. Usage: bash scripts/bench_training.sh DEMOS_DIR [STEPS]
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/lib.sh
demos="$1"; steps="${2:-300}"
out="$(mktemp -d)"
trap 'rm -rf "$out"' EXIT
for compact in true false; do
  "$PY" - "$compact" "$out/config-$compact.json" <<'PY'
import json, sys
c = json.load(open("models/maniskill.train.json"))
c["compact_batches"] = sys.argv[1] == "true"
json.dump(c, open(sys.argv[2], "w"))
PY
  "$GORDON" train --demos "$demos" --task bench --out "$out/$compact" --config "$out/config-$compact.json" --steps "$steps" \
    | tail -1 | "$PY" -c "import json,sys; r=json.load(sys.stdin); print(f'compact_batches=$compact: {r[\"seconds_per_step\"]:.4f} s/step, {r[\"seconds\"]:.1f} s in all')"
done
