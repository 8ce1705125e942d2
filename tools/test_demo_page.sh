#!/usr/bin/env bash
# The demo page (GET /) in a real browser: installs Debian's chromium if it is missing (apt), serves
# weights/ with the built binary on a free port, and runs tools/demo_browser_test.py against it (load
# the example, click a point, forecast, check the DOM and a screenshot, show an error in words).
# Usage: tools/test_demo_page.sh [path/to/surgwam] [screenshot.png]
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${1:-target/release/surgwam}
SHOT=${2:-}
if ! command -v chromium >/dev/null 2>&1; then
  apt-get update -qq && apt-get install -y -qq chromium >/dev/null
fi
PORT=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
LOG=$(mktemp)
"$BIN" serve --port "$PORT" >"$LOG" 2>&1 &
PID=$!
trap 'kill "$PID" 2>/dev/null || true; wait "$PID" 2>/dev/null || true; rm -f "$LOG"' EXIT
for _ in $(seq 1 150); do
  curl -sf "http://127.0.0.1:$PORT/health" >/dev/null 2>&1 && break
  kill -0 "$PID" 2>/dev/null || { cat "$LOG" >&2; exit 1; }
  sleep 0.2
done
python3 tools/demo_browser_test.py --url "http://127.0.0.1:$PORT" ${SHOT:+--screenshot "$SHOT"}
