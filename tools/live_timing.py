#!/usr/bin/env python3
"""Per-frame latency and frames per second of a `GET /live` session on a running `surgwam serve`
(Python standard library only: a minimal WebSocket client). Streams the frames of SurgWMBench-layout
clips (annotation.json with `frames[].frame_path` and `human_coord_px`) one at a time, waiting for
each answer before sending the next frame, as a live video would, and prints the p50 / p95 latency
of the forecasts (frames 5 on) and the frames per second over the whole run.

    python3 tools/live_timing.py --port 8080 data/synth/clips/video_19/video_19_seg000 [more clip dirs]
"""

import argparse
import base64
import json
import os
import socket
import struct
import time


class WebSocket:
    def __init__(self, host, port, path):
        self.sock = socket.create_connection((host, port), timeout=120)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (
                f"GET {path} HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
            ).encode()
        )
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("closed during the handshake")
            head += chunk
        status = head.split(b"\r\n", 1)[0]
        if b" 101 " not in status:
            raise ConnectionError(f"upgrade refused: {head.decode(errors='replace')}")
        self.buf = head.split(b"\r\n\r\n", 1)[1]

    def send_text(self, text):
        data = text.encode()
        mask = os.urandom(4)
        n = len(data)
        if n < 126:
            header = struct.pack("!BB", 0x81, 0x80 | n)
        elif n < 1 << 16:
            header = struct.pack("!BBH", 0x81, 0x80 | 126, n)
        else:
            header = struct.pack("!BBQ", 0x81, 0x80 | 127, n)
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(data))
        self.sock.sendall(header + mask + masked)

    def _read(self, n):
        while len(self.buf) < n:
            chunk = self.sock.recv(1 << 16)
            if not chunk:
                raise ConnectionError("closed")
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def recv_text(self):
        while True:
            b0, b1 = self._read(2)
            n = b1 & 0x7F
            if n == 126:
                (n,) = struct.unpack("!H", self._read(2))
            elif n == 127:
                (n,) = struct.unpack("!Q", self._read(8))
            payload = self._read(n)
            opcode = b0 & 0x0F
            if opcode == 1:
                return payload.decode()
            if opcode == 8:
                raise ConnectionError(f"closed by the server: {payload[2:].decode(errors='replace')}")


def pct(xs, q):
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))] * 1e3


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("clips", nargs="+", help="clip directories (annotation.json inside)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--query", default="", help="session options, e.g. 'return_frames=false'")
    a = p.parse_args()
    latencies, sent, t0 = [], 0, time.perf_counter()
    for clip in a.clips:
        ann = json.load(open(os.path.join(clip, "annotation.json")))
        root = clip
        for _ in range(len(ann["annotation_path"].split("/")) - 1):
            root = os.path.dirname(root)
        ws = WebSocket(a.host, a.port, "/live" + (f"?{a.query}" if a.query else ""))
        for f in ann["frames"]:
            frame = base64.b64encode(open(os.path.join(root, f["frame_path"]), "rb").read()).decode()
            t = time.perf_counter()
            ws.send_text(json.dumps({"frame": frame, "point": f["human_coord_px"]}))
            reply = json.loads(ws.recv_text())
            dt = time.perf_counter() - t
            sent += 1
            if reply["type"] == "error":
                raise SystemExit(f"frame {reply['frame']}: {reply['error']}")
            if reply["type"] == "forecast":
                latencies.append(dt)
        ws.sock.close()
    wall = time.perf_counter() - t0
    print(
        f"{len(a.clips)} clips, {sent} frames, {len(latencies)} forecasts ({a.query or 'default options'}): "
        f"per-frame forecast latency p50 {pct(latencies, 0.5):.1f} ms, p95 {pct(latencies, 0.95):.1f} ms; "
        f"{sent / wall:.1f} frames/s over the run"
    )


if __name__ == "__main__":
    main()
