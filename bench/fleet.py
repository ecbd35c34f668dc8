"""A fleet at control rate: how many robots one `irvs-service` keeps on time, against the sampler in each robot's
own process.

    python -m bench.fleet --models kitchen --json bench/results/fleet-kitchen.json
    python -m bench.fleet --models 512x8 --json bench/results/fleet-512x8.json
    python -m bench.fleet --models kitchen --duration-s 10 --live-episodes 0      # a quick look

Every robot is a `FixedRateController` (clients/controller.py) at `--rate-hz` (FrankaKitchen: 12.5 Hz, an action
every 80 ms) whose action deadline is its period. Replay robots ask for the observations of a kitchen dataset's
episodes in order (`trainer datagen kitchen`, or `--dataset`), so the load generator spends no CPU on physics;
they run in one process of their own (its CPU is reported), phases spread evenly over the period.

Contenders (`--contenders`):
    http, zenoh      the service over HTTP / Zenoh (stream): each robot its own session (warm starts), each
                     request with deadline_ms = --deadline-fraction x the period (fewer Langevin steps when late)
    http-cold        the service over HTTP at the card's chains and steps, no sessions, no deadline
    ort-cold/-warm   the service's ONNX Runtime sampler (clients.local.LocalPolicy, one thread) in each robot's own
                     process: the card's settings, or with sessions at the warm rows' steps
    torch-cold/-warm the trainer's torch-eager sampler in each robot's own process (one thread; random weights of
                     the card's size; no warm starts, so its warm row runs the warm steps from uniform chains)

A miss is an action later than its period, a fallback, or an answer that ran fewer Langevin steps than the
model asks (kitchen: 1, so an answer that ran none; 512x8: 5). For each N: misses, p50/p99 action latency,
Langevin steps per action actually run, the service's CPU per action (its process, from /proc) and the robots'
own. N_max is the largest N with no miss over --duration-s (after --warmup-s), found by doubling then bisection.

Models (`--models`): `kitchen` is models/kitchen.onnx as it is when run (`--kitchen-model`); `512x8` is the paper's
net on the kitchen model's sizes with random weights (speed only), exported with the project's exporter, its
card at 64 chains and 5 steps, int8 validated by the exporter's own check so `--precision auto` may take it.

Task success (kitchen): `--live-episodes` live MuJoCo episodes at the operating point (the http contender at its
N_max, `--live-robots` of the N being live robots in a process of their own), against one robot served cold at
the card's settings (`clients.rollout.run_episodes`, the same env seeds).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import ServiceProcess, cpu_flags, export_bench_model, free_port, machine, write_json
from bench.fleet_report import (
    markdown,
    print_summary,
    print_trials,
    search_n_max,
    success_comparison,
    trial_row,
)
from bench.fleet_robots import GroupSpec, LiveSpec
from clients.console import setup_output
from clients.envs import make_env
from clients.http import HttpPolicy
from clients.rollout import RolloutSettings, run_episodes
from service.model import load_model
from trainer.data.loaders import load_offline_dataset

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Contender:
    # Where actions come from (bench.fleet_robots.KINDS) and how each robot asks.
    kind: str
    sessions: bool
    deadline: bool
    # The warm rows' steps (--steps) rather than the card's.
    warm_steps: bool


CONTENDERS = {
    "http": Contender("http", True, True, True),
    "zenoh": Contender("zenoh-stream", True, True, True),
    "http-cold": Contender("http", False, False, False),
    "ort-cold": Contender("ort", False, False, False),
    "ort-warm": Contender("ort", True, False, True),
    "torch-cold": Contender("torch", False, False, False),
    # No warm starts in torch: the warm setting's steps from uniform chains.
    "torch-warm": Contender("torch", False, False, True),
}


@dataclass(frozen=True)
class ServedModel:
    name: str
    path: Path
    card: dict[str, Any]
    # Fewest Langevin steps an answer must have run.
    min_steps: int
    precision: str

    @property
    def net(self) -> dict[str, Any]:
        sampler = self.card["sampler"]
        return {
            "width": self.card["width"], "depth": self.card["depth"],
            "spectral_norm": bool(self.card["training"]["config"]["network"].get("spectral_norm", True)),
            "obs_dim": self.card["obs_dim"], "act_dim": self.card["act_dim"],
            "steps": sampler["steps"], "num_samples": sampler["num_samples"],
        }  # fmt: skip


def _card(path: Path) -> dict[str, Any]:
    return load_model(path).card.model_dump(mode="json")


def prepare_model(name: str, args: argparse.Namespace, work: Path) -> ServedModel:
    if name == "kitchen":
        path = args.kitchen_model
        return ServedModel(name, path, _card(path), 1, _auto_choice(path, args))
    if name != "512x8":
        raise SystemExit(f"unknown model {name!r}: kitchen or 512x8")
    path = work / "paper-512x8.onnx"
    if not path.exists():
        _export_paper_net(path, _card(args.kitchen_model))
    return ServedModel(name, path, _card(path), 5, _auto_choice(path, args))


def _export_paper_net(path: Path, kitchen: dict[str, Any]) -> None:
    """The paper's 512x8 energy net (spectral norm) on the kitchen model's sizes, untrained, at 64 chains and 5
    steps; int8 checked by the exporter's own precision check on random states and recorded where it passes."""
    # torch only where the 512x8 net is made: the fleet's other models are read, not built.
    from trainer.export import check_precision, record_precisions

    tmp = path.with_suffix(".part.onnx")
    export_bench_model(
        tmp, 512, 8, steps=5, num_samples=64, obs_dim=kitchen["obs_dim"], act_dim=kitchen["act_dim"]
    )
    states = np.random.default_rng(0).standard_normal((32, kitchen["obs_dim"])).astype(np.float32)
    checks = [check_precision(tmp, states, "int8", chains=64, steps=20)]
    record_precisions(tmp, checks)
    tmp.rename(path)


def _auto_choice(path: Path, args: argparse.Namespace) -> str:
    """What --precision resolves to on this machine, loaded as the service loads it (auto times its
    candidates at load; the service's own choice is logged at its start)."""
    model = load_model(path, threads=args.threads, precision=args.precision)
    return f"{model.precision} ({model.precision_reason})"


def replay_observations(args: argparse.Namespace, card: dict[str, Any], work: Path) -> Path:
    """[episodes, T, obs_dim] observations of a kitchen dataset, in the card's key order, as a .npy."""
    source = args.dataset
    if source is None:
        folder = work / "kitchen-replay"
        if not folder.exists():
            subprocess.run(
                [sys.executable, "-m", "trainer.cli", "datagen", "kitchen", "--out", str(folder), "--variant",
                 "partial", "--episodes", str(args.replay_episodes), "--seed", "0"],
                check=True, cwd=ROOT, env=_env(),
            )  # fmt: skip
        source = str(folder)
    data = load_offline_dataset(source)
    if card.get("obs_keys") and data.obs_keys and list(data.obs_keys) != list(card["obs_keys"]):
        raise SystemExit(
            f"{source} flattens its observations as {data.obs_keys}, the model as {card['obs_keys']}"
        )
    length = min(len(ep.observations) for ep in data.episodes)
    episodes = np.stack([ep.observations[:length] for ep in data.episodes]).astype(np.float32)
    if episodes.shape[2] != card["obs_dim"]:
        raise SystemExit(
            f"{source} has {episodes.shape[2]}-D observations; the model takes {card['obs_dim']}"
        )
    out = work / f"replay-{episodes.shape[0]}x{length}.npy"
    np.save(out, episodes)
    return out


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


def run_groups(specs: list[GroupSpec], work: Path, timeout_s: float) -> list[dict[str, Any]]:
    """Start one process per group, wait until every one is ready, give them one start time, collect results."""
    procs = []
    for i, spec in enumerate(specs):
        spec_path, out_path = work / f"group-{i}.json", work / f"group-{i}-result.json"
        spec_path.write_text(json.dumps(asdict(spec)))
        out_path.unlink(missing_ok=True)
        log = (work / f"group-{i}.log").open("w")
        proc = subprocess.Popen(
            [sys.executable, "-m", "bench.fleet_group", str(spec_path), str(out_path)],
            cwd=ROOT, env=_env(), stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, text=True,
        )  # fmt: skip
        procs.append((proc, out_path, work / f"group-{i}.log"))
    try:
        for proc, _, log in procs:
            if proc.stdout is None or proc.stdout.readline().strip() != "ready":
                raise RuntimeError(f"a robot group did not start: {log.read_text()[-2000:]}")
        start = time.time() + 0.5
        for proc, _, _ in procs:
            assert proc.stdin is not None
            proc.stdin.write(f"{start}\n")
            proc.stdin.flush()
        results = []
        for proc, out, log in procs:
            code = proc.wait(timeout=max(timeout_s - (time.time() - start), 10.0))
            if code != 0:
                raise RuntimeError(f"a robot group exited {code}: {log.read_text()[-2000:]}")
            results.append(json.loads(out.read_text()))
        return results
    finally:
        for proc, _, _ in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


class Fleet:
    """One model's trials: its service (for the service contenders), its replay data and the run's settings."""

    def __init__(self, model: ServedModel, args: argparse.Namespace, work: Path, obs_path: Path) -> None:
        self.model, self.args, self.work, self.obs_path = model, args, work, obs_path
        self.period = 1.0 / args.rate_hz
        self.service: ServiceProcess | None = None
        # The checkout whose service runs (None: this one; --before-root: another, for a before/after).
        self.root: Path | None = None
        self.zenoh_port = free_port()
        self.trials: list[tuple[str, dict[str, Any]]] = []
        # Called after every trial (the run's JSON is rewritten with what is done so far).
        self.on_trial: Callable[[], None] | None = None

    def start_service(self) -> ServiceProcess:
        if self.service is None:
            a = self.args
            self.service = ServiceProcess(
                self.model.path, "--threads", str(a.threads), "--precision", a.precision,
                "--zenoh-listen", f"tcp/127.0.0.1:{self.zenoh_port}", "--max-batch", str(a.max_batch),
                "--queue-limit", "4096", "--session-mb", "256", *a.service_args.split(), root=self.root,
            )  # fmt: skip
        return self.service

    def use_root(self, root: Path | None) -> None:
        """Serve from another checkout (None: this one), restarting the service when that changes."""
        if root != self.root:
            self.stop_service()
            self.root = root

    def stop_service(self) -> None:
        if self.service is not None:
            self.service.stop()
            self.service = None

    def spec(self, contender: Contender, robots: list[int], fleet_size: int, **changes: Any) -> GroupSpec:
        a = self.args
        steps = a.steps if contender.warm_steps else None
        settings: dict[str, Any] = {
            "steps": steps if steps is not None else self.model.card["sampler"]["steps"]
        }
        if contender.deadline:
            settings["deadline_ms"] = round(1000 * a.deadline_fraction * self.period, 3)
        service = self.start_service() if contender.kind in ("http", "zenoh-stream", "zenoh-query") else None
        spec = GroupSpec(
            kind=contender.kind, robots=robots, fleet_size=fleet_size, rate_hz=a.rate_hz,
            duration_s=a.duration_s, warmup_s=a.warmup_s, settings=settings, sessions=contender.sessions,
            min_steps=self.model.min_steps, obs_path=str(self.obs_path),
            url=service.url if service else None, zenoh_connect=f"tcp/127.0.0.1:{self.zenoh_port}",
            model_name=self.model.path.stem, model_path=str(self.model.path), precision=a.precision,
            torch_net={**self.model.net, "steps": settings["steps"]},
            service_pid=service.proc.pid if service else None, act_dim=self.model.card["act_dim"],
            fail_fast_s=a.fail_fast_s,
            run_id=uuid.uuid4().hex[:8], seed=a.seed,
        )  # fmt: skip
        return replace(spec, **changes)

    def trial(self, name: str, n: int, contender_name: str | None = None) -> dict[str, Any]:
        contender = CONTENDERS[contender_name or name]
        if contender.kind in ("ort", "torch"):
            specs = [self.spec(contender, [i], n) for i in range(n)]
        else:
            specs = [self.spec(contender, list(range(n)), n)]
        load_start = os.getloadavg()[0]
        groups = run_groups(specs, self.work, self.args.warmup_s + self.args.duration_s + 300)
        row = {**trial_row(groups, self.period), "load_start": load_start, "load_end": os.getloadavg()[0]}
        self.trials.append((name, row))
        print_trials([(name, row)])
        if self.on_trial is not None:
            self.on_trial()
        return row

    def n_max(self, name: str) -> tuple[int, int | None]:
        kind = CONTENDERS[name].kind
        limit = self.args.max_procs if kind in ("ort", "torch") else self.args.max_n
        start = self.args.start_n if kind not in ("ort", "torch") else 1
        return search_n_max(
            lambda n: self.trial(name, n)["passed"], start=start, limit=limit, resolution=self.args.resolution
        )

    def live(self, n: int) -> tuple[list[dict[str, Any]], dict[str, Any]]:
        """Live episodes at the operating point: the http contender with n robots, the first few live."""
        a, card = self.args, self.model.card
        count = min(a.live_robots, n, a.live_episodes)
        seeds = list(range(a.live_seed, a.live_seed + a.live_episodes))
        limit = _episode_limit(card)
        duration = -(-len(seeds) // count) * (limit + 2) * self.period + 5.0
        live = LiveSpec(card["env_id"], card.get("env_kwargs") or {}, card.get("obs_keys"), seeds)
        contender = CONTENDERS["http"]
        specs = [self.spec(contender, list(range(count)), n, live=live, obs_path=None, fail_fast_s=0.0)]
        if n > count:
            specs.append(self.spec(contender, list(range(count, n)), n, duration_s=duration, fail_fast_s=0.0))
        groups = run_groups(specs, self.work, a.warmup_s + duration + 600)
        row = {**trial_row(groups, self.period), "load_start": os.getloadavg()[0]}
        episodes = [e for robot in groups[0]["robots"] for e in robot["episodes"]]
        return episodes, row

    def reference(self) -> list[dict[str, Any]]:
        """One robot served cold at the card's settings, alone: the episode runner, one request per step."""
        a, card = self.args, self.model.card
        rollout = RolloutSettings(
            episodes=a.live_episodes, seed=a.live_seed, progress=False, transport="http"
        )
        with HttpPolicy(self.start_service().url) as policy:
            report = run_episodes(policy, card["env_id"], card, rollout)
        return [{"seed": r.seed, "tasks": r.total_return, "success": r.success} for r in report.results]


def _episode_limit(card: dict[str, Any]) -> int:
    env = make_env(card["env_id"], **(card.get("env_kwargs") or {}))
    try:
        return int(getattr(env.spec, "max_episode_steps", None) or 1000)
    finally:
        env.close()


def run_model(
    name: str, args: argparse.Namespace, work: Path, save: Callable[[dict[str, Any]], None]
) -> dict[str, Any]:
    """One model's contenders, searched (or at --n), then its live episodes; `save(partial)` after each trial."""
    model = prepare_model(name, args, work)
    obs_path = replay_observations(args, model.card, work)
    fleet = Fleet(model, args, work, obs_path)
    fleet.on_trial = lambda: save({"model": name, "trials": [{"contender": c, **r} for c, r in fleet.trials]})
    print(f"\n== {name}: {model.path} ({model.card['width']}x{model.card['depth']}, "
          f"{model.card['sampler']['num_samples']} chains x {model.card['sampler']['steps']} steps; "
          f"--precision {args.precision}: {model.precision})", flush=True)  # fmt: skip
    out: dict[str, Any] = {"model": name, "path": str(model.path), "precision": model.precision,
                           "card_sampler": model.card["sampler"], "min_steps": model.min_steps}  # fmt: skip
    try:
        live = args.live_episodes > 0 and name == "kitchen" and args.before_root is None
        reference = fleet.reference() if live else []
        n_max = {}
        if args.before_root is not None:
            out["before_after"] = before_after(fleet, args)
            args = argparse.Namespace(**{**vars(args), "contenders": []})
        for contender in args.contenders:
            if args.n:
                for n in args.n:
                    fleet.trial(contender, n)
                continue
            n_max[contender] = fleet.n_max(contender)
        out["n_max"] = {k: {"passed": low, "failed": high} for k, (low, high) in n_max.items()}
        if n_max:
            print_summary(name, n_max, {k: _limit(k, args) for k in n_max})
        if live:
            op_n = args.op_n or n_max.get("http", (1, None))[0] or 1
            episodes, row = fleet.live(op_n)
            out["live"] = {"n": op_n, "trial": row, "episodes": episodes, "reference": reference,
                           "comparison": success_comparison(episodes, reference)}  # fmt: skip
            print(f"\nlive episodes at N = {op_n}: {json.dumps(out['live']['comparison'], indent=1)}")
    finally:
        fleet.stop_service()
    out["trials"] = [{"contender": c, **row} for c, row in fleet.trials]
    return out


def before_after(fleet: Fleet, args: argparse.Namespace) -> list[dict[str, Any]]:
    """Each contender at each --n, served from --before-root and then from this checkout, --rounds times in
    turn; the ratios of the two services' CPU per action and misses."""
    rows = []
    for contender in args.contenders:
        for n in args.n or [args.start_n]:
            runs: dict[str, list[dict[str, Any]]] = {"before": [], "after": []}
            for _ in range(args.rounds):
                for label, root in (("before", args.before_root), ("after", None)):
                    fleet.use_root(root)
                    runs[label].append(fleet.trial(f"{contender}@{label}", n, contender))
            cpu = {k: [r["service_cpu_ms_per_action"] or 0.0 for r in v] for k, v in runs.items()}
            row = {
                "contender": contender, "n": n, "rounds": args.rounds,
                "before_cpu_ms_per_action": cpu["before"], "after_cpu_ms_per_action": cpu["after"],
                "cpu_ratio_before_over_after": float(np.mean(cpu["before"]) / max(np.mean(cpu["after"]), 1e-9)),
                "before_switches_per_action": [r["service_switches_per_action"] for r in runs["before"]],
                "after_switches_per_action": [r["service_switches_per_action"] for r in runs["after"]],
                "before_misses": [r["misses"] for r in runs["before"]],
                "after_misses": [r["misses"] for r in runs["after"]],
                "before_p99_ms": [r["p99_ms"] for r in runs["before"]],
                "after_p99_ms": [r["p99_ms"] for r in runs["after"]],
            }  # fmt: skip
            rows.append(row)
            print(f"\n{contender} at N = {n}: service CPU per action before/after "
                  f"{row['cpu_ratio_before_over_after']:.2f}x (before {cpu['before']}, after {cpu['after']}); misses "
                  f"before {row['before_misses']}, after {row['after_misses']}; service context switches per "
                  f"action before {_rounded(row['before_switches_per_action'])}, after "
                  f"{_rounded(row['after_switches_per_action'])}", flush=True)  # fmt: skip
    fleet.use_root(None)
    return rows


def _rounded(values: list[float | None]) -> list[float | None]:
    return [None if v is None else round(v, 2) for v in values]


def _limit(contender: str, args: argparse.Namespace) -> int:
    return args.max_procs if CONTENDERS[contender].kind in ("ort", "torch") else args.max_n


def _names(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m bench.fleet", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--models", type=_names, default=["kitchen", "512x8"], help="kitchen, 512x8 (default both)"
    )
    p.add_argument("--kitchen-model", type=Path, default=ROOT / "models" / "kitchen.onnx")
    p.add_argument("--contenders", type=_names, default=list(CONTENDERS), help=", ".join(CONTENDERS))
    p.add_argument("--rate-hz", type=float, default=12.5)
    p.add_argument("--duration-s", type=float, default=60.0, help="measured seconds per N")
    p.add_argument("--warmup-s", type=float, default=5.0, help="seconds every robot runs before the window")
    p.add_argument(
        "--fail-fast-s",
        type=float,
        default=10.0,
        help="a trial with a miss stops once its window has run this long (0: never early)",
    )
    p.add_argument(
        "--n",
        type=lambda t: [int(x) for x in _names(t)],
        default=None,
        help="try these N only, no search (e.g. 64)",
    )
    p.add_argument("--start-n", type=int, default=8, help="the service's search starts here (baselines at 1)")
    p.add_argument("--max-n", type=int, default=256)
    p.add_argument("--max-procs", type=int, default=32, help="most robot processes for in-process samplers")
    p.add_argument("--resolution", type=float, default=0.125, help="bisection stops within this fraction")
    p.add_argument(
        "--steps", type=int, default=None, help="Langevin steps of the warm rows (default: the card's)"
    )
    p.add_argument(
        "--deadline-fraction", type=float, default=0.8, help="deadline_ms as a fraction of the period"
    )
    p.add_argument("--threads", type=int, default=2, help="irvs-service --threads")
    p.add_argument(
        "--precision", default="auto", help="irvs-service --precision (and the in-process samplers')"
    )
    p.add_argument("--max-batch", type=int, default=256, help="irvs-service --max-batch")
    p.add_argument("--service-args", default="", help="more irvs-service flags, e.g. '--max-delay-ms 4'")
    p.add_argument(
        "--dataset", default=None, help="replay observations from this dataset (default: generated)"
    )
    p.add_argument("--replay-episodes", type=int, default=8)
    p.add_argument("--live-episodes", type=int, default=30)
    p.add_argument("--live-robots", type=int, default=6)
    p.add_argument("--live-seed", type=int, default=200000)
    p.add_argument(
        "--op-n", type=int, default=None, help="robots at the live operating point (default: N_max)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--before-root",
        type=Path,
        default=None,
        help="a before/after: every contender at every --n served from this other checkout of the "
        "project, then from this one, --rounds times in turn (no search, no live episodes)",
    )
    p.add_argument("--rounds", type=int, default=2, help="before/after rounds")
    p.add_argument(
        "--render",
        type=Path,
        default=None,
        help="print the docs' tables (markdown) of an earlier run's JSON and exit",
    )
    p.add_argument("--work", type=Path, default=None, help="folder for data, exports and group files")
    p.add_argument("--json", type=Path, default=Path("bench/results/fleet.json"))
    args = p.parse_args(argv)
    unknown = [c for c in args.contenders if c not in CONTENDERS]
    if unknown:
        p.error(f"unknown contenders {unknown}: choose from {', '.join(CONTENDERS)}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.render is not None:
        print(markdown(json.loads(args.render.read_text())))
        return 0
    work = args.work or Path(tempfile.mkdtemp(prefix="irvs-fleet-"))
    work.mkdir(parents=True, exist_ok=True)
    command = "python -m bench.fleet " + " ".join(sys.argv[1:] if argv is None else argv)
    load_start = os.getloadavg()
    models: list[dict[str, Any]] = []

    def report(partial: dict[str, Any] | None = None) -> dict[str, Any]:
        return {
            "benchmark": "fleet", "command": command, "complete": partial is None,
            "machine": {**machine(), "cpu_flags": cpu_flags(), "load_start": load_start,
                        "load_end": os.getloadavg()},
            "settings": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
            "models": models + ([partial] if partial is not None else []),
        }  # fmt: skip

    def save(partial: dict[str, Any]) -> None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report(partial), indent=2) + "\n")

    for name in args.models:
        models.append(run_model(name, args, work, save))
    final = report()
    write_json(args.json, final)
    print("\n" + markdown(final))
    return 0


if __name__ == "__main__":
    # The project's log lines, no third-party warnings (gymnasium's environment checker warns on every reset).
    setup_output()
    raise SystemExit(main())
