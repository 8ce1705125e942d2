#!/usr/bin/env bash
# Tests the Python client (clients/python) against a real surgwam server: installs the package with its
# dependencies (numpy, pillow) into a throwaway venv, serves weights/ on a free loopback port, and runs
# the client's unittest suite with SURGWAM_URL set. The server and the venv are removed on exit.
# Usage: tools/test_python_client.sh [path/to/surgwam]   (default target/release/surgwam)
# Env: PORT (default: 18301 if free, else any free port), PYTHON (default python3).
set -euo pipefail
orig_pwd=$PWD
cd "$(dirname "$0")/.."
BIN=${1:-target/release/surgwam}
# A relative path given on the command line is the caller's; the default is the repo root's.
if [[ $# -ge 1 && "$BIN" != /* && ! -e "$BIN" && -e "$orig_pwd/$BIN" ]]; then BIN="$orig_pwd/$BIN"; fi
[[ -x "$BIN" ]] || { echo "test_python_client: no surgwam binary at $BIN (build it or pass its path)" >&2; exit 2; }
PYTHON=${PYTHON:-python3}

TMP=$(mktemp -d -t surgwam-pyclient.XXXXXX)
SERVER_PID=
cleanup() {
  local rc=$?
  if [[ -n "$SERVER_PID" ]] && kill -0 "$SERVER_PID" 2>/dev/null; then
    kill "$SERVER_PID" 2>/dev/null || true
    wait "$SERVER_PID" 2>/dev/null || true
  fi
  if [[ $rc -ne 0 && -s "$TMP/server.log" ]]; then
    echo "test_python_client: last server log lines:" >&2
    tail -n 20 "$TMP/server.log" >&2 || true
  fi
  rm -rf "$TMP"
  exit "$rc"
}
trap cleanup EXIT

echo "== venv and pip install ./clients/python"
"$PYTHON" -m venv "$TMP/venv"
PY="$TMP/venv/bin/python"
had_build=; [[ -e clients/python/build ]] && had_build=1
"$PY" -m pip install -q ./clients/python
# pip builds a local directory in place; drop the build leftovers it made there.
[[ -n "$had_build" ]] || rm -rf clients/python/build
rm -rf clients/python/*.egg-info

# A free loopback port: PORT, else 18301, else one the kernel picks.
if [[ -z "${PORT:-}" ]]; then
  PORT=$("$PY" - <<'PY'
import socket
for port in (18301, 0):
    s = socket.socket()
    try:
        s.bind(("127.0.0.1", port))
    except OSError:
        s.close()
        continue
    print(s.getsockname()[1])
    s.close()
    break
PY
)
fi
URL="http://127.0.0.1:$PORT"

echo "== surgwam serve on $URL"
"$BIN" serve --host 127.0.0.1 --port "$PORT" --weights weights >"$TMP/server.log" 2>&1 &
SERVER_PID=$!
for _ in $(seq 1 120); do
  if ! kill -0 "$SERVER_PID" 2>/dev/null; then
    echo "test_python_client: the server exited before it was healthy" >&2
    exit 1
  fi
  if "$PY" -c "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('$URL/health', timeout=2).status == 200 else 1)" 2>/dev/null; then
    break
  fi
  sleep 0.5
done
"$PY" -c "import urllib.request; urllib.request.urlopen('$URL/health', timeout=2)" \
  || { echo "test_python_client: $URL/health did not answer within 60 s" >&2; exit 1; }

echo "== python -m unittest discover -s clients/python/tests -v"
# Run from outside clients/python so that the installed package, not the source tree, is imported.
SURGWAM_URL="$URL" SURGWAM_EXAMPLES="$PWD/examples" "$PY" -m unittest discover -s clients/python/tests -v
