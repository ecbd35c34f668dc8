"""`irvs-service --model PATH ...`: serve an exported model; `irvs-service inspect model.onnx` checks and describes
one. Every serving flag has an IRVS_* environment twin (flags win).

Exit codes: 0 served and stopped with every accepted request served (or inspect succeeded); 1 could not start
serving (HTTP or Zenoh port in use, Zenoh failed to open); 2 usage or model error (no --model, a missing,
unreadable or invalid model file, a bad flag value); 3 stopped, but accepted requests were answered 503 at the
drain deadline (their count is printed).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import socket
import sys
from typing import NoReturn

SUBCOMMANDS = {"inspect": "check a model file against the contract and print its card and graph signature"}

EXIT_CODES = (
    "exit codes: 0 stopped with every accepted request served; 1 could not start serving (a port in use, Zenoh "
    "failed to open); 2 usage or model error (no --model, a missing or invalid model file, a bad value); 3 "
    "stopped, but accepted requests were answered 503 at the drain deadline"
)
EXIT_OK, EXIT_START, EXIT_USAGE, EXIT_DROPPED = 0, 1, 2, 3


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="irvs-service",
        description="Serve an ONNX policy exported by `trainer export` over HTTP (POST /act, KServe v2) and "
        "Zenoh. Every flag has an environment twin: --max-batch is IRVS_MAX_BATCH, and so on. Subcommands: "
        + "; ".join(f"{name}: {text}" for name, text in SUBCOMMANDS.items()),
        epilog=EXIT_CODES,
    )
    add = parser.add_argument
    add("--model", help="ONNX file written by `trainer export` (IRVS_MODEL)")
    add("--name", help="served model name in URLs and Zenoh keys (default: the file's stem)")
    add("--host", help="HTTP bind address (default 127.0.0.1)")
    add("--port", type=int, help="HTTP port (default 8000)")
    add(
        "--zenoh-listen",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint to listen on, e.g. "
        "tcp/0.0.0.0:7447 (repeatable; IRVS_ZENOH_LISTEN takes a comma-separated list)",
    )
    add(
        "--zenoh-connect",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint (router or peer) to connect to (repeatable)",
    )
    add(
        "--zenoh-config",
        metavar="FILE",
        help="a Zenoh config file (JSON5) the settings here are applied on: ACL rules (access_control), TLS "
        "(transport/link/tls), anything Zenoh configures",
    )
    add(
        "--zenoh-users-file",
        metavar="FILE",
        help="peers allowed to connect, one 'user:password' line each (Zenoh user/password authentication)",
    )
    add(
        "--zenoh-user", metavar="USER", help="the user this service logs in as (to a router that requires it)"
    )
    add("--zenoh-password", metavar="PASSWORD", help="its password (better: IRVS_ZENOH_PASSWORD)")
    add("--zenoh-tls-cert", metavar="FILE", help="TLS certificate for tls/ listen endpoints")
    add("--zenoh-tls-key", metavar="FILE", help="its private key")
    add("--zenoh-tls-ca", metavar="FILE", help="CA certificate peers' certificates are checked against")
    add(
        "--zenoh-require-login",
        action="store_const",
        const=True,
        help="with --api-key and no --zenoh-users-file: Zenoh peers log in as user 'irvs' with the API key as "
        "password (the image sets IRVS_ZENOH_REQUIRE_LOGIN=1)",
    )
    add(
        "--zenoh",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="serve Zenoh as well as HTTP (default); --no-zenoh serves HTTP only (IRVS_NO_ZENOH=1), and --zenoh "
        "overrides that environment setting",
    )
    add("--max-batch", type=int, metavar="ROWS", help="most observation rows per sampler call (default 64)")
    add(
        "--max-delay-ms",
        type=float,
        metavar="MS",
        help="how long a batch waits for more requests (default 2)",
    )
    add(
        "--deadline-window",
        type=float,
        metavar="FRACTION",
        help="a request with deadline_ms waits up to this fraction of its time left for others to join its "
        "sampler call, when traffic suggests company (default 0.25; 0: --max-delay-ms only)",
    )
    add(
        "--queue-limit", type=int, metavar="N", help="waiting requests before 503 + Retry-After (default 256)"
    )
    add("--api-key", metavar="KEY", help="require `Authorization: Bearer KEY` (health probes excepted)")
    add(
        "--threads",
        type=int,
        metavar="N",
        help="cores the sampler may use: ONNX Runtime intra-op threads for small blocks, concurrent row tiles "
        "for large ones (default: the CPUs this process may run on, capped by a cgroup CPU quota such as docker --cpus)",
    )
    add(
        "--precision",
        choices=["fp32", "bf16", "int8", "auto"],
        help="arithmetic of the energy graph: fp32 (ONNX Runtime), bf16 (OpenVINO on a CPU with AMX or "
        "AVX512_BF16), int8 (quantised), or auto: fp32 and every precision the model card validated that this "
        "machine runs are timed at load and the fastest measured is served (default auto; fp32 when the card "
        "validates none). The log says what was chosen and each timing",
    )
    add(
        "--device",
        choices=["auto", "cpu", "cuda"],
        help="where the energy graph runs: cpu, cuda (an NVIDIA GPU through ONNX Runtime's CUDA execution "
        "provider, TensorRT first where present; needs pip install 'irvs[gpu]'), or auto: cuda when ONNX Runtime "
        "offers it, else cpu (default auto; the log says which and why)",
    )
    add("--max-body-bytes", type=int, metavar="BYTES", help="largest request body (default 4 MiB)")
    add(
        "--max-work-gflop",
        type=float,
        metavar="GFLOP",
        help="largest sampling work one request may ask for: rows x chains x (steps + 1) x FLOPs per chain-step "
        "(from the card's net size); past it 422 (default 5000)",
    )
    add(
        "--drain-timeout-s",
        type=float,
        metavar="S",
        help="the one shutdown deadline: on SIGTERM everything accepted is served, or answered 503 once this "
        "many seconds have passed; keep it below the orchestrator's grace period (default 30)",
    )
    add(
        "--max-queue-wait-s",
        type=float,
        metavar="S",
        help="/readyz answers 503 while the queue's estimated wait exceeds this (default 10)",
    )
    add(
        "--session-mb",
        type=float,
        metavar="MB",
        help="memory for warm-start chains of client sessions (requests with a session id); past it the least "
        "recently used sessions are forgotten; 0 turns warm starts off (default 64)",
    )
    add(
        "--session-ttl-s",
        type=float,
        metavar="S",
        help="a session's chains are forgotten this long after its last request (default 60)",
    )
    add(
        "--session-keep",
        type=float,
        metavar="FRACTION",
        help="fraction of a warm request's chains that start from its session's best chains; the rest start "
        "uniform (default 0.5)",
    )
    add(
        "--ood-quantile",
        type=float,
        metavar="LEVEL",
        help="flag an answer's row out of distribution (`ood`) when its chosen action's energy lies beyond this "
        "quantile of the training energies the model card records (0.9, 0.95, 0.975, 0.99, 0.995, 0.999, ...; "
        "0: off; default 0.99)",
    )
    add("--header-timeout-s", type=float, metavar="S", help="time to send the request head (default 10)")
    add("--body-timeout-s", type=float, metavar="S", help="time to send the request body (default 30)")
    add(
        "--keep-alive-s",
        type=float,
        metavar="S",
        help="idle time before a keep-alive connection closes (default 5)",
    )
    add(
        "--max-connections",
        type=int,
        metavar="N",
        help="open HTTP connections; past it the longest-idle one is closed, or the new one refused with 503 "
        "(default 1000)",
    )
    add("--log-level", choices=["critical", "error", "warning", "info", "debug"], help="default info")
    return parser


def _settings(args: argparse.Namespace):
    from pydantic import ValidationError

    from service.settings import ServiceSettings

    given = {k: v for k, v in vars(args).items() if v is not None}
    if "zenoh" in given:
        given["no_zenoh"] = not given.pop("zenoh")
    try:
        return ServiceSettings(**given)
    except ValidationError as exc:
        first = exc.errors()[0]
        field = ".".join(str(p) for p in first["loc"]) or "settings"
        message = str(first["msg"]).removeprefix("Value error, ")
        if first["type"] == "missing" and field == "model":
            message = "a model is required: pass --model PATH or set IRVS_MODEL"
            raise UsageError(message) from None
        raise UsageError(f"--{field.replace('_', '-')}: {message}") from None


class UsageError(Exception):
    pass


def _error(message: str, code: int) -> int:
    print(f"irvs-service: error: {message}", file=sys.stderr)
    return code


def _bind(host: str, port: int) -> socket.socket:
    """The HTTP listening socket, bound before anything else starts, so a busy port is one line."""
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
        raise OSError(
            f"cannot listen for HTTP on {host}:{port} ({exc.strerror}); is another irvs-service running there? "
            "Pass --port or stop it"
        ) from None
    sock.listen(2048)
    sock.set_inheritable(True)
    return sock


def serve(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    try:
        settings = _settings(args)
    except UsageError as exc:
        return _error(str(exc), EXIT_USAGE)
    logging.basicConfig(
        level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )

    from service.app import create_app
    from service.backends import DeviceUnavailable
    from service.model import ModelContractError, load_model
    from service.server import Server, server_config

    # Check the model before any port opens: a bad file exits 2 with one sentence.
    try:
        model = load_model(
            settings.model, threads=settings.threads, precision=settings.precision, device=settings.device
        )
    except (ModelContractError, DeviceUnavailable) as exc:
        return _error(str(exc), EXIT_USAGE)
    try:
        sock = _bind(settings.host, settings.port)
    except OSError as exc:
        return _error(str(exc), EXIT_START)
    session = None
    if not settings.no_zenoh:
        from service.zenoh_channel import ZenohStartError, open_session

        try:
            session = open_session(settings)
        except ZenohStartError as exc:
            sock.close()
            return _error(str(exc), EXIT_START)
    app = create_app(settings, model, zenoh_session=session)
    server = Server(server_config(app, settings), freeze_gc=True)
    # uvicorn re-raises the signal it stopped on once it has shut down; the exit code is ours to give.
    signal.signal(signal.SIGTERM, lambda *_: None)
    signal.signal(signal.SIGINT, lambda *_: None)
    server.run(sockets=[sock])
    if not server.started:
        return EXIT_START
    dropped = getattr(app.state, "dropped", 0)
    if dropped:
        _error(
            f"{dropped} accepted requests were answered 503 at the drain deadline "
            f"({settings.drain_timeout_s:g} s) instead of served",
            EXIT_DROPPED,
        )
    _exit_now(EXIT_DROPPED if dropped else EXIT_OK)


def _exit_now(code: int) -> NoReturn:
    """Exit once the drain has answered every accepted request, without the interpreter's teardown: the batcher's
    worker may still be inside one Langevin step of a sampler call nobody waits for (a step of a large admitted
    request can take many seconds), and tearing ONNX Runtime down under it waits for that step, then aborts.
    Logs and standard streams are flushed first; nothing else is left to do."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):  # a closed pipe: nothing more can be said
            stream.flush()
    os._exit(code)


# Flags of the serving parser that take a value (so a token after one is not a subcommand).
def _valued_flags() -> set[str]:
    parser = build_parser()
    return {
        opt
        for action in parser._actions
        if action.nargs != 0 and action.option_strings
        for opt in action.option_strings
    }


def _subcommand(argv: list[str]) -> int | None:
    """Index of a subcommand token anywhere in argv (not the value of a flag), else None."""
    valued = _valued_flags()
    skip = False
    for i, token in enumerate(argv):
        if skip:
            skip = False
            continue
        if token in SUBCOMMANDS:
            return i
        if token in valued:
            skip = True
    return None


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    where = _subcommand(argv)
    if where is not None:
        from service.inspect import main_inspect

        return main_inspect(argv[:where] + argv[where + 1 :])
    return serve(argv)


if __name__ == "__main__":
    raise SystemExit(main())
