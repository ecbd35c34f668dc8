"""An answer's head goes out with its body in one write (`service.server._HeadWithBody`), and nothing is lost
or reordered for the answers that write differently: pipelined requests, 100 Continue, connection: close."""

from __future__ import annotations

import asyncio
import json
import socket

from service.server import _HeadWithBody


class RecordingTransport:
    """Stands in for the socket's asyncio transport: records what would be sent, in order."""

    def __init__(self) -> None:
        self.writes: list[bytes] = []
        self.closed = False

    def write(self, data: bytes) -> None:
        assert not self.closed, "a write after close"
        self.writes.append(bytes(data))

    def is_closing(self) -> bool:
        return self.closed

    def close(self) -> None:
        self.closed = True

    def get_extra_info(self, name: str) -> str:
        return f"extra {name}"


async def _turn() -> None:
    """Let the event loop run the callbacks scheduled so far."""
    await asyncio.sleep(0)


def test_the_head_waits_for_the_body_and_goes_out_with_it():
    async def run() -> RecordingTransport:
        real = RecordingTransport()
        held = _HeadWithBody(real, asyncio.get_running_loop())  # type: ignore[arg-type]
        held.write(b"HEAD")
        assert real.writes == []
        held.write(b"BODY")
        held.write(b"")
        held.write(b"MORE")
        await _turn()
        assert held.get_extra_info("peername") == "extra peername"
        return real

    assert asyncio.run(run()).writes == [b"HEADBODY", b"MORE"]


def test_a_head_alone_goes_out_at_the_end_of_the_turn_and_before_a_close():
    async def run() -> tuple[RecordingTransport, RecordingTransport]:
        loop = asyncio.get_running_loop()
        alone, closing = RecordingTransport(), RecordingTransport()
        first = _HeadWithBody(alone, loop)  # type: ignore[arg-type]
        first.write(b"HTTP/1.1 204 No Content\r\n\r\n")
        await _turn()
        second = _HeadWithBody(closing, loop)  # type: ignore[arg-type]
        second.write(b"HEAD")
        second.close()
        await _turn()
        return alone, closing

    alone, closing = asyncio.run(run())
    assert alone.writes == [b"HTTP/1.1 204 No Content\r\n\r\n"]
    assert closing.writes == [b"HEAD"] and closing.closed


def _read_answers(sock: socket.socket, count: int) -> list[tuple[int, bytes]]:
    """`count` HTTP/1.1 answers with content-length off a blocking socket."""
    buffer = b""
    answers = []
    while len(answers) < count:
        while b"\r\n\r\n" not in buffer:
            chunk = sock.recv(65536)
            assert chunk, f"connection closed after {len(answers)} answers"
            buffer += chunk
        head, buffer = buffer.split(b"\r\n\r\n", 1)
        lines = head.decode("latin-1").split("\r\n")
        status = int(lines[0].split()[1])
        if status == 100:
            answers.append((status, b""))
            continue
        length = int(
            next(v for k, v in (line.split(":", 1) for line in lines[1:]) if k.lower() == "content-length")
        )
        while len(buffer) < length:
            chunk = sock.recv(65536)
            assert chunk, "connection closed inside a body"
            buffer += chunk
        answers.append((status, buffer[:length]))
        buffer = buffer[length:]
    return answers


def _request(port: int, body: dict, extra: str = "") -> bytes:
    data = json.dumps(body).encode()
    head = (
        f"POST /act HTTP/1.1\r\nhost: 127.0.0.1:{port}\r\ncontent-type: application/json\r\n"
        f"content-length: {len(data)}\r\n{extra}\r\n"
    )
    return head.encode() + data


def test_pipelined_continue_and_closing_answers_arrive_whole_and_in_order(irvs_server):
    port = int(irvs_server.url.rsplit(":", 1)[1])
    with socket.create_connection(("127.0.0.1", port), timeout=120) as sock:
        # Three requests in one send (pipelined): three answers, in order, each whole.
        sock.sendall(b"".join(_request(port, {"observations": [[0.1, 0.2]], "id": str(i)}) for i in range(3)))
        answers = _read_answers(sock, 3)
        assert [status for status, _ in answers] == [200, 200, 200]
        assert [json.loads(body)["id"] for _, body in answers] == ["0", "1", "2"]
        # Expect: 100-continue: the interim answer, then the answer once the body is sent.
        request = _request(port, {"observations": [[0.1, 0.2]], "id": "late"}, "expect: 100-continue\r\n")
        head, body = request.split(b"\r\n\r\n", 1)
        sock.sendall(head + b"\r\n\r\n")
        assert _read_answers(sock, 1) == [(100, b"")]
        sock.sendall(body)
        ((status, answer),) = _read_answers(sock, 1)
        assert status == 200 and json.loads(answer)["id"] == "late"
        # connection: close: the whole answer, then the server closes.
        sock.sendall(_request(port, {"observations": [[0.1, 0.2]], "id": "last"}, "connection: close\r\n"))
        ((status, answer),) = _read_answers(sock, 1)
        assert status == 200 and json.loads(answer)["id"] == "last"
        assert sock.recv(1) == b""
