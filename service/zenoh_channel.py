"""The Zenoh side of the service: pub-sub and request-reply over the same batcher as HTTP, on the key
expressions of `service.protocol.keys` (the payloads are the HTTP /act schemas).

Zenoh calls the handlers on its own threads; they only parse and enqueue (never run the sampler), and the answer
is sent from the batcher's completion callback. A malformed payload is answered with an error and nothing else.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import tempfile
import threading
import time
from collections.abc import Iterator
from concurrent.futures import Future
from contextlib import contextmanager
from pathlib import Path

import zenoh
from pydantic import ValidationError

from service.errors import BadRequest, ServiceError
from service.protocol.errors import validation_message
from service.protocol.keys import MAX_PAYLOAD_BYTES, ZenohKeys
from service.protocol.schemas import ActRequest, ErrorResponse
from service.protocol.zenoh_config import zenoh_config
from service.repository.manager import ModelRepository
from service.runtime import Runtime

logger = logging.getLogger(__name__)


class ZenohStartError(RuntimeError):
    """The Zenoh session could not be opened (one sentence: which endpoint, why)."""


# The user a peer logs in as when the API key is its password (--zenoh-require-login).
API_KEY_USER = "irvs"
_LOOPBACK = ("127.", "localhost", "[::1]")


@contextmanager
def service_zenoh_config(settings) -> Iterator[tuple[zenoh.Config, bool]]:
    """The service's Zenoh config from its settings, and whether peers must authenticate to reach it. Open the
    session inside the `with`: with --zenoh-require-login the users file holding the API key exists only until
    then (Zenoh reads it once, when the session opens)."""
    base = zenoh.Config.from_file(str(settings.zenoh_config)) if settings.zenoh_config is not None else None
    # Credentials only when asked for: a session that presents them cannot join a router that has no users
    # file, so logging in to the service's own listener does not make the service log in anywhere.
    user, password = settings.zenoh_user, settings.zenoh_password
    login = None if user is None else (user, password.get_secret_value() if password is not None else "")
    config = zenoh_config(
        connect=settings.zenoh_connect, listen=settings.zenoh_listen, base=base, login=login
    )
    by_key = (
        settings.zenoh_users_file is None and settings.zenoh_require_login and settings.api_key is not None
    )
    with (
        _api_key_users_file(settings.api_key.get_secret_value())
        if by_key
        else contextlib.nullcontext(settings.zenoh_users_file)
    ) as users_file:
        if users_file is not None:
            config.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(users_file)))
        for key, path in (
            ("listen_certificate", settings.zenoh_tls_cert),
            ("listen_private_key", settings.zenoh_tls_key),
            ("root_ca_certificate", settings.zenoh_tls_ca),
        ):
            if path is not None:
                config.insert_json5(f"transport/link/tls/{key}", json.dumps(str(path)))
        closed = users_file is not None or _config_has(config, "transport/auth/usrpwd/dictionary_file")
        yield config, closed


def _config_has(config: zenoh.Config, key: str) -> bool:
    try:
        return json.loads(config.get_json(key)) not in (None, "", [])
    except (zenoh.ZError, ValueError):
        return False


@contextmanager
def _api_key_users_file(key: str) -> Iterator[Path]:
    """A dictionary file with the one user `irvs` whose password is the API key, for as long as the `with` lasts.
    On Linux it is an anonymous in-memory file (memfd, named by /proc/self/fd), so the key never reaches a disk
    or a shared temp folder, and nothing is left behind whatever ends the process; elsewhere a private (0600)
    temp file, removed on the way out."""
    line = f"{API_KEY_USER}:{key}\n".encode()
    if hasattr(os, "memfd_create") and Path("/proc/self/fd").is_dir():
        fd = os.memfd_create("irvs-zenoh-users", os.MFD_CLOEXEC)
        try:
            os.write(fd, line)
            yield Path(f"/proc/self/fd/{fd}")
        finally:
            os.close(fd)
        return
    folder = Path(tempfile.mkdtemp(prefix="irvs-zenoh-"))
    path = folder / "users.txt"
    try:
        path.touch(mode=0o600)
        path.write_bytes(line)
        yield path
    finally:
        path.unlink(missing_ok=True)
        folder.rmdir()


def warn_if_open(settings, closed: bool) -> None:
    """One start-up warning when any peer that reaches the service's Zenoh endpoints may use it."""
    if closed:
        return
    local = settings.zenoh_listen and all(
        e.split("/", 1)[-1].startswith(_LOOPBACK) for e in settings.zenoh_listen
    )
    if local and not settings.zenoh_connect:
        return
    where = (
        ", ".join(settings.zenoh_listen + settings.zenoh_connect)
        or "every network multicast scouting reaches"
    )
    logger.warning(
        "zenoh is open (%s): any peer there can send requests and subscribe to other clients' answers, whatever "
        "--api-key says; require authentication with --zenoh-users-file (or --zenoh-require-login with "
        "--api-key) and ACL rules in --zenoh-config, or listen on loopback only",
        where,
    )


def open_session(settings) -> zenoh.Session:
    """Open the service's Zenoh session from its settings, or raise ZenohStartError in one sentence."""
    try:
        with service_zenoh_config(settings) as (config, closed):
            session = _open(config, settings)
    except (zenoh.ZError, OSError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ZenohStartError(f"the Zenoh settings cannot be used: {first[:300]}") from None
    warn_if_open(settings, closed)
    return session


def _open(config: zenoh.Config, settings) -> zenoh.Session:
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        text = str(exc)
        busy = "Address already in use" in text or "AddrInUse" in text
        where = ", ".join(settings.zenoh_listen) or "Zenoh's default endpoints"
        if busy:
            raise ZenohStartError(
                f"cannot listen for Zenoh on {where}: the address is in use (another irvs-service or a Zenoh "
                "router?); pass --zenoh-listen with a free port, or --no-zenoh"
            ) from None
        first = text.strip().splitlines()[0] if text.strip() else type(exc).__name__
        raise ZenohStartError(f"cannot open the Zenoh session (listen {where}): {first[:300]}") from None


def parse_request(payload: bytes | None, max_bytes: int = MAX_PAYLOAD_BYTES) -> ActRequest:
    """An ActRequest from a Zenoh payload, or BadRequest saying what is wrong with it. Payloads over `max_bytes`
    are refused unparsed; nesting past the JSON parser's depth limit (about 200 levels; a request needs 2) is
    refused by the parser itself, with no recursion in Python."""
    if payload is None or not payload:
        raise BadRequest('the payload is empty; send an /act request as JSON: {"observations": [[...]]}')
    if len(payload) > max_bytes:
        raise BadRequest(f"the payload exceeds {max_bytes} bytes; send fewer observations per message")
    try:
        return ActRequest.model_validate_json(payload)
    except ValidationError as exc:
        errors = list(exc.errors())
        if errors and "recursion limit" in str(errors[0].get("msg", "")):
            raise BadRequest(
                "the payload nests arrays or objects too deep for the JSON parser; an /act request nests 2 levels"
            ) from None
        raise BadRequest(validation_message(errors)) from None


def _request_id(payload: bytes | None) -> str | None:
    """Best-effort id of a payload that failed validation, so the client can still match the error."""
    try:
        raw = json.loads(payload or b"")
    except (ValueError, UnicodeDecodeError, RecursionError):
        return None
    value = raw.get("id") if isinstance(raw, dict) else None
    return value if isinstance(value, str) else None


class ZenohChannel:
    """One model's keys (`irvs/<name>/...`) on the service's Zenoh session. A request goes to the version its
    payload names (default: the newest ready one) through the repository, as an HTTP request does; the answer
    names the version that served it."""

    def __init__(
        self, repository: ModelRepository, name: str, session: zenoh.Session, max_body_bytes: int
    ) -> None:
        self.repository = repository
        self.name = name
        self.keys = ZenohKeys(name)
        self.session: zenoh.Session | None = session
        self.max_body_bytes = max_body_bytes
        self.metrics = repository.metrics
        self._subscriber = None
        self._queryable = None
        self._card_queryable = None
        self._lock = threading.Lock()
        self._open = False

    def start(self) -> None:
        assert self.session is not None
        self._subscriber = self.session.declare_subscriber(self.keys.all_obs, self._on_sample)
        self._queryable = self.session.declare_queryable(self.keys.query, self._on_query)
        self._card_queryable = self.session.declare_queryable(self.keys.model, self._on_card_query)
        self._open = True
        logger.info(
            "zenoh: subscribed to %s, queryables on %s and %s",
            self.keys.all_obs,
            self.keys.query,
            self.keys.model,
        )

    def stop_intake(self) -> None:
        """Undeclare the subscriber and the queryables: new messages are no longer taken; answers still go out."""
        with self._lock:
            if not self._open:
                return
            self._open = False
            for entity in (self._subscriber, self._queryable, self._card_queryable):
                if entity is not None:
                    try:
                        entity.undeclare()
                    except zenoh.ZError:
                        logger.warning("zenoh: could not undeclare %s", entity)

    # ------------------------------------------------------------------------------------------ handlers

    def _submit(self, payload: bytes | None) -> tuple[Runtime, ActRequest, Future]:
        """Parse and queue a payload on the version it asks for; ServiceError saying why not."""
        request = parse_request(payload, self.max_body_bytes)
        if request.model not in (None, self.name):
            raise BadRequest(
                f"this key serves model {self.name!r} but the payload names {request.model!r}; publish on "
                f"{ZenohKeys(request.model).root}/... or leave 'model' out"
            )
        runtime, job = self.repository.submit(self.name, request.version, lambda rt: rt.submit_act(request))
        return runtime, request, job.future

    def _observe(self, endpoint: str, status: int, start: float, runtime: Runtime | None = None) -> None:
        version = runtime.version if runtime is not None else ""
        self.metrics.observe_request(endpoint, status, time.perf_counter() - start, self.name, version)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        start = time.perf_counter()
        client = self.keys.client_of(str(sample.key_expr))
        payload = sample.payload.to_bytes()
        try:
            runtime, request, future = self._submit(payload)
        except ServiceError as exc:
            self._publish_error(client, exc, _request_id(payload), start)
            return
        future.add_done_callback(lambda fut: self._publish_answer(client, runtime, request, fut, start))

    def _publish_answer(
        self, client: str, runtime: Runtime, request: ActRequest, future: Future, start: float
    ) -> None:
        try:
            body = runtime.act_response(future.result(), request.id).model_dump_json()
        except Exception as exc:  # the sampler failed: the client still gets one answer
            self._publish_error(client, _as_service_error(exc), request.id, start, runtime)
            return
        self._put(self.keys.act(client), body)
        self._observe("zenoh:obs", 200, start, runtime)

    def _publish_error(
        self,
        client: str,
        exc: ServiceError,
        request_id: str | None,
        start: float,
        runtime: Runtime | None = None,
    ) -> None:
        body = ErrorResponse(error=exc.message, status=exc.status, id=request_id).model_dump_json()
        self._put(self.keys.error(client), body)
        self._observe("zenoh:obs", exc.status, start, runtime)

    def _put(self, key: str, body: str) -> None:
        session = self.session
        if session is None:
            logger.warning("zenoh: session closed, dropping answer on %s", key)
            return
        try:
            session.put(key, body, encoding=zenoh.Encoding.APPLICATION_JSON)
        except zenoh.ZError:
            logger.exception("zenoh: could not publish on %s", key)

    def _on_query(self, query: zenoh.Query) -> None:
        start = time.perf_counter()
        payload = query.payload.to_bytes() if query.payload is not None else None
        try:
            runtime, request, future = self._submit(payload)
        except ServiceError as exc:
            self._reply_error(query, exc, _request_id(payload), start)
            return
        future.add_done_callback(lambda fut: self._reply(query, runtime, request, fut, start))

    def _on_card_query(self, query: zenoh.Query) -> None:
        """The card of the newest ready version, or of the version a payload `{"version": N}` names."""
        start = time.perf_counter()
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            runtime = self.repository.runtime(self.name, _card_version(payload))
            card = runtime.model.card.model_dump_json()
        except ServiceError as exc:
            self._reply_error(query, exc, None, start, endpoint="zenoh:model")
            return
        try:
            query.reply(query.key_expr, card, encoding=zenoh.Encoding.APPLICATION_JSON)
        except zenoh.ZError:
            logger.exception("zenoh: could not reply to a query on %s", query.key_expr)
        finally:
            query.drop()
        self._observe("zenoh:model", 200, start, runtime)

    def _reply(
        self, query: zenoh.Query, runtime: Runtime, request: ActRequest, future: Future, start: float
    ) -> None:
        try:
            body = runtime.act_response(future.result(), request.id).model_dump_json()
        except Exception as exc:
            self._reply_error(query, _as_service_error(exc), request.id, start, runtime=runtime)
            return
        try:
            query.reply(query.key_expr, body, encoding=zenoh.Encoding.APPLICATION_JSON)
        except zenoh.ZError:
            logger.exception("zenoh: could not reply to a query on %s", query.key_expr)
        finally:
            query.drop()
        self._observe("zenoh:query", 200, start, runtime)

    def _reply_error(
        self,
        query: zenoh.Query,
        exc: ServiceError,
        request_id: str | None,
        start: float,
        runtime: Runtime | None = None,
        endpoint: str = "zenoh:query",
    ) -> None:
        body = ErrorResponse(error=exc.message, status=exc.status, id=request_id).model_dump_json()
        try:
            query.reply_err(body, encoding=zenoh.Encoding.APPLICATION_JSON)
        except zenoh.ZError:
            logger.exception("zenoh: could not send an error reply on %s", query.key_expr)
        finally:
            query.drop()
        self._observe(endpoint, exc.status, start, runtime)


def _card_version(payload: bytes) -> int | None:
    """The version a card query asks for: none (the newest ready one) or `{"version": N}`."""
    if not payload.strip():
        return None
    try:
        raw = json.loads(payload)
    except (ValueError, UnicodeDecodeError, RecursionError):
        raw = None
    version = raw.get("version") if isinstance(raw, dict) and set(raw) <= {"version"} else "bad"
    if version is not None and (isinstance(version, bool) or not isinstance(version, int) or version < 1):
        raise BadRequest('a card query takes no payload or {"version": N} with N >= 1')
    return version


class ZenohChannels:
    """The service's Zenoh side: one session, and a `ZenohChannel` for every model while it has a version that
    takes requests (declared when its first version is ready, undeclared when its last one retires)."""

    def __init__(self, repository: ModelRepository, settings, session: zenoh.Session | None = None) -> None:
        """`session`: one already opened (the CLI opens it before the HTTP server starts, so a busy port is one
        line); otherwise `open()` opens it."""
        self.repository = repository
        self.settings = settings
        self.session = session
        self.channels: dict[str, ZenohChannel] = {}
        self._lock = threading.Lock()
        self._open = False

    def open(self) -> None:
        if self.session is None:
            self.session = open_session(self.settings)
        logger.info(
            "zenoh: listen %s, connect %s",
            self.settings.zenoh_listen or "default",
            self.settings.zenoh_connect or "default",
        )
        self._open = True
        self.repository.listeners.append(self._changed)
        for name in self.repository.serving():
            self._changed(name, True)

    def _changed(self, name: str, serving: bool) -> None:
        with self._lock:
            if serving and self._open and name not in self.channels:
                assert self.session is not None
                channel = ZenohChannel(self.repository, name, self.session, self.settings.max_body_bytes)
                channel.start()
                self.channels[name] = channel
            elif not serving and name in self.channels:
                self.channels.pop(name).stop_intake()

    def stop_intake(self) -> None:
        """No new messages on any model's keys; answers to accepted ones still go out."""
        with self._lock:
            self._open = False
            channels = list(self.channels.values())
        for channel in channels:
            channel.stop_intake()

    def close(self) -> None:
        self.stop_intake()
        if self.session is not None:
            for channel in self.channels.values():
                channel.session = None
            self.session.close()
            self.session = None


def _as_service_error(exc: BaseException) -> ServiceError:
    if isinstance(exc, ServiceError):
        return exc
    logger.error("sampler call failed: %s", exc)
    return ServiceError("internal error while serving the request; the server log has the details")
