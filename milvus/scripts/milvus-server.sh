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
#   MILVUS_PORT        gRPC/REST port (default 19530); the server's internal ports (embedded
#                      etcd included) are MILVUS_PORT+1 .. MILVUS_PORT+10, so two servers
#                      coexist 11 or more ports apart
#   MILVUS_START_SECS  how long to wait for /healthz before giving up (default 180)
#   MILVUS_STOP_SECS   how long SIGTERM gets before SIGKILL (default 20; 3 for `run`, whose
#                      data is thrown away)
#   MILVUS_EXTRA_ARGS  more milvus-server arguments, e.g.
#                      "--extra-config proxy.timeTickInterval=50"
set -euo pipefail

VENV=${MILVUS_VENV:-/work/venvs/milvus}
VERSION=${MILVUS_VERSION:-2.3.5}
PORT=${MILVUS_PORT:-19530}
START_SECS=${MILVUS_START_SECS:-180}
STOP_SECS=${MILVUS_STOP_SECS:-20}
[[ ${1:-} == run && -z ${MILVUS_STOP_SECS:-} ]] && STOP_SECS=3
read -r -a EXTRA <<<"${MILVUS_EXTRA_ARGS:-}"

# Never fails: a closed stderr must not stop a cleanup half-way.
log() { echo "milvus-server.sh: $*" >&2 2>/dev/null || true; }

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
# Prints "PID PORT" of the `milvus run standalone` child once it exists.
server_process() {
    local pgid=$1 pid port
    for pid in $(pgrep -g "$pgid" 2>/dev/null); do
        port=$({ tr '\0' '\n' <"/proc/$pid/environ" | sed -n 's/^METRICS_PORT=//p'; } 2>/dev/null || true)
        if [[ -n $port ]]; then
            echo "$pid $port"
            return 0
        fi
    done
    return 1
}

# Alive and not a zombie.
alive() {
    local state
    state=$({ awk '{print $3}' "/proc/$1/stat"; } 2>/dev/null || true)
    [[ -n $state && $state != Z ]]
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
    # The embedded etcd listens on etcd's default client and peer ports (2379, 2380) unless
    # given a config file; Milvus reads `etcd.config.path` from ETCD_CONFIG_PATH.
    local etcd_client="http://127.0.0.1:$((PORT + 2))" etcd_peer="http://127.0.0.1:$((PORT + 10))"
    cat >"$dir/etcd.yaml" <<YAML
name: default
listen-client-urls: $etcd_client
advertise-client-urls: $etcd_client
listen-peer-urls: $etcd_peer
initial-advertise-peer-urls: $etcd_peer
initial-cluster: default=$etcd_peer
YAML
    # setsid: the wrapper and the server it spawns form their own process group, which stop()
    # signals as a whole.
    ETCD_CONFIG_PATH="$dir/etcd.yaml" setsid "$VENV/bin/milvus-server" --data "$dir" \
        --proxy-port "$PORT" --proxy-internal-port $((PORT + 1)) --etcd-port $((PORT + 2)) \
        --root-coord-port $((PORT + 3)) --query-coord-port $((PORT + 4)) \
        --query-node-port $((PORT + 5)) --index-coord-port $((PORT + 6)) \
        --index-node-port $((PORT + 7)) --data-coord-port $((PORT + 8)) \
        --data-node-port $((PORT + 9)) "${EXTRA[@]}" \
        >"$dir/server.log" 2>&1 </dev/null &
    local pid=$!
    echo "$pid" >"$dir/server.pgid"
    local deadline=$((SECONDS + START_SECS)) proc="" mpid="" hport=""
    while ((SECONDS < deadline)); do
        if [[ -z $proc ]] && proc=$(server_process "$pid"); then
            read -r mpid hport <<<"$proc"
        fi
        # The wrapper outlives a server that died (say, on a port in use): watch both.
        if ! alive "$pid" || { [[ -n $mpid ]] && ! alive "$mpid"; }; then
            log "server exited during start; last log lines:"
            tail -n 5 "$dir/server.log" "$dir/logs/milvus-stdout.log" >&2 2>/dev/null || true
            stop "$dir"
            return 1
        fi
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

RUN_DIR=""
run() {
    local url rc=0
    RUN_DIR=$(mktemp -d "${TMPDIR:-/tmp}/safeauto-milvus.XXXXXX")
    # The trap stops the server on every exit path, including an interrupted CMD (it runs after
    # this function has returned, hence the global).
    trap 'trap "" PIPE; set +e; stop "$RUN_DIR"; rm -rf "$RUN_DIR"' EXIT
    # Signals (a closed pipe included) exit through the EXIT trap instead of killing the shell.
    trap 'exit 130' INT TERM HUP
    trap 'exit 141' PIPE
    url=$(start "$RUN_DIR")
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
    sed -n '2,19p' "$0" >&2
    exit 2
    ;;
esac
