"""HTTP client for the surgwam forecast service (standard library only)."""

from __future__ import annotations

import base64
import http.client
import io
import json
import os
from typing import TYPE_CHECKING, Any, Dict, Iterator, List, Mapping, Optional, Sequence, Union
from urllib.parse import urlsplit

import numpy as np
from PIL import Image

from .errors import SurgwamError
from .models import Chunk, Done, Forecast

if TYPE_CHECKING:
    from ._live import LiveSession

__all__ = ["Client", "ForecastStream", "FrameInput", "forecast", "stream", "live", "DEFAULT_URL"]

DEFAULT_URL = "http://127.0.0.1:8080"
_USER_AGENT = "surgwam-client-python/0.1.0"

#: What one history frame may be: a file path, encoded PNG/JPEG bytes, a PIL
#: image, or a numpy uint8 array of shape (H, W, 3) (RGB).
FrameInput = Union[str, "os.PathLike[str]", bytes, bytearray, memoryview, Image.Image, np.ndarray]


def _encode_frame(frame: FrameInput) -> str:
    """Return one frame as the base64 text the service expects.

    Paths and bytes are sent as they are (the service decodes PNG and JPEG);
    PIL images and numpy arrays are encoded losslessly as PNG.
    """
    if isinstance(frame, (bytes, bytearray, memoryview)):
        data = bytes(frame)
    elif isinstance(frame, (str, os.PathLike)):
        with open(frame, "rb") as f:
            data = f.read()
    elif isinstance(frame, Image.Image):
        img = frame if frame.mode in ("RGB", "L") else frame.convert("RGB")
        buf = io.BytesIO()
        img.save(buf, format="PNG")
        data = buf.getvalue()
    elif isinstance(frame, np.ndarray):
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            raise ValueError(
                f"a numpy frame must be a uint8 array of shape (H, W, 3), got {frame.dtype} {frame.shape}"
            )
        buf = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(frame), mode="RGB").save(buf, format="PNG")
        data = buf.getvalue()
    else:
        raise TypeError(
            "a frame must be a file path, PNG/JPEG bytes, a PIL image or a uint8 (H, W, 3) "
            f"numpy array, got {type(frame).__name__}"
        )
    return base64.b64encode(data).decode("ascii")


def _encode_points(points: Any) -> List[List[float]]:
    """Return the points as a JSON-ready list of [x, y] pairs (pixels).

    The count is not checked here: the service validates it (422 validation).
    """
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"points must be an (N, 2) array-like of [x, y] pixels, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("points must be finite numbers")
    return arr.tolist()


def _error_from_response(resp: http.client.HTTPResponse, body: bytes) -> SurgwamError:
    """Turn an HTTP error response into a SurgwamError."""
    error_type, message = "http", ""
    try:
        data = json.loads(body.decode("utf-8"))
        if isinstance(data, dict) and "error" in data:
            message = str(data["error"])
            error_type = str(data.get("error_type", "http"))
        else:
            message = body.decode("utf-8", "replace")[:500]
    except (ValueError, UnicodeDecodeError):
        message = body.decode("utf-8", "replace")[:500] or (resp.reason or "")
    retry_after: Optional[float] = None
    ra = resp.getheader("Retry-After")
    if ra is not None:
        try:
            retry_after = float(ra)
        except ValueError:
            retry_after = None
    return SurgwamError(
        resp.status, error_type, message, retry_after=retry_after, request_id=resp.getheader("x-request-id")
    )


class ForecastStream(Iterator[Chunk]):
    """Iterator over the chunks of a streamed forecast.

    Each :class:`Chunk` is yielded as soon as its NDJSON line arrives (the
    response is read line by line, not buffered). Iteration ends after the
    ``done`` line, whose data is then on :attr:`done`. A streamed error line
    raises :class:`SurgwamError`. The connection is closed at the end, on an
    error, or by :meth:`close` (the stream is also a context manager).

    Attributes:
        done: The :class:`Done` line, once it has been read; None before.
        status: The HTTP status of the stream (200).
        request_id: The response's ``x-request-id`` header.
    """

    def __init__(self, conn: http.client.HTTPConnection, resp: http.client.HTTPResponse) -> None:
        self._conn = conn
        self._resp = resp
        self._finished = False
        self.done: Optional[Done] = None
        self.status: int = resp.status
        self.request_id: Optional[str] = resp.getheader("x-request-id")

    def __iter__(self) -> "ForecastStream":
        return self

    def __next__(self) -> Chunk:
        if self._finished:
            raise StopIteration
        try:
            while True:
                line = self._resp.readline()
                if not line:
                    raise SurgwamError(
                        self.status, "protocol", "the stream ended before its done line", request_id=self.request_id
                    )
                line = line.strip()
                if not line:
                    continue
                try:
                    data = json.loads(line.decode("utf-8"))
                except (ValueError, UnicodeDecodeError) as e:
                    raise SurgwamError(
                        self.status, "protocol", f"a stream line is not JSON: {e}", request_id=self.request_id
                    ) from None
                kind = data.get("type") if isinstance(data, dict) else None
                if kind == "chunk":
                    return Chunk.from_json(data)
                if kind == "done":
                    self.done = Done.from_json(data)
                    self.close()
                    raise StopIteration
                if kind == "error":
                    raise SurgwamError(
                        self.status,
                        str(data.get("error_type", "backend")),
                        str(data.get("error", "")),
                        request_id=self.request_id,
                    )
                raise SurgwamError(
                    self.status, "protocol", f"unknown stream line type {kind!r}", request_id=self.request_id
                )
        except StopIteration:
            raise
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Stop reading and close the connection (safe to call twice)."""
        self._finished = True
        try:
            self._resp.close()
        finally:
            self._conn.close()

    def __enter__(self) -> "ForecastStream":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class Client:
    """A client of one surgwam service.

    Args:
        base_url: The service's address, e.g. ``"http://127.0.0.1:8080"``
            (``https://`` and a path prefix are accepted).
        api_key: Bearer token, for a service run with ``--api-key``.
        timeout: Socket timeout in seconds for connecting and for each read
            (for a stream: the longest wait between two lines).

    Each call opens its own connection, so one Client may be shared between
    threads. Network failures raise the standard library's ``OSError``
    (e.g. ``ConnectionRefusedError``, ``socket.timeout``).
    """

    def __init__(self, base_url: str = DEFAULT_URL, api_key: Optional[str] = None, timeout: float = 120.0) -> None:
        parts = urlsplit(base_url)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"base_url must be an http:// or https:// URL, got {base_url!r}")
        self.base_url = base_url
        self.api_key = api_key
        self.timeout = timeout
        self._scheme = parts.scheme
        self._host = parts.hostname
        self._port = parts.port
        self._prefix = parts.path.rstrip("/")

    def __repr__(self) -> str:
        return f"Client(base_url={self.base_url!r})"

    # -- transport ---------------------------------------------------------

    def _connection(self) -> http.client.HTTPConnection:
        if self._scheme == "https":
            return http.client.HTTPSConnection(self._host, self._port, timeout=self.timeout)
        return http.client.HTTPConnection(self._host, self._port, timeout=self.timeout)

    def _open(
        self, method: str, path: str, body: Optional[bytes] = None, headers: Optional[Mapping[str, str]] = None
    ) -> "tuple[http.client.HTTPConnection, http.client.HTTPResponse]":
        """Send a request; return the open connection and response, or raise on an HTTP error."""
        h = {"User-Agent": _USER_AGENT}
        if self.api_key:
            h["Authorization"] = f"Bearer {self.api_key}"
        if body is not None:
            h["Content-Type"] = "application/json"
        h.update(headers or {})
        conn = self._connection()
        try:
            conn.request(method, self._prefix + path, body=body, headers=h)
            resp = conn.getresponse()
            if resp.status >= 400:
                raise _error_from_response(resp, resp.read())
            return conn, resp
        except BaseException:
            conn.close()
            raise

    def _json(self, method: str, path: str, body: Optional[bytes] = None) -> Dict[str, Any]:
        conn, resp = self._open(method, path, body, {"Accept": "application/json"})
        try:
            raw = resp.read()
        finally:
            conn.close()
        try:
            data = json.loads(raw.decode("utf-8"))
        except (ValueError, UnicodeDecodeError) as e:
            raise SurgwamError(resp.status, "protocol", f"the response is not JSON: {e}") from None
        if not isinstance(data, dict):
            raise SurgwamError(resp.status, "protocol", "the response is not a JSON object")
        return data

    @staticmethod
    def _forecast_body(
        frames: Sequence[FrameInput],
        points: Any,
        mode: str,
        horizon: int,
        return_frames: bool,
        output_size: str,
    ) -> bytes:
        if isinstance(frames, (str, bytes, bytearray, os.PathLike, Image.Image)):
            raise TypeError("frames must be a sequence of five frames, not a single frame")
        if isinstance(frames, np.ndarray) and frames.ndim != 4:
            raise ValueError(f"a frames array must have shape (5, H, W, 3), got {frames.shape}")
        body = {
            "frames": [_encode_frame(f) for f in frames],
            "points": _encode_points(points),
            "mode": mode,
            "horizon": int(horizon),
            "return_frames": bool(return_frames),
            "output_size": output_size,
        }
        return json.dumps(body, allow_nan=False).encode("utf-8")

    # -- API ---------------------------------------------------------------

    def health(self) -> Dict[str, Any]:
        """``GET /health``: ``{"status": "ok"}``; raises SurgwamError (503 unhealthy) otherwise."""
        return self._json("GET", "/health")

    def info(self) -> Dict[str, Any]:
        """``GET /info``: the served model (identity, input_size, history, chunk, horizon, modes, ...)."""
        return self._json("GET", "/info")

    def forecast(
        self,
        frames: Sequence[FrameInput],
        points: Any,
        *,
        mode: str = "chunked",
        horizon: int = 15,
        return_frames: bool = True,
        output_size: str = "model",
    ) -> Forecast:
        """Forecast future instrument points and frames.

        Args:
            frames: Five history frames, oldest first, all of one size: file
                paths, PNG/JPEG bytes, PIL images or uint8 (H, W, 3) RGB arrays
                (a (5, H, W, 3) array works too).
            points: The instrument point of each frame, a (5, 2) array-like of
                ``[x, y]`` in input-frame pixels (origin top-left).
            mode: ``"chunked"`` (the default rollout) or ``"oneshot"``.
            horizon: Steps to predict, 3 to 15, a multiple of 3.
            return_frames: Whether to return the predicted frames.
            output_size: ``"model"`` (the model's resolution) or ``"input"``
                (resized to the input frames' size).

        Returns:
            The :class:`Forecast`.

        Raises:
            SurgwamError: the service answered an error (e.g. 422 validation).
            ValueError, TypeError: a frame or the points cannot be encoded.
        """
        body = self._forecast_body(frames, points, mode, horizon, return_frames, output_size)
        return Forecast.from_json(self._json("POST", "/forecast", body))

    def stream(
        self,
        frames: Sequence[FrameInput],
        points: Any,
        *,
        mode: str = "chunked",
        horizon: int = 15,
        return_frames: bool = True,
        output_size: str = "model",
    ) -> ForecastStream:
        """Forecast with streaming: yield each :class:`Chunk` as the service sends it.

        Takes the same arguments as :meth:`forecast`. The request is sent at
        once, so an error before the first line (e.g. 422 validation) raises
        here; an error line later raises while iterating. After the loop the
        ``done`` line is on the returned stream's ``.done``::

            with client.stream(frames, points) as s:
                for chunk in s:
                    ...
                print(s.done.timings_ms)

        Returns:
            A :class:`ForecastStream`, an iterator of :class:`Chunk`.
        """
        body = self._forecast_body(frames, points, mode, horizon, return_frames, output_size)
        conn, resp = self._open("POST", "/forecast", body, {"Accept": "application/x-ndjson"})
        return ForecastStream(conn, resp)

    def live(
        self,
        *,
        mode: str = "chunked",
        horizon: int = 15,
        return_frames: bool = True,
        output_size: str = "model",
    ) -> "LiveSession":
        """Open a ``GET /live`` WebSocket session: send frames one by one, get a forecast per frame.

        The options are those of :meth:`forecast`, fixed for the session (sent
        once, in the upgrade URL's query). The connection is ``ws://`` for an
        ``http://`` base URL and ``wss://`` for ``https://``; the bearer token
        goes on the upgrade request. ``timeout`` bounds connecting and the wait
        for each answer::

            with client.live() as session:
                for frame, point in zip(frames, points):
                    fc = session.send(frame, point)   # None for frames 1-4, then a LiveForecast

        Returns:
            An open :class:`LiveSession` (a context manager).

        Raises:
            SurgwamError: the upgrade was refused, with its HTTP status: 422 for
                bad options (e.g. ``horizon=4``), 429 when every live session
                is taken (``retry_after`` set), 401 without a valid token.
            OSError: the connection failed.
        """
        from ._live import LiveSession

        options = {
            "mode": str(mode),
            "horizon": str(int(horizon)),
            "return_frames": "true" if return_frames else "false",
            "output_size": str(output_size),
        }
        headers = {"User-Agent": _USER_AGENT}
        if self.api_key:
            headers["Authorization"] = f"Bearer {self.api_key}"
        secure = self._scheme == "https"
        port = self._port or (443 if secure else 80)
        return LiveSession.open(
            self._host, port, self._prefix + "/live", options, secure=secure, headers=headers, timeout=self.timeout
        )


def forecast(
    frames: Sequence[FrameInput],
    points: Any,
    *,
    url: str = DEFAULT_URL,
    api_key: Optional[str] = None,
    timeout: float = 120.0,
    mode: str = "chunked",
    horizon: int = 15,
    return_frames: bool = True,
    output_size: str = "model",
) -> Forecast:
    """One-off :meth:`Client.forecast` against the service at ``url``."""
    return Client(url, api_key=api_key, timeout=timeout).forecast(
        frames, points, mode=mode, horizon=horizon, return_frames=return_frames, output_size=output_size
    )


def stream(
    frames: Sequence[FrameInput],
    points: Any,
    *,
    url: str = DEFAULT_URL,
    api_key: Optional[str] = None,
    timeout: float = 120.0,
    mode: str = "chunked",
    horizon: int = 15,
    return_frames: bool = True,
    output_size: str = "model",
) -> ForecastStream:
    """One-off :meth:`Client.stream` against the service at ``url``."""
    return Client(url, api_key=api_key, timeout=timeout).stream(
        frames, points, mode=mode, horizon=horizon, return_frames=return_frames, output_size=output_size
    )


def live(
    *,
    url: str = DEFAULT_URL,
    api_key: Optional[str] = None,
    timeout: float = 120.0,
    mode: str = "chunked",
    horizon: int = 15,
    return_frames: bool = True,
    output_size: str = "model",
) -> "LiveSession":
    """One-off :meth:`Client.live` against the service at ``url``.

    ``url`` may be the service's ``http(s)://`` address or a ``ws(s)://`` one
    (a trailing ``/live`` is dropped).
    """
    if url.startswith("ws://"):
        url = "http://" + url[len("ws://") :]
    elif url.startswith("wss://"):
        url = "https://" + url[len("wss://") :]
    parts = urlsplit(url)
    if parts.path.rstrip("/").endswith("/live"):
        url = parts._replace(path=parts.path.rstrip("/")[: -len("/live")], query="").geturl()
    return Client(url, api_key=api_key, timeout=timeout).live(
        mode=mode, horizon=horizon, return_frames=return_frames, output_size=output_size
    )
