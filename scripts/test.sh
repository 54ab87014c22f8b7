#!/usr/bin/env bash
# The README's test command: the Rust workspace, then the Python client against a live server,
# then the Milvus-backed suite against a real Milvus standalone. Each step sets up what it needs
# (virtual environments under ${TMPDIR:-/tmp}, servers on loopback ports) and stops its servers.
# The Python steps print why they skip where python3 is absent; any other failure fails the run.
set -euo pipefail
cd "$(dirname "$0")/.."
target=${CARGO_TARGET_DIR:-target}

echo "== Rust workspace"
cargo test --release --workspace

echo "== Python client (clients/python) against the built server"
# The workspace tests above built the binary with their feature set; `cargo build --bin` would
# resolve features without dev-dependencies and compile every dependency a second time.
clients/python/run-tests.sh "$target/release/safeauto-db"

echo "== Milvus backend against a real Milvus standalone"
milvus/scripts/ci.sh

echo "== OpenAPI: the served document, a generated client and schemathesis against the built server"
clients/openapi/check.sh "$target/release/safeauto-db"
