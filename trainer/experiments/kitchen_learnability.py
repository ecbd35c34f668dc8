"""The kitchen data's two checks (issue 31): can the scripted controller do the kitchen, and can a policy that
sees only the observation learn it from the data?

1. **Controller check.** The scripted controller with the data's action noise (`DEFAULT_NOISE`) on seeded
   evaluation starts (`irvs/FrankaKitchen-v1` with the data's reset noise, the env's 280-step limit): how often it
   completes all four tasks, each task's rate, the mean number of tasks and of steps.
2. **Learnability.** BC (`trainer fit --algo bc`: the project's own trainer, `trainer/algos/explicit.py`) trained on
   `complete` data, rolled out (`trainer.evaluate`, the clients' episode runner) on the same evaluation seeds,
   which are disjoint from the data's. The bar: BC's tasks per episode are at least `bar` (0.9) of the noisy
   controller's. Beside it, where BC goes wrong: its action error against the controller's noise-free action on
   held-out episodes (seeds disjoint from both), by controller phase.

   `--algo irvs` (or `ibc`) runs the same check for the energy model: the same data, starts and diagnostics,
   its counter-example chains set by `--chain-steps`, rolled out with the kitchen model's 64 chains (x the cpu
   preset's 50 steps) at eta_inv 0 (the likeliest action, no tilt: the clone of the controller). The page's bar
   reads BC's rows only.

    python -m trainer.experiments.kitchen_learnability --work WORK [--algo bc|irvs|ibc] [--docs docs/results]

writes the JSON result and prints the tables of docs/results/kitchen-data.md. The data and the fit are cached under
WORK, keyed by what they depend on.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium_robotics.envs.franka_kitchen.kitchen_env import BONUS_THRESH, OBS_ELEMENT_GOALS

from clients.console import progress as progress_bar
from service.protocol.observations import flatten_observation, flatten_observations
from trainer.config import ACTIVATIONS, check_activation, merge, preset, without_later_defaults
from trainer.datagen import kitchen, kitchen_controller, kitchen_ik
from trainer.datagen.kitchen import (
    COMPLETE_ORDER,
    default_id,
    generate_kitchen,
    make_kitchen_env,
    run_episode,
)
from trainer.diagnostics import action_error, dataset_sample, minimum_check
from trainer.evaluate import act_raw, evaluate, policy_spec
from trainer.experiments.core import machine
from trainer.experiments.kitchen_learnability_report import ALGOS, ENERGY_ALGOS, policy_name, write_page
from trainer.experiments.robotic.configuration import RoboticConfig
from trainer.fit import fit
from trainer.run import load_policy
from trainer.run_folder import CHECKPOINT_FILE

log = logging.getLogger(__name__)

# Where the checks start their episodes: the data's env seeds are data_seed * 1_000_003 + i (generate_kitchen),
# so with data seed 0 and fewer than this many episodes the evaluation and held-out seeds are never the data's.
EVAL_SEED = 50_000
HELDOUT_SEED = 60_000
# Data states of the clone check (the action error and the energy minimum's place).
CLONE_STATES = 500
# Checkpoints over a fit (a stopped fit resumes from the last).
CHECKPOINTS_PER_FIT = 20


@dataclass
class LearnabilityConfig:
    # The policy trained and rolled out: "bc" (the bar's), or an energy model ("irvs", "ibc").
    algo: str = "bc"
    # `complete` episodes the policy trains on, and the seed of their plans, noise and resets.
    data_episodes: int = 300
    data_seed: int = 0
    # Evaluation episodes (env seeds eval_seed ..), shared by the controller and the policy.
    eval_episodes: int = 50
    eval_seed: int = EVAL_SEED
    # Held-out controller episodes for the per-phase action error (env seeds heldout_seed ..).
    heldout_episodes: int = 10
    heldout_seed: int = HELDOUT_SEED
    # Std of the controller's action noise, in the data and in the controller check.
    noise: float = 0.05
    # The budget: an MLP width x depth, Adam from `lr` down to 0 over the steps (half a cosine).
    width: int = 256
    depth: int = 4
    steps: int = 30_000
    batch_size: int = 256
    lr: float = 1e-3
    train_seed: int = 0
    # Observations standardised by max(std, floor) (raw units; 0: the data's std). Several kitchen coordinates
    # (object velocities at rest) have a std near 1e-5 in the data, so a knock in a rollout would otherwise reach
    # thousands of standard deviations at the net's input.
    obs_std_floor: float = 0.0
    # Torch threads of the fit (1: the CPU seconds on the page are one core's).
    threads: int = 1
    # Energy models only: Langevin steps of the training counter-example chains, and counter-examples per
    # positive.
    chain_steps: int = 10
    counter_examples: int = 8
    # Energy models only: above 0, the chains' ends centre a proposal with this std (normalised units) and the
    # loss is ranking NCE over `proposal_samples` of its draws (trainer.algos.proposal); 0: plain InfoNCE.
    proposal_scale: float = 0.0
    proposal_samples: int = 32
    # Energy models only: the energy net's nonlinearity (trainer.config.ACTIVATIONS).
    activation: str = "relu"
    # BC's tasks per episode over the controller's, at least.
    bar: float = 0.9

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {', '.join(ALGOS)}, got {self.algo!r}")
        check_activation(self.activation)

    def overrides(self, dataset: str) -> dict[str, Any]:
        """The trainer config keys the fit trains with (over the cpu preset)."""
        out = {
            "algo": self.algo,
            "dataset": dataset,
            "seed": self.train_seed,
            "threads": self.threads,
            "network": {"width": self.width, "depth": self.depth},
            "optim": {
                "lr": self.lr,
                "lr_schedule": "cosine",
                "batch_size": self.batch_size,
                "steps": self.steps,
            },
            "data": {"obs_std_floor": self.obs_std_floor},
            # The key's value (cached_fit checkpoints every 1/CHECKPOINTS_PER_FIT of the steps, outside the key).
            "checkpoint_every": self.steps,
            "log_every": max(self.steps // 20, 1),
        }
        if self.algo in ENERGY_ALGOS:
            out["ebm"] = {
                "num_counter_examples": self.counter_examples,
                "train_sampler": {"steps": self.chain_steps},
            }
            out["network"]["activation"] = self.activation
            if self.proposal_scale:
                out["ebm"] |= {
                    "proposal_scale": self.proposal_scale,
                    "proposal_samples": self.proposal_samples,
                }
            # The kitchen model's chains (64) over the preset's steps (50; 20 and 50 give the same action error
            # on the kitchen, `python -m trainer.diagnostics`), at eta_inv 0: the clone, no tilt.
            out["inference"] = {**(RoboticConfig().inference_for("irvs") or {}), "eta_inv": 0.0}
        return out


# ------------------------------------------------------------------------------------------ controller check
def controller_check(
    episodes: int, *, seed: int = EVAL_SEED, noise: float = 0.05, progress: bool = False
) -> dict[str, Any]:
    """The scripted controller with N(0, noise^2) action noise on env seeds seed .. seed + episodes - 1, each run
    until the env ends it (all four tasks, or its step limit), as evaluation runs a policy."""
    env = make_kitchen_env()
    started = time.process_time()
    rows = []
    for index in progress_bar(range(episodes), desc="kitchen controller", disable=not progress):
        # The noise of each episode has its own generator, so any one episode can be replayed alone.
        rng = np.random.default_rng([seed, index])
        record = run_episode(env, list(COMPLETE_ORDER), seed + index, rng, noise=noise, to_limit=True)
        done_at = {
            task: step for task in COMPLETE_ORDER if (step := completion_step(record, task)) is not None
        }
        rows.append(
            {
                "seed": seed + index,
                "tasks": float(record.rewards.sum()),
                "steps": len(record.actions),
                **done_at,
            }
        )
    env.close()
    tasks = np.array([r["tasks"] for r in rows])
    return {
        "episodes": episodes,
        "seed": seed,
        "noise": noise,
        "all_four_rate": float(np.mean(tasks == 4)),
        "mean_tasks": float(tasks.mean()),
        "tasks": tasks.tolist(),
        "per_task_rate": {t: float(np.mean([t in r for r in rows])) for t in COMPLETE_ORDER},
        "mean_steps": float(np.mean([r["steps"] for r in rows])),
        "max_steps": int(np.max([r["steps"] for r in rows])),
        "cpu_seconds": time.process_time() - started,
    }


def completion_step(record: Any, task: str) -> int | None:
    """The first step at which `task` is within the env's bonus distance of its goal (None: never)."""
    achieved = np.asarray(record.observations["achieved_goal"][task])[1:]
    hits = np.flatnonzero(np.linalg.norm(achieved - OBS_ELEMENT_GOALS[task], axis=1) < BONUS_THRESH)
    return int(hits[0]) + 1 if len(hits) else None


# ---------------------------------------------------------------------------------------------- data and fit
def _key(payload: Any) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:12]


def controller_version() -> str:
    """A hash of the controller's, the IK's and the episode runner's source: cached data and controller checks
    are made again when any of them changes."""
    return _key([Path(module.__file__).read_text() for module in (kitchen, kitchen_controller, kitchen_ik)])


def cached_controller_check(cfg: LearnabilityConfig, work: Path) -> dict[str, Any]:
    """`controller_check` on the evaluation seeds, cached under WORK per config and controller version."""
    spec = {
        "episodes": cfg.eval_episodes,
        "seed": cfg.eval_seed,
        "noise": cfg.noise,
        "code": controller_version(),
    }
    file = work / "controller" / f"check-{_key(spec)}.json"
    if file.is_file():
        return json.loads(file.read_text())
    report = controller_check(cfg.eval_episodes, seed=cfg.eval_seed, noise=cfg.noise)
    file.parent.mkdir(parents=True, exist_ok=True)
    file.write_text(json.dumps(report, indent=2) + "\n")
    return report


def cached_data(cfg: LearnabilityConfig, work: Path) -> tuple[Path, float | None]:
    """The `complete` dataset under WORK (made once per episodes/seed/noise and data version); (path, CPU s)."""
    spec = {
        "episodes": cfg.data_episodes,
        "seed": cfg.data_seed,
        "noise": cfg.noise,
        "id": default_id("complete"),
        "code": controller_version(),
    }
    folder = work / "data" / f"complete-{_key(spec)}"
    stamp = folder / "made.json"
    if stamp.is_file():
        made = json.loads(stamp.read_text())
        return Path(made["path"]), made["cpu_seconds"]
    started = time.process_time()
    path = generate_kitchen(
        str(folder / "dataset"),
        variant="complete",
        episodes=cfg.data_episodes,
        noise=cfg.noise,
        seed=cfg.data_seed,
        progress=False,
    )
    cpu = time.process_time() - started
    stamp.write_text(json.dumps({"spec": spec, "path": str(path), "cpu_seconds": cpu}, indent=2) + "\n")
    return path, cpu


def cached_fit(cfg: LearnabilityConfig, dataset: Path, work: Path) -> dict[str, Any]:
    """The policy on `dataset` (trained once per config); its run folder, steps and CPU seconds."""
    config = merge(preset("cpu"), cfg.overrides(str(dataset)))
    run_dir = work / "runs" / f"{cfg.algo}-{_key(without_later_defaults(config.to_dict()))}"
    done = run_dir / "fit.json"
    if done.is_file():
        return json.loads(done.read_text())
    key_config = without_later_defaults(config.to_dict())
    # Checkpoints on the way, so a stopped fit goes on where it was. The folder's key keeps the config without
    # them (they do not change the fit), so fits made before this find their cache.
    config.checkpoint_every = max(config.optim.steps // CHECKPOINTS_PER_FIT, 1)
    checkpoint = run_dir / CHECKPOINT_FILE
    done_before = int(torch.load(checkpoint, weights_only=False)["step"]) if checkpoint.is_file() else 0
    if done_before:
        log.info("%s: resuming at step %d of %d", run_dir.name, done_before, config.optim.steps)
    torch.set_num_threads(cfg.threads)
    started = time.process_time()
    fit(config, run_dir, progress=False, resume=bool(done_before))
    piece = time.process_time() - started
    remaining = config.optim.steps - done_before
    info: dict[str, Any] = {
        "run_dir": str(run_dir),
        "steps": config.optim.steps,
        # A resumed fit's earlier pieces were not timed: its last piece's CPU per step over all the steps.
        "cpu_seconds": piece * config.optim.steps / remaining if remaining > 0 else None,
        "config": key_config,
    }
    if done_before:
        info["resumed_at_step"] = done_before
    done.write_text(json.dumps(info, indent=2) + "\n")
    return info


# ---------------------------------------------------------------------------------------------- evaluations
def evaluate_policy(run_dir: Path, episodes: int, seed: int) -> dict[str, Any]:
    """Roll the run out (its own inference settings) on env seeds seed .. seed + episodes - 1 (the clients'
    runner, all episodes in lockstep)."""
    started = time.process_time()
    report = evaluate(load_policy(run_dir), episodes=episodes, seed=seed, parallel=episodes, progress=False)
    tasks = np.array([r.total_return for r in report.results])
    return {
        "episodes": episodes,
        "seed": seed,
        "mean_tasks": float(tasks.mean()),
        "all_four_rate": float(np.mean(tasks == 4)),
        "tasks": tasks.tolist(),
        "mean_steps": report.mean_steps,
        "cpu_seconds": time.process_time() - started,
    }


def phase_errors(run_dir: Path, episodes: int, seed: int, noise: float) -> dict[str, dict[str, float]]:
    """The policy's mean absolute action error against the controller's noise-free action, by controller phase,
    on `episodes` held-out noisy controller episodes (env seeds seed ..): where the policy and the demonstrator
    part ways."""
    policy = load_policy(run_dir)
    spec = policy_spec(policy)
    keys = policy.dataset.obs_keys
    env = make_kitchen_env()
    observations, clean, phases = [], [], []

    def record(_: int, controller: Any) -> None:
        command = controller.command()
        clean.append(controller.ik.action(command.pos, command.rot, command.finger))
        phases.append(command.phase)

    for index in range(episodes):
        rng = np.random.default_rng([seed, index])
        episode = run_episode(
            env, list(COMPLETE_ORDER), seed + index, rng, noise=noise, to_limit=True, on_step=record
        )
        # The observations the actions were taken in (Minari's last one has no action).
        observations.append(flatten_observations(episode.observations, keys)[: len(episode.actions)])
    env.close()
    with torch.no_grad():
        predicted, _ = act_raw(policy, np.concatenate(observations), spec, None)
    error = np.abs(predicted - np.clip(np.asarray(clean), -1.0, 1.0)).mean(axis=1)
    names = np.asarray(phases)
    out = {}
    for name in sorted(set(phases), key=phases.index):
        picked = error[names == name]
        out[name] = {"steps": int(len(picked)), "mean_abs_error": float(picked.mean())}
    out["all"] = {"steps": int(len(error)), "mean_abs_error": float(error.mean())}
    return out


def failures(run_dir: Path, seeds: list[int], tail: int = 40) -> dict[str, Any]:
    """Where the policy's failed episodes end: each one rolled out again alone (env seed as in the evaluation)
    with the controller reading every state the policy reaches, so that the controller's phase names what the
    policy should be doing there. Per episode: the tasks of the re-roll, the controller's most common phase over
    its last `tail` steps and the policy's mean absolute action error against the controller's action there."""
    policy = load_policy(run_dir)
    spec = policy_spec(policy)
    keys = policy.dataset.obs_keys
    env = make_kitchen_env()
    rows = []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        controller = kitchen_controller.KitchenController(kitchen_ik.FrankaIK(env), list(COMPLETE_ORDER))
        phases, errors, tasks = [], [], 0.0
        while True:
            clean = np.clip(controller.act(), -1.0, 1.0)
            phases.append(controller.command().phase)
            with torch.no_grad():
                action, _ = act_raw(policy, flatten_observation(obs, keys)[None], spec, None)
            errors.append(float(np.abs(action[0] - clean).mean()))
            obs, reward, terminated, truncated, _ = env.step(action[0])
            tasks += float(reward)
            if terminated or truncated:
                break
        last = phases[-tail:]
        stuck = max(set(last), key=last.count)
        rows.append(
            {"seed": seed, "tasks": tasks, "phase": stuck, "tail_error": float(np.mean(errors[-tail:]))}
        )
    env.close()
    by_phase: dict[str, int] = {}
    for row in rows:
        by_phase[row["phase"]] = by_phase.get(row["phase"], 0) + 1
    return {"tail_steps": tail, "episodes": rows, "by_phase": by_phase}


# --------------------------------------------------------------------------------------------------- the run
@dataclass
class LearnabilityResult:
    config: dict[str, Any]
    controller: dict[str, Any]
    policy: dict[str, Any]
    fit: dict[str, Any]
    data: dict[str, Any]
    phases: dict[str, dict[str, float]] = field(default_factory=dict)
    failures: dict[str, Any] = field(default_factory=dict)
    # At the data's states: the action error, and (energy models) the energy gap between the sampler's pick and
    # the data's action (trainer.diagnostics.minimum_check).
    clone: dict[str, Any] = field(default_factory=dict)

    @property
    def ratio(self) -> float:
        return self.policy["mean_tasks"] / max(self.controller["mean_tasks"], 1e-9)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["ratio"] = self.ratio
        out["passes"] = bool(self.ratio >= self.config["bar"])
        return out


def run(cfg: LearnabilityConfig, work: Path) -> LearnabilityResult:
    """Both checks, with the data and the fit cached under `work`."""
    work.mkdir(parents=True, exist_ok=True)
    controller = cached_controller_check(cfg, work)
    log.info(
        "controller: %.2f tasks per episode, all four in %.0f%%",
        controller["mean_tasks"],
        100 * controller["all_four_rate"],
    )
    dataset, data_cpu = cached_data(cfg, work)
    fit_info = cached_fit(cfg, dataset, work)
    run_dir = Path(fit_info["run_dir"])
    checks = cached_checks(cfg, run_dir)
    data = {"path": str(dataset), "episodes": cfg.data_episodes, "cpu_seconds": data_cpu}
    fit_summary = {k: v for k, v in fit_info.items() if k != "config"}
    return LearnabilityResult(
        asdict(cfg),
        controller,
        checks["policy"],
        fit_summary,
        data,
        checks["phases"],
        checks["failures"],
        checks["clone"],
    )


def cached_checks(cfg: LearnabilityConfig, run_dir: Path) -> dict[str, Any]:
    """The policy's rollouts, per-phase errors, failed episodes' re-rolls and clone check, saved in its run folder
    (keyed by the episodes and seeds they use and the controller's code), so a page is rebuilt in minutes."""
    spec = {
        "eval": [cfg.eval_episodes, cfg.eval_seed],
        "heldout": [cfg.heldout_episodes, cfg.heldout_seed, cfg.noise],
        "clone_states": CLONE_STATES,
        "code": controller_version(),
    }
    file = run_dir / f"checks-{_key(spec)}.json"
    if file.is_file():
        return json.loads(file.read_text())
    rolled = evaluate_policy(run_dir, cfg.eval_episodes, cfg.eval_seed)
    phases = (
        phase_errors(run_dir, cfg.heldout_episodes, cfg.heldout_seed, cfg.noise)
        if cfg.heldout_episodes
        else {}
    )
    failed = [cfg.eval_seed + i for i, tasks in enumerate(rolled["tasks"]) if tasks < 4]
    checks = {
        "policy": rolled,
        "phases": phases,
        "failures": failures(run_dir, failed) if failed else {},
        "clone": clone_check(run_dir),
    }
    file.write_text(json.dumps(checks, indent=2) + "\n")
    return checks


def clone_check(run_dir: Path, states: int = CLONE_STATES) -> dict[str, Any]:
    """The policy at `states` of its training data's states (seeded): action MSE (normalised units; its own
    inference settings at eta_inv 0) and, for energy models, the share of states whose pick is below the data's
    action in energy and the mean gap E(pick) - E(data)."""
    policy = load_policy(run_dir)
    sample = dataset_sample(policy, states)
    return {
        "states": len(sample.obs),
        "action_mse": action_error(policy, sample)["mse"],
        **minimum_check(policy, sample),
    }


def table(result: dict[str, Any]) -> str:
    """The checks as a markdown table (one row each for the controller and the policy) and the per-phase
    errors."""
    cfg, c, rolled = result["config"], result["controller"], result["policy"]
    lines = [
        "| policy | episodes | tasks per episode | all four | mean steps |",
        "| --- | --- | --- | --- | --- |",
        f"| scripted controller (noise {cfg['noise']:g}) | {c['episodes']} | {c['mean_tasks']:.2f} | "
        f"{c['all_four_rate']:.0%} | {c['mean_steps']:.0f} |",
        f"| {policy_name(cfg)}, {result['fit']['steps']} steps | {rolled['episodes']} | "
        f"{rolled['mean_tasks']:.2f} ({result['ratio']:.0%} of the controller's) | "
        f"{rolled['all_four_rate']:.0%} | {rolled['mean_steps']:.0f} |",
    ]
    clone = result.get("clone") or {}
    if clone:
        below = clone.get("pick_below_data")
        lines += [
            "",
            f"At {clone['states']} of its data's states: action MSE {clone['action_mse']:.4f} (normalised units)"
            + (
                ""
                if below is None
                else f"; its pick is below the data's action in energy in {below:.0%} of them, by "
                f"{-clone['mean_gap']:.2f} on average"
            ),
        ]
    if result.get("phases"):
        lines += [
            "",
            "| controller phase | held-out steps | the policy's mean abs action error |",
            "| --- | --- | --- |",
        ]
        for name, row in result["phases"].items():
            lines.append(f"| {name} | {row['steps']} | {row['mean_abs_error']:.4f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m trainer.experiments.kitchen_learnability",
        description="The kitchen controller check and the learnability check on complete data: BC (the bar's) "
        "or an energy model trained on the controller's episodes and rolled out on the controller's starts.",
    )
    defaults = LearnabilityConfig()
    parser.add_argument("--work", required=True, help="folder for the cached data and fit")
    parser.add_argument(
        "--algo",
        choices=ALGOS,
        default=defaults.algo,
        help="the policy to train: bc (the bar's) or an energy model (irvs, ibc; rolled out at eta_inv 0)",
    )
    parser.add_argument("--out", default=None, help="write the JSON result here")
    parser.add_argument(
        "--docs",
        type=Path,
        default=None,
        help="save the result under DOCS/kitchen-data/ and rewrite DOCS/kitchen-data.md from every saved one "
        "(e.g. docs/results)",
    )
    for name in (
        "data_episodes",
        "eval_episodes",
        "heldout_episodes",
        "steps",
        "width",
        "depth",
        "batch_size",
        "train_seed",
        "chain_steps",
        "counter_examples",
        "proposal_samples",
    ):
        parser.add_argument(f"--{name.replace('_', '-')}", type=int, default=getattr(defaults, name))
    parser.add_argument(
        "--proposal-scale",
        type=float,
        default=defaults.proposal_scale,
        help="energy models: counter-examples from a proposal of this std around the chains' ends, with the "
        "ranking-NCE correction (normalised units; 0: the chains' ends, plain InfoNCE)",
    )
    parser.add_argument(
        "--activation",
        choices=ACTIVATIONS,
        default=defaults.activation,
        help="energy models: the energy net's nonlinearity (relu: the paper's, E piecewise linear in (a, G); "
        "silu: E smooth, with curved minima)",
    )
    parser.add_argument("--lr", type=float, default=defaults.lr)
    parser.add_argument("--noise", type=float, default=defaults.noise)
    parser.add_argument(
        "--obs-std-floor",
        type=float,
        default=defaults.obs_std_floor,
        help="standardise observations by max(std, this) (raw units; 0: the data's std)",
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    cfg = LearnabilityConfig(**{k: v for k, v in vars(args).items() if k not in ("work", "out", "docs")})
    started = time.time()
    result = run(cfg, Path(args.work)).to_dict()
    result["wall_seconds"] = time.time() - started
    result["machine"] = machine()
    given = sys.argv[1:] if argv is None else argv
    result["command"] = " ".join(["python -m trainer.experiments.kitchen_learnability", *given])
    print(table(result))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    if args.docs:
        print(f"wrote {write_page(result, args.docs)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
