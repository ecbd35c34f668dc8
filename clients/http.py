"""HTTP policy clients for irvs-service's POST /act: `HttpPolicy` (sync) and `AsyncHttpPolicy` (asyncio).

Both keep one connection pool alive (keep-alive), bound every request by a timeout, and retry a 503 (queue full)
after the server's Retry-After, and a refused connection (a replica restarting) with backoff, until one overall
deadline per call. Other errors raise at once with the server's message.
"""

from __future__ import annotations

import asyncio
import email.utils
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import httpx

from clients.errors import PolicyConnectionError, PolicyTimeoutError, ServiceBusyError, ServiceError
from clients.policy import ActResult, SamplerSettings, build_request, error_message, parse_response

# Wait before retrying a 503 that carries no Retry-After, and before retrying a refused connection.
DEFAULT_RETRY_S = 0.05
MAX_BACKOFF_S = 1.0


@dataclass(frozen=True)
class HttpConfig:
    # Base URL of the service, e.g. http://127.0.0.1:8000.
    url: str
    # Bearer token for a service started with --api-key.
    api_key: str | None = None
    # Limit on one HTTP exchange (connect, write, read), seconds.
    timeout: float = 10.0
    # Limit on a whole infer() call, retries included, seconds.
    deadline: float = 30.0

    def __post_init__(self) -> None:
        if not self.url.startswith(("http://", "https://")):
            raise ValueError(f"the service URL must start with http:// or https://, got {self.url!r}")
        if self.timeout <= 0 or self.deadline <= 0:
            raise ValueError(f"timeout and deadline must be > 0, got {self.timeout}, {self.deadline}")

    def headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.api_key}"} if self.api_key else {}


def parse_retry_after(value: str | None) -> float | None:
    """Retry-After as seconds: delta-seconds or an HTTP date; None when absent or unreadable."""
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, (when - datetime.now(UTC)).total_seconds())


def _decode(response: httpx.Response) -> Any:
    try:
        return response.json()
    except ValueError:
        return response.text


class _Attempts:
    """The retry bookkeeping both clients share: one deadline, Retry-After or exponential backoff."""

    def __init__(self, config: HttpConfig) -> None:
        self.config = config
        self.start = time.monotonic()
        self.end = self.start + config.deadline
        self.tries = 0
        # The last try's connection was refused: if the deadline passes now, that is why (not a slow answer).
        self.refused: Exception | None = None

    def request_timeout(self) -> float:
        remaining = self.end - time.monotonic()
        if remaining <= 0:
            if self.refused is not None:
                raise _unreachable(self.config, self.refused) from self.refused
            raise PolicyTimeoutError(
                f"no answer from {self.config.url} within the {self.config.deadline:g} s deadline "
                f"({self.tries} tries)"
            )
        self.tries += 1
        return min(self.config.timeout, remaining)

    def backoff(self) -> float:
        return min(MAX_BACKOFF_S, DEFAULT_RETRY_S * 2 ** (self.tries - 1))

    def wait_busy(self, response: httpx.Response) -> float:
        """Seconds to wait before retrying a 503, or raise ServiceBusyError if that passes the deadline."""
        self.refused = None
        retry_after = parse_retry_after(response.headers.get("retry-after"))
        wait = retry_after if retry_after is not None else self.backoff()
        if time.monotonic() + wait >= self.end:
            raise ServiceBusyError(
                f"{error_message(_decode(response))} (still busy at the {self.config.deadline:g} s deadline "
                f"after {self.tries} tries)",
                retry_after,
            )
        return wait

    def wait_refused(self, exc: Exception) -> float:
        self.refused = exc
        wait = self.backoff()
        if time.monotonic() + wait >= self.end:
            raise _unreachable(self.config, exc) from exc
        return wait

    def elapsed_ms(self) -> float:
        return (time.monotonic() - self.start) * 1e3


def _result_or_raise(response: httpx.Response, attempts: _Attempts) -> ActResult:
    body = _decode(response)
    if response.status_code != 200:
        raise ServiceError(response.status_code, error_message(body))
    try:
        return parse_response(body, latency_ms=attempts.elapsed_ms())
    except ValueError as exc:
        raise ServiceError(response.status_code, str(exc)) from None


def _unreachable(config: HttpConfig, exc: Exception) -> PolicyConnectionError:
    return PolicyConnectionError(f"cannot reach {config.url} ({exc}); is irvs-service running there?")


def _get_json(response: httpx.Response) -> Any:
    body = _decode(response)
    if response.status_code != 200:
        raise ServiceError(response.status_code, error_message(body))
    return body


class HttpPolicy:
    """Blocking client. Thread-safe: one client may serve several threads (httpx pools connections)."""

    def __init__(
        self,
        url: str,
        *,
        api_key: str | None = None,
        timeout: float = 10.0,
        deadline: float = 30.0,
        settings: SamplerSettings | None = None,
        max_connections: int = 100,
    ) -> None:
        self.config = HttpConfig(url.rstrip("/"), api_key, timeout, deadline)
        self.settings = settings or SamplerSettings()
        # Every connection kept alive, as in AsyncHttpPolicy: with httpx's default (20 kept) a rollout's 100
        # threads closed and reopened connections on every step, and such runs failed reading a closed socket
        # ("Bad file descriptor").
        self._client = httpx.Client(
            base_url=self.config.url,
            headers=self.config.headers(),
            limits=httpx.Limits(max_connections=max_connections, max_keepalive_connections=max_connections),
        )

    def infer(self, observations: Any, **settings: Any) -> ActResult:
        payload = build_request(observations, self.settings.merged(**settings))
        attempts = _Attempts(self.config)
        while True:
            try:
                response = self._client.post("/act", json=payload, timeout=attempts.request_timeout())
            except httpx.ConnectError as exc:
                time.sleep(attempts.wait_refused(exc))
                continue
            except httpx.TimeoutException as exc:
                raise PolicyTimeoutError(
                    f"{self.config.url}/act did not answer within {self.config.timeout:g} s ({exc})"
                ) from None
            if response.status_code == 503:
                time.sleep(attempts.wait_busy(response))
                continue
            return _result_or_raise(response, attempts)

    def reset(self) -> None:
        """Nothing to forget: the service is stateless per request."""

    def card(self) -> dict[str, Any]:
        """The model card (GET /v1/model) as a dict."""
        try:
            return _get_json(self._client.get("/v1/model", timeout=self.config.timeout))
        except httpx.TransportError as exc:
            raise _unreachable(self.config, exc) from None

    def ready(self) -> bool:
        try:
            return self._client.get("/readyz", timeout=self.config.timeout).status_code == 200
        except httpx.TransportError:
            return False

    def wait_ready(self, timeout: float = 30.0) -> None:
        """Block until /readyz answers 200 (the service is up and warmed up), or raise PolicyConnectionError
        once `timeout` seconds have passed."""
        end = time.monotonic() + timeout
        while True:
            remaining = end - time.monotonic()
            try:
                status = self._client.get("/readyz", timeout=max(0.1, min(self.config.timeout, remaining)))
                if status.status_code == 200:
                    return
                seen = f"/readyz answered {status.status_code}"
            except httpx.TransportError as exc:
                seen = str(exc) or type(exc).__name__
            if time.monotonic() + 0.1 >= end:
                raise PolicyConnectionError(
                    f"{self.config.url} was not ready within {timeout:g} s ({seen}); is irvs-service running there?"
                )
            time.sleep(0.1)

    def close(self) -> None:
        self._client.close()

    def __enter__(self) -> HttpPolicy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class AsyncHttpPolicy:
    """asyncio client: `await policy.infer(obs)`; many calls may be in flight on one client."""

    def __init__(
        self,
        url: str,
        *,
        api_key: str | None = None,
        timeout: float = 10.0,
        deadline: float = 30.0,
        settings: SamplerSettings | None = None,
        max_connections: int = 100,
    ) -> None:
        self.config = HttpConfig(url.rstrip("/"), api_key, timeout, deadline)
        self.settings = settings or SamplerSettings()
        self._client = httpx.AsyncClient(
            base_url=self.config.url,
            headers=self.config.headers(),
            limits=httpx.Limits(max_connections=max_connections, max_keepalive_connections=max_connections),
        )

    async def infer(self, observations: Any, **settings: Any) -> ActResult:
        payload = build_request(observations, self.settings.merged(**settings))
        attempts = _Attempts(self.config)
        while True:
            try:
                response = await self._client.post("/act", json=payload, timeout=attempts.request_timeout())
            except httpx.ConnectError as exc:
                await asyncio.sleep(attempts.wait_refused(exc))
                continue
            except httpx.TimeoutException as exc:
                raise PolicyTimeoutError(
                    f"{self.config.url}/act did not answer within {self.config.timeout:g} s ({exc})"
                ) from None
            if response.status_code == 503:
                await asyncio.sleep(attempts.wait_busy(response))
                continue
            return _result_or_raise(response, attempts)

    def reset(self) -> None:
        """Nothing to forget: the service is stateless per request."""

    async def card(self) -> dict[str, Any]:
        """The model card (GET /v1/model) as a dict."""
        try:
            return _get_json(await self._client.get("/v1/model", timeout=self.config.timeout))
        except httpx.TransportError as exc:
            raise _unreachable(self.config, exc) from None

    async def aclose(self) -> None:
        await self._client.aclose()

    async def __aenter__(self) -> AsyncHttpPolicy:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()
