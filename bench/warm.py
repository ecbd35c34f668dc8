"""Warm-started chains against cold starts: rollout success against Langevin steps per action, over HTTP.

    python -m bench.warm --model didactic.onnx --eta-inv 5 --episodes 100 --json bench/results/warm-didactic.json

One `irvs-service` process (`--threads`, `--session-keep`) serves the model; `clients.rollout.run_episodes` rolls
out --episodes episodes of the card's environment through `HttpPolicy`, all in lockstep, env seeds from --seed
on. Cold: no session, one request per env step for all live episodes, each row starting from uniform chains.
Warm: each episode is its own session and sends its own one-row request per step, concurrently (the service
merges them into one sampler call), so every step after an episode's first starts from the best chains its
last step kept plus fresh uniform ones; an episode's first request has no chains to start from and runs cold,
at --first-steps (default: the same steps; a comma-separated list runs every first-steps with every
--warm-steps). Each configuration is one (start, first steps, steps) at --chains chains. Success is the environment's own rule, its
standard error sqrt(p (1 - p) / n). The steps and warm rows per action are the service's own counts
(`timing.steps`, `timing.warm_rows`), the sampler milliseconds its `timing.sampler_ms` per request.

The verdict: the reference is cold success at the most steps run; for cold and warm, the fewest Langevin steps
per action (the service's count, first requests included) whose success is not below the reference's by more
than two standard errors of the difference (pooled), and their ratio.
"""

from __future__ import annotations

import argparse
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.common import ServiceProcess, cpu_flags, machine, print_table, write_json
from clients.http import HttpPolicy
from clients.rollout import RolloutSettings, run_episodes


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


@dataclass
class _Counts:
    """What the service said about the requests of one configuration."""

    requests: int = 0
    rows: int = 0
    step_rows: int = 0
    warm_rows: int = 0
    # Each request's share of its sampler call (the call's time over the rows merged into it), per row.
    sampler_ms: list[float] = field(default_factory=list)


class CountingPolicy:
    """An `HttpPolicy` that adds up the service's own timing fields of every answer."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy
        self.counts = _Counts()

    def infer(self, observations: Any, **settings: Any) -> Any:
        result = self.policy.infer(observations, **settings)
        rows = len(result.actions)
        timing = result.timing
        self.counts.requests += 1
        self.counts.rows += rows
        self.counts.step_rows += rows * int(timing.get("steps") or 0)
        self.counts.warm_rows += int(timing.get("warm_rows") or 0)
        merged = max(int(timing.get("batch_rows") or rows), 1)
        self.counts.sampler_ms.append(float(timing.get("sampler_ms") or 0.0) * rows / merged)
        return result

    def reset(self) -> None:
        self.policy.reset()


def equal_success(success: float, reference: float, episodes: int) -> bool:
    """Not below `reference` by more than two standard errors of the difference (pooled proportion)."""
    pooled = (success + reference) / 2
    se = math.sqrt(max(2 * pooled * (1 - pooled) / episodes, 0.0))
    return success >= reference - max(2 * se, 1e-12)


def fewest_steps(results: list[dict[str, Any]], start: str, reference: float, episodes: int) -> float | None:
    """The fewest steps per action of `start` whose success equals `reference` (`equal_success`)."""
    fits = [
        r["steps_per_action"]
        for r in results
        if r["start"] == start and equal_success(r["success"], reference, episodes)
    ]
    return min(fits, default=None)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m bench.warm", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--model", type=Path, required=True, help="exported energy model with an env_id in its card"
    )
    parser.add_argument(
        "--cold-steps", default="1,2,4,8,16", help="comma-separated Langevin steps, cold starts"
    )
    parser.add_argument("--warm-steps", default="1,2,4", help="comma-separated Langevin steps, warm starts")
    parser.add_argument(
        "--first-steps",
        default=None,
        help="comma-separated steps of an episode's first request, warm runs (default: the row's steps)",
    )
    parser.add_argument("--chains", type=int, default=8, help="chains per state (num_samples)")
    parser.add_argument("--keep", type=float, default=0.5, help="irvs-service --session-keep")
    parser.add_argument("--eta-inv", type=float, default=None, help="tilt (default: the card's)")
    parser.add_argument("--env", default=None, help="environment (default: the card's)")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=10_000, help="first env seed (apart from training seeds)")
    parser.add_argument("--threads", type=int, default=1, help="irvs-service --threads")
    parser.add_argument("--parallel", type=int, default=100, help="episodes in lockstep at a time")
    parser.add_argument("--json", type=Path, default=Path("bench/results/warm.json"))
    return parser


def _measure(args: argparse.Namespace, configs: list[tuple[str, int | None, int]]) -> dict[str, Any]:
    """Every configuration's rollouts against one service process; with the load before and after."""
    load_start = os.getloadavg()
    service = ServiceProcess(
        args.model, "--no-zenoh", "--threads", str(args.threads), "--session-keep", str(args.keep),
        "--max-batch", str(max(args.parallel, 64)), "--max-delay-ms", "20", "--keep-alive-s", "120",
    )  # fmt: skip
    results: list[dict[str, Any]] = []
    try:
        with HttpPolicy(service.url, deadline=600.0, timeout=600.0) as http:
            card = http.card()
            env_id = args.env or card.get("env_id")
            if not env_id:
                raise SystemExit(f"{args.model} records no env_id: pass --env")
            for start, first, steps in configs:
                policy = CountingPolicy(http)
                rollout = RolloutSettings(
                    episodes=args.episodes, seed=args.seed, parallel=min(args.parallel, args.episodes), progress=False,
                    transport="http", sessions=f"bench-{first}-{steps}" if start == "warm" else None, first_steps=first,
                    sampler={"steps": steps, "num_samples": args.chains, "eta_inv": args.eta_inv},
                )  # fmt: skip
                report = run_episodes(policy, env_id, card, rollout)
                counts = policy.counts
                success = report.success_rate
                results.append(
                    {
                        "start": start,
                        "steps": steps,
                        "first_steps": first if first is not None else steps,
                        "success": success,
                        "success_se": math.sqrt(max(success * (1 - success), 0.0) / args.episodes),
                        "mean_return": report.mean_return,
                        "mean_episode_steps": report.mean_steps,
                        "steps_per_action": counts.step_rows / max(counts.rows, 1),
                        "warm_fraction": counts.warm_rows / max(counts.rows, 1),
                        "sampler_ms_per_action": sum(counts.sampler_ms) / max(counts.rows, 1),
                        "requests": counts.requests,
                        "actions": counts.rows,
                    }
                )
                print(
                    f"{start} {steps} steps (first {first or steps}): success {success:.3f}, {report.mean_steps:.1f} env steps per "
                    f"episode, warm rows {results[-1]['warm_fraction']:.2f}",
                    flush=True,
                )
    finally:
        service.stop()
    load_end = os.getloadavg()
    return {"results": results, "env_id": env_id, "load_start": load_start, "load_end": load_end}


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    firsts: list[int | None] = list(_ints(args.first_steps)) if args.first_steps else [None]
    configs = [("cold", None, k) for k in _ints(args.cold_steps)] + [
        ("warm", first, k) for first in firsts for k in _ints(args.warm_steps)
    ]
    measured = _measure(args, configs)
    results, env_id = measured["results"], measured["env_id"]
    load_start, load_end = measured["load_start"], measured["load_end"]

    cold = [r for r in results if r["start"] == "cold"]
    top = max(cold, key=lambda r: r["steps"])
    cold_fewest = fewest_steps(results, "cold", top["success"], args.episodes)
    warm_fewest = fewest_steps(results, "warm", top["success"], args.episodes)
    ratio = warm_fewest / cold_fewest if cold_fewest and warm_fewest else None
    flags = cpu_flags()
    print(
        f"\n{args.model.name}: {env_id}, {args.episodes} episodes from seed {args.seed}, {args.chains} chains, "
        f"keep {args.keep}, warm first requests at {args.first_steps or 'the same'} steps, eta_inv {args.eta_inv if args.eta_inv is not None else 'card'}; service threads "
        f"{args.threads}; load average {load_start[0]:.1f} -> {load_end[0]:.1f}; CPU flags: "
        f"{' '.join(flags) or 'none of amx/avx512/avx_vnni'}"
    )
    print_table(
        ["start", "first", "steps", "steps/action", "success", "se", "return", "env steps", "warm rows", "sampler ms/action"],
        [
            [r["start"], r["first_steps"], r["steps"], r["steps_per_action"], r["success"], r["success_se"], r["mean_return"],
             r["mean_episode_steps"], r["warm_fraction"], r["sampler_ms_per_action"]]
            for r in results
        ],
    )  # fmt: skip
    print(
        f"reference: cold at {top['steps']} steps, success {top['success']:.3f}; fewest steps per action at "
        f"equal success (within 2 se): cold {cold_fewest}, warm {warm_fewest}"
        + (f" (warm / cold = {ratio:.3g})" if ratio is not None else "")
    )
    write_json(
        args.json,
        {
            "benchmark": "warm",
            "machine": {**machine(), "cpu_flags": flags, "load_start": load_start, "load_end": load_end},
            "model": str(args.model),
            "env_id": env_id,
            "episodes": args.episodes,
            "seed": args.seed,
            "chains": args.chains,
            "keep": args.keep,
            "first_steps": firsts,
            "eta_inv": args.eta_inv,
            "threads": args.threads,
            "results": results,
            "reference": {"steps": top["steps"], "success": top["success"]},
            "fewest_steps": {"cold": cold_fewest, "warm": warm_fewest, "ratio": ratio},
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
