"""Tests of surgwam_client (standard library unittest only).

``LiveServerTests`` run against a real surgwam service whose URL is in the
environment variable SURGWAM_URL (e.g. http://127.0.0.1:18301); they are
skipped when it is unset. ``OfflineTests`` need no service: they use a small
stand-in HTTP server in a thread to check streaming line by line, a streamed
error line, the bearer token and error bodies. ``OfflineLiveTests`` use a
stand-in WebSocket server for what the real one does not do on demand (ping,
fragmented and 64-bit-length messages, the idle close, a 429 refusal).

Run: ``SURGWAM_URL=http://127.0.0.1:18301 python -m unittest discover -s clients/python/tests -v``
"""

from __future__ import annotations

import io
import json
import os
import pathlib
import socket
import socketserver
import struct
import threading
import time
import unittest
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, Dict, List

import numpy as np
from PIL import Image

import surgwam_client
from surgwam_client import Chunk, Client, Done, Forecast, LiveForecast, LiveSessionClosed, SurgwamError

URL = os.environ.get("SURGWAM_URL", "").strip()
API_KEY = os.environ.get("SURGWAM_API_KEY") or None
EXAMPLES = pathlib.Path(
    os.environ.get("SURGWAM_EXAMPLES", pathlib.Path(__file__).resolve().parents[3] / "examples")
)
FRAME_PATHS = [EXAMPLES / f"frame_{i}.png" for i in range(1, 6)]


def _points() -> List[List[float]]:
    with open(EXAMPLES / "points.json") as f:
        return json.load(f)


@unittest.skipUnless(URL, "SURGWAM_URL is not set: start `surgwam serve` and set SURGWAM_URL to run these tests")
class LiveServerTests(unittest.TestCase):
    """Against the real service with the repository's examples."""

    client: Client
    points: List[List[float]]
    reference: Forecast

    @classmethod
    def setUpClass(cls) -> None:
        cls.client = Client(URL, api_key=API_KEY, timeout=120.0)
        cls.points = _points()
        cls.reference = cls.client.forecast([str(p) for p in FRAME_PATHS], cls.points)

    def test_health_and_info(self) -> None:
        self.assertEqual(self.client.health(), {"status": "ok"})
        info = self.client.info()
        self.assertEqual(info["horizon"], 15)
        self.assertIn("chunked", info["modes"])
        self.assertEqual(info["model"], self.reference.model)

    def test_forecast_examples(self) -> None:
        fc = self.reference
        self.assertIsInstance(fc, Forecast)
        self.assertEqual(fc.trajectory.shape, (15, 2))
        self.assertEqual(fc.trajectory_norm.shape, (15, 2))
        self.assertEqual(fc.trajectory.dtype, np.float64)
        self.assertTrue(np.all(np.isfinite(fc.trajectory)))
        self.assertEqual(fc.steps.tolist(), list(range(1, 16)))
        self.assertEqual(len(fc.frames), 15)
        for img in fc.frames:
            self.assertIsInstance(img, Image.Image)
            self.assertEqual(img.size, (128, 128))
        # x_norm = x / input width, y_norm = y / input height
        with Image.open(FRAME_PATHS[0]) as first:
            w, h = first.size
        np.testing.assert_allclose(fc.trajectory / [w, h], fc.trajectory_norm, rtol=1e-5)
        self.assertIn("weights_sha256", fc.model)
        self.assertIn("total", fc.timings_ms)
        self.assertEqual(fc.raw["horizon"], 15)
        self.assertEqual(fc.mode, "chunked")

    def test_stream_matches_forecast(self) -> None:
        with self.client.stream([str(p) for p in FRAME_PATHS], self.points) as s:
            chunks = list(s)
        self.assertEqual([c.chunk for c in chunks], [1, 2, 3, 4, 5])
        for c in chunks:
            self.assertIsInstance(c, Chunk)
            self.assertEqual(c.trajectory.shape, (3, 2))
            self.assertEqual(len(c.frames), 3)
            for img in c.frames:
                self.assertEqual(img.size, (128, 128))
        traj = np.concatenate([c.trajectory for c in chunks])
        np.testing.assert_array_equal(traj, self.reference.trajectory)
        norm = np.concatenate([c.trajectory_norm for c in chunks])
        np.testing.assert_array_equal(norm, self.reference.trajectory_norm)
        self.assertEqual(np.concatenate([c.steps for c in chunks]).tolist(), list(range(1, 16)))
        streamed_pngs = [f["png_base64"] for c in chunks for f in c.raw["frames"]]
        self.assertEqual(streamed_pngs, [f["png_base64"] for f in self.reference.raw["frames"]])
        self.assertIsInstance(s.done, Done)
        assert s.done is not None
        self.assertEqual(s.done.model, self.reference.model)
        self.assertEqual(s.done.horizon, 15)
        self.assertIn("total", s.done.timings_ms)

    def test_wrong_number_of_points_is_422(self) -> None:
        with self.assertRaises(SurgwamError) as cm:
            self.client.forecast(FRAME_PATHS, self.points[:4])
        self.assertEqual(cm.exception.status, 422)
        self.assertEqual(cm.exception.error_type, "validation")
        self.assertTrue(cm.exception.message)
        # The stream's request is sent at once, so its early error raises too.
        with self.assertRaises(SurgwamError) as cm:
            self.client.stream(FRAME_PATHS, self.points[:4])
        self.assertEqual((cm.exception.status, cm.exception.error_type), (422, "validation"))

    def test_input_kinds_give_same_trajectory(self) -> None:
        raw = [p.read_bytes() for p in FRAME_PATHS]
        pil = [Image.open(io.BytesIO(b)).convert("RGB") for b in raw]
        arrays = [np.asarray(img, dtype=np.uint8) for img in pil]
        inputs: Dict[str, Any] = {
            "pathlib": FRAME_PATHS,
            "bytes": raw,
            "pil": pil,
            "numpy": arrays,
            "numpy_stacked": np.stack(arrays),
        }
        for name, frames in inputs.items():
            with self.subTest(input=name):
                fc = self.client.forecast(frames, np.asarray(self.points), return_frames=False)
                np.testing.assert_array_equal(fc.trajectory, self.reference.trajectory)
                self.assertEqual(fc.frames, [])

    def test_horizon_6(self) -> None:
        fc = self.client.forecast(FRAME_PATHS, self.points, horizon=6)
        self.assertEqual(fc.trajectory.shape, (6, 2))
        self.assertEqual(len(fc.frames), 6)
        self.assertEqual(fc.horizon, 6)
        np.testing.assert_array_equal(fc.trajectory, self.reference.trajectory[:6])

    def test_module_level_functions(self) -> None:
        fc = surgwam_client.forecast(FRAME_PATHS, self.points, url=URL, api_key=API_KEY, horizon=3)
        self.assertEqual(fc.trajectory.shape, (3, 2))
        chunks = list(surgwam_client.stream(FRAME_PATHS, self.points, url=URL, api_key=API_KEY, horizon=3))
        self.assertEqual(len(chunks), 1)
        np.testing.assert_array_equal(chunks[0].trajectory, fc.trajectory)


    def test_live_session_matches_forecast(self) -> None:
        paths = [str(p) for p in FRAME_PATHS]
        with self.client.live() as session:
            answers = [session.send(f, p) for f, p in zip(paths + paths, self.points + self.points)]
        self.assertTrue(session.closed)
        self.assertEqual(answers[:4], [None, None, None, None])
        forecasts = answers[4:]
        self.assertEqual(len(forecasts), 6)
        for n, fc in enumerate(forecasts, start=5):
            assert fc is not None
            self.assertIsInstance(fc, LiveForecast)
            self.assertIsInstance(fc, Forecast)
            self.assertEqual(fc.frame, n)
            self.assertEqual(fc.trajectory.shape, (15, 2))
            self.assertEqual(fc.steps.tolist(), list(range(1, 16)))
            self.assertEqual(len(fc.frames), 15)
            self.assertEqual(fc.mode, "chunked")
            self.assertEqual(fc.horizon, 15)
            self.assertEqual(fc.model, self.reference.model)
        first, last = forecasts[0], forecasts[-1]
        assert first is not None and last is not None
        # Frame 5 forecasts from frames 1-5, frame 10 from the same five again: both are forecast()'s.
        np.testing.assert_array_equal(first.trajectory, self.reference.trajectory)
        np.testing.assert_array_equal(first.trajectory_norm, self.reference.trajectory_norm)
        np.testing.assert_array_equal(last.trajectory, self.reference.trajectory)
        self.assertEqual([f["png_base64"] for f in first.raw["frames"]],
                         [f["png_base64"] for f in self.reference.raw["frames"]])

    def test_live_bad_frame_then_next_frame_works(self) -> None:
        raw = [p.read_bytes() for p in FRAME_PATHS]
        pil = [Image.open(io.BytesIO(b)).convert("RGB") for b in raw]
        with self.client.live(return_frames=False) as session:
            # Mixed input kinds: bytes, PIL, numpy, pathlib, path string.
            inputs = [raw[0], pil[1], np.asarray(pil[2], dtype=np.uint8), FRAME_PATHS[3]]
            for f, p in zip(inputs, self.points[:4]):
                self.assertIsNone(session.send(f, np.asarray(p)))
            with self.assertRaises(SurgwamError) as cm:
                session.send(b"not an image", self.points[4])
            self.assertEqual(cm.exception.status, 200)
            self.assertEqual(cm.exception.error_type, "validation")
            self.assertTrue(cm.exception.message)
            self.assertFalse(session.closed)
            fc = session.send(str(FRAME_PATHS[4]), self.points[4])
            assert fc is not None
            self.assertEqual(fc.frame, 6)  # the refused frame counts
            self.assertEqual(fc.frames, [])
            np.testing.assert_array_equal(fc.trajectory, self.reference.trajectory)
            with self.assertRaises(ValueError):
                session.send(FRAME_PATHS[0], [1.0, float("nan")])  # nothing sent
            self.assertEqual(session.frames_sent, 6)
        session.close()  # twice is fine

    def test_live_bad_options_are_422(self) -> None:
        with self.assertRaises(SurgwamError) as cm:
            self.client.live(horizon=4)
        self.assertEqual(cm.exception.status, 422)
        self.assertEqual(cm.exception.error_type, "validation")
        self.assertIn("horizon", cm.exception.message)
        with self.assertRaises(SurgwamError) as cm:
            surgwam_client.live(url=URL, api_key=API_KEY, mode="sideways")
        self.assertEqual((cm.exception.status, cm.exception.error_type), (422, "validation"))

    def test_live_module_level_horizon_3(self) -> None:
        ws_url = "ws" + URL[len("http"):] if URL.startswith("http") else URL
        with surgwam_client.live(url=ws_url, api_key=API_KEY, horizon=3, return_frames=False) as session:
            answers = [session.send(f, p) for f, p in zip(FRAME_PATHS, self.points)]
        fc = answers[-1]
        assert fc is not None
        self.assertEqual(fc.trajectory.shape, (3, 2))
        np.testing.assert_array_equal(fc.trajectory, self.reference.trajectory[:3])


# --- offline: a stand-in server -------------------------------------------------


def _point(step: int) -> Dict[str, Any]:
    return {"step": step, "x": float(step), "y": 2.0 * step, "x_norm": step / 10, "y_norm": step / 20}


def _png_b64() -> str:
    import base64

    buf = io.BytesIO()
    Image.new("RGB", (4, 4), (10, 20, 30)).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


class _Fake(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    first_chunk_read = threading.Event()
    waited_for_client = False
    last_headers: Dict[str, str] = {}

    def log_message(self, *args: Any) -> None:  # quiet
        pass

    def handle_one_request(self) -> None:
        # One request per connection: the client opens a connection per call.
        super().handle_one_request()
        self.close_connection = True

    def _send_chunked(self, line: Dict[str, Any]) -> None:
        data = (json.dumps(line) + "\n").encode()
        self.wfile.write(b"%x\r\n%s\r\n" % (len(data), data))
        self.wfile.flush()

    def do_GET(self) -> None:
        type(self).last_headers = dict(self.headers)
        if self.path == "/pfx/health":
            body = b'{"status":"ok"}'
            self.send_response(200)
        else:
            body = b"<html>not json</html>"
            self.send_response(502)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def do_POST(self) -> None:
        type(self).last_headers = dict(self.headers)
        req = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        if len(req["points"]) != 5:
            body = b'{"error":"busy","error_type":"overloaded"}'
            self.send_response(429)
            self.send_header("Retry-After", "2")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)
            return
        self.send_response(200)
        self.send_header("Content-Type", "application/x-ndjson")
        self.send_header("Transfer-Encoding", "chunked")
        self.end_headers()
        frames = [{"step": s, "width": 4, "height": 4, "png_base64": _png_b64()} for s in (1, 2, 3)]
        self._send_chunked({"type": "chunk", "chunk": 1, "trajectory": [_point(s) for s in (1, 2, 3)],
                            "frames": frames, "timings_ms": {"total": 1.0}})
        # Send the rest only once the client has handed chunk 1 to its caller.
        type(self).waited_for_client = type(self).first_chunk_read.wait(10)
        if req.get("horizon") == 6:
            self._send_chunked({"type": "chunk", "chunk": 2, "trajectory": [_point(s) for s in (4, 5, 6)],
                                "timings_ms": {"total": 2.0}})
            self._send_chunked({"type": "done", "model": {"preset": "fake"}, "mode": "chunked", "horizon": 6,
                                "timings_ms": {"total": 3.0}})
        else:
            self._send_chunked({"type": "error", "error": "decoder produced NaN",
                                "error_type": "non_finite_output"})
        self.wfile.write(b"0\r\n\r\n")
        self.wfile.flush()


class OfflineTests(unittest.TestCase):
    """Client behaviour that the real service cannot be made to show on demand."""

    server: ThreadingHTTPServer
    url: str

    @classmethod
    def setUpClass(cls) -> None:
        cls.server = ThreadingHTTPServer(("127.0.0.1", 0), _Fake)
        cls.thread = threading.Thread(target=cls.server.serve_forever, daemon=True)
        cls.thread.start()
        cls.url = f"http://127.0.0.1:{cls.server.server_address[1]}/pfx"

    @classmethod
    def tearDownClass(cls) -> None:
        cls.server.shutdown()
        cls.server.server_close()

    def setUp(self) -> None:
        _Fake.first_chunk_read.clear()
        _Fake.waited_for_client = False
        self.frames = [np.zeros((4, 4, 3), np.uint8)] * 5
        self.points = [[1, 1]] * 5

    def test_stream_is_read_line_by_line(self) -> None:
        client = Client(self.url, api_key="sekrit", timeout=20)
        s = client.stream(self.frames, self.points, horizon=6)
        first = next(s)
        self.assertEqual(first.chunk, 1)
        self.assertEqual(len(first.frames), 3)
        self.assertIsNone(s.done)
        _Fake.first_chunk_read.set()
        rest = list(s)
        self.assertTrue(_Fake.waited_for_client, "the server had to send everything before the client yielded")
        self.assertEqual([c.chunk for c in rest], [2])
        self.assertEqual(rest[0].frames, [])
        assert s.done is not None
        self.assertEqual(s.done.model, {"preset": "fake"})
        self.assertEqual(s.done.timings_ms["total"], 3.0)
        self.assertEqual(list(s), [])
        self.assertEqual(_Fake.last_headers.get("Authorization"), "Bearer sekrit")
        self.assertEqual(_Fake.last_headers.get("Accept"), "application/x-ndjson")

    def test_stream_error_line_raises(self) -> None:
        s = Client(self.url).stream(self.frames, self.points)
        self.assertEqual(next(s).chunk, 1)
        _Fake.first_chunk_read.set()
        with self.assertRaises(SurgwamError) as cm:
            next(s)
        self.assertEqual(cm.exception.status, 200)
        self.assertEqual(cm.exception.error_type, "non_finite_output")
        self.assertEqual(cm.exception.message, "decoder produced NaN")
        self.assertIsNone(s.done)
        self.assertNotIn("Authorization", _Fake.last_headers)

    def test_http_errors(self) -> None:
        client = Client(self.url)
        self.assertEqual(client.health(), {"status": "ok"})
        with self.assertRaises(SurgwamError) as cm:
            client.forecast(self.frames, self.points[:4])
        self.assertEqual((cm.exception.status, cm.exception.error_type), (429, "overloaded"))
        self.assertEqual(cm.exception.retry_after, 2.0)
        with self.assertRaises(SurgwamError) as cm:
            client.info()  # answers 502 with a non-JSON body
        self.assertEqual((cm.exception.status, cm.exception.error_type), (502, "http"))

    def test_bad_inputs_raise_before_sending(self) -> None:
        client = Client(self.url)
        with self.assertRaises(ValueError):
            client.forecast([np.zeros((4, 4), np.uint8)] * 5, self.points)
        with self.assertRaises(ValueError):
            client.forecast([np.zeros((4, 4, 3), np.float32)] * 5, self.points)
        with self.assertRaises(TypeError):
            client.forecast([object()] * 5, self.points)  # type: ignore[list-item]
        with self.assertRaises(TypeError):
            client.forecast("frame.png", self.points)
        with self.assertRaises(ValueError):
            client.forecast(self.frames, [[1.0, float("nan")]] * 5)
        with self.assertRaises(ValueError):
            client.forecast(self.frames, [1, 2, 3])
        with self.assertRaises(ValueError):
            Client("ftp://example")


# --- offline: a stand-in WebSocket server ---------------------------------------

_WS_GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"


def _ws_frame(opcode: int, payload: bytes, fin: bool = True) -> bytes:
    b0 = (0x80 if fin else 0) | opcode
    n = len(payload)
    if n < 126:
        return struct.pack("!BB", b0, n) + payload
    if n < 1 << 16:
        return struct.pack("!BBH", b0, 126, n) + payload
    return struct.pack("!BBQ", b0, 127, n) + payload


class _FakeLive(socketserver.BaseRequestHandler):
    """One WebSocket session per connection. The point's x picks the answer:
    0 buffering; 1 a ping, then a forecast fragmented in three frames (16- and
    64-bit lengths); 2 an error; 3 the idle close (1001)."""

    headers: Dict[str, str] = {}
    pongs: List[bytes] = []
    unmasked: List[int] = []

    def _read(self, n: int) -> bytes:
        while len(self.buf) < n:
            chunk = self.request.recv(65536)
            if not chunk:
                raise ConnectionError
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def _recv_frame(self) -> "tuple[int, bytes]":
        b0, b1 = self._read(2)
        n = b1 & 0x7F
        if n == 126:
            (n,) = struct.unpack("!H", self._read(2))
        elif n == 127:
            (n,) = struct.unpack("!Q", self._read(8))
        if not b1 & 0x80:
            type(self).unmasked.append(b0 & 0x0F)
        key = self._read(4) if b1 & 0x80 else b"\0\0\0\0"
        data = self._read(n)
        return b0 & 0x0F, bytes(c ^ key[i % 4] for i, c in enumerate(data))

    def handle(self) -> None:
        import base64
        import hashlib

        self.buf = b""
        while b"\r\n\r\n" not in self.buf:
            self.buf += self.request.recv(4096)
        head, self.buf = self.buf.split(b"\r\n\r\n", 1)
        lines = head.decode().split("\r\n")
        hdrs = {k.strip().lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:])}
        type(self).headers = dict(hdrs, target=lines[0].split(" ")[1])
        if "mode=busy" in lines[0]:
            body = b'{"error":"every live session is taken","error_type":"overloaded"}'
            self.request.sendall(b"HTTP/1.1 429 Too Many Requests\r\ncontent-type: application/json\r\n"
                                 b"retry-after: 1\r\ncontent-length: %d\r\n\r\n%s" % (len(body), body))
            return
        accept = base64.b64encode(hashlib.sha1((hdrs["sec-websocket-key"] + _WS_GUID).encode()).digest())
        self.request.sendall(b"HTTP/1.1 101 Switching Protocols\r\nupgrade: websocket\r\nconnection: upgrade\r\n"
                             b"sec-websocket-accept: " + accept + b"\r\n\r\n")
        frame = 0
        try:
            while True:
                opcode, data = self._recv_frame()
                if opcode == 0x8:
                    self.request.sendall(_ws_frame(0x8, data[:2]))
                    return
                if opcode == 0xA:
                    type(self).pongs.append(data)
                    continue
                frame += 1
                x = json.loads(data)["point"][0]
                if x == 0:
                    self.request.sendall(_ws_frame(0x1, json.dumps({"type": "buffering", "frame": frame,
                                                                    "needed": 5}).encode()))
                elif x == 1:
                    msg = json.dumps({"type": "forecast", "frame": frame, "model": {"preset": "fake"},
                                      "mode": "chunked", "horizon": 3, "trajectory": [_point(s) for s in (1, 2, 3)],
                                      "timings_ms": {"total": 1.0}, "pad": "x" * 70000}).encode()
                    self.request.sendall(_ws_frame(0x9, b"hi") + _ws_frame(0x1, msg[:10], fin=False)
                                         + _ws_frame(0x0, msg[10:300], fin=False) + _ws_frame(0xA, b"unasked")
                                         + _ws_frame(0x0, msg[300:]))
                elif x == 2:
                    self.request.sendall(_ws_frame(0x1, json.dumps({"type": "error", "frame": frame,
                                                                    "error": "bad point", "error_type": "validation"}
                                                                   ).encode()))
                else:
                    self.request.sendall(_ws_frame(0x8, struct.pack("!H", 1001) + b"idle"))
                    opcode, data = self._recv_frame()  # the client's answer to the close
                    type(self).pongs.append(b"close:" + data)
                    return
        except ConnectionError:
            return


class OfflineLiveTests(unittest.TestCase):
    """The WebSocket client against a stand-in server."""

    server: socketserver.ThreadingTCPServer
    url: str

    @classmethod
    def setUpClass(cls) -> None:
        cls.server = socketserver.ThreadingTCPServer(("127.0.0.1", 0), _FakeLive)
        cls.server.daemon_threads = True
        cls.thread = threading.Thread(target=cls.server.serve_forever, daemon=True)
        cls.thread.start()
        cls.url = f"http://127.0.0.1:{cls.server.server_address[1]}/pfx"

    @classmethod
    def tearDownClass(cls) -> None:
        cls.server.shutdown()
        cls.server.server_close()

    def setUp(self) -> None:
        _FakeLive.pongs = []
        _FakeLive.unmasked = []
        self.frame = np.zeros((4, 4, 3), np.uint8)

    def test_ping_fragments_errors_and_idle_close(self) -> None:
        client = Client(self.url, api_key="sekrit", timeout=20)
        with client.live(horizon=3, return_frames=False) as session:
            self.assertEqual(_FakeLive.headers.get("authorization"), "Bearer sekrit")
            self.assertEqual(_FakeLive.headers["target"],
                             "/pfx/live?mode=chunked&horizon=3&return_frames=false&output_size=model")
            self.assertIsNone(session.send(self.frame, [0, 0]))
            fc = session.send(self.frame, [1, 0])
            self.assertIsInstance(fc, LiveForecast)
            assert fc is not None
            self.assertEqual(fc.frame, 2)
            self.assertEqual(fc.steps.tolist(), [1, 2, 3])
            self.assertEqual(len(fc.raw["pad"]), 70000)
            with self.assertRaises(SurgwamError) as cm:
                session.send(self.frame, [2, 0])
            self.assertEqual((cm.exception.status, cm.exception.error_type, cm.exception.message),
                             (200, "validation", "bad point"))
            self.assertEqual(_FakeLive.pongs, [b"hi"])  # the ping was answered with its payload
            with self.assertRaises(LiveSessionClosed) as closed:
                session.send(self.frame, [3, 0])
            self.assertEqual((closed.exception.code, closed.exception.reason), (1001, "idle"))
            self.assertEqual(closed.exception.error_type, "closed")
            self.assertTrue(session.closed)
            self.assertEqual((session.close_code, session.close_reason), (1001, "idle"))
            with self.assertRaises(LiveSessionClosed):
                session.send(self.frame, [0, 0])
        # The stand-in records the client's close answer on its own thread, which may run after this
        # one has left the session (a busy machine made that race fail once), so wait for it.
        deadline = time.monotonic() + 10
        while len(_FakeLive.pongs) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        self.assertEqual(_FakeLive.pongs[-1], b"close:" + struct.pack("!H", 1001))
        self.assertEqual(_FakeLive.unmasked, [])  # every client frame was masked

    def test_close_handshake_and_refused_upgrade(self) -> None:
        session = surgwam_client.live(url=self.url.replace("http://", "ws://") + "/live")
        self.assertIsNone(session.send(b"\x89PNG", (0, 0)))
        session.close()
        session.close()
        self.assertTrue(session.closed)
        self.assertEqual(session.close_code, 1000)  # the server echoed our close
        with self.assertRaises(SurgwamError) as cm:
            Client(self.url).live(mode="busy")
        self.assertEqual((cm.exception.status, cm.exception.error_type), (429, "overloaded"))
        self.assertEqual(cm.exception.retry_after, 1.0)
        self.assertNotIn("authorization", _FakeLive.headers)


if __name__ == "__main__":
    unittest.main()
