"""Result types: :class:`Forecast`, :class:`LiveForecast`, :class:`Chunk` and :class:`Done`."""

from __future__ import annotations

import base64
import io
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
from PIL import Image

__all__ = ["Forecast", "LiveForecast", "Chunk", "Done"]


def _trajectory(points: Sequence[Dict[str, Any]]) -> "tuple[np.ndarray, np.ndarray, np.ndarray]":
    """Steps (H,), pixel trajectory (H, 2) and normalised trajectory (H, 2)."""
    steps = np.array([int(p["step"]) for p in points], dtype=np.int64)
    xy = np.array([[float(p["x"]), float(p["y"])] for p in points], dtype=np.float64).reshape(-1, 2)
    xy_norm = np.array(
        [[float(p["x_norm"]), float(p["y_norm"])] for p in points], dtype=np.float64
    ).reshape(-1, 2)
    return steps, xy, xy_norm


def _frames(frames: Optional[Sequence[Dict[str, Any]]]) -> List[Image.Image]:
    """Decode the response's base64 PNG frames into loaded PIL images."""
    out: List[Image.Image] = []
    for f in frames or []:
        img = Image.open(io.BytesIO(base64.b64decode(f["png_base64"])))
        img.load()
        out.append(img)
    return out


@dataclass
class Forecast:
    """The answer of ``POST /forecast``.

    Attributes:
        trajectory: Predicted instrument points, float64 array of shape (H, 2),
            ``[x, y]`` in input-frame pixels, step 1 first.
        trajectory_norm: The same points divided by the input width and height,
            shape (H, 2).
        frames: The predicted frames as PIL images, one per step (empty when
            ``return_frames=False``). Use ``numpy.asarray(img)`` for an array.
        model: The model identity (preset, weights_sha256, files, trained).
        timings_ms: Stage timings (queue, encode, rollout, decode, total).
        steps: The 1-based step numbers, int64 array of shape (H,).
        mode: ``"chunked"`` or ``"oneshot"``.
        horizon: Number of predicted steps H.
        raw: The whole decoded JSON response.
    """

    trajectory: np.ndarray
    trajectory_norm: np.ndarray
    frames: List[Image.Image]
    model: Dict[str, Any]
    timings_ms: Dict[str, Any]
    steps: np.ndarray
    mode: str
    horizon: int
    raw: Dict[str, Any] = field(repr=False)

    def __repr__(self) -> str:
        return (
            f"Forecast(mode={self.mode!r}, horizon={self.horizon}, trajectory=<{self.trajectory.shape}>, "
            f"frames={len(self.frames)}, model={self.model.get('preset')!r}, "
            f"total_ms={self.timings_ms.get('total')})"
        )

    @classmethod
    def from_json(cls, data: Dict[str, Any]) -> "Forecast":
        """Build a Forecast from the service's ForecastResponse JSON."""
        steps, xy, xy_norm = _trajectory(data.get("trajectory", []))
        return cls(
            trajectory=xy,
            trajectory_norm=xy_norm,
            frames=_frames(data.get("frames")),
            model=dict(data.get("model", {})),
            timings_ms=dict(data.get("timings_ms", {})),
            steps=steps,
            mode=str(data.get("mode", "")),
            horizon=int(data.get("horizon", len(steps))),
            raw=data,
        )


@dataclass(repr=False)
class LiveForecast(Forecast):
    """A forecast answered in a ``/live`` session: a :class:`Forecast` plus its frame number.

    Attributes:
        frame: The 1-based number of the session's frame this forecast answers
            (the forecast is from that frame and the four before it; 5 for the
            first forecast). Frames the service refused count too.
    """

    frame: int = 0

    def __repr__(self) -> str:
        return f"Live{super().__repr__()[:-1]}, frame={self.frame})"

    @classmethod
    def from_json(cls, data: Dict[str, Any]) -> "LiveForecast":
        """Build a LiveForecast from a ``{"type": "forecast"}`` live message."""
        base = Forecast.from_json(data)
        return cls(**{f: getattr(base, f) for f in Forecast.__dataclass_fields__}, frame=int(data.get("frame", 0)))


@dataclass
class Chunk:
    """One streamed chunk of a forecast (three steps by default).

    Attributes:
        chunk: 1-based chunk number; chunk c holds steps 3c-2 to 3c.
        trajectory: This chunk's points, (n, 2) in input-frame pixels.
        trajectory_norm: The same points normalised by the input size, (n, 2).
        frames: This chunk's predicted frames as PIL images (empty when
            ``return_frames=False``).
        timings_ms: The batch's stage timings so far; ``total`` is the time from
            arrival to this line.
        steps: The 1-based step numbers of this chunk, shape (n,).
        raw: The decoded JSON line.
    """

    chunk: int
    trajectory: np.ndarray
    trajectory_norm: np.ndarray
    frames: List[Image.Image]
    timings_ms: Dict[str, Any]
    steps: np.ndarray
    raw: Dict[str, Any] = field(repr=False)

    def __repr__(self) -> str:
        return (
            f"Chunk(chunk={self.chunk}, steps={self.steps.tolist()}, trajectory=<{self.trajectory.shape}>, "
            f"frames={len(self.frames)}, total_ms={self.timings_ms.get('total')})"
        )

    @classmethod
    def from_json(cls, data: Dict[str, Any]) -> "Chunk":
        """Build a Chunk from a ``{"type": "chunk"}`` stream line."""
        steps, xy, xy_norm = _trajectory(data.get("trajectory", []))
        return cls(
            chunk=int(data["chunk"]),
            trajectory=xy,
            trajectory_norm=xy_norm,
            frames=_frames(data.get("frames")),
            timings_ms=dict(data.get("timings_ms", {})),
            steps=steps,
            raw=data,
        )


@dataclass
class Done:
    """The closing ``{"type": "done"}`` line of a stream.

    Attributes:
        model: The model identity.
        timings_ms: Totals of the stages for the whole forecast.
        mode: ``"chunked"`` or ``"oneshot"``.
        horizon: Number of predicted steps.
        raw: The decoded JSON line (also has input_size, batch_size,
            history_steps).
    """

    model: Dict[str, Any]
    timings_ms: Dict[str, Any]
    mode: str
    horizon: int
    raw: Dict[str, Any] = field(repr=False)

    def __repr__(self) -> str:
        return (
            f"Done(mode={self.mode!r}, horizon={self.horizon}, model={self.model.get('preset')!r}, "
            f"total_ms={self.timings_ms.get('total')})"
        )

    @classmethod
    def from_json(cls, data: Dict[str, Any]) -> "Done":
        """Build a Done from a ``{"type": "done"}`` stream line."""
        return cls(
            model=dict(data.get("model", {})),
            timings_ms=dict(data.get("timings_ms", {})),
            mode=str(data.get("mode", "")),
            horizon=int(data.get("horizon", 0)),
            raw=data,
        )
