"""Errors raised by the surgwam client."""

from __future__ import annotations

from typing import Optional

__all__ = ["SurgwamError"]


class SurgwamError(Exception):
    """An error answered by the surgwam service.

    Raised for an HTTP error status (4xx/5xx, whose JSON body is the service's
    ``{"error": ..., "error_type": ...}``), for a streamed ``{"type": "error"}``
    line, and for a response the client cannot understand.

    Attributes:
        status: The HTTP status of the response. For an error line inside a
            stream this is the stream's status (200), since the error came after
            the headers were sent.
        error_type: The service's ``error_type`` (``"validation"``,
            ``"overloaded"``, ``"timeout"``, ``"unauthorized"``, ...). The client
            uses ``"http"`` for an error body that is not the service's JSON shape
            and ``"protocol"`` for a malformed or cut-off response.
        message: The service's ``error`` text, for a person.
        retry_after: The ``Retry-After`` header in seconds (sent with 429), or
            None.
        request_id: The response's ``x-request-id`` header, or None.
    """

    def __init__(
        self,
        status: int,
        error_type: str,
        message: str,
        *,
        retry_after: Optional[float] = None,
        request_id: Optional[str] = None,
    ) -> None:
        super().__init__(status, error_type, message)
        self.status = status
        self.error_type = error_type
        self.message = message
        self.retry_after = retry_after
        self.request_id = request_id

    def __str__(self) -> str:
        return f"surgwam error {self.status} ({self.error_type}): {self.message}"

    def __repr__(self) -> str:
        return (
            f"SurgwamError(status={self.status!r}, error_type={self.error_type!r}, "
            f"message={self.message!r})"
        )
