#!/usr/bin/env bash
# Import and export throughput of the columnar file paths, with the JSONL ingest of the same rows
# as the peer in the same run (BDD-X-shaped, 1024-d video, seeded).
#
#   scripts/bench-files.sh [BINARY] [--n 100000]
#
# Prints one JSON object: the per-second figures of `synth` -> `export --format parquet|arrow`,
# `import parquet` of that export into a new collection, `ingest` of the same rows as JSONL, and
# their ratios. Every step is a command of the binary; its own `--json` report is kept whole.
set -euo pipefail
bin="target/release/safeauto-db"; n=100000
while [ $# -gt 0 ]; do
  case "$1" in
    --n) n="$2"; shift 2 ;;
    *) bin="$1"; shift ;;
  esac
done
dir="$(mktemp -d)"; trap 'rm -rf "$dir"' EXIT
db="$dir/db"
"$bin" synth --n "$n" --seed 42 --data "$db" --collection src >/dev/null
"$bin" synth --n "$n" --seed 42 --out "$dir/rows.jsonl" >/dev/null
pq=$("$bin" export --data "$db" --collection src --format parquet --json "$dir/x.parquet")
ar=$("$bin" export --data "$db" --collection src --format arrow --json "$dir/x.arrow")
im=$("$bin" import parquet --data "$db" --collection dst --json "$dir/x.parquet")
"$bin" create --data "$db" --collection jl --json >/dev/null
js=$("$bin" ingest --data "$db" --collection jl --json "$dir/rows.jsonl")
python3 - "$pq" "$ar" "$im" "$js" "$(uptime)" <<'PY'
import json, sys
pq, ar, im, js = (json.loads(a) for a in sys.argv[1:5])
print(json.dumps({
    "experiences": im["imported"], "uptime": sys.argv[5].strip(),
    "export_parquet": pq, "export_arrow": ar, "import_parquet": im, "ingest_jsonl": js,
    "ratios": {"import_parquet_over_ingest_jsonl": im["per_second"] / js["per_second"],
               "export_arrow_over_export_parquet": ar["per_second"] / pq["per_second"]},
}, indent=2))
PY
