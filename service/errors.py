"""Errors the service answers with: a status code and one message that says what to fix. Library code raises
ValueError; the request edge (`service.runtime`) turns it into these, and HTTP and Zenoh render them alike
(validation errors as the sentences of `service.protocol.errors`)."""

from __future__ import annotations

from starlette.responses import JSONResponse


class ServiceError(Exception):
    status = 500

    def __init__(self, message: str, *, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.headers = headers or {}


class BadRequest(ServiceError):
    """The request is well-formed JSON but cannot be served as sent (shape, values, settings)."""

    status = 422


class NotFound(ServiceError):
    status = 404


class Overloaded(ServiceError):
    """The queue is full or the service is shutting down: retry later (503 with Retry-After)."""

    status = 503

    def __init__(self, message: str, *, retry_after_s: int = 1) -> None:
        super().__init__(message, headers={"Retry-After": str(retry_after_s)})
        self.retry_after_s = retry_after_s


def error_json(status: int, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    """An error as HTTP answers it: `{"error": message, "status": status}`."""
    return JSONResponse({"error": message, "status": status}, status_code=status, headers=headers)
