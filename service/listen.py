"""Listening TCP sockets, bound before anything else starts, so a taken port is one sentence and not a traceback."""

from __future__ import annotations

import socket


def listen_tcp(host: str, port: int, *, backlog: int, busy: str) -> socket.socket:
    """A socket listening on (host, port); OSError "cannot listen for {busy}" in one sentence when it is taken
    (`busy` names what listens and what to do, e.g. "HTTP on H:P (...); pass --port")."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    # The protocol named: asyncio turns Nagle off (TCP_NODELAY) only on connections whose socket says IPPROTO_TCP,
    # and without it a keep-alive answer's body (a second write after the head) waits ~40 ms for the client's
    # delayed ACK.
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise OSError(busy.format(host=host, port=port, reason=exc.strerror)) from None
    sock.listen(backlog)
    return sock
