"""`trainer`: learn implicit (energy-based) and explicit offline RL policies, evaluate and export them.

Each subcommand lives in trainer/commands/<name>.py and exposes `add_parser(subparsers)`; the parser it adds
carries its handler as `func(args) -> int`. Conventions shared by all of them: trainer/commands/common.py.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import traceback

from clients.console import setup_output
from trainer.commands.common import add_verbose
from trainer.process_group import RanksLost

# Subcommand modules, in the order `trainer --help` lists them.
COMMANDS = ("datagen", "fit", "eval", "export", "reproduce")

# Exit codes of every `trainer` command (also in `trainer --help` and docs/cli.md).
EXIT_OK = 0
EXIT_INTERNAL = (
    1  # an unexpected error (a bug, a library failure), or a check that failed (export --precision)
)
EXIT_USAGE = 2  # bad command line, input or files (argparse's own errors too)
EXIT_INTERRUPTED = 130  # Ctrl-C

# Errors the commands raise on purpose with a sentence for the user: bad input, missing or existing files.
USER_ERRORS = (ValueError, FileNotFoundError, FileExistsError, NotADirectoryError, IsADirectoryError)

EXIT_CODES = f"""exit codes:
  {EXIT_OK:<4} success
  {EXIT_INTERNAL:<4} unexpected error (a bug or a library failure; -v shows the traceback), or a check that
       failed (trainer export --precision)
  {EXIT_USAGE:<4} bad command line, input or files (one sentence on stderr)
  {EXIT_INTERRUPTED:<4} interrupted (Ctrl-C)
"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="trainer",
        description="Train IRvS (implicit RvS) and its baselines on offline datasets, evaluate them in their "
        "environments, and export them to ONNX for irvs-service.",
        epilog=EXIT_CODES
        + "\nList options take values separated by spaces or commas (--seeds 0 1 2 = --seeds 0,1,2); -v works "
        "before or after the subcommand.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"trainer.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"trainer.commands.{name}":
                continue
            raise
        module.add_parser(subparsers)
    add_verbose(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    verbose = bool(getattr(args, "verbose", False))
    setup_output(verbose)
    name = " ".join(
        part
        for part in (args.command, getattr(args, "generator", None), getattr(args, "experiment", None))
        if part
    )
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"trainer {name}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (
        RanksLost
    ) as exc:  # a torchrun job's collective timed out: no traceback says more than the sentence
        if verbose:
            traceback.print_exc()
        print(f"trainer {name}: error: {exc}", file=sys.stderr)
        return EXIT_INTERNAL
    except USER_ERRORS as exc:
        if verbose:
            traceback.print_exc()
        print(f"trainer {name}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except Exception as exc:
        if verbose:
            traceback.print_exc()
            hint = ""
        else:
            hint = " (run with -v for the traceback)"
        print(f"trainer {name}: unexpected error: {type(exc).__name__}: {exc}{hint}", file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":
    raise SystemExit(main())
