#!/usr/bin/env bash
# The REST API fuzzed against its OpenAPI document by schemathesis, for longer than the test
# in server/tests/operations.rs does:  scripts/schemathesis.sh [SECONDS]  (default 60).
# Uses target/release/abs (cargo build --release --bin abs) and a virtual environment under
# ~/.cache/abs-schemathesis, made on first use.
set -euo pipefail
cd "$(dirname "$0")/.."
seconds="${1:-60}"
venv="$HOME/.cache/abs-schemathesis"
[ -x "$venv/bin/schemathesis" ] || { python3 -m venv "$venv" && "$venv/bin/pip" install -q schemathesis; }
dir="$(mktemp -d)"
trap 'kill "$pid" 2>/dev/null || true; rm -rf "$dir"' EXIT
./target/release/abs up --data-dir "$dir" --http 127.0.0.1:0 --grpc 127.0.0.1:0 --workers 1 \
    --rate-limit 0 >/dev/null 2>"$dir/log" &
pid=$!
for _ in $(seq 100); do
    http="$(sed -n 's/^abs: listening http=\([^ ]*\).*/\1/p' "$dir/log")"
    [ -n "$http" ] && break
    sleep 0.2
done
NO_COLOR=1 "$venv/bin/schemathesis" run "http://$http/api/v1/openapi.json" --url "http://$http" \
    --checks all --exclude-checks positive_data_acceptance --max-time "$seconds" --workers 1 \
    --exclude-path-regex 'events|teleop'
