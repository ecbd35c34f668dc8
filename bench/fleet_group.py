"""One group of `python -m bench.fleet`'s robots in its own process (`bench.fleet_robots` for what a group is
and what it writes):

    python -m bench.fleet_group GROUP.json RESULT.json
"""

from __future__ import annotations

import json
import logging
import sys
from dataclasses import asdict
from pathlib import Path

from bench.fleet_robots import GroupSpec, LiveSpec, run_replay_group


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print("usage: python -m bench.fleet_group GROUP.json RESULT.json", file=sys.stderr)
        return 2
    # Controllers log every fallback; an overloaded trial has thousands, and the result counts them.
    logging.basicConfig(level=logging.ERROR)
    raw = json.loads(Path(argv[0]).read_text())
    live = raw.pop("live", None)
    spec = GroupSpec(**raw, live=LiveSpec(**live) if live else None)
    if spec.live is not None:
        # Here, not at the top: live robots load MuJoCo environments, which replay groups never need.
        from bench.fleet_live import run_live_group

        results, window = run_live_group(spec)
    else:
        results, window = run_replay_group(spec)
    payload = {"spec": asdict(spec), "robots": [asdict(r) for r in results], **window}
    Path(argv[1]).write_text(json.dumps(payload))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
