"""Conventions every `trainer` subcommand shares.

- A list option is a plural noun and takes its values separated by spaces or commas (`--seeds 0 1 2` is
  `--seeds 0,1,2`); its values are checked when the command line is parsed.
- A count is a plural noun of a quantity (`--episodes 20`, `--steps 3000`) and takes one integer.
- `-v` / `--verbose` works before or after the subcommand.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from typing import Any


class ListAction(argparse.Action):
    """nargs='+' whose items may also be comma-separated; each value converted by `convert` and checked
    against `allowed`."""

    def __init__(
        self,
        option_strings: Sequence[str],
        dest: str,
        convert: Callable[[str], Any] = str,
        allowed: Sequence[Any] | None = None,
        **kwargs: Any,
    ) -> None:
        kwargs.setdefault("nargs", "+")
        super().__init__(option_strings, dest, **kwargs)
        self.convert = convert
        self.allowed = tuple(allowed) if allowed is not None else None

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        items = [part for value in values for part in str(value).split(",") if part.strip()]
        if not items:
            parser.error(f"{option_string} needs at least one value")
        out = []
        for item in items:
            try:
                value = self.convert(item.strip())
            except ValueError:
                name = getattr(self.convert, "__name__", "value")
                parser.error(f"{option_string}: {item.strip()!r} is not a valid {name}")
            if self.allowed is not None and value not in self.allowed:
                parser.error(
                    f"{option_string}: unknown value {value!r}; choose from {', '.join(map(str, self.allowed))}"
                )
            out.append(value)
        setattr(namespace, self.dest, tuple(out))


def add_list(
    parser: argparse.ArgumentParser,
    flag: str,
    *,
    convert: Callable[[str], Any] = str,
    allowed: Sequence[Any] | None = None,
    help: str,
    **kwargs: Any,
) -> None:
    """A list option under the convention above (space- or comma-separated, checked at parse time)."""
    metavar = kwargs.pop("metavar", flag.lstrip("-").rstrip("s").upper().replace("-", "_"))
    parser.add_argument(
        flag, action=ListAction, convert=convert, allowed=allowed, metavar=metavar, help=help, **kwargs
    )


def add_verbose(parser: argparse.ArgumentParser) -> None:
    """-v on `parser` and on every subcommand under it; a -v given before the subcommand is kept."""
    parser.add_argument(
        "-v",
        "--verbose",
        action="store_true",
        default=argparse.SUPPRESS,
        help="debug logs, third-party warnings, and the full traceback of an error",
    )
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in dict.fromkeys(action.choices.values()):
                add_verbose(sub)
