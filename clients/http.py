"""HTTP policy clients for irvs-service's POST /act: `HttpPolicy` (sync) and `AsyncHttpPolicy` (asyncio).

Both keep one connection pool alive (keep-alive), bound every request by a timeout, and retry a 503 (queue full)
after the server's Retry-After, a refused connection (a replica restarting) with backoff, and a connection that
dropped with no answer once on a new one, until one overall deadline per call. Other errors raise at once with
the server's message. Each call is written once, as a generator of the requests and pauses it needs (`_act_call`,
`_card_call`); the two clients differ only in how they run one (`_run`: blocking, or awaiting) and in the library
that moves the bytes: urllib3 for the blocking client (a fixed-rate robot asks 12.5 times a second or more, and
urllib3 spends under half of httpx's CPU on a request: `docs/benchmarks.md`), httpx for asyncio.
"""

from __future__ import annotations

import asyncio
import email.utils
import json
import time
from collections.abc import Generator, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import httpx
import urllib3
from urllib3.exceptions import HTTPError as Urllib3Error
from urllib3.exceptions import NewConnectionError
from urllib3.exceptions import TimeoutError as Urllib3Timeout

from clients.errors import (
    NotAServiceError,
    PolicyConnectionError,
    PolicyTimeoutError,
    ServiceBusyError,
    ServiceError,
)
from clients.policy import ActResult, SamplerSettings, build_request, error_message, parse_response

# Wait before retrying a 503 that carries no Retry-After, and before retrying a refused connection.
DEFAULT_RETRY_S = 0.05
MAX_BACKOFF_S = 1.0
# Times an action request is sent again after its connection dropped with no answer.
DROPPED_RETRIES = 1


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
    # The model to ask and its version (none: the service's one model, its newest ready version).
    model: str | None = None
    version: int | None = None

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


@dataclass(frozen=True)
class _Response:
    """One HTTP answer, whichever library fetched it."""

    status_code: int
    # Case-insensitive (both libraries' header maps are).
    headers: Mapping[str, str]
    content: bytes


class _TransportError(Exception):
    """No HTTP answer: the library's own error, sorted into what a call does about it (below)."""


class _Refused(_TransportError):
    """The connection could not be made (nothing listens there, yet)."""


class _TimedOut(_TransportError):
    """An exchange passed its timeout."""


class _Dropped(_TransportError):
    """The connection closed before the answer came."""


def _from_httpx(exc: httpx.TransportError) -> _TransportError:
    if isinstance(exc, httpx.ConnectError):
        return _Refused(str(exc) or type(exc).__name__)
    if isinstance(exc, httpx.TimeoutException):
        return _TimedOut(str(exc) or type(exc).__name__)
    return _Dropped(f"{type(exc).__name__}: {exc}")


def _from_urllib3(exc: Urllib3Error) -> _TransportError:
    # NewConnectionError subclasses urllib3's connect timeout: a refusal is told apart first.
    if isinstance(exc, NewConnectionError):
        return _Refused(str(exc))
    if isinstance(exc, Urllib3Timeout):
        return _TimedOut(str(exc))
    # ProtocolError (the peer closed or reset the connection) and the rest: no answer came.
    return _Dropped(f"{type(exc).__name__}: {exc}")


def _decode(response: _Response) -> Any:
    try:
        return json.loads(response.content)
    except ValueError:
        return response.content.decode("utf-8", errors="replace")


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

    def wait_busy(self, response: _Response) -> float:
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


def _result_or_raise(response: _Response, attempts: _Attempts) -> ActResult:
    body = _decode(response)
    if response.status_code != 200:
        raise ServiceError(response.status_code, error_message(body))
    try:
        return parse_response(body, latency_ms=attempts.elapsed_ms())
    except ValueError as exc:
        raise ServiceError(response.status_code, str(exc)) from None


def _unreachable(config: HttpConfig, exc: Exception) -> PolicyConnectionError:
    return PolicyConnectionError(f"cannot reach {config.url} ({exc}); is irvs-service running there?")


def _get_json(response: _Response) -> Any:
    body = _decode(response)
    if response.status_code != 200:
        raise ServiceError(response.status_code, error_message(body))
    return body


@dataclass(frozen=True)
class _Request:
    """One HTTP exchange a call asks its client to make."""

    method: str
    path: str
    timeout: float
    json: Any = None


@dataclass(frozen=True)
class _Pause:
    """A wait before the next try."""

    seconds: float


# A call written once for both clients: a generator that yields what to do next (a request, a pause), is sent
# each response (or has the transport error thrown in where it yielded the request) and returns the result. The
# sync client runs it with blocking I/O, the async one with awaits.
Call = Generator[_Request | _Pause, Any, Any]


def _act_call(config: HttpConfig, payload: dict[str, Any]) -> Call:
    """POST /act under the call's deadline: a 503 retried after its Retry-After, a refused connection with
    backoff, a slow exchange raised at its timeout, anything else answered at once."""
    attempts = _Attempts(config)
    dropped = 0
    while True:
        try:
            response = yield _Request("POST", "/act", attempts.request_timeout(), payload)
        except _Refused as exc:
            yield _Pause(attempts.wait_refused(exc))
            continue
        except _TimedOut as exc:
            raise PolicyTimeoutError(
                f"{config.url}/act did not answer within {config.timeout:g} s ({exc})"
            ) from None
        except _Dropped as exc:
            # The connection dropped with no answer: most often a kept-alive one the server closed (its keep-alive
            # timeout) as this request went out. An action request changes nothing on the server but a session's
            # kept chains, so it is sent once more, on a new connection.
            dropped += 1
            if dropped > DROPPED_RETRIES:
                raise PolicyConnectionError(
                    f"{config.url}/act: the connection dropped with no answer, {dropped} times "
                    f"({exc}); is the service restarting or a proxy cutting connections?"
                ) from None
            continue
        if response.status_code == 503:
            yield _Pause(attempts.wait_busy(response))
            continue
        return _result_or_raise(response, attempts)


def _card_call(config: HttpConfig) -> Call:
    """GET /v1/model: the model card (of the model and version asked for) as a dict."""
    target = {"model": config.model, "version": config.version}
    query = "&".join(f"{key}={value}" for key, value in target.items() if value is not None)
    try:
        response = yield _Request("GET", "/v1/model" + (f"?{query}" if query else ""), config.timeout)
    except _TransportError as exc:
        raise _unreachable(config, exc) from None
    return _get_json(response)


class _HttpClient:
    """What both clients hold: the config, the default sampler settings and one keep-alive pool, opened by
    the subclass's `_open_pool(max_connections)`."""

    def __init__(
        self,
        url: str,
        *,
        api_key: str | None = None,
        timeout: float = 10.0,
        deadline: float = 30.0,
        settings: SamplerSettings | None = None,
        max_connections: int = 100,
        model: str | None = None,
        version: int | None = None,
    ) -> None:
        """`model` and `version`: what to ask a service with a model repository (none: its one model, the
        newest ready version)."""
        self.config = HttpConfig(url.rstrip("/"), api_key, timeout, deadline, model, version)
        self.settings = settings or SamplerSettings()
        # Every connection kept alive: with httpx's default (20 kept) a rollout's 100 threads closed and reopened
        # connections on every step, and such runs failed reading a closed socket ("Bad file descriptor").
        self._open_pool(max_connections)

    def _act(self, observations: Any, settings: dict[str, Any]) -> Call:
        payload = build_request(
            observations,
            self.settings.merged(**settings),
            model=self.config.model,
            version=self.config.version,
        )
        return _act_call(self.config, payload)

    @property
    def _ready_path(self) -> str:
        """The readiness to wait for: the service's, or the model's (and version's) asked for."""
        if self.config.model is None:
            return "/readyz"
        version = "" if self.config.version is None else f"/versions/{self.config.version}"
        return f"/v2/models/{self.config.model}{version}/ready"

    def reset(self) -> None:
        """Nothing to forget: the service is stateless per request."""


class HttpPolicy(_HttpClient):
    """Blocking client. Thread-safe: one client may serve several threads (urllib3 pools connections)."""

    def _open_pool(self, max_connections: int) -> None:
        # Retries are the call's own (_act_call), under its one deadline, so urllib3 makes none.
        self._pool = urllib3.connection_from_url(
            self.config.url, maxsize=max_connections, retries=False, headers=self.config.headers()
        )
        # A base URL with a path (behind a proxy's prefix) keeps it before every route.
        self._prefix = (urllib3.util.parse_url(self.config.url).path or "").rstrip("/")
        # Headers given to a request replace the pool's, so a body's carry the pool's too.
        self._json_headers = {**self.config.headers(), "Content-Type": "application/json"}

    def _send(self, method: str, path: str, timeout: float, payload: Any = None) -> _Response:
        body = None if payload is None else json.dumps(payload, separators=(",", ":")).encode()
        headers = None if body is None else self._json_headers
        try:
            answer = self._pool.request(
                method, self._prefix + path, body=body, headers=headers, timeout=urllib3.Timeout(timeout)
            )
        except Urllib3Error as exc:
            raise _from_urllib3(exc) from None
        return _Response(answer.status, answer.headers, answer.data)

    def _run(self, call: Call) -> Any:
        try:
            step = next(call)
            while True:
                if isinstance(step, _Pause):
                    time.sleep(step.seconds)
                    step = call.send(None)
                    continue
                try:
                    response = self._send(step.method, step.path, step.timeout, step.json)
                except _TransportError as exc:
                    step = call.throw(exc)
                    continue
                step = call.send(response)
        except StopIteration as done:
            return done.value

    def infer(self, observations: Any, **settings: Any) -> ActResult:
        return self._run(self._act(observations, settings))

    def card(self) -> dict[str, Any]:
        """The model card (GET /v1/model) as a dict."""
        return self._run(_card_call(self.config))

    def ready(self) -> bool:
        try:
            return self._send("GET", self._ready_path, self.config.timeout).status_code == 200
        except _TransportError:
            return False

    def wait_ready(self, timeout: float = 30.0) -> None:
        """Block until /readyz answers 200 (the service is up and warmed up; with a model named, until that
        model's, or version's, readiness does), or raise PolicyConnectionError once `timeout` seconds have
        passed."""
        end = time.monotonic() + timeout
        path = self._ready_path
        while True:
            remaining = end - time.monotonic()
            limit = max(0.1, min(self.config.timeout, remaining))
            try:
                status = self._send("GET", path, limit).status_code
                if status == 200:
                    return
                # A model not (yet) in the repository is a 404 too: only a server without /readyz is no service.
                if status in (404, 405) and (
                    path == "/readyz" or self._send("GET", "/readyz", limit).status_code in (404, 405)
                ):
                    raise NotAServiceError(_not_a_service(self.config.url, status))
                seen = f"{path} answered {status}"
            except _TransportError as exc:
                seen = str(exc) or type(exc).__name__
            if time.monotonic() + 0.1 >= end:
                raise PolicyConnectionError(
                    f"{self.config.url} was not ready within {timeout:g} s ({seen}); is irvs-service running there?"
                )
            time.sleep(0.1)

    def close(self) -> None:
        self._pool.close()

    def __enter__(self) -> HttpPolicy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _not_a_service(url: str, status: int) -> str:
    """A wrong base URL in one sentence, with the likely right one when the URL has a path."""
    parts = httpx.URL(url)
    base = f"{parts.scheme}://{parts.netloc.decode()}"
    hint = f" (try {base})" if parts.path not in ("", "/") else ""
    return (
        f"{url}/readyz answered {status}, so no irvs-service answers at {url}; pass the service's base URL, "
        f"e.g. http://127.0.0.1:8000{hint}"
    )


class AsyncHttpPolicy(_HttpClient):
    """asyncio client: `await policy.infer(obs)`; many calls may be in flight on one client."""

    def _open_pool(self, max_connections: int) -> None:
        self._client = httpx.AsyncClient(
            base_url=self.config.url,
            headers=self.config.headers(),
            limits=httpx.Limits(max_connections=max_connections, max_keepalive_connections=max_connections),
        )

    async def _run(self, call: Call) -> Any:
        try:
            step = next(call)
            while True:
                if isinstance(step, _Pause):
                    await asyncio.sleep(step.seconds)
                    step = call.send(None)
                    continue
                try:
                    answer = await self._client.request(
                        step.method, step.path, json=step.json, timeout=step.timeout
                    )
                except httpx.TransportError as exc:
                    step = call.throw(_from_httpx(exc))
                    continue
                step = call.send(_Response(answer.status_code, answer.headers, answer.content))
        except StopIteration as done:
            return done.value

    async def infer(self, observations: Any, **settings: Any) -> ActResult:
        return await self._run(self._act(observations, settings))

    async def card(self) -> dict[str, Any]:
        """The model card (GET /v1/model) as a dict."""
        return await self._run(_card_call(self.config))

    async def aclose(self) -> None:
        await self._client.aclose()

    async def __aenter__(self) -> AsyncHttpPolicy:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()
