"""Typed client errors: each carries the service's own message, so the caller sees what to fix."""

from __future__ import annotations


class PolicyError(RuntimeError):
    """Getting an action failed."""


class ServiceError(PolicyError):
    """The service answered with an error (HTTP status or Zenoh error reply) and this message."""

    def __init__(self, status: int | None, message: str) -> None:
        self.status = status
        self.message = message
        super().__init__(
            f"service error {status}: {message}" if status is not None else f"service error: {message}"
        )


class ServiceBusyError(ServiceError):
    """The service's queue stayed full (503) until the caller's deadline."""

    def __init__(self, message: str, retry_after: float | None) -> None:
        self.retry_after = retry_after
        super().__init__(503, message)


class PolicyTimeoutError(PolicyError, TimeoutError):
    """No answer within the deadline."""


class PolicyConnectionError(PolicyError, ConnectionError):
    """The service could not be reached."""


class NotAServiceError(PolicyError, ValueError):
    """The URL answers, but not as irvs-service does (a 404 for /readyz): the wrong URL, not a service to wait
    for."""
