"""The deadline clock's loop: a request read after a busy turn counts from that turn, one read by an idle loop
from when it came."""

from __future__ import annotations

import socket
import threading
import time

from service.server import TurnClockLoop


def _ready_since_of_a_read(busy_s: float, idle_s: float) -> tuple[float, float, float]:
    """(when the bytes were sent, the loop's `ready_since` in the turn that read them, when they were read).

    The bytes are sent from the loop itself at the start of a turn that then stays busy for `busy_s`, or, with
    `idle_s`, from another thread while the loop waits idle."""
    loop = TurnClockLoop()
    reader, writer = socket.socketpair()
    reader.setblocking(False)
    marks: dict[str, float] = {}

    def on_readable() -> None:
        marks["ready_since"], marks["read"] = loop.turns.ready_since, time.monotonic()
        reader.recv(64)
        loop.stop()

    def send_then_stay_busy() -> None:
        marks["sent"] = time.monotonic()
        writer.send(b"x")
        end = time.monotonic() + busy_s
        while time.monotonic() < end:
            pass

    def send_later() -> None:
        time.sleep(idle_s)
        marks["sent"] = time.monotonic()
        writer.send(b"x")

    try:
        loop.add_reader(reader.fileno(), on_readable)
        if idle_s:
            threading.Thread(target=send_later, daemon=True).start()
        else:
            loop.call_soon(send_then_stay_busy)
        loop.run_forever()
    finally:
        loop.close()
        reader.close()
        writer.close()
    return marks["sent"], marks["ready_since"], marks["read"]


def test_bytes_that_arrive_while_the_loop_is_busy_count_from_before_they_came() -> None:
    sent, ready_since, read = _ready_since_of_a_read(busy_s=0.05, idle_s=0.0)
    assert read - sent >= 0.05  # they sat unread through the busy turn
    assert ready_since <= sent


def test_bytes_that_wake_an_idle_loop_count_from_when_they_came() -> None:
    sent, ready_since, read = _ready_since_of_a_read(busy_s=0.0, idle_s=0.2)
    # Not from when the loop began to wait (0.2 s before): no earlier than just before they were sent.
    assert ready_since >= sent - 0.0005
    assert ready_since <= read
