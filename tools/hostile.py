#!/usr/bin/env python3
"""Hostile-traffic checks against a running `surgwam serve` (Python standard library only).

  slowloris: opens N connections that send the start of a request's headers and then one more byte
             a second, never finishing them, while probing GET /health every 100 ms on fresh
             connections; prints the probes' latencies and the server's resident memory.
  burst:     POSTs the examples/ request from C concurrent clients for a while, then stays idle,
             sampling the server's resident memory (VmRSS) before, at the peak and after.

    python3 tools/hostile.py slowloris --port 8080 --pid $(pgrep -f 'surgwam serve') --connections 19000
    python3 tools/hostile.py burst --port 8080 --pid $(pgrep -f 'surgwam serve') --concurrency 64

The client needs a file descriptor per connection: raise `ulimit -n` first.
"""

import argparse
import asyncio
import base64
import json
import os
import resource
import statistics
import time


def rss_mb(pid):
    if not pid:
        return None
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return None


async def request(host, port, raw, timeout):
    """Sends raw bytes on a fresh connection; returns (status, seconds) or (None, seconds)."""
    t0 = time.perf_counter()
    try:
        reader, writer = await asyncio.wait_for(asyncio.open_connection(host, port), timeout)
        writer.write(raw)
        await writer.drain()
        line = await asyncio.wait_for(reader.readline(), timeout)
        await asyncio.wait_for(reader.read(), timeout)
        writer.close()
        status = int(line.split()[1]) if line else None
    except (OSError, asyncio.TimeoutError, ValueError, IndexError):
        status = None
    return status, time.perf_counter() - t0


def summary(latencies):
    if not latencies:
        return "none"
    s = sorted(latencies)
    pct = lambda q: s[min(len(s) - 1, int(q * len(s)))] * 1e3
    return f"n={len(s)} p50={pct(0.5):.1f} ms p99={pct(0.99):.1f} ms max={s[-1] * 1e3:.1f} ms"


async def slowloris(a):
    opened, closed_by_server = [], 0

    async def slow_client():
        nonlocal closed_by_server
        try:
            reader, writer = await asyncio.open_connection(a.host, a.port)
        except OSError:
            return
        opened.append(1)
        try:
            writer.write(b"GET /health HTTP/1.1\r\nHost: x\r\nX-Slow: ")
            await writer.drain()
            while True:
                await asyncio.sleep(1.0)
                writer.write(b"a")
                await writer.drain()
                if reader.at_eof():
                    raise ConnectionResetError
        except (OSError, ConnectionResetError):
            closed_by_server += 1

    health = f"GET /health HTTP/1.1\r\nHost: {a.host}\r\nConnection: close\r\n\r\n".encode()
    base_lat = [(await request(a.host, a.port, health, 5))[1] for _ in range(20)]
    print(f"before: /health {summary(base_lat)}, server RSS {rss_mb(a.pid)} MB")
    tasks = []
    t0 = time.perf_counter()
    for i in range(a.connections):
        tasks.append(asyncio.ensure_future(slow_client()))
        if i % 500 == 499:
            await asyncio.sleep(0.05)
    lat, failed, peak = [], 0, rss_mb(a.pid) or 0
    while time.perf_counter() - t0 < a.seconds:
        status, dt = await request(a.host, a.port, health, 5)
        if status == 200:
            lat.append(dt)
        else:
            failed += 1
        peak = max(peak, rss_mb(a.pid) or 0)
        await asyncio.sleep(0.1)
    print(
        f"during {a.seconds:.0f} s of {a.connections} slow connections ({len(opened)} opened, "
        f"{closed_by_server} closed by the server): /health {summary(lat)}, {failed} failed; "
        f"server peak RSS {peak:.0f} MB"
    )
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)


async def burst(a):
    b64 = lambda p: base64.b64encode(open(p, "rb").read()).decode()
    frames = [b64(os.path.join(a.examples, f"frame_{i}.png")) for i in range(1, 6)]
    points = json.load(open(os.path.join(a.examples, "points.json")))
    body = json.dumps({"frames": frames, "points": points}).encode()
    head = (
        f"POST /forecast HTTP/1.1\r\nHost: {a.host}\r\nContent-Type: application/json\r\n"
        f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n"
    ).encode()
    print(f"idle before: RSS {rss_mb(a.pid):.0f} MB")
    statuses, peak, stop = {}, 0.0, time.perf_counter() + a.seconds

    async def client():
        while time.perf_counter() < stop:
            status, _ = await request(a.host, a.port, head + body, 120)
            statuses[status] = statuses.get(status, 0) + 1

    async def sample():
        nonlocal peak
        while time.perf_counter() < stop:
            peak = max(peak, rss_mb(a.pid) or 0)
            await asyncio.sleep(0.1)

    await asyncio.gather(sample(), *[client() for _ in range(a.concurrency)])
    print(f"{a.concurrency} clients for {a.seconds:.0f} s: statuses {statuses}; peak RSS {peak:.0f} MB")
    for wait in (1, 3, 10):
        await asyncio.sleep(wait)
        print(f"idle, after {wait} s more: RSS {rss_mb(a.pid):.0f} MB")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mode", choices=["slowloris", "burst"])
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--pid", type=int, help="the server's pid, to read its resident memory")
    p.add_argument("--connections", type=int, default=2000)
    p.add_argument("--concurrency", type=int, default=64)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--examples", default=os.path.join(os.path.dirname(__file__), "..", "examples"))
    a = p.parse_args()
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    asyncio.run(slowloris(a) if a.mode == "slowloris" else burst(a))


if __name__ == "__main__":
    main()
