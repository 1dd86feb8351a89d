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

server_target() {
  # Reads `gordon serve`'s stdout (file descriptor $1, e.g. a coproc's) until the reward
  # service's `listening on HOST:PORT`, the last of its address lines, and sets
  # SERVER_TARGET; the other address lines (`metrics listening on …`) go to stderr. The
  # shell's one reader of those lines, as gordon_client.server is Python's. Fails after
  # ${2:-60} s without it.
  local line
  SERVER_TARGET=""
  while read -r -t "${2:-60}" line <&"$1"; do
    case "$line" in
      "listening on "*) SERVER_TARGET="${line#listening on }"; return 0 ;;
      *" listening on "*) echo "gordon serve: $line" >&2 ;;
    esac
  done
  return 1
}
