#!/usr/bin/env bash
# Bundled ManiSkill3 reward models (models/<task>/<version>/ with eval.json beside each):
# demos, fresh episodes and negatives from fixed seeds, `gordon train` with
# models/maniskill.train.json, then `gordon eval --negatives`. Resumable; see
# scripts/maniskill_models.py.
# Usage: bash scripts/train-maniskill-models.sh [StackCube-v1 PushCube-v1 ...]  (default: all six)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/lib.sh
setup_rust
bash scripts/setup-maniskill.sh
if [ $# -gt 0 ]; then
  exec "$PY" scripts/maniskill_models.py --tasks "$@"
fi
exec "$PY" scripts/maniskill_models.py
