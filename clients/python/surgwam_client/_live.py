"""``GET /live``: a WebSocket session, one forecast per frame (standard library only).

The WebSocket client here is minimal but complete for the service's use
(RFC 6455): the HTTP/1.1 upgrade with ``Sec-WebSocket-Accept`` checked, masked
client frames with 7-, 16- and 64-bit lengths, fragmented messages, ping
answered with pong, and the close handshake. ``ws://`` (for an ``http://``
service) and ``wss://`` (for ``https://``, through :mod:`ssl`).
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import os
import socket
import ssl
import struct
from typing import Any, Dict, List, Mapping, Optional, Tuple
from urllib.parse import urlencode

from .errors import SurgwamError
from .models import LiveForecast

__all__ = ["LiveSession", "LiveSessionClosed", "WebSocket"]

_GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"
_OP_CONT, _OP_TEXT, _OP_BINARY, _OP_CLOSE, _OP_PING, _OP_PONG = 0x0, 0x1, 0x2, 0x8, 0x9, 0xA
_MAX_HEAD = 64 * 1024


class LiveSessionClosed(SurgwamError):
    """The live session is closed: by the server (e.g. code 1001 ``"idle"``), by
    :meth:`LiveSession.close`, or because the connection ended.

    ``status`` is 200 (the session had been accepted) and ``error_type`` is
    ``"closed"``.

    Attributes:
        code: The WebSocket close code the server sent (1001 for an idle
            session), or None when there was none.
        reason: The close reason the server sent (``"idle"``), or ``""``.
    """

    def __init__(self, code: Optional[int], reason: str, message: str) -> None:
        super().__init__(200, "closed", message)
        self.code = code
        self.reason = reason


class _Head:
    """The parts of an HTTP response head that :func:`_error_from_response` reads."""

    def __init__(self, status: int, reason: str, headers: Dict[str, str]) -> None:
        self.status = status
        self.reason = reason
        self._headers = headers

    def getheader(self, name: str, default: Optional[str] = None) -> Optional[str]:
        return self._headers.get(name.lower(), default)


def _mask(data: bytes, key: bytes) -> bytes:
    """XOR ``data`` with the repeated 4-byte ``key`` (fast for large payloads)."""
    n = len(data)
    if n == 0:
        return b""
    rep = (key * (n // 4 + 1))[:n]
    return (int.from_bytes(data, "big") ^ int.from_bytes(rep, "big")).to_bytes(n, "big")


class WebSocket:
    """A client WebSocket connection (text and binary messages, ping/pong, close).

    Args:
        sock: A connected socket (already wrapped in TLS for ``wss://``).
        buffered: Bytes read past the upgrade response's head (the start of
            the first frames).
    """

    def __init__(self, sock: socket.socket, buffered: bytes = b"") -> None:
        self.sock = sock
        self._buf = bytearray(buffered)
        self.closed = False
        self.close_code: Optional[int] = None
        self.close_reason = ""

    # -- opening -----------------------------------------------------------

    @classmethod
    def connect(
        cls,
        host: str,
        port: int,
        target: str,
        *,
        secure: bool = False,
        headers: Optional[Mapping[str, str]] = None,
        timeout: Optional[float] = 120.0,
    ) -> "Tuple[WebSocket, _Head]":
        """Open a connection and send the upgrade request for ``target`` (path and query).

        Returns:
            ``(websocket, head)`` on ``101 Switching Protocols``.

        Raises:
            SurgwamError: the server refused the upgrade (its HTTP status and
                JSON error), or answered an upgrade that is not valid
                (``error_type="protocol"``).
            OSError: the connection failed.
        """
        from .client import _error_from_response  # the HTTP client's error parsing

        sock = socket.create_connection((host, port), timeout=timeout)
        try:
            if secure:
                sock = ssl.create_default_context().wrap_socket(sock, server_hostname=host)
            key = base64.b64encode(os.urandom(16)).decode("ascii")
            default_port = 443 if secure else 80
            host_header = host if ":" not in host else f"[{host}]"
            if port != default_port:
                host_header += f":{port}"
            lines = [
                f"GET {target} HTTP/1.1",
                f"Host: {host_header}",
                "Upgrade: websocket",
                "Connection: Upgrade",
                f"Sec-WebSocket-Key: {key}",
                "Sec-WebSocket-Version: 13",
            ]
            lines += [f"{k}: {v}" for k, v in (headers or {}).items()]
            sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode("latin-1"))

            buf = bytearray()
            while b"\r\n\r\n" not in buf:
                if len(buf) > _MAX_HEAD:
                    raise SurgwamError(0, "protocol", "the upgrade response's head is too long")
                chunk = sock.recv(4096)
                if not chunk:
                    raise SurgwamError(0, "protocol", "the connection closed during the WebSocket upgrade")
                buf += chunk
            head_bytes, rest = bytes(buf).split(b"\r\n\r\n", 1)
            status_line, *header_lines = head_bytes.decode("latin-1").split("\r\n")
            parts = status_line.split(" ", 2)
            try:
                status = int(parts[1])
            except (IndexError, ValueError):
                raise SurgwamError(0, "protocol", f"bad upgrade status line {status_line!r}") from None
            hdrs: Dict[str, str] = {}
            for line in header_lines:
                name, _, value = line.partition(":")
                hdrs[name.strip().lower()] = value.strip()
            head = _Head(status, parts[2] if len(parts) > 2 else "", hdrs)

            if status != 101:
                body = cls._read_body(sock, rest, hdrs)
                raise _error_from_response(head, body)  # type: ignore[arg-type]
            expected = base64.b64encode(hashlib.sha1((key + _GUID).encode("ascii")).digest()).decode("ascii")
            if hdrs.get("sec-websocket-accept") != expected or hdrs.get("upgrade", "").lower() != "websocket":
                raise SurgwamError(101, "protocol", "the server's WebSocket upgrade answer is not valid")
            return cls(sock, rest), head
        except BaseException:
            sock.close()
            raise

    @staticmethod
    def _read_body(sock: socket.socket, rest: bytes, hdrs: Mapping[str, str]) -> bytes:
        """Read an HTTP error body (Content-Length, chunked, or until close), at most 1 MiB."""
        data = bytearray(rest)
        limit = 1 << 20

        def fill(n: int) -> bool:
            while len(data) < n and len(data) <= limit:
                chunk = sock.recv(65536)
                if not chunk:
                    return False
                data.extend(chunk)
            return len(data) >= n

        try:
            if "content-length" in hdrs:
                n = min(int(hdrs["content-length"]), limit)
                fill(n)
                return bytes(data[:n])
            if "chunked" in hdrs.get("transfer-encoding", "").lower():
                out, pos = bytearray(), 0
                while len(out) <= limit:
                    while b"\r\n" not in data[pos:]:
                        if not fill(len(data) + 1):
                            return bytes(out)
                    end = data.index(b"\r\n", pos)
                    size = int(bytes(data[pos:end]).split(b";")[0].strip() or b"0", 16)
                    if size == 0:
                        break
                    fill(end + 2 + size)
                    out += data[end + 2 : end + 2 + size]
                    pos = end + 2 + size + 2
                return bytes(out)
            fill(limit + 1)  # until the server closes
        except (OSError, ValueError):
            pass
        return bytes(data[:limit])

    # -- frames ------------------------------------------------------------

    def _send_frame(self, opcode: int, payload: bytes) -> None:
        n = len(payload)
        b0 = 0x80 | opcode  # FIN: messages are sent unfragmented
        if n < 126:
            header = struct.pack("!BB", b0, 0x80 | n)
        elif n < 1 << 16:
            header = struct.pack("!BBH", b0, 0x80 | 126, n)
        else:
            header = struct.pack("!BBQ", b0, 0x80 | 127, n)
        key = os.urandom(4)
        self.sock.sendall(header + key + _mask(payload, key))

    def _read(self, n: int) -> bytes:
        while len(self._buf) < n:
            chunk = self.sock.recv(max(65536, n - len(self._buf)))
            if not chunk:
                raise ConnectionError("the connection closed")
            self._buf += chunk
        out = bytes(self._buf[:n])
        del self._buf[:n]
        return out

    def _read_frame(self) -> Tuple[bool, int, bytes]:
        b0, b1 = self._read(2)
        fin, opcode = bool(b0 & 0x80), b0 & 0x0F
        n = b1 & 0x7F
        if n == 126:
            (n,) = struct.unpack("!H", self._read(2))
        elif n == 127:
            (n,) = struct.unpack("!Q", self._read(8))
        key = self._read(4) if b1 & 0x80 else None  # servers do not mask, but accept it
        payload = self._read(n)
        if key is not None:
            payload = _mask(payload, key)
        return fin, opcode, payload

    def send_text(self, text: str) -> None:
        """Send one text message."""
        if self.closed:
            raise LiveSessionClosed(self.close_code, self.close_reason, "the WebSocket is closed")
        self._send_frame(_OP_TEXT, text.encode("utf-8"))

    def recv(self) -> Tuple[int, bytes]:
        """Read the next data message as ``(opcode, payload)``: 1 text, 2 binary.

        Pings are answered with pongs and pongs are skipped on the way;
        fragmented messages are joined. A close frame is answered (the close
        handshake) and raises :class:`LiveSessionClosed` with the server's code
        and reason.
        """
        if self.closed:
            raise LiveSessionClosed(self.close_code, self.close_reason, "the WebSocket is closed")
        message_op: Optional[int] = None
        parts: List[bytes] = []
        while True:
            try:
                fin, opcode, payload = self._read_frame()
            except ConnectionError:
                self._abort()
                raise LiveSessionClosed(None, "", "the connection closed without a close frame") from None
            if opcode == _OP_PING:
                self._send_frame(_OP_PONG, payload)
                continue
            if opcode == _OP_PONG:
                continue
            if opcode == _OP_CLOSE:
                code = struct.unpack("!H", payload[:2])[0] if len(payload) >= 2 else None
                reason = payload[2:].decode("utf-8", "replace")
                self.close_code, self.close_reason = code, reason
                try:
                    self._send_frame(_OP_CLOSE, payload[:2])  # echo the code: close handshake
                except OSError:
                    pass
                self._abort()
                what = f"code {code}" + (f", reason {reason!r}" if reason else "") if code is not None else "no code"
                raise LiveSessionClosed(code, reason, f"the server closed the live session ({what})")
            if opcode in (_OP_TEXT, _OP_BINARY):
                if message_op is not None:
                    raise SurgwamError(200, "protocol", "a new WebSocket message began inside a fragmented one")
                message_op = opcode
            elif opcode == _OP_CONT:
                if message_op is None:
                    raise SurgwamError(200, "protocol", "a WebSocket continuation frame without a message")
            else:
                raise SurgwamError(200, "protocol", f"unknown WebSocket opcode {opcode}")
            parts.append(payload)
            if fin:
                return message_op, b"".join(parts)

    def close(self, code: int = 1000, reason: str = "", wait: float = 2.0) -> None:
        """Start the close handshake, wait up to ``wait`` s for the server's close, and close the socket.

        Safe to call twice; data messages that arrive meanwhile are dropped.
        """
        if self.closed:
            return
        try:
            self._send_frame(_OP_CLOSE, struct.pack("!H", code) + reason.encode("utf-8")[:123])
            self.sock.settimeout(wait)
            while True:
                _, opcode, payload = self._read_frame()
                if opcode == _OP_CLOSE:
                    if len(payload) >= 2:
                        self.close_code = struct.unpack("!H", payload[:2])[0]
                        self.close_reason = payload[2:].decode("utf-8", "replace")
                    break
        except (OSError, ConnectionError, struct.error):
            pass
        finally:
            self._abort()

    def _abort(self) -> None:
        self.closed = True
        try:
            self.sock.close()
        except OSError:
            pass


class LiveSession:
    """An open ``GET /live`` session: send frames one at a time, get a forecast per frame.

    Made by :meth:`Client.live` (or :func:`surgwam_client.live`); the options
    (mode, horizon, return_frames, output_size) are fixed for the session. Use
    it as a context manager, or call :meth:`close`::

        with client.live(horizon=15) as session:
            for frame, point in video:
                fc = session.send(frame, point)   # None for frames 1-4
                if fc is not None:
                    print(fc.frame, fc.trajectory[-1])

    Attributes:
        options: The session's options as sent in the upgrade query.
        frames_sent: The number of frames sent so far (refused ones included).
        last_reply: The last decoded message from the server, or None.
        request_id: The upgrade response's ``x-request-id`` header, or None.
    """

    def __init__(self, ws: WebSocket, options: Dict[str, str], request_id: Optional[str] = None) -> None:
        self._ws = ws
        self.options = options
        self.frames_sent = 0
        self.last_reply: Optional[Dict[str, Any]] = None
        self.request_id = request_id

    @classmethod
    def open(
        cls,
        host: str,
        port: int,
        path: str,
        options: Dict[str, str],
        *,
        secure: bool = False,
        headers: Optional[Mapping[str, str]] = None,
        timeout: Optional[float] = 120.0,
    ) -> "LiveSession":
        """Upgrade ``path`` (e.g. ``"/live"``) with ``options`` in the query; see :meth:`Client.live`."""
        target = path + ("?" + urlencode(options) if options else "")
        ws, head = WebSocket.connect(host, port, target, secure=secure, headers=headers, timeout=timeout)
        return cls(ws, options, head.getheader("x-request-id"))

    @property
    def closed(self) -> bool:
        """Whether the session is closed (by :meth:`close` or by the server)."""
        return self._ws.closed

    @property
    def close_code(self) -> Optional[int]:
        """The close code the server sent (1001 for an idle session), or None."""
        return self._ws.close_code

    @property
    def close_reason(self) -> str:
        """The close reason the server sent (``"idle"``), or ``""``."""
        return self._ws.close_reason

    def send(self, frame: Any, point: Any) -> Optional[LiveForecast]:
        """Send one frame and its instrument point; return the service's answer to it.

        Args:
            frame: A file path, PNG/JPEG bytes, a PIL image or a uint8 (H, W, 3)
                RGB array (as for :meth:`Client.forecast`); every frame of a
                session has one size.
            point: The instrument point ``[x, y]`` in this frame's pixels.

        Returns:
            None while the service buffers (frames 1-4), then a
            :class:`LiveForecast` from the latest five frames, whose ``frame``
            is this frame's number.

        Raises:
            SurgwamError: the service refused this frame or its forecast failed
                (``status`` 200, the message's ``error_type``, e.g.
                ``"validation"``); the frame is dropped and the session stays
                usable.
            LiveSessionClosed: the session is closed (e.g. by the server after
                being idle: ``code`` 1001, ``reason`` ``"idle"``).
            ValueError, TypeError: the frame or point cannot be encoded
                (nothing is sent).
            OSError: a network failure or timeout.
        """
        from .client import _encode_frame

        data = _encode_frame(frame)
        try:
            x, y = (float(v) for v in point)
        except (TypeError, ValueError):
            raise ValueError(f"point must be [x, y] (two numbers, pixels), got {point!r}") from None
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError("point must be finite numbers")
        message = json.dumps({"frame": data, "point": [x, y]}, allow_nan=False)
        self._ws.send_text(message)
        self.frames_sent += 1
        while True:
            opcode, payload = self._ws.recv()
            if opcode == _OP_TEXT:
                break  # the service only answers text; skip anything else
        try:
            reply = json.loads(payload.decode("utf-8"))
        except (ValueError, UnicodeDecodeError) as e:
            raise SurgwamError(200, "protocol", f"a live message is not JSON: {e}", request_id=self.request_id) from None
        if not isinstance(reply, dict):
            raise SurgwamError(200, "protocol", "a live message is not a JSON object", request_id=self.request_id)
        self.last_reply = reply
        kind = reply.get("type")
        if kind == "buffering":
            return None
        if kind == "forecast":
            return LiveForecast.from_json(reply)
        if kind == "error":
            raise SurgwamError(
                200, str(reply.get("error_type", "backend")), str(reply.get("error", "")), request_id=self.request_id
            )
        raise SurgwamError(200, "protocol", f"unknown live message type {kind!r}", request_id=self.request_id)

    def close(self) -> None:
        """Close the session (the WebSocket close handshake, code 1000); safe to call twice."""
        self._ws.close()

    def __enter__(self) -> "LiveSession":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self.closed else "open"
        return f"LiveSession({state}, frames_sent={self.frames_sent}, options={self.options})"
