#!/usr/bin/env bash
# The Milvus backend's CI: install a Milvus standalone server into a virtual environment, start it
# on free loopback ports with a temporary data directory, run the tests that need a real server
# against it, and stop it whatever happened.
#
#   milvus/scripts/ci.sh [VENV]     VENV defaults to ${TMPDIR:-/tmp}/safeauto-milvus-venv
#
# Exits with the tests' status; exits 0, saying why, when python3 is absent (the tests then
# cannot have a server, and their Milvus halves skip in the ordinary suite). Needs pip access
# the first time (the `milvus` wheel is about 57 MB) and curl. Environment: MILVUS_VERSION,
# MILVUS_START_SECS (see milvus-server.sh).
set -euo pipefail
cd "$(dirname "$0")/../.."

log() { echo "ci.sh: $*" >&2; }

if ! command -v python3 >/dev/null 2>&1; then
    log "python3 not found: no Milvus server can be installed; the Milvus tests are skipped"
    exit 0
fi

export MILVUS_VENV=${1:-${TMPDIR:-/tmp}/safeauto-milvus-venv}

# A base port with itself and the next ten free on loopback (the server's proxy, internal and
# embedded-etcd ports are PORT .. PORT+10).
free_base() {
    python3 - <<'PY'
import random, socket, sys
rng = random.Random()
for _ in range(200):
    base = rng.randrange(20000, 60000 - 11)
    socks = []
    try:
        for p in range(base, base + 11):
            s = socket.socket()
            s.bind(("127.0.0.1", p))
            socks.append(s)
    except OSError:
        continue
    finally:
        for s in socks:
            s.close()
    print(base)
    sys.exit(0)
sys.exit("no free block of 11 loopback ports")
PY
}

MILVUS_PORT=$(free_base)
export MILVUS_PORT
t0=$SECONDS
CI_T0=$(date +%s)
export CI_T0
milvus/scripts/milvus-server.sh install
log "server installed in $MILVUS_VENV after $((SECONDS - t0))s; starting it on 127.0.0.1:$MILVUS_PORT"
rc=0
# `run` starts the server in a fresh temporary directory, sets SAFEAUTO_MILVUS_URL, and stops the
# server (a trap) on every exit path before returning the command's status.
milvus/scripts/milvus-server.sh run -- bash -c '
    set -e
    echo "ci.sh: server up $(($(date +%s) - CI_T0))s after the start (install included) at $SAFEAUTO_MILVUS_URL" >&2
    # --workspace keeps the feature set of the ordinary workspace build, so nothing recompiles.
    cargo test --release --workspace --test integration --test filter_expr --test backends
' || rc=$?
log "done after $((SECONDS - t0))s, status $rc"
exit "$rc"
