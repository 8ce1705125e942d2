#!/usr/bin/env bash
# Smoke test: start the built server, call it with curl in both encodings, check the answers, stop it.
# Usage: tests/smoke.sh [path/to/surgwam]   (default target/release/surgwam; build it first)
set -euo pipefail
cd "$(dirname "$0")/.."

BIN=${1:-target/release/surgwam}
PORT=${SMOKE_PORT:-18089}
EX=examples
URL="http://127.0.0.1:$PORT"
LOG=$(mktemp)
WORK=$(mktemp -d)
fail() { echo "smoke: FAIL: $*" >&2; echo "--- server log ---" >&2; tail -n 40 "$LOG" >&2; exit 1; }

"$BIN" serve --port "$PORT" >"$LOG" 2>&1 &
PID=$!
trap 'kill "$PID" 2>/dev/null || true; wait "$PID" 2>/dev/null || true; rm -rf "$WORK" "$LOG"' EXIT
for _ in $(seq 1 150); do
  curl -sf "$URL/health" >/dev/null 2>&1 && break
  kill -0 "$PID" 2>/dev/null || fail "server exited at start"
  sleep 0.2
done
curl -sf "$URL/health" | jq -e '.status == "ok"' >/dev/null || fail "/health"
curl -sf "$URL/info" | jq -e '.history == 5 and .horizon == 15' >/dev/null || fail "/info"

POINTS=$(jq -c . "$EX/points.json")
passed=0
check_forecast() { # $1: response file, $2: expected steps, $3: label
  jq -e --argjson n "$2" '(.trajectory | length) == $n and (.frames | length) == $n
      and (.trajectory | all((.x | type) == "number" and (.y | type) == "number")) and (.frames[0].png_base64 | length) > 100' "$1" >/dev/null \
    || fail "$3: unexpected response $(head -c 300 "$1")"
  jq -r '.frames[0].png_base64' "$1" | base64 -d > "$WORK/first.png"
  [[ "$(head -c 4 "$WORK/first.png" | od -An -c | tr -d ' ')" == "211PNG" ]] || fail "$3: frame is not a PNG"
  passed=$((passed + 1))
}

# 1. multipart, as in README
curl -sf -o "$WORK/multipart.json" "$URL/forecast" \
  -F frame=@"$EX/frame_1.png" -F frame=@"$EX/frame_2.png" -F frame=@"$EX/frame_3.png" \
  -F frame=@"$EX/frame_4.png" -F frame=@"$EX/frame_5.png" -F points="$POINTS" || fail "multipart request"
check_forecast "$WORK/multipart.json" 15 multipart

# 2. JSON with base64 frames and options
for i in 1 2 3 4 5; do base64 -w0 "$EX/frame_$i.png" > "$WORK/f$i.b64"; done
jq -n --argjson points "$POINTS" \
  --rawfile f1 "$WORK/f1.b64" --rawfile f2 "$WORK/f2.b64" --rawfile f3 "$WORK/f3.b64" \
  --rawfile f4 "$WORK/f4.b64" --rawfile f5 "$WORK/f5.b64" \
  '{frames: [$f1, $f2, $f3, $f4, $f5], points: $points, horizon: 9, mode: "chunked", output_size: "input"}' > "$WORK/req.json"
curl -sf -o "$WORK/json.json" -H 'content-type: application/json' --data-binary @"$WORK/req.json" "$URL/forecast" \
  || fail "json request"
check_forecast "$WORK/json.json" 9 json

# 3. a bad request gets the JSON error shape, and the server still answers
code=$(curl -s -o "$WORK/err.json" -w '%{http_code}' "$URL/forecast" -F frame=@"$EX/frame_1.png" -F points="$POINTS")
[[ "$code" == 422 ]] || fail "bad request gave HTTP $code"
jq -e '.error_type == "validation" and (.error | length) > 0' "$WORK/err.json" >/dev/null || fail "error shape"
passed=$((passed + 1))
curl -sf -o "$WORK/metrics.txt" "$URL/metrics" || fail "/metrics"
grep -q 'surgwam_requests_total{route="/forecast",status="200"}' "$WORK/metrics.txt" || fail "/metrics content"
passed=$((passed + 1))

# 4. graceful stop on SIGTERM
kill -TERM "$PID"
for _ in $(seq 1 50); do kill -0 "$PID" 2>/dev/null || break; sleep 0.1; done
kill -0 "$PID" 2>/dev/null && fail "server did not stop on SIGTERM"
passed=$((passed + 1))
echo "smoke: $passed passed, 0 failed"
