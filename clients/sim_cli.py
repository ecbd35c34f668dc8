"""`irvs-sim`: run a gymnasium / MuJoCo environment with actions from irvs-service, over HTTP or Zenoh."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

import httpx
from tqdm import tqdm

from clients.console import setup_output
from clients.errors import PolicyConnectionError, PolicyError, ServiceError
from clients.http import HttpPolicy
from clients.policy import add_sampler_arguments, error_message, parse_target, sampler_arguments
from clients.rollout import EpisodeStats, RolloutReport, RolloutSettings, run_episodes
from clients.sim import plot_paths
from clients.zenoh_policy import ZenohPolicy

# Seconds irvs-sim waits for a service that is still starting (loading and warming up its model).
DEFAULT_WAIT_S = 30.0
DEFAULT_REPORT = "sim-report.json"
# Exit codes: 0 done, 1 the service failed or could not be reached, 2 bad arguments or input, 130 interrupted.

TABLE_HEADER = (
    f"{'episode':>7} {'seed':>6} {'return':>9} {'success':>7} {'steps':>6} {'p50 ms':>8} {'p99 ms':>8}"
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="irvs-sim",
        description="Roll out episodes of a gymnasium environment (irvs/*, PointMaze, FrankaKitchen, ...) with "
        "one action request per step to irvs-service. Dict observations are flattened in the key order of the "
        "model card (fetched from the service, over HTTP or Zenoh, or given with --card). Waits up to --wait "
        "seconds for a service that is still starting. Prints one line per episode and a summary (with the "
        "normalised score where the card knows reference scores) and writes a JSON report (--out; default "
        f"./{DEFAULT_REPORT}, never over an earlier one).",
        epilog="exit codes: 0 done; 1 the service failed or was not ready within --wait; 2 bad arguments or "
        "input (unknown environment, observations of another width, unreadable card); 130 interrupted",
    )
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--server", metavar="URL", help="service base URL, e.g. http://127.0.0.1:8000")
    where.add_argument(
        "--zenoh", metavar="ENDPOINT", help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447"
    )
    parser.add_argument("--env", help="gymnasium id (default: the environment recorded in the model card)")
    parser.add_argument(
        "--model",
        "--name",
        dest="model",
        metavar="NAME[:VERSION]",
        help="the model to ask and, after a colon, its version (default: the newest ready one): needed over "
        "Zenoh (the keys irvs/NAME/...) and over HTTP when the service serves several models; NAME is "
        "irvs-service's --name (the model file's stem) or a repository model's name",
    )
    parser.add_argument(
        "--mode",
        choices=("stream", "query"),
        default="stream",
        help="Zenoh mode: publish observations and subscribe to answers (stream, default) or query",
    )
    parser.add_argument("--episodes", type=int, default=10, help="episodes to run (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="first episode seed; also seeds the sampler")
    add_sampler_arguments(parser, "the model card's")
    parser.add_argument(
        "--session",
        metavar="PREFIX",
        help="warm starts: each episode is a session PREFIX/EPISODE, so every step after its first starts "
        "from the chains the service kept from its last step (then fewer --steps do)",
    )
    parser.add_argument(
        "--max-hz", type=float, help="cap the environment step rate (default: as fast as answers)"
    )
    parser.add_argument(
        "--api-key", default=os.environ.get("IRVS_API_KEY"), help="bearer key (default $IRVS_API_KEY)"
    )
    parser.add_argument(
        "--zenoh-user",
        metavar="USER",
        help="log in to Zenoh as USER, with $IRVS_ZENOH_PASSWORD as the password, else the API key (a service "
        "run with --zenoh-require-login and an API key, as the image is, takes user irvs with the key)",
    )
    parser.add_argument(
        "--timeout", type=float, default=10.0, help="seconds to wait for one answer (default 10)"
    )
    parser.add_argument(
        "--wait",
        type=float,
        default=DEFAULT_WAIT_S,
        metavar="SECONDS",
        help=f"seconds to wait for the service to be ready before giving up (default {DEFAULT_WAIT_S:g}): over "
        "HTTP until /readyz answers 200, over Zenoh until the model card's queryable answers",
    )
    parser.add_argument(
        "--card",
        metavar="FILE|URL",
        help="model card: a JSON file or a URL serving one (e.g. http://host:8000/v1/model); default: the "
        "service's own (GET /v1/model over HTTP, the irvs/<name>/model queryable over Zenoh)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        help=f"JSON report to write (default: ./{DEFAULT_REPORT}, or the first free ./sim-report-N.json if that "
        "exists: an earlier report is never overwritten; an explicit --out that exists is replaced, and the "
        "output says so)",
    )
    parser.add_argument("--plot", type=Path, help="PNG of the episode paths (first two observation numbers)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar and no per-episode lines")
    parser.add_argument(
        "-v", "--verbose", action="store_true", help="debug logs and third-party warnings and notices"
    )
    return parser


def load_card(source: str, api_key: str | None = None, timeout: float = 10.0) -> dict[str, Any]:
    """A model card from a JSON file or from a URL that serves one (the service's GET /v1/model)."""
    if source.startswith(("http://", "https://")):
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        try:
            response = httpx.get(source, headers=headers, timeout=timeout)
        except httpx.TransportError as exc:
            raise PolicyConnectionError(f"cannot fetch the model card from {source}: {exc}") from None
        if response.status_code != 200:
            raise ServiceError(response.status_code, error_message(response.text))
        return response.json()
    try:
        return json.loads(Path(source).read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"model card file {source} does not exist") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"model card file {source} is not JSON: {exc}") from None


def _open_policy(args: argparse.Namespace) -> tuple[Any, str]:
    """(policy, transport label) for the chosen transport."""
    name, version = parse_target(args.model) if args.model else (None, None)
    if args.server:
        policy = HttpPolicy(
            args.server, api_key=args.api_key, timeout=args.timeout, model=name, version=version
        )
        return policy, "http"
    if name is None:
        raise ValueError(
            "--zenoh needs --model NAME[:VERSION] (the served model name: irvs-service --name, the file's stem, "
            "or a repository model's name)"
        )
    login = None
    if args.zenoh_user:
        password = os.environ.get("IRVS_ZENOH_PASSWORD") or args.api_key
        if not password:
            raise ValueError("--zenoh-user needs a password: set IRVS_ZENOH_PASSWORD, or pass --api-key")
        login = (args.zenoh_user, password)
    return ZenohPolicy(
        name, connect=args.zenoh, mode=args.mode, timeout=args.timeout, login=login, version=version
    ), f"zenoh-{args.mode}"


def _wait_and_card(policy: Any, args: argparse.Namespace) -> dict[str, Any]:
    """Wait up to --wait seconds for the service, then the card (--card, else the service's own)."""
    if args.server:
        policy.wait_ready(args.wait)
        return load_card(args.card, args.api_key, args.timeout) if args.card else policy.card()
    card = policy.card(wait=args.wait)  # the card's queryable answering is the Zenoh side's readiness
    return load_card(args.card, args.api_key, args.timeout) if args.card else card


def report_path(out: Path | None) -> tuple[Path, bool]:
    """(where the report goes, whether that replaces an existing file). Without --out: ./sim-report.json, or
    the first free ./sim-report-N.json, so an earlier report is never overwritten."""
    if out is not None:
        return out, out.exists()
    candidate, n = Path(DEFAULT_REPORT), 1
    while candidate.exists():
        n += 1
        candidate = Path(f"sim-report-{n}.json")
    return candidate, False


def _error(exc: BaseException) -> str:
    message = f"irvs-sim: error: {exc}"
    if isinstance(exc, ServiceError) and exc.status == 401:
        message += "; pass the service's key with --api-key KEY or the IRVS_API_KEY environment variable"
    return message


def _row(stats: EpisodeStats) -> str:
    return (
        f"{stats.episode:>7} {stats.seed:>6} {stats.total_return:>9.3f} {'yes' if stats.success else 'no':>7} "
        f"{stats.steps:>6} {stats.latency_p50_ms:>8.2f} {stats.latency_p99_ms:>8.2f}"
    )


def _summary(report: RolloutReport) -> str:
    score = "" if report.normalized_score is None else f", normalised score {report.normalized_score:.1f}"
    return (
        f"{report.env_id} via {report.transport} ({report.model}): {report.episodes} episodes, "
        f"success {report.success_rate:.0%}, return {report.mean_return:.3f} ± {report.std_return:.3f}{score}, "
        f"{report.mean_steps:.1f} steps, latency p50 {report.latency_p50_ms:.2f} ms p99 "
        f"{report.latency_p99_ms:.2f} ms, {report.steps_per_s:.0f} steps/s"
    )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_output(args.verbose)

    if args.wait < 0:
        print(f"irvs-sim: error: --wait must be >= 0, got {args.wait:g}", file=sys.stderr)
        return 2
    policy = None
    try:
        settings = sampler_arguments(args)  # checked before anything connects
        if args.env:
            # gymnasium (and MuJoCo behind gymnasium-robotics) only once an id is to be checked.
            from clients.envs import check_env_id

            check_env_id(args.env)  # before anything connects
        policy, transport = _open_policy(args)
        card = _wait_and_card(policy, args)
        env_id = args.env or card.get("env_id")
        if not env_id:
            raise ValueError("the model card records no environment; pass --env with a gymnasium id")
        if not args.quiet:
            print(TABLE_HEADER)
        rollout = RolloutSettings(
            episodes=args.episodes,
            seed=args.seed,
            max_hz=args.max_hz,
            transport=transport,
            record_paths=args.plot is not None,
            progress=not args.quiet,
            sessions=args.session,
            sampler=settings.to_payload(),
        )
        report = run_episodes(
            policy,
            env_id,
            card,
            rollout,
            on_episode=None if args.quiet else lambda stats: tqdm.write(_row(stats)),
        )
    except (ValueError, KeyError, FileNotFoundError) as exc:  # a wrong URL (NotAServiceError) included
        print(_error(exc), file=sys.stderr)
        return 2
    except PolicyError as exc:
        print(_error(exc), file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("irvs-sim: interrupted", file=sys.stderr)
        return 130
    finally:
        if policy is not None:
            policy.close()
    out, replaces = report_path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(report.to_json() + "\n")
    print(_summary(report))
    print(f"report: {out}" + (" (replaced the earlier file)" if replaces else ""))
    if args.plot is not None:
        print(f"plot: {plot_paths(report, args.plot)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
