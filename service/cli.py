"""`irvs-service --model PATH ...`: serve an exported model; `irvs-service inspect model.onnx` checks and describes
one. Every serving flag has an IRVS_* environment twin (flags win)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from types import FrameType

SUBCOMMANDS = {"inspect": "check a model file against the contract and print its card and graph signature"}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="irvs-service",
        description="Serve an ONNX policy exported by `trainer export` over HTTP (POST /act, KServe v2) and "
        "Zenoh. Every flag has an environment twin: --max-batch is IRVS_MAX_BATCH, and so on. Subcommands: "
        + "; ".join(f"{name}: {text}" for name, text in SUBCOMMANDS.items()),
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
    add("--no-zenoh", action="store_const", const=True, help="serve HTTP only")
    add("--max-batch", type=int, metavar="ROWS", help="most observation rows per sampler call (default 64)")
    add(
        "--max-delay-ms",
        type=float,
        metavar="MS",
        help="how long a batch waits for more requests (default 2)",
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
    add("--max-body-bytes", type=int, metavar="BYTES", help="largest request body (default 4 MiB)")
    add("--log-level", choices=["critical", "error", "warning", "info", "debug"], help="default info")
    return parser


def _settings(args: argparse.Namespace):
    from pydantic import ValidationError

    from service.settings import ServiceSettings

    given = {k: v for k, v in vars(args).items() if v is not None}
    try:
        return ServiceSettings(**given)
    except ValidationError as exc:
        first = exc.errors()[0]
        field = ".".join(str(p) for p in first["loc"]) or "settings"
        message = str(first["msg"]).removeprefix("Value error, ")
        if first["type"] == "missing" and field == "model":
            message = "a model is required: pass --model PATH or set IRVS_MODEL"
            raise SystemExit(f"irvs-service: error: {message}") from None
        raise SystemExit(f"irvs-service: error: {field.replace('_', '-')}: {message}") from None


def serve(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    settings = _settings(args)
    logging.basicConfig(
        level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )

    import uvicorn

    from service.app import create_app, request_stop
    from service.model import ModelContractError, load_model

    # Check the model before any port opens: a bad file exits non-zero with one sentence.
    try:
        model = load_model(settings.model, threads=settings.threads)
    except ModelContractError as exc:
        print(f"irvs-service: error: {exc}", file=sys.stderr)
        return 2
    app = create_app(settings, model)

    class Server(uvicorn.Server):
        def handle_exit(self, sig: int, frame: FrameType | None) -> None:
            if not self.should_exit:
                # Close intake (readiness, Zenoh) at once; off the signal handler, which must not take locks.
                threading.Thread(target=request_stop, args=(app,), daemon=True).start()
            super().handle_exit(sig, frame)

    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        timeout_graceful_shutdown=int(settings.drain_timeout_s),
    )
    server = Server(config)
    # uvicorn re-raises the signal it shut down on; a SIGTERM-initiated drain is a clean exit.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    server.run()
    return 0 if server.started else 1


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "inspect":
        from service.inspect import main_inspect

        return main_inspect(argv[1:])
    return serve(argv)


if __name__ == "__main__":
    raise SystemExit(main())
