"""Consecutive two-process `trainer fit` runs under CPU load: does every one exit 0, and how long does each take?

    python -m bench.torchrun_soak [--runs 20] [--steps 10] [--burners 2] [--log bench/results/torchrun-soak.log]

Each run is `python -m torch.distributed.run --standalone --nproc-per-node 2 -m trainer fit --algo irvs` on a
didactic dataset generated once (`--episodes` episodes), the cpu preset and `--steps` steps, as a user launches
it. Meanwhile `--burners` processes keep CPUs busy with matrix products (the machine's own load comes on top; its
load averages are logged). A run that has not ended after `--limit-s` seconds is killed and counted as a hang.
Writes one log line per run (exit code, seconds, the load average, the last line of stderr when it failed) and
JSON beside the log.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import machine, write_json

ROOT = Path(__file__).resolve().parents[1]


def _burn(stop: Any) -> None:
    """Keep one CPU busy until `stop` is set (a 256x256 float32 product at a time)."""
    a = np.random.default_rng(0).standard_normal((256, 256)).astype(np.float32)
    while not stop.is_set():
        a = np.tanh(a @ a)


def _one_run(dataset: Path, out: Path, steps: int, limit_s: float) -> dict[str, Any]:
    command = [
        *(sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"),
        *("-m", "trainer", "fit", "--algo", "irvs", "--dataset", str(dataset), "--out", str(out)),
        *("--steps", str(steps), "--quiet"),
    ]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "GLOO_SOCKET_IFNAME": "lo"}
    start = time.monotonic()
    # Its own session: a hang is killed with every process torchrun started.
    proc = subprocess.Popen(
        command,
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        _, err = proc.communicate(timeout=limit_s)
        code: int | str = proc.returncode
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        _, err = proc.communicate()
        code = "hang"
    lines = [line for line in err.splitlines() if line.strip()]
    return {
        "exit": code,
        "seconds": round(time.monotonic() - start, 1),
        "load_average": os.getloadavg()[0],
        "last_line": "" if code == 0 else (lines[-1] if lines else "")[:300],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.torchrun_soak", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--runs", type=int, default=20, help="consecutive torchrun fits")
    parser.add_argument("--steps", type=int, default=10, help="training steps of each")
    parser.add_argument("--episodes", type=int, default=500, help="episodes of the didactic dataset")
    parser.add_argument("--burners", type=int, default=2, help="processes keeping CPUs busy meanwhile")
    parser.add_argument("--limit-s", type=float, default=600.0, help="a run not ended by then is a hang")
    parser.add_argument("--log", type=Path, default=ROOT / "bench" / "results" / "torchrun-soak.log")
    args = parser.parse_args(argv)

    from trainer.datagen.didactic import generate_didactic

    context = multiprocessing.get_context("spawn")
    stop = context.Event()
    burners = [context.Process(target=_burn, args=(stop,), daemon=True) for _ in range(args.burners)]
    runs: list[dict[str, Any]] = []
    args.log.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp, open(args.log, "w") as log:
        dataset = Path(generate_didactic(str(Path(tmp) / "didactic"), episodes=args.episodes, progress=False))
        for burner in burners:
            burner.start()
        head = (
            f"{args.runs} x torchrun --nproc-per-node 2 -m trainer fit --algo irvs --steps {args.steps} "
            f"(didactic, {args.episodes} episodes), {args.burners} CPU burners, load average "
            f"{os.getloadavg()[0]:.1f} at the start, {os.cpu_count()} CPUs"
        )
        print(head, file=log, flush=True)
        print(head)
        try:
            for i in range(args.runs):
                result = _one_run(dataset, Path(tmp) / f"run-{i}", args.steps, args.limit_s)
                runs.append(result)
                line = (
                    f"run {i + 1:>2}: exit {result['exit']}, {result['seconds']:.1f} s, load average "
                    f"{result['load_average']:.1f}"
                    + (f": {result['last_line']}" if result["last_line"] else "")
                )
                print(line, file=log, flush=True)
                print(line)
        finally:
            stop.set()
            for burner in burners:
                burner.join(10)
        ok = sum(r["exit"] == 0 for r in runs)
        seconds = [r["seconds"] for r in runs]
        tail = (
            f"{ok} of {len(runs)} exited 0; {sum(r['exit'] == 'hang' for r in runs)} hung; seconds per run: "
            f"median {float(np.median(seconds)):.1f}, max {max(seconds):.1f}"
        )
        print(tail, file=log, flush=True)
        print(tail)
    write_json(
        args.log.with_suffix(".json"),
        {
            "benchmark": "torchrun_soak",
            "command": "python -m bench.torchrun_soak " + " ".join(sys.argv[1:] if argv is None else argv),
            "machine": machine(),
            "runs": runs,
            "exit_0": ok,
        },
    )
    print(json.dumps({"exit_0": ok, "runs": len(runs)}))
    return 0 if ok == len(runs) else 1


if __name__ == "__main__":
    raise SystemExit(main())
