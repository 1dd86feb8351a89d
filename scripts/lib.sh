# Shared set-up for the scripts (sourced). Idempotent: a second run only checks.
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${GORDON_VENV:-$ROOT/.venv}"
PY="$VENV/bin/python"
GORDON="$ROOT/target/release/gordon"
export CARGO_TERM_COLOR="${CARGO_TERM_COLOR:-never}"

setup_rust() {
  # The release binary alone (quick start, Docker, scripts).
  (cd "$ROOT" && cargo build --release --locked -p gordon)
}

setup_rust_tests() {
  # One release build for `cargo test` and the Python integration tests. `cargo build -p
  # gordon` alone resolves other features than `cargo test --workspace` (criterion, a
  # dev-dependency, turns on ciborium's and regex's defaults; ciborium is under burn-pack),
  # so building the binary first made `cargo test` compile burn a second time. This builds
  # the test set, which includes target/release/gordon, once.
  (cd "$ROOT" && cargo test --release --locked --workspace --no-run)
  [ -x "$GORDON" ] || { echo "setup_rust_tests: $GORDON was not built" >&2; exit 1; }
}

setup_python() {
  if [ ! -x "$PY" ]; then
    python3 -m venv "$VENV" || { python3 -m pip install --quiet virtualenv && python3 -m virtualenv "$VENV"; }
    "$PY" -m pip install --quiet --upgrade pip
  fi
  "$PY" -m pip install --quiet -e "$ROOT/client-py[dev]"
}
