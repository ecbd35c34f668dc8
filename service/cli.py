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
import types
import typing
from typing import Annotated, Any, Literal, NoReturn

from pydantic import ValidationError
from pydantic.fields import FieldInfo

from service.app import create_app
from service.backends import DeviceUnavailable
from service.inspect import main_inspect
from service.listen import listen_tcp
from service.model import ModelContractError, load_model
from service.probes import ProbeListener, bind_probe_port
from service.protocol.repository import scan_repository
from service.server import Server, server_config
from service.settings import ServiceSettings
from service.zenoh_channel import ZenohStartError, open_session

SUBCOMMANDS = {"inspect": "check a model file against the contract and print its card and graph signature"}

EXIT_CODES = (
    "exit codes: 0 stopped with every accepted request served; 1 could not start serving (a port in use, Zenoh "
    "failed to open); 2 usage or model error (no --model or --model-repository, a missing or invalid model file, "
    "a repository that is not a folder, a bad value); 3 "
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
    for name, field in ServiceSettings.model_fields.items():
        flags, options = setting_flag(name, field)
        parser.add_argument(*flags, **options)
    return parser


class _NegatedFlag(argparse.BooleanOptionalAction):
    """`--zenoh` / `--no-zenoh` for the setting `no_zenoh`: the `--no-` form sets it."""

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        setattr(namespace, self.dest, bool(option_string and option_string.startswith("--no-")))


def setting_flag(name: str, field: FieldInfo) -> tuple[list[str], dict[str, Any]]:
    """The flag(s) and argparse options of one ServiceSettings field: its description as the help, followed by
    its default and environment twin. Absent flags stay out of the namespace (`SUPPRESS`), so the environment
    and the field's own default apply."""
    env = f"IRVS_{name.upper()}"
    flag = "--" + name.replace("_", "-")
    kind = _value_type(field.annotation)
    extra = field.json_schema_extra if isinstance(field.json_schema_extra, dict) else {}
    options: dict[str, Any] = {"dest": name, "default": argparse.SUPPRESS}
    if "metavar" in extra:
        options["metavar"] = extra["metavar"]
    help_text = (field.description or "").replace("%", "%%")
    if kind is bool:
        # Both forms, so a flag can undo its environment twin; the help names the form in effect by default.
        positive = "--" + name.removeprefix("no_").replace("_", "-")
        negated = name.startswith("no_")
        shown = positive if field.default != negated else "--no-" + positive.removeprefix("--")
        if negated:
            help_text = f"{flag}: {help_text}"
        help_text = f"{help_text} [default: {shown}; env {env}=1]"
        action = _NegatedFlag if negated else argparse.BooleanOptionalAction
        return [positive], {**options, "action": action, "help": help_text}
    if typing.get_origin(kind) is Literal:
        options["choices"] = list(typing.get_args(kind))
    elif kind in (int, float):
        options["type"] = kind
    if typing.get_origin(kind) is list:
        options["action"] = "append"
        help_text += "; repeatable"
        env += ", a comma-separated list"
    if field.is_required():
        return [flag], {**options, "help": f"{help_text} [required: this flag or env {env}]"}
    return [flag], {**options, "help": f"{help_text} [default: {shown_default(field)}; env {env}]"}


def shown_default(field: FieldInfo) -> str:
    """A field's default as the help says it: none for None or an empty list, floats in %g form."""
    default = field.get_default(call_default_factory=True)
    if default is None or default == []:
        return "none"
    return f"{default:g}" if isinstance(default, float) else str(default)


def _value_type(annotation: Any) -> Any:
    """The type a field holds, without `| None` and `Annotated[...]`."""
    if typing.get_origin(annotation) is Annotated:
        annotation = typing.get_args(annotation)[0]
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        inner = [arg for arg in typing.get_args(annotation) if arg is not type(None)]
        annotation = inner[0]
    return annotation


def _settings(args: argparse.Namespace) -> ServiceSettings:
    given = vars(args)
    try:
        return ServiceSettings(**given)
    except ValidationError as exc:
        first = exc.errors()[0]
        field = ".".join(str(p) for p in first["loc"])
        message = str(first["msg"]).removeprefix("Value error, ")
        if not field:  # a rule across settings says which flags it is about
            raise UsageError(message) from None
        raise UsageError(f"--{field.replace('_', '-')}: {message}") from None


class UsageError(Exception):
    pass


def _error(message: str, code: int) -> int:
    print(f"irvs-service: error: {message}", file=sys.stderr)
    return code


def _bind(host: str, port: int) -> socket.socket:
    """The HTTP listening socket, bound before anything else starts, so a busy port is one line."""
    sock = listen_tcp(
        host,
        port,
        backlog=2048,
        busy="cannot listen for HTTP on {host}:{port} ({reason}); is another irvs-service running there? "
        "Pass --port or stop it",
    )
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

    # Check the model before any port opens: a bad file exits 2 with one sentence. A repository's folder is
    # checked here too; its models load in the app's startup, each failure recorded in the index.
    model = None
    try:
        if settings.model is not None:
            model = load_model(
                settings.model, threads=settings.threads, precision=settings.precision, device=settings.device
            )
        else:
            scan_repository(settings.model_repository)
    except (ModelContractError, DeviceUnavailable, ValueError) as exc:
        return _error(str(exc), EXIT_USAGE)
    try:
        sock = _bind(settings.host, settings.port)
    except OSError as exc:
        return _error(str(exc), EXIT_START)
    probe_sock = None
    if settings.health_port is not None:
        try:
            probe_sock = bind_probe_port(settings.host, settings.health_port)
        except OSError as exc:
            sock.close()
            return _error(str(exc), EXIT_START)
    session = None
    if not settings.no_zenoh:
        try:
            session = open_session(settings)
        except ZenohStartError as exc:
            sock.close()
            if probe_sock is not None:
                probe_sock.close()
            return _error(str(exc), EXIT_START)
    app = create_app(settings, model, zenoh_session=session)
    probes = None if probe_sock is None else ProbeListener(app, settings, probe_sock)
    server = Server(server_config(app, settings), freeze_gc=True, probes=probes)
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
        return main_inspect(argv[:where] + argv[where + 1 :])
    return serve(argv)


if __name__ == "__main__":
    raise SystemExit(main())
