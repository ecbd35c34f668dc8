"""Zenoh policy client for irvs-service, in its two modes (same JSON payloads as HTTP POST /act):

    stream  publish the request on irvs/<name>/obs/<client>; the answer comes on irvs/<name>/act/<client>,
            an error on irvs/<name>/error/<client>. For sims and robots streaming observations.
    query   a get on the queryable irvs/<name>/act; the reply is the answer (or an error reply).

`card()` gets the model card from the queryable irvs/<name>/model (the service's GET /v1/model over Zenoh).

Both wait for the service to be matched on the network before the first request (a sample published before the
peers have met is lost), and bound every call by a timeout.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any, Literal

import zenoh

from clients.errors import PolicyConnectionError, PolicyTimeoutError, ServiceBusyError, ServiceError
from clients.http import DEFAULT_RETRY_S, MAX_BACKOFF_S
from clients.policy import ActResult, SamplerSettings, build_request, error_message, parse_response
from service.protocol.keys import ZenohKeys, check_endpoint, check_name
from service.protocol.zenoh_config import zenoh_config

log = logging.getLogger(__name__)

ZenohMode = Literal["stream", "query"]


@dataclass(frozen=True)
class ZenohClientConfig:
    # Model name the service serves under (irvs-service --name; default the model file's stem).
    name: str
    # Endpoints to connect to, e.g. ["tcp/127.0.0.1:7447"] (the service's --zenoh-listen, or a router).
    connect: list[str] = field(default_factory=list)
    # Endpoints this client listens on (rarely needed).
    listen: list[str] = field(default_factory=list)
    # stream (pub-sub) or query (get on the queryable).
    mode: ZenohMode = "query"
    # This client's id in the stream keys (default: a random one).
    client_id: str = ""
    # Limit on waiting for one answer, seconds.
    timeout: float = 10.0
    # Limit on a whole infer() call (waiting for the service to appear and busy retries included), seconds.
    deadline: float = 30.0
    # The version to ask (none: the newest ready one).
    version: int | None = None

    def __post_init__(self) -> None:
        if self.mode not in ("stream", "query"):
            raise ValueError(f"mode must be 'stream' or 'query', got {self.mode!r}")
        check_name(self.name)
        for endpoint in [*self.connect, *self.listen]:
            check_endpoint(endpoint)
        if self.client_id:
            check_name(self.client_id, "client id")
        if self.timeout <= 0 or self.deadline <= 0:
            raise ValueError(f"timeout and deadline must be > 0, got {self.timeout}, {self.deadline}")
        if self.version is not None and self.version < 1:
            raise ValueError(f"a model version is an integer >= 1, got {self.version}")


def _text(payload: zenoh.ZBytes) -> str:
    return payload.to_bytes().decode("utf-8", errors="replace")


def _json_or_text(text: str) -> Any:
    try:
        return json.loads(text)
    except ValueError:
        return text


def _is_busy(raw: Any) -> bool:
    """A queue-full error: the service's ErrorResponse with status 503."""
    return isinstance(raw, dict) and raw.get("status") == 503


class ZenohPolicy:
    """Zenoh client; `infer` is thread-safe (stream mode keeps one request in flight per client id)."""

    def __init__(
        self,
        name: str,
        *,
        connect: list[str] | str | None = None,
        listen: list[str] | str | None = None,
        mode: ZenohMode = "query",
        client_id: str | None = None,
        timeout: float = 10.0,
        deadline: float = 30.0,
        settings: SamplerSettings | None = None,
        session: zenoh.Session | None = None,
        login: tuple[str, str] | None = None,
        version: int | None = None,
    ) -> None:
        """`name`: the model (its keys are irvs/<name>/...); `version`: the one to ask (none: the newest ready);
        `login`: (user, password) for a service or router that requires Zenoh's usrpwd auth (a service run
        with --zenoh-require-login and an API key takes user `irvs` with the key)."""
        connect = [connect] if isinstance(connect, str) else list(connect or [])
        listen = [listen] if isinstance(listen, str) else list(listen or [])
        self.config = ZenohClientConfig(
            name, connect, listen, mode, client_id or uuid.uuid4().hex[:12], timeout, deadline, version
        )
        self.settings = settings or SamplerSettings()
        self._own_session = session is None
        self._session: zenoh.Session | None = (
            session if session is not None else zenoh.open(zenoh_config(connect, listen, login=login))
        )
        self._lock = threading.Lock()
        self._seq = 0
        self._entities: list[Any] = []
        self.keys = ZenohKeys(self.config.name)
        try:
            self._declare(self._session, mode, timeout)
        except BaseException:
            self.close()  # a half-built client must not leave a session running (the process would not exit)
            raise

    def _declare(self, session: zenoh.Session, mode: ZenohMode, timeout: float) -> None:
        client = self.config.client_id
        if mode == "query":
            self._querier = session.declare_querier(self.keys.query, timeout=timeout)
            self._entities.append(self._querier)
            return
        self._answers: queue.Queue[tuple[str, str]] = queue.Queue()
        self._publisher = session.declare_publisher(self.keys.obs(client))
        self._entities.append(self._publisher)
        for kind, key in (("act", self.keys.act(client)), ("error", self.keys.error(client))):
            self._entities.append(
                session.declare_subscriber(
                    key, lambda s, kind=kind: self._answers.put((kind, _text(s.payload)))
                )
            )

    @property
    def client_id(self) -> str:
        return self.config.client_id

    def _wait_matched(self, end: float) -> None:
        entity = self._querier if self.config.mode == "query" else self._publisher
        while not entity.matching_status.matching:
            if time.monotonic() >= end:
                raise PolicyConnectionError(
                    f"no irvs-service serving {self.config.name!r} was found over Zenoh "
                    f"(connect={self.config.connect or 'scouting'}) within {self.config.deadline:g} s; "
                    "check the model name (--name) and the endpoint (--zenoh-listen)"
                )
            time.sleep(0.01)

    def infer(self, observations: Any, **settings: Any) -> ActResult:
        merged = self.settings.merged(**settings)
        start = time.monotonic()
        end = start + self.config.deadline
        self._wait_matched(end)
        tries = 0
        while True:
            tries += 1
            version = self.config.version
            if self.config.mode == "query":
                status, raw = self._query(build_request(observations, merged, version=version))
            else:
                with self._lock:
                    self._seq += 1
                    request_id = f"{self.client_id}-{self._seq}"
                    status, raw = self._stream(
                        build_request(observations, merged, request_id, version=version), request_id, end
                    )
            if status == "act":
                try:
                    return parse_response(raw, latency_ms=(time.monotonic() - start) * 1e3)
                except ValueError as exc:
                    raise ServiceError(None, f"unreadable answer: {exc}") from None
            if not _is_busy(raw):
                code = raw.get("status") if isinstance(raw, dict) else None
                raise ServiceError(code if isinstance(code, int) else None, error_message(raw))
            wait = min(MAX_BACKOFF_S, DEFAULT_RETRY_S * 2 ** (tries - 1))
            if time.monotonic() + wait >= end:
                raise ServiceBusyError(
                    f"{error_message(raw)} (still busy at the {self.config.deadline:g} s deadline after "
                    f"{tries} tries)",
                    None,
                )
            time.sleep(wait)

    def _query(self, payload: dict[str, Any]) -> tuple[str, Any]:
        replies = self._querier.get(payload=json.dumps(payload))
        for reply in replies:
            if reply.ok is not None:
                return "act", _json_or_text(_text(reply.ok.payload))
            return "error", _json_or_text(_text(reply.err.payload))
        raise PolicyTimeoutError(
            f"no reply on {self.keys.query} within {self.config.timeout:g} s "
            "(the service may be overloaded or gone)"
        )

    def _stream(self, payload: dict[str, Any], request_id: str, end: float) -> tuple[str, Any]:
        self._publisher.put(json.dumps(payload))
        wait_until = min(end, time.monotonic() + self.config.timeout)
        while True:
            try:
                status, text = self._answers.get(timeout=max(0.0, wait_until - time.monotonic()))
            except queue.Empty:
                raise PolicyTimeoutError(
                    f"no answer on {self.keys.act(self.client_id)} within "
                    f"{min(self.config.timeout, self.config.deadline):g} s (the service may be overloaded or gone)"
                ) from None
            raw = _json_or_text(text)
            answer_id = raw.get("id") if isinstance(raw, dict) else None
            # An error about a payload the service could not read carries no id; it can only be ours, since
            # this client has one request in flight at a time. Anything else is a late answer: dropped.
            if answer_id == request_id or (status == "error" and answer_id is None):
                return status, raw
            log.debug("dropping a late answer %s on %s", answer_id, self.client_id)

    def card(self, wait: float | None = None) -> dict[str, Any]:
        """The model card as a dict, from irvs/<name>/model (of the version asked for, else the newest ready).
        Retries until the service is found on the network (a get before the peers have met reaches nobody) or
        `wait` seconds (default: the deadline) pass."""
        wait = self.config.deadline if wait is None else wait
        end = time.monotonic() + wait
        key = self.keys.model
        payload = None if self.config.version is None else json.dumps({"version": self.config.version})
        while True:
            timeout = max(0.05, min(self.config.timeout, end - time.monotonic()))
            for reply in self._session.get(key, payload=payload, timeout=timeout):
                if reply.ok is None:
                    raise ServiceError(None, f"the card query on {key} failed: {_text(reply.err.payload)}")
                card = _json_or_text(_text(reply.ok.payload))
                if not isinstance(card, dict):
                    raise ServiceError(None, f"unreadable model card on {key}: {str(card)[:200]}")
                return card
            if time.monotonic() >= end:
                raise PolicyConnectionError(
                    f"no irvs-service answered for the model card on {key} within {wait:g} s; "
                    "check the model name (--name) and the endpoint (--zenoh-listen)"
                )
            time.sleep(0.05)

    def reset(self) -> None:
        """Nothing to forget: the service is stateless per request."""

    def close(self) -> None:
        """Undeclare everything and close the session this client opened (idempotent). Until then Zenoh's
        threads keep the process alive, so every way out of a client, errors included, must pass here."""
        entities, self._entities = self._entities, []
        for entity in entities:
            try:
                entity.undeclare()
            except zenoh.ZError:
                log.debug("could not undeclare %s", entity)
        session, self._session = self._session, None
        if session is not None and self._own_session:
            session.close()

    def __enter__(self) -> ZenohPolicy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
