#!/usr/bin/env bash
# Instruction counts of exact top-10 queries (no index, so every row is scanned), for one or more
# builds of safeauto-db, under callgrind: wall time on a shared box does not repeat, Ir does.
#
#   scripts/callgrind-query.sh OLD_BINARY NEW_BINARY [--n 20000] [--queries 20]
#
# For each binary it runs `bench ingest` (BDD-X-shaped rows with 1024-d video) and prints the
# inclusive instructions of the query path, of the embedding cache build inside it (the first
# query pays it), and the scan work that remains, per query. To compare against an old commit:
#   git worktree add /tmp/old <commit> && (cd /tmp/old && cargo build --release)
set -euo pipefail
bins=(); n=20000; q=20
while [ $# -gt 0 ]; do
  case "$1" in
    --n) n="$2"; shift 2 ;;
    --queries) q="$2"; shift 2 ;;
    *) bins+=("$1"); shift ;;
  esac
done
[ ${#bins[@]} -ge 1 ] || { echo "usage: $0 BINARY... [--n N] [--queries Q]" >&2; exit 2; }
out=$(mktemp -d)
for b in "${bins[@]}"; do
  valgrind --tool=callgrind --callgrind-out-file="$out/cg.out" "$b" bench ingest --n "$n" --queries "$q" --json >/dev/null 2>"$out/err"
  callgrind_annotate --inclusive=yes "$out/cg.out" >"$out/ann" 2>/dev/null
  # The query entry point and the cache build, whatever module they live in.
  query=$(grep -E "::query_batch \[" "$out/ann" | head -1 | awk '{gsub(",","",$1); print $1}')
  cache=$(grep -E "::cache_for \[" "$out/ann" | head -1 | awk '{gsub(",","",$1); print $1}')
  python3 - "$b" "$query" "$cache" "$q" <<'PY'
import json, sys
b, query, cache, q = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
print(json.dumps({"binary": b, "query_path_ir": query, "cache_build_ir": cache,
                  "scan_ir_per_query": (query - cache) / (q + 1)}))
PY
done
rm -rf "$out"
