#!/usr/bin/env python3
"""Time to the first streamed chunk against time to the whole forecast, on a running `surgwam serve`
(Python standard library only). Sends the examples/ request N times unstreamed and N times with
`Accept: application/x-ndjson`, one at a time, and prints the p50 / p95 of each.

    python3 tools/stream_timing.py --port 8080 --n 30 [--mode chunked]
"""

import argparse
import base64
import http.client
import json
import os
import time


def pct(xs, q):
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))] * 1e3


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--n", type=int, default=30)
    p.add_argument("--mode", default="chunked")
    p.add_argument("--examples", default=os.path.join(os.path.dirname(__file__), "..", "examples"))
    a = p.parse_args()
    frames = [
        base64.b64encode(open(os.path.join(a.examples, f"frame_{i}.png"), "rb").read()).decode()
        for i in range(1, 6)
    ]
    points = json.load(open(os.path.join(a.examples, "points.json")))
    body = json.dumps({"frames": frames, "points": points, "mode": a.mode}).encode()

    def post(stream):
        conn = http.client.HTTPConnection(a.host, a.port, timeout=120)
        headers = {"Content-Type": "application/json"}
        if stream:
            headers["Accept"] = "application/x-ndjson"
        t0 = time.perf_counter()
        conn.request("POST", "/forecast", body=body, headers=headers)
        r = conn.getresponse()
        assert r.status == 200, (r.status, r.read())
        first = None
        if stream:
            while True:
                line = r.readline()
                if not line:
                    break
                if first is None:
                    first = time.perf_counter() - t0
                kind = json.loads(line)["type"]
                assert kind != "error", line
        else:
            r.read()
        whole = time.perf_counter() - t0
        conn.close()
        return first, whole

    post(False)  # warm-up
    plain = [post(False)[1] for _ in range(a.n)]
    streamed = [post(True) for _ in range(a.n)]
    firsts, wholes = [s[0] for s in streamed], [s[1] for s in streamed]
    print(f"mode {a.mode}, {a.n} requests each, one at a time")
    print(f"unstreamed: whole forecast p50 {pct(plain, 0.5):.1f} ms, p95 {pct(plain, 0.95):.1f} ms")
    print(f"streamed:   first chunk    p50 {pct(firsts, 0.5):.1f} ms, p95 {pct(firsts, 0.95):.1f} ms")
    print(f"streamed:   last line      p50 {pct(wholes, 0.5):.1f} ms, p95 {pct(wholes, 0.95):.1f} ms")


if __name__ == "__main__":
    main()
