"""Output for people and for logs, shared by the `trainer` and `irvs-sim` commands (torch-free).

- `progress(...)`: a tqdm bar on a terminal; elsewhere (a pipe, a log file, CI) one plain line every
  `IRVS_PROGRESS_SECONDS` seconds (default 30) and one when the bar closes, never `\\r`-joined bar frames.
- `setup_output(verbose)`: log lines without a level prefix for INFO, only this project's INFO messages, and no
  third-party warnings or import-time notices unless `verbose` (`-v`).
"""

from __future__ import annotations

import logging
import os
import sys
import time
import warnings
from collections.abc import Iterable, Iterator
from typing import Any, TextIO

from tqdm import tqdm

# The packages whose log messages and warnings are this project's own.
PROJECT_PACKAGES = ("trainer", "service", "clients", "bench")
DEFAULT_LINE_SECONDS = 30.0


def line_seconds() -> float:
    """Seconds between progress lines when the output is not a terminal (`IRVS_PROGRESS_SECONDS`)."""
    raw = os.environ.get("IRVS_PROGRESS_SECONDS", "")
    try:
        value = float(raw) if raw else DEFAULT_LINE_SECONDS
    except ValueError:
        raise ValueError(f"IRVS_PROGRESS_SECONDS must be a number of seconds, got {raw!r}") from None
    return max(0.0, value)


class LineProgress:
    """The part of tqdm's interface the commands use, written as whole lines: `desc: n/total unit [elapsed<eta,
    rate, postfix]` every `seconds` seconds and once at close."""

    def __init__(
        self,
        iterable: Iterable[Any] | None = None,
        *,
        total: float | None = None,
        desc: str = "",
        unit: str = "it",
        initial: float = 0,
        file: TextIO | None = None,
        seconds: float | None = None,
    ) -> None:
        self.iterable = iterable
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)  # type: ignore[arg-type]
        self.total = total
        self.desc = desc
        self.unit = unit
        self.n = initial
        self.initial = initial
        self.file = file
        self.seconds = line_seconds() if seconds is None else seconds
        self.start = self.last = time.monotonic()
        self.postfix = ""
        self.closed = False

    def __iter__(self) -> Iterator[Any]:
        assert self.iterable is not None, "LineProgress was built without an iterable"
        try:
            for item in self.iterable:
                yield item
                self.update(1)
        finally:
            self.close()

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def update(self, n: float = 1) -> None:
        self.n += n
        now = time.monotonic()
        if now - self.last >= self.seconds:
            self.last = now
            self._write(now)

    def set_postfix(self, refresh: bool = True, **values: Any) -> None:
        self.postfix = ", ".join(f"{key}={value}" for key, value in values.items())

    def set_description(self, desc: str | None = None, refresh: bool = True) -> None:
        self.desc = desc or ""

    def refresh(self) -> None:
        pass

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._write(time.monotonic())

    def line(self, now: float | None = None) -> str:
        elapsed = (time.monotonic() if now is None else now) - self.start
        rate = (self.n - self.initial) / elapsed if elapsed > 0 else None
        return tqdm.format_meter(
            self.n,
            self.total,
            elapsed,
            prefix=self.desc,
            unit=self.unit,
            rate=rate,
            postfix=self.postfix or None,
            bar_format="{desc}: {n_fmt}/{total_fmt} {unit} [{elapsed}<{remaining}, {rate_fmt}{postfix}]"
            if self.total
            else "{desc}: {n_fmt} {unit} [{elapsed}, {rate_fmt}{postfix}]",
        )

    def _write(self, now: float) -> None:
        out = self.file if self.file is not None else sys.stderr
        print(self.line(now), file=out, flush=True)


def progress(
    iterable: Iterable[Any] | None = None,
    *,
    total: float | None = None,
    desc: str = "",
    unit: str = "it",
    disable: bool = False,
    initial: float = 0,
    file: TextIO | None = None,
) -> Any:
    """A tqdm bar when `file` (default stderr) is a terminal, else a `LineProgress`; a disabled tqdm (which
    shows nothing) when `disable`."""
    out = file if file is not None else sys.stderr
    if disable:
        return tqdm(iterable, total=total, disable=True)
    if getattr(out, "isatty", lambda: False)():
        return tqdm(
            iterable, total=total, desc=desc, unit=unit, initial=initial, file=out, dynamic_ncols=True
        )
    return LineProgress(iterable, total=total, desc=desc, unit=unit, initial=initial, file=out)


class _ProjectFormatter(logging.Formatter):
    """INFO lines are the message alone; other levels are prefixed (`WARNING: ...`)."""

    def format(self, record: logging.LogRecord) -> str:
        message = super().format(record)
        return message if record.levelno == logging.INFO else f"{record.levelname}: {message}"


def setup_output(verbose: bool = False) -> None:
    """Logging and warnings for a command-line run: this project's INFO lines (everything at DEBUG with
    `verbose`), and without `verbose` no third-party warnings, log messages below ERROR, or import notices."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_ProjectFormatter("%(message)s"))
    handler.set_name("irvs-console")
    root = logging.getLogger()
    for old in list(root.handlers):
        if old.get_name() == "irvs-console":  # ours from an earlier call in this process
            root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(logging.DEBUG if verbose else logging.ERROR)
    for name in PROJECT_PACKAGES:
        logging.getLogger(name).setLevel(logging.DEBUG if verbose else logging.INFO)
    if verbose:
        return
    warnings.filterwarnings("ignore")
    project = "|".join(PROJECT_PACKAGES)
    warnings.filterwarnings("default", module=rf"({project})(\.|$)")
    # gymnasium's environment checker warns through warnings.warn with the caller's module; its messages start
    # with a coloured "WARN: ".
    warnings.filterwarnings("ignore", message=r"(\x1b\[\d+m)?WARN: ")
    try:
        # Here, not at the top: farama_notifications comes with gymnasium (the sim extra), which a client without
        # environments does not have. gymnasium and gymnasium-robotics print a notice for some versions to stderr when first imported
        # (gymnasium-robotics 1.4.2: the Adroit reward note); drop them before anything imports either.
        import farama_notifications

        for package in ("gymnasium", "gymnasium_robotics"):
            farama_notifications.notifications.pop(package, None)
    except ImportError:
        pass
