"""The HTTP server around the app: uvicorn on asyncio and httptools, plus the connection hygiene uvicorn leaves out.

uvicorn closes an idle keep-alive connection (`--keep-alive-s`) but has no deadline for a request's head and no
bound on open connections, so slow or silent sockets pile up until the process runs out of file descriptors.
`GuardedProtocol` adds:

- a head timeout (`--header-timeout-s`): a connection that has not sent a complete request line and headers in
  time is closed (with a JSON 408 if it sent part of one);
- a connection bound (`--max-connections`): past it, the connection that has waited longest without a request in
  progress (idle or still sending its head) is closed to make room, so a flood of slow sockets evicts itself and
  probes still get in; only when every connection is busy with a request is the new one refused (JSON 503);
- JSON bodies for the protocol-level errors (a malformed or oversized head: 400).

The body has its own deadline (`--body-timeout-s`, in `service.app.BodyLimitMiddleware`). Errors accepting a
connection (out of file descriptors) and malformed-request warnings are logged at most once per interval, with a
count of what was suppressed. `Server` also starts the drain on SIGTERM (`service.hooks.request_stop`).
"""

from __future__ import annotations

import asyncio
import gc
import json
import logging
import resource
import selectors
import threading
import time
from collections import OrderedDict
from types import FrameType
from typing import Any, Protocol

import httptools
import uvicorn
from fastapi import FastAPI
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from service.hooks import CLOSED_STATUS_KEY, PROBE_PATHS, RECEIVED_KEY, request_stop
from service.logs import RateLimitedLog
from service.settings import ServiceSettings

logger = logging.getLogger(__name__)

# Connections past --max-connections a health probe may still use when every connection is busy with a request
# (each takes one GET of a probe path; anything else there gets 503).
PROBE_RESERVE = 16
# File descriptors kept for everything that is not an HTTP connection (model, Zenoh, logs, the listener, the
# probe reserve).
_FD_RESERVE = 64 + PROBE_RESERVE
# A request body's first seconds do not count against --min-body-rate (a client's first packets, slow start).
BODY_GRACE_S = 2.0


def _raw_json_response(status: int, reason: str, message: str, extra: str = "") -> bytes:
    body = json.dumps({"error": message, "status": status}).encode()
    head = (
        f"HTTP/1.1 {status} {reason}\r\ncontent-type: application/json\r\ncontent-length: {len(body)}\r\n"
        f"connection: close\r\n{extra}\r\n"
    ).encode()
    return head + body


_noisy = RateLimitedLog(logger)


class _RateLimitFilter(logging.Filter):
    """uvicorn warns once per malformed request; under a flood that is the log's whole content."""

    NOISY = ("Invalid HTTP request received.", "Exceeded concurrency limit.")

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        if message in self.NOISY:
            _noisy(message, record.levelno, f"uvicorn: {message}")
            return False
        return True


class TurnClockSelector(selectors.DefaultSelector):
    """The event loop's selector, timing its turns for the deadline clock. While the loop is busy (16 answers
    leaving one after another), a request that arrives sits unread until the next turn: time its client counts
    and the service would not. `ready_since` is when what the turn now running reads became readable, at the
    earliest. A select first looks without waiting: what is ready then came after the previous turn's select
    returned (that select would have reported it). Only when nothing is ready does it wait, and what wakes it
    comes as the wait ends."""

    def __init__(self) -> None:
        super().__init__()
        self._returned = time.monotonic()
        self.ready_since = self._returned

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        events = super().select(0)
        if events or timeout == 0:
            self.ready_since = self._returned
        else:
            events = super().select(timeout)
            self.ready_since = time.monotonic()
        self._returned = time.monotonic()
        return events


class TurnClockLoop(asyncio.SelectorEventLoop):
    """asyncio's event loop on a `TurnClockSelector` (`turns`), the loop uvicorn runs the service on."""

    def __init__(self) -> None:
        self.turns = TurnClockSelector()
        super().__init__(self.turns)


class _HeadWithBody:
    """The transport a request's cycle writes its answer through. uvicorn writes a response's head and its body
    separately and the service's sockets have TCP_NODELAY, so each would be a send and a TCP segment of its
    own; this holds the cycle's first write (the head) and sends it with the next one (the body) as one. A head
    with nothing after it in the same turn of the event loop (an empty body, 100 Continue, a streamed answer)
    goes out at the end of that turn. Everything else is the real transport's."""

    def __init__(self, transport: asyncio.Transport, loop: asyncio.AbstractEventLoop) -> None:
        self._transport = transport
        self._loop = loop
        self._held: bytes | None = None
        self._first = True

    def write(self, data: bytes) -> None:
        if self._first and data:
            self._first = False
            self._held = bytes(data)
            self._loop.call_soon(self.flush)
            return
        if self._held is not None:
            data, self._held = self._held + data, None
        if data:
            self._transport.write(data)

    def flush(self) -> None:
        if self._held is not None:
            data, self._held = self._held, None
            if not self._transport.is_closing():
                self._transport.write(data)

    def close(self) -> None:
        self.flush()
        self._transport.close()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._transport, name)


class GuardedProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol with a head timeout, a connection bound, a head size bound and JSON protocol
    errors. httptools (llhttp, in C) rather than h11: every request and every answer of a merged call passes
    through the one event loop, and h11 parses and writes in pure Python (`python -m bench.deadline` reports
    the loop's CPU per request)."""

    header_timeout_s = 10.0
    max_connections = 1000
    max_header_bytes = 16 * 1024
    min_body_rate = 1024.0

    # Per server (a fresh class per `guarded_protocol`): the connections that may be closed to make room, oldest
    # first (idle, still sending a head, or still sending a body: every one that has not sent a request in full),
    # those of the probe reserve apart, and how many connections hold reserve places.
    _waiting: OrderedDict[GuardedProtocol, None] = OrderedDict()
    _waiting_reserve: OrderedDict[GuardedProtocol, None] = OrderedDict()
    _reserve_count = 0

    def _mark_waiting(self) -> None:
        """From now on this connection waits (its place in the eviction order: last)."""
        queue = type(self)._waiting_reserve if self._probe_only else type(self)._waiting
        queue.pop(self, None)
        queue[self] = None

    def _unmark_waiting(self) -> None:
        type(self)._waiting.pop(self, None)
        type(self)._waiting_reserve.pop(self, None)

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        self._head_timer: asyncio.TimerHandle | None = None
        # Bytes of the head now arriving (0 between requests), and whether one has begun and not completed.
        self._head_bytes = 0
        self._in_head = False
        # In the read being parsed: heads completed, and body bytes since the last of them.
        self._heads_read = 0
        self._body_since_head = 0
        # When the data now being parsed was read, and when the request now parsed began (its first bytes).
        self._turns: TurnClockSelector | None = getattr(self.loop, "turns", None)
        self._read_at = self._readable_since()
        self._begun_at = self._read_at
        self._refused = False
        # When this connection started waiting for a request (None while one is in progress).
        self.waiting_since: float | None = time.monotonic()
        # While a request's body is arriving: when its head completed (loop time), its bytes so far and the
        # timer that checks the body keeps up --min-body-rate.
        self._body_since: float | None = None
        self._body_bytes = 0
        self._body_timer: asyncio.TimerHandle | None = None
        # Admitted into the probe reserve (every connection busy, none to evict): health probes only.
        self._probe_only = False
        self._not_a_probe = False
        super().connection_made(transport)
        if not self._admitted():
            self._refused = True
            _noisy(
                "refused",
                logging.WARNING,
                f"refusing connections: {self.max_connections} are busy with requests",
            )
            transport.write(
                _raw_json_response(
                    503,
                    "Service Unavailable",
                    f"the server has {self.max_connections} connections busy with requests; retry shortly",
                    "retry-after: 1\r\n",
                )
            )
            transport.close()
            return
        self._arm_head_timer()

    def _admitted(self) -> bool:
        """Room for this new connection: under the bound, or made by closing one that waits (`_evict_oldest`), or
        else a place in the probe reserve (health probes only; when that is full too, made by closing a reserve
        connection that has not sent its probe yet). False: every connection is busy with a request."""
        cls = type(self)
        if len(self.connections) - cls._reserve_count <= self.max_connections or self._evict_oldest(
            cls._waiting
        ):
            self._mark_waiting()
            return True
        if cls._reserve_count < PROBE_RESERVE or self._evict_oldest(cls._waiting_reserve):
            self._probe_only = True
            cls._reserve_count += 1
            self._mark_waiting()
            return True
        return False

    def _evict_oldest(self, queue: OrderedDict[GuardedProtocol, None]) -> bool:
        """Close the connection of `queue` that has waited longest without a request it sent in full, to make room
        for a new one; False when there is none."""
        while queue:
            oldest, _ = queue.popitem(last=False)
            if oldest is self or oldest.transport is None:
                continue
            if oldest.transport.is_closing():
                return True  # on its way out already: its place is the room
            _noisy(
                "evict",
                logging.WARNING,
                f"{self.max_connections} connections open: closing the one that has waited longest without a "
                "complete request",
            )
            oldest.close_waiting()
            return True
        return False

    def close_waiting(self) -> None:
        """Close a connection that has no request in full (answering 408 if it sent part of a head or body)."""
        self._cancel_head_timer()
        if self.transport.is_closing():
            return
        if self._body_since is not None:
            self._close_body(
                f"the request body did not arrive in time: the server has {self.max_connections} connections open "
                "and closed the one that had waited longest"
            )
            return
        if self._head_bytes:
            self.transport.write(
                _raw_json_response(
                    408,
                    "Request Timeout",
                    f"the request line and headers did not arrive within {self.header_timeout_s:g} s",
                )
            )
        self.transport.close()

    def _close_body(self, message: str) -> None:
        """Answer a request whose body is still arriving with 408 and close its connection; the app, waiting on
        the body, sees the disconnect, and the metrics count the 408."""
        self._cancel_body_timer()
        self._body_since = None
        if self.cycle is not None:
            self.cycle.scope[CLOSED_STATUS_KEY] = 408  # type: ignore[index]
        self.transport.write(_raw_json_response(408, "Request Timeout", message))
        self.transport.close()

    def _arm_body_timer(self) -> None:
        """Check the body again when, with nothing more arriving, it would fall below --min-body-rate."""
        self._cancel_body_timer()
        if not self.min_body_rate or self._body_since is None:
            return
        due = self._body_since + BODY_GRACE_S + self._body_bytes / self.min_body_rate
        self._body_timer = self.loop.call_at(max(due, self.loop.time()) + 0.001, self._check_body_rate)

    def _cancel_body_timer(self) -> None:
        if self._body_timer is not None:
            self._body_timer.cancel()
            self._body_timer = None

    def _check_body_rate(self) -> None:
        self._body_timer = None
        if self._body_since is None or self.transport.is_closing():
            return
        elapsed = self.loop.time() - self._body_since
        if self._body_bytes < self.min_body_rate * (elapsed - BODY_GRACE_S):
            _noisy(
                "slow-body",
                logging.WARNING,
                f"closing a connection whose request body arrives at under {self.min_body_rate:g} bytes/s",
            )
            self._close_body(
                f"the request body arrived at {self._body_bytes / elapsed:.0f} bytes/s, under the "
                f"{self.min_body_rate:g} bytes/s the server needs (--min-body-rate); send it at once"
            )
            return
        self._arm_body_timer()

    def data_received(self, data: bytes) -> None:
        if self._refused or self.parser is None:
            return
        self._read_at = self._readable_since()
        carried = self._head_bytes if self._in_head else 0
        self._heads_read = 0
        self._body_since_head = 0
        super().data_received(data)
        if self.transport.is_closing():
            return
        if self._in_head:
            # The head now arriving is incomplete (the parser keeps a header it has not finished): its bytes so
            # far are what came after the last head this read completed, less that request's body, or else the
            # whole read on top of what earlier reads carried. Counting the whole read when it also held
            # complete requests turned deep pipelining into a false 400.
            if self._heads_read:
                tail = len(data) - (data.rfind(b"\r\n\r\n") + 4) - self._body_since_head
                self._head_bytes = max(tail, 0)
            else:
                self._head_bytes = carried + len(data)
            if self._head_bytes > self.max_header_bytes:
                self.send_400_response("head too large")
                return
        else:
            self._head_bytes = 0
        if self.cycle is not None and not self.cycle.response_complete:
            # A request is in progress: its body has its own deadline (BodyLimitMiddleware).
            self.waiting_since = None
            self._cancel_head_timer()
        elif self._head_timer is None:
            self._arm_head_timer()

    def _readable_since(self) -> float:
        return time.monotonic() if self._turns is None else self._turns.ready_since

    def on_message_begin(self) -> None:
        super().on_message_begin()
        self._in_head = True
        self._head_size = 0
        self._begun_at = self._read_at

    def on_url(self, url: bytes) -> None:
        self._count_head(len(url))
        super().on_url(url)

    def on_header(self, name: bytes, value: bytes) -> None:
        self._count_head(len(name) + len(value) + 4)
        super().on_header(name, value)

    def _count_head(self, size: int) -> None:
        # A complete head over the bound (with a body in the same read, the bytes read do not tell).
        self._head_size += size
        if self._head_size > self.max_header_bytes:
            raise httptools.HttpParserError("head too large")

    def on_body(self, body: bytes) -> None:
        self._body_since_head += len(body)
        self._body_bytes += len(body)
        super().on_body(body)

    def on_headers_complete(self) -> None:
        self._in_head = False
        self._heads_read += 1
        self._body_since_head = 0
        if self._probe_only:
            path = (self.url or b"").split(b"?", 1)[0].decode("latin-1")
            if self.parser.get_method() != b"GET" or path not in PROBE_PATHS:
                self._not_a_probe = True
                raise httptools.HttpParserError("not a probe")
        # Until the message completes, its body is arriving (no body: it completes in this same read); it waits,
        # for eviction, from now.
        self._body_since = self.loop.time()
        self._body_bytes = 0
        self._arm_body_timer()
        self._mark_waiting()
        cycle = self.cycle
        super().on_headers_complete()
        if self.cycle is not None and self.cycle is not cycle:
            # The handler runs as a task later, so the scope has the mark before it reads it; the answer's head
            # goes out with its body.
            self.cycle.scope[RECEIVED_KEY] = self._begun_at  # type: ignore[index]
            self.cycle.transport = _HeadWithBody(self.transport, self.loop)  # type: ignore[assignment]

    def shutdown(self) -> None:
        if self.cycle is not None and isinstance(self.cycle.transport, _HeadWithBody):
            self.cycle.transport.flush()  # an answer completed in this turn is sent before the close
        super().shutdown()

    def on_message_complete(self) -> None:
        # Sent in full: it is served, never evicted, until its answer is complete.
        self._body_since = None
        self._cancel_body_timer()
        self._unmark_waiting()
        super().on_message_complete()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing() and (self.cycle is None or self.cycle.response_complete):
            # Idle on a keep-alive connection: uvicorn's keep-alive timer runs; a new head starts the head timer.
            self.waiting_since = time.monotonic()
            self._head_bytes = 0
            self._mark_waiting()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_head_timer()
        self._cancel_body_timer()
        self._unmark_waiting()
        if self._probe_only:
            self._probe_only = False
            type(self)._reserve_count -= 1
        super().connection_lost(exc)

    def _arm_head_timer(self) -> None:
        self._cancel_head_timer()
        self._head_timer = self.loop.call_later(self.header_timeout_s, self._head_timeout)

    def _cancel_head_timer(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _head_timeout(self) -> None:
        self._head_timer = None
        if self.cycle is not None and not self.cycle.response_complete:
            return
        if self.waiting_since is not None and self._head_bytes == 0 and self.cycle is not None:
            # Idle after a response: uvicorn's keep-alive timer owns this case.
            return
        self.close_waiting()

    def send_400_response(self, msg: str) -> None:
        self._cancel_head_timer()
        if self._not_a_probe:
            self.transport.write(
                _raw_json_response(
                    503,
                    "Service Unavailable",
                    f"the server has {self.max_connections} connections busy with requests; retry shortly (its "
                    "reserve takes health probes only)",
                    "retry-after: 1\r\n",
                )
            )
            self.transport.close()
            return
        self.transport.write(
            _raw_json_response(
                400,
                "Bad Request",
                "the request is not valid HTTP/1.1 (malformed request line or headers, or a head over "
                f"{self.max_header_bytes} bytes)",
            )
        )
        self.transport.close()


def guarded_protocol(settings: ServiceSettings) -> type[GuardedProtocol]:
    return type(
        "ServiceHttpProtocol",
        (GuardedProtocol,),
        {
            "header_timeout_s": settings.header_timeout_s,
            "max_connections": settings.max_connections,
            "max_header_bytes": settings.max_header_bytes,
            "min_body_rate": settings.min_body_rate,
            "_waiting": OrderedDict(),
            "_waiting_reserve": OrderedDict(),
            "_reserve_count": 0,
        },
    )


def connection_limit(wanted: int) -> int:
    """The connection bound the process's file-descriptor limit allows (raising the soft limit if need be)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    need = wanted + _FD_RESERVE
    if soft != resource.RLIM_INFINITY and soft < need:
        target = need if hard == resource.RLIM_INFINITY else min(need, hard)
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
            soft = target
        except (ValueError, OSError):
            pass
    if soft != resource.RLIM_INFINITY and soft < need:
        allowed = max(soft - _FD_RESERVE, 8)
        logger.warning(
            "the file-descriptor limit (%d) allows %d connections, not the %d of --max-connections",
            soft,
            allowed,
            wanted,
        )
        return allowed
    return wanted


def server_config(app: FastAPI, settings: ServiceSettings, **overrides: Any) -> uvicorn.Config:
    """uvicorn's settings for the service: asyncio on the turn-timing loop and the guarded httptools protocol
    (the same with or without uvloop installed), the keep-alive and head limits, and a graceful-shutdown timeout
    that never cuts a request short before the drain deadline has answered it (the lifespan drain owns it)."""
    settings = settings.model_copy(update={"max_connections": connection_limit(settings.max_connections)})
    values: dict[str, Any] = {
        "host": settings.host,
        "port": settings.port,
        "log_level": settings.log_level,
        "access_log": settings.access_log,
        "loop": "service.server:TurnClockLoop",
        "http": guarded_protocol(settings),
        "timeout_keep_alive": max(int(round(settings.keep_alive_s)), 1),
        "timeout_graceful_shutdown": int(settings.drain_timeout_s) + 2,
        "server_header": False,
        **overrides,
    }
    return uvicorn.Config(app, **values)


def _loop_exception_handler(loop: asyncio.AbstractEventLoop, context: dict[str, Any]) -> None:
    message = str(context.get("message", ""))
    if "socket.accept() out of system resource" in message:
        exc = context.get("exception")
        _noisy(
            "accept",
            logging.ERROR,
            f"cannot accept connections: {exc}; lower --max-connections or raise the file-descriptor limit",
        )
        return
    loop.default_exception_handler(context)


class Probes(Protocol):
    def start(self) -> None: ...

    def stop(self) -> None: ...


class Server(uvicorn.Server):
    """uvicorn's server; SIGTERM/SIGINT also closes intake at once (readiness, Zenoh, the batcher's drain
    deadline), off the signal handler, which must not take locks."""

    def __init__(self, config: uvicorn.Config, freeze_gc: bool = False, probes: Probes | None = None) -> None:
        """`probes`: the health probes' own listener (`service.probes.ProbeListener`, --health-port), started once
        the app has started and stopped with the server."""
        super().__init__(config)
        self.freeze_gc = freeze_gc
        self.probes = probes
        logging.getLogger("uvicorn.error").addFilter(_RateLimitFilter())

    async def startup(self, sockets: list | None = None) -> None:
        asyncio.get_running_loop().set_exception_handler(_loop_exception_handler)
        await super().startup(sockets)
        if self.probes is not None and self.started:
            self.probes.start()
        if self.freeze_gc:
            # What startup built (the model, the app, the imported libraries: ~5x10^4 objects) lives as long as
            # the process. Left tracked, every full collection walks it holding the GIL: 15-50 ms pauses of the
            # event loop and the sampler mid-request. Frozen, a full collection walks only what came later. Only
            # for a process that is the service alone (`irvs-service`): frozen cycles are never collected.
            gc.collect()
            gc.freeze()

    async def shutdown(self, sockets: list | None = None) -> None:
        try:
            await super().shutdown(sockets)
        finally:
            if self.probes is not None:
                self.probes.stop()

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        if not self.should_exit:
            threading.Thread(target=request_stop, args=(self.config.app,), daemon=True).start()
        super().handle_exit(sig, frame)
