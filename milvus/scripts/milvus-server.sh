#!/usr/bin/env bash
# Install, start and stop a Milvus standalone server (the `milvus` PyPI wheel) on loopback ports.
#
#   milvus-server.sh install            create the venv and pip-install the server (idempotent)
#   milvus-server.sh start DIR          start a server with its data in DIR; prints its URL
#   milvus-server.sh stop DIR           stop the server started with DIR (bounded; SIGKILL last)
#   milvus-server.sh run -- CMD ARGS..  start a server in a fresh temporary dir, run CMD with
#                                       SAFEAUTO_MILVUS_URL set, stop the server whatever CMD did,
#                                       exit with CMD's status
#
# Environment:
#   MILVUS_VENV        venv path (default /work/venvs/milvus)
#   MILVUS_VERSION     PyPI version of `milvus` (default 2.3.5)
#   MILVUS_PORT        gRPC/REST port (default 19530); the server's internal ports are
#                      MILVUS_PORT+1 .. MILVUS_PORT+9, so two servers coexist 10 ports apart
#   MILVUS_START_SECS  how long to wait for /healthz before giving up (default 180)
#   MILVUS_STOP_SECS   how long SIGTERM gets before SIGKILL (default 20)
set -euo pipefail

VENV=${MILVUS_VENV:-/work/venvs/milvus}
VERSION=${MILVUS_VERSION:-2.3.5}
PORT=${MILVUS_PORT:-19530}
START_SECS=${MILVUS_START_SECS:-180}
STOP_SECS=${MILVUS_STOP_SECS:-20}

log() { echo "milvus-server.sh: $*" >&2; }

install() {
    local have=""
    # Captured first: `pip show | grep -q` would fail under pipefail when grep exits early.
    [[ -x "$VENV/bin/milvus-server" ]] && have=$("$VENV/bin/pip" show milvus 2>/dev/null || true)
    if grep -qx "Version: $VERSION" <<<"$have"; then
        return 0
    fi
    log "installing milvus==$VERSION into $VENV"
    python3 -m venv "$VENV"
    "$VENV/bin/pip" install --quiet "milvus==$VERSION"
}

# The metrics/health port is chosen by the wrapper (first free port from 9091), not by a flag:
# read it from the environment of the server process itself so we never poll another server.
health_port() {
    local pgid=$1 pid
    for pid in $(pgrep -g "$pgid" 2>/dev/null); do
        if [[ -r /proc/$pid/environ ]] && tr '\0' '\n' <"/proc/$pid/environ" 2>/dev/null | grep -q '^DEPLOY_MODE=STANDALONE$'; then
            tr '\0' '\n' <"/proc/$pid/environ" | sed -n 's/^METRICS_PORT=//p'
            return 0
        fi
    done
    return 1
}

start() {
    local dir=$1
    install
    mkdir -p "$dir"
    dir=$(cd "$dir" && pwd)
    if [[ -f "$dir/server.pgid" ]] && kill -0 -- "-$(cat "$dir/server.pgid")" 2>/dev/null; then
        log "a server is already running for $dir (process group $(cat "$dir/server.pgid"))"
        return 1
    fi
    # setsid: the server and its child form their own process group, which stop() signals.
    setsid "$VENV/bin/milvus-server" --data "$dir" \
        --proxy-port "$PORT" --proxy-internal-port $((PORT + 1)) --etcd-port $((PORT + 2)) \
        --root-coord-port $((PORT + 3)) --query-coord-port $((PORT + 4)) \
        --query-node-port $((PORT + 5)) --index-coord-port $((PORT + 6)) \
        --index-node-port $((PORT + 7)) --data-coord-port $((PORT + 8)) \
        --data-node-port $((PORT + 9)) \
        >"$dir/server.log" 2>&1 </dev/null &
    local pid=$!
    echo "$pid" >"$dir/server.pgid"
    local deadline=$((SECONDS + START_SECS)) hport=""
    while ((SECONDS < deadline)); do
        if ! kill -0 "$pid" 2>/dev/null; then
            log "server exited during start; last log lines:"
            tail -n 20 "$dir/server.log" >&2 || true
            rm -f "$dir/server.pgid"
            return 1
        fi
        [[ -n $hport ]] || hport=$(health_port "$pid" || true)
        if [[ -n $hport ]] && [[ $(curl -s --max-time 2 "http://127.0.0.1:$hport/healthz" || true) == OK ]]; then
            echo "$hport" >"$dir/server.health-port"
            log "ready after ${SECONDS}s at http://127.0.0.1:$PORT (health port $hport)"
            echo "http://127.0.0.1:$PORT"
            return 0
        fi
        sleep 1
    done
    log "not healthy within ${START_SECS}s; stopping it"
    stop "$dir"
    return 1
}

stop() {
    local dir=$1 pgid
    [[ -f "$dir/server.pgid" ]] || { log "no server recorded in $dir"; return 0; }
    pgid=$(cat "$dir/server.pgid")
    if kill -TERM -- "-$pgid" 2>/dev/null; then
        local deadline=$((SECONDS + STOP_SECS))
        while ((SECONDS < deadline)) && kill -0 -- "-$pgid" 2>/dev/null; do sleep 0.5; done
        if kill -0 -- "-$pgid" 2>/dev/null; then
            log "process group $pgid ignored SIGTERM for ${STOP_SECS}s: SIGKILL"
            kill -KILL -- "-$pgid" 2>/dev/null || true
            while kill -0 -- "-$pgid" 2>/dev/null; do sleep 0.2; done
        fi
    fi
    rm -f "$dir/server.pgid" "$dir/server.health-port"
    log "stopped"
}

run() {
    local dir url rc=0
    dir=$(mktemp -d "${TMPDIR:-/tmp}/safeauto-milvus.XXXXXX")
    # The trap stops the server on every exit path, including an interrupted CMD.
    trap 'stop "$dir"; rm -rf "$dir"' EXIT
    trap 'exit 130' INT TERM
    url=$(start "$dir")
    SAFEAUTO_MILVUS_URL=$url "$@" || rc=$?
    return "$rc"
}

cmd=${1:-}
shift || true
case $cmd in
install) install ;;
start) start "${1:?usage: start DIR}" ;;
stop) stop "${1:?usage: stop DIR}" ;;
run)
    [[ ${1:-} == -- ]] && shift
    (($#)) || { log "usage: run -- CMD ARGS.."; exit 2; }
    run "$@"
    ;;
*)
    sed -n '2,17p' "$0" >&2
    exit 2
    ;;
esac
