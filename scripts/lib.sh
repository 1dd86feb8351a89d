# Shared set-up for the scripts (sourced). Idempotent: a second run only checks.
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${GORDON_VENV:-$ROOT/.venv}"
PY="$VENV/bin/python"
GORDON="$ROOT/target/release/gordon"
export CARGO_TERM_COLOR="${CARGO_TERM_COLOR:-never}"

setup_rust() {
  # One release build serves the CLI, the tests and the Python integration tests.
  (cd "$ROOT" && cargo build --release --locked -p gordon)
}

setup_python() {
  if [ ! -x "$PY" ]; then
    python3 -m venv "$VENV" || { python3 -m pip install --quiet virtualenv && python3 -m virtualenv "$VENV"; }
    "$PY" -m pip install --quiet --upgrade pip
  fi
  "$PY" -m pip install --quiet -e "$ROOT/client-py[dev]"
}
