"""Errors the service answers with: a status code and one message that says what to fix. Library code raises
ValueError; the request edge (`service.runtime`) turns it into these, and HTTP and Zenoh render them alike."""

from __future__ import annotations

from typing import Any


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


def validation_message(errors: list[Any]) -> str:
    """One sentence from pydantic's errors: where (without the 'body' prefix) and what."""
    first = errors[0]
    loc = [str(p) for p in first.get("loc", ()) if p != "body"]
    msg = str(first.get("msg", "invalid value")).removeprefix("Value error, ")
    if first.get("type") == "json_invalid":
        return "the request is not valid JSON; send a JSON object"
    if first.get("type") == "missing" and loc:
        return f"{'.'.join(loc)} is required"
    if first.get("type") == "extra_forbidden" and loc:
        return f"unknown field {'.'.join(loc)!r}; allowed fields are observations, eta_inv, num_samples, steps, seed, select, id"
    if not loc and first.get("type") in ("model_attributes_type", "dict_type"):
        return "the request body must be a JSON object; send it with Content-Type: application/json"
    where = ".".join(loc)
    # Messages from our own validators already name the field.
    return f"{where}: {msg}" if where and not msg.startswith(loc[0]) else msg
