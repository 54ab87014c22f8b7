#!/usr/bin/env bash
# Run the Python client's tests against a real server.
#   clients/python/run-tests.sh [BINARY]
# BINARY defaults to $CARGO_TARGET_DIR/release/safeauto-db (target/ of the repository when
# CARGO_TARGET_DIR is unset); build it first: cargo build --release --bin safeauto-db.
# The virtual environment goes to $SAFEAUTO_PY_VENV (default ${TMPDIR:-/tmp}/safeauto-client-venv).
# Without python3 the tests are skipped (exit 0); any other failure exits non-zero.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
target="${CARGO_TARGET_DIR:-$repo/target}"
bin="${1:-$target/release/safeauto-db}"
venv="${SAFEAUTO_PY_VENV:-${TMPDIR:-/tmp}/safeauto-client-venv}"

if ! command -v python3 >/dev/null 2>&1; then
    echo "skipped: python3 is not installed, so the Python client tests cannot run"
    exit 0
fi
if [ ! -x "$bin" ]; then
    echo "error: $bin is not an executable safeauto-db (cargo build --release --bin safeauto-db)" >&2
    exit 1
fi
bin="$(cd "$(dirname "$bin")" && pwd)/$(basename "$bin")"

if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check "$here[test]"
cd "$here"
SAFEAUTO_DB_BIN="$bin" exec "$venv/bin/python" -m pytest -q tests
