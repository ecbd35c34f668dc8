"""`irvs-service`: serve an exported model; `irvs-service inspect model.onnx` checks and describes one."""

from __future__ import annotations

import argparse
import sys

SUBCOMMANDS = {"inspect": "check a model file against the contract and print its card and graph signature"}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="irvs-service",
        description="Serve an ONNX policy exported by `trainer export`. Subcommands: "
        + "; ".join(f"{name}: {text}" for name, text in SUBCOMMANDS.items()),
    )
    parser.add_argument("--model", help="ONNX file written by `trainer export`")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "inspect":
        from service.inspect import main_inspect

        return main_inspect(argv[1:])
    args = build_parser().parse_args(argv)
    if args.model is None:
        build_parser().print_usage(sys.stderr)
        print(
            "irvs-service: error: --model is required (or use `irvs-service inspect PATH`)", file=sys.stderr
        )
        return 2
    print("irvs-service: error: serving is not wired into this command yet", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
