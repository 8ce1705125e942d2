"""Python client for the surgwam forecast service.

>>> from surgwam_client import Client
>>> client = Client("http://127.0.0.1:8080")
>>> fc = client.forecast(["f1.png", "f2.png", "f3.png", "f4.png", "f5.png"], points)  # doctest: +SKIP
>>> fc.trajectory.shape  # doctest: +SKIP
(15, 2)

>>> with client.live() as session:  # doctest: +SKIP
...     for frame, point in zip(frames, points):
...         fc = session.send(frame, point)  # None for frames 1-4, then a LiveForecast
"""

from .client import DEFAULT_URL, Client, ForecastStream, FrameInput, forecast, live, stream
from .errors import SurgwamError
from ._live import LiveSession, LiveSessionClosed
from .models import Chunk, Done, Forecast, LiveForecast

__version__ = "0.1.0"

__all__ = [
    "Client",
    "Forecast",
    "LiveForecast",
    "LiveSession",
    "LiveSessionClosed",
    "Chunk",
    "Done",
    "ForecastStream",
    "FrameInput",
    "SurgwamError",
    "forecast",
    "stream",
    "live",
    "DEFAULT_URL",
    "__version__",
]
