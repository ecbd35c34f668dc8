"""A Zenoh router on eclipse-zenoh's Python API: the router of deploy/compose.yaml where the eclipse/zenoh image
cannot be pulled (deploy/router.Dockerfile). Takes zenohd's `-c FILE` (a config whose mode is router), serves
until SIGTERM or SIGINT, and exits 0.

    python deploy/zenoh/router.py -c deploy/zenoh/router.json5 [--listen tcp/127.0.0.1:7447]
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading

import zenoh

logger = logging.getLogger("zenoh-router")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="zenoh-router", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "-c", "--config", required=True, metavar="FILE", help="Zenoh config (JSON5), mode router"
    )
    parser.add_argument(
        "--listen", action="append", metavar="ENDPOINT", help="listen here instead of the config's endpoints"
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    zenoh.init_log_from_env_or("error")
    try:
        config = zenoh.Config.from_file(args.config)
    except (zenoh.ZError, OSError) as exc:
        print(
            f"zenoh-router: error: cannot read {args.config}: {str(exc).split(' at /')[0].strip()[:300]}",
            file=sys.stderr,
        )
        return 2
    mode = json.loads(config.get_json("mode"))
    if mode != "router":
        print(
            f"zenoh-router: error: {args.config} says mode {mode!r}; a router needs mode 'router'",
            file=sys.stderr,
        )
        return 2
    if args.listen:
        config.insert_json5("listen/endpoints", json.dumps(args.listen))
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        print(f"zenoh-router: error: cannot open the router: {str(exc).strip()[:300]}", file=sys.stderr)
        return 1
    with session:
        logger.info(
            "router %s listening on %s", session.info.zid(), json.loads(config.get_json("listen/endpoints"))
        )
        stop.wait()
        logger.info("stopping")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
