"""The paper's left-most-goal navigation experiments (section 5.1, Figure 4): IRvS against explicit RvS and BC on
discontinuity (delta), dimension (D) and extrapolation (test goal radius epsilon).

`trainer reproduce navigation` generates one dataset per (D, delta) setting, trains every algorithm on every seed,
chooses IRvS's eta_inv on a separate training seed and separate episodes (never the test episodes), rolls the test
episodes out in lockstep (one batched sampler call per step for all live episodes), draws the plots and rewrites
docs/results/navigation.md. Runs are cached in the work folder by their resolved config: a rerun with the same
settings re-evaluates without retraining, so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import resource
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from clients.envs import LEFTMOST_GOAL, make_env
from trainer.config import TrainConfig, default_eta_inv, merge, preset
from trainer.datagen.leftmost import DEFAULT_NOISE, LeftmostSpec, generate_leftmost
from trainer.evaluate import act_raw, evaluate, policy_spec
from trainer.experiments.core import (
    Clock,
    Sweep,
    cached_fit,
    fit_seconds,
    is_finished,
    machine,
    markdown_table,
    render,
    save_results,
)
from trainer.experiments.core import load_results as load_core_results
from trainer.experiments.report import claims_table
from trainer.run import TrainedPolicy, load_policy

log = logging.getLogger(__name__)

ALGOS = ("irvs", "rvs", "bc")
EXPERIMENTS = ("delta", "dim", "radius")
# `--experiments ablation` runs the defaults' ablation (its own results file, ablation.json).
ABLATION = "ablation"
LABELS = {"irvs": "IRvS", "rvs": f"RvS (eta_inv={default_eta_inv('rvs'):g})", "bc": "BC"}
# Episode seeds: test episodes and selection episodes never overlap (and neither overlaps the data's rng).
TEST_EPISODE_SEED = 1_000_000
SELECTION_EPISODE_SEED = 2_000_000


@dataclass
class NavigationConfig:
    # Demonstrations (behaviour episodes) per dataset, as the paper.
    size: int = 100_000
    # Relative behaviour noise of the data-collecting policy.
    noise: float = DEFAULT_NOISE
    # Training seeds of the reported runs (mean +- std over them).
    seeds: tuple[int, ...] = (0, 1, 2)
    # Training seed of the IRvS run that chooses eta_inv; None chooses on the first reported seed's run (still on
    # separate selection episodes, never the test episodes).
    selection_seed: int | None = 100
    # Test episodes per (setting, algorithm, seed).
    test_episodes: int = 1000
    # Episodes per eta_inv candidate when choosing it.
    selection_episodes: int = 300
    # IRvS eta_inv candidates (0 and values below 1 included: the tilt must earn its place); the explicit RvS
    # tilt is the paper's 10 (`trainer.config.default_eta_inv`).
    eta_grid: tuple[float, ...] = (0.0, 0.3, 1.0, 3.0, 10.0)
    # Which experiments to run; each writes its own results file, and the doc shows every file present.
    experiments: tuple[str, ...] = ("delta", "dim", "radius")
    # The three experiments: delta at D=2, D with independent goals, test radius at D=2 (models of D=2).
    deltas: tuple[float, ...] = (1e-1, 1e-2, 1e-3, 1e-4)
    dims: tuple[int, ...] = (1, 2, 4, 8, 16)
    radii: tuple[float, ...] = (0.1, 0.2, 0.4, 0.7, 1.0)
    # Gradient steps and batch of every method (the same training samples for all; 3200 steps: at 800 IRvS's
    # success spread 0.1-0.53 over seeds, at 3200 0.83-0.84).
    steps: int = 3200
    batch_size: int = 128
    # Energy-model settings changed from the cpu preset (the ablation's rows; empty for the reported runs).
    ebm_overrides: dict[str, Any] = field(default_factory=dict)
    network_overrides: dict[str, Any] = field(default_factory=dict)
    optim_overrides: dict[str, Any] = field(default_factory=dict)
    # Training processes at a time (each with one torch thread).
    jobs: int = 2
    # Trajectory figure (paper Figure 4b): delta and number of start states.
    trajectory_delta: float = 1e-4
    trajectory_starts: int = 12
    algos: tuple[str, ...] = ALGOS

    def __post_init__(self) -> None:
        unknown = sorted(set(self.experiments) - set(EXPERIMENTS) - {ABLATION})
        if unknown:
            raise ValueError(f"unknown experiment(s) {unknown}; choose from {list(EXPERIMENTS)}")
        unknown = sorted(set(self.algos) - set(ALGOS))
        if unknown:
            raise ValueError(f"unknown algorithm(s) {unknown}; choose from {list(ALGOS)}")
        if not self.seeds:
            raise ValueError("seeds must name at least one training seed")
        if self.test_episodes < 1 or self.selection_episodes < 1 or self.size < 1:
            raise ValueError(
                f"size, test_episodes and selection_episodes must be >= 1, got {self.size}, "
                f"{self.test_episodes}, {self.selection_episodes}"
            )


def quick_config() -> NavigationConfig:
    """The --quick variant: one seed (eta_inv chosen on separate episodes of that run), 300 test episodes, and the
    settings that show each experiment's shape within 15 minutes on two cores. Its runs are the full protocol's
    seed-0 runs (same training configs), so a full run after it reuses them.

    * delta 1e-3 is left out: like 1e-4 the goals cannot be told apart from the state there (both are the
      near-discontinuity regime the paper's 35-65% claim is about), and each setting costs one IRvS training.
    * D = 16 is left out: at 3,200 steps of a 128x2 net every method is near 0 there (IRvS 0.08, RvS and BC 0.00
      on one seed), so it decides nothing and costs as much as any other setting.
    * 120 selection episodes per candidate (the full protocol's 300): one standard error is at most 0.046, so the
      smallest difference between candidates that decided a choice on the full protocol (0.11 at D = 2) is 2.4
      of them; at 200 the protocol took 15.4 minutes on two idle cores, selection most of its evaluation."""
    return NavigationConfig(
        seeds=(0,),
        selection_seed=None,
        test_episodes=300,
        selection_episodes=120,
        deltas=(1e-1, 1e-2, 1e-4),
        dims=(1, 2, 4, 8),
    )


def train_config(algo: str, dataset: str, seed: int, config: NavigationConfig) -> TrainConfig:
    """One run's config: the `cpu` preset's values (trainer/config.py says why each is what it is) with the
    task's return definition and a budget equal for every method: the same steps x batch, i.e. the same number of
    training samples (the CPU seconds each method spent are reported beside the results). The explicit models
    keep their own 256x2 MLPs; `ablation` overrides one energy-model setting at a time."""
    base = preset("cpu")
    return merge(
        base,
        {
            "algo": algo,
            "dataset": dataset,
            "seed": seed,
            "threads": 1,
            "log_every": 50,
            "checkpoint_every": 500,
            # G in {0, 1}: whether the episode reached the left-most goal.
            "data": {"return_definition": "cumulative"},
            "optim": {
                "batch_size": config.batch_size,
                "steps": config.steps,
                **(config.optim_overrides if algo == "irvs" else {}),
            },
            "rvs": {"num_atoms": 101, "width": 256, "depth": 2},
            "network": {"width": 256, "depth": 2}
            if algo == "bc"
            else dict(config.network_overrides if algo == "irvs" else {}),
            "ebm": dict(config.ebm_overrides if algo == "irvs" else {}),
        },
    )


# ------------------------------------------------------------------------------------------------ pipeline
@dataclass
class EvaluationTask:
    """Every roll-out one run needs, done by one process (so each run's evaluations.json has one writer)."""

    spec: LeftmostSpec
    algo: str
    seed: int
    # (episodes, episode seed, goal radius, eta_inv) rolled out as given.
    fixed: list[tuple[int, int, float, float | None]] = field(default_factory=list)
    # (episodes, episode seed, goal radius) rolled out at the dataset's chosen eta_inv (`Navigation.choose_eta`).
    chosen: list[tuple[int, int, float]] = field(default_factory=list)
    # The model's G against the data's G (`Navigation.return_agreement`).
    agreement: bool = False

    def episodes(self) -> int:
        return sum(e[0] for e in self.fixed) + sum(e[0] for e in self.chosen)


def _evaluation_job(job: tuple[Path, NavigationConfig, EvaluationTask]) -> float:
    """Run one task in a worker process; returns the CPU seconds it spent."""
    work, config, task = job
    started = time.process_time()
    _evaluate(Navigation(work, config), task)
    return time.process_time() - started


def _evaluate(nav: Navigation, task: EvaluationTask) -> None:
    """Every roll-out of `task`, each cached in its run's evaluations.json."""
    policy = nav.policy(task.spec, task.algo, task.seed)
    for episodes, seed, radius, eta in task.fixed:
        nav.success(policy, episodes=episodes, seed=seed, radius=radius, eta_inv=eta)
    if task.chosen:
        eta = nav.choose_eta(task.spec)["eta_inv"]
        for episodes, seed, radius in task.chosen:
            nav.success(policy, episodes=episodes, seed=seed, radius=radius, eta_inv=eta)
    if task.agreement:
        nav.return_agreement(policy)


class Navigation:
    """Datasets, runs and evaluations of one reproduction, cached under `work` (`trainer.experiments.core`)."""

    def __init__(self, work: Path, config: NavigationConfig, *, progress: bool = False) -> None:
        self.work = Path(work)
        self.config = config
        self.progress = progress
        # One thread: the roll-outs run outside any Trainer (which sets its own), and on a shared small CPU a
        # second spinning thread costs more than it gains for these matrix sizes.
        torch.set_num_threads(1)
        self.clock = Clock()
        self.sweep = Sweep(self.work, jobs=config.jobs, progress=progress)
        self._policies: dict[tuple[str, str, int], TrainedPolicy] = {}
        self._etas: dict[str, dict[str, Any]] = {}

    @property
    def timings(self) -> dict[str, float]:
        return dict(self.clock.wall)

    def dataset(self, spec: LeftmostSpec) -> str:
        """The setting's dataset as a D4RL-style HDF5 file (generated once; same seed for every setting)."""
        path = self.work / "data" / (spec.dataset_id().split("/")[-1] + f"-n{self.config.size}.hdf5")
        if not path.is_file():
            with self.clock.phase("datagen"):
                generate_leftmost(
                    str(path), spec=spec, size=self.config.size, noise=self.config.noise, seed=0
                )
        return str(path)

    def run_config(self, spec: LeftmostSpec, algo: str, seed: int) -> tuple[TrainConfig, str]:
        return train_config(algo, self.dataset(spec), seed, self.config), spec.dataset_id().split("/")[-1]

    def train(self, runs: list[tuple[LeftmostSpec, str, int]]) -> None:
        """Fit every run not in the cache yet, `config.jobs` processes at a time."""
        with self.clock.phase("train"):
            self.sweep.train([self.run_config(spec, algo, seed) for spec, algo, seed in runs])

    def policy(self, spec: LeftmostSpec, algo: str, seed: int) -> TrainedPolicy:
        """Train (or reuse a finished run with the same config) and load."""
        key = (spec.dataset_id(), algo, seed)
        if key in self._policies:
            return self._policies[key]
        config, label = self.run_config(spec, algo, seed)
        run_dir = self.sweep.run_dir(config, label)
        if not is_finished(run_dir, config):
            with self.clock.phase("train"):
                cached_fit(config, run_dir, progress=self.progress)
        policy = load_policy(run_dir)
        # The flat HDF5 file records the env id but not its kwargs: restore them for the roll-outs.
        policy.dataset.env_kwargs = spec.env_kwargs()
        self._policies[key] = policy
        return policy

    def success(
        self, policy: TrainedPolicy, *, episodes: int, seed: int, radius: float, eta_inv: float | None
    ) -> dict[str, Any]:
        """Success of `policy` on `episodes` episodes from episode seed `seed`; cached in the run folder, so a
        rerun (or the other protocol) with the same episodes re-reads instead of rolling out again."""
        cache = policy.run_dir / "evaluations.json"
        stored = json.loads(cache.read_text()) if cache.is_file() else {}
        key = f"episodes={episodes} seed={seed} radius={radius:g} eta_inv={eta_inv}"
        if key in stored:
            return stored[key]
        report = evaluate(
            policy,
            env_id=LEFTMOST_GOAL,
            episodes=episodes,
            seed=seed,
            parallel=episodes,
            progress=False,
            reset_options={"goal_radius": radius},
            eta_inv=eta_inv,
        )
        outcomes = np.array([r.outcome if r.outcome is not None else -1 for r in report.results])
        out = {
            "success": report.success_rate,
            "no_goal": float(np.mean(outcomes < 0)),
            "mean_steps": report.mean_steps,
        }
        stored[key] = out
        save_results(cache, stored)
        return out

    def return_agreement(self, policy: TrainedPolicy) -> dict[str, Any]:
        """The model's G (eta_inv = 0) against the data's G at 1,000 dataset states (cached in the run folder)."""
        from trainer.diagnostics import dataset_sample, return_agreement

        cache = policy.run_dir / "evaluations.json"
        stored = json.loads(cache.read_text()) if cache.is_file() else {}
        if "return_agreement" not in stored:
            stored["return_agreement"] = return_agreement(
                policy, dataset_sample(policy, 1000, seed=0), seed=0
            )
            save_results(cache, stored)
        return stored["return_agreement"]

    def choose_eta(self, spec: LeftmostSpec) -> dict[str, Any]:
        """IRvS eta_inv for a dataset: best success on the selection run and selection episodes with training goals
        (ties: the smaller eta_inv). The extrapolation settings reuse it: the test radius is not known in training."""
        if spec.dataset_id() in self._etas:
            return self._etas[spec.dataset_id()]
        seed = self.config.selection_seed if self.config.selection_seed is not None else self.config.seeds[0]
        policy = self.policy(spec, "irvs", seed)
        with self.clock.phase("select"):
            scores = {
                eta: self.success(
                    policy,
                    episodes=self.config.selection_episodes,
                    seed=SELECTION_EPISODE_SEED,
                    radius=spec.goal_radius,
                    eta_inv=eta,
                )["success"]
                for eta in self.config.eta_grid
            }
        best = max(self.config.eta_grid, key=lambda eta: (scores[eta], -eta))
        chosen = {"eta_inv": best, "selection_seed": seed, "scores": {f"{k:g}": v for k, v in scores.items()}}
        self._etas[spec.dataset_id()] = chosen
        return chosen

    def evaluation_waves(self, settings: list[tuple[LeftmostSpec, float]]) -> list[list[EvaluationTask]]:
        """The roll-outs `setting` reads for every (dataset, test radius), as one task per run, in two waves: the
        eta_inv selections and every run whose tests need no chosen eta_inv (or that is the selection run itself)
        first, then the other IRvS runs' tests. Costliest first within a wave (IRvS chains, then episodes)."""
        config = self.config
        selection_seed = config.selection_seed if config.selection_seed is not None else config.seeds[0]
        tasks: dict[tuple[str, str, int], EvaluationTask] = {}

        def task(spec: LeftmostSpec, algo: str, seed: int) -> EvaluationTask:
            return tasks.setdefault((spec.dataset_id(), algo, seed), EvaluationTask(spec, algo, seed))

        for spec, radius in settings:
            if "irvs" in config.algos:
                selection = task(spec, "irvs", selection_seed)
                for eta in config.eta_grid:
                    entry = (config.selection_episodes, SELECTION_EPISODE_SEED, spec.goal_radius, eta)
                    if entry not in selection.fixed:
                        selection.fixed.append(entry)
            for algo in config.algos:
                for seed in config.seeds:
                    t = task(spec, algo, seed)
                    if algo == "irvs":
                        if (config.test_episodes, TEST_EPISODE_SEED, radius) not in t.chosen:
                            t.chosen.append((config.test_episodes, TEST_EPISODE_SEED, radius))
                    elif (config.test_episodes, TEST_EPISODE_SEED, radius, None) not in t.fixed:
                        t.fixed.append((config.test_episodes, TEST_EPISODE_SEED, radius, None))
                if algo in ("irvs", "rvs"):
                    task(spec, algo, config.seeds[0]).agreement = True
        first = [t for t in tasks.values() if not t.chosen or (t.algo == "irvs" and t.seed == selection_seed)]
        then = [t for t in tasks.values() if t not in first]
        cost = lambda t: (t.algo != "irvs", -t.episodes())  # noqa: E731
        return [sorted(first, key=cost), sorted(then, key=cost)]

    def evaluate_all(self, settings: list[tuple[LeftmostSpec, float]]) -> None:
        """Fill every evaluation cache the experiments read, `config.jobs` processes at a time; the experiments'
        own pass then reads them (and rolls out, in this process, only what a worker could not)."""
        with self.clock.phase("evaluate"):
            worker_seconds = 0.0
            for wave in self.evaluation_waves(settings):
                if self.config.jobs > 1 and len(wave) > 1:
                    jobs = [(self.work, self.config, t) for t in wave]
                    worker_seconds += sum(self.sweep.map(_evaluation_job, jobs))
                else:
                    for t in wave:
                        _evaluate(self, t)
        # The workers' CPU seconds belong to this phase too.
        self.clock.add("evaluate", 0.0, worker_seconds)

    def setting(self, spec: LeftmostSpec, radius: float) -> dict[str, Any]:
        """Every algorithm on every seed for one (dataset, test radius) setting."""
        out: dict[str, Any] = {"spec": asdict(spec), "radius": radius, "algos": {}}
        if "irvs" in self.config.algos:
            out["irvs_selection"] = self.choose_eta(spec)
        for algo in self.config.algos:
            eta = out["irvs_selection"]["eta_inv"] if algo == "irvs" else None
            per_seed = []
            for seed in self.config.seeds:
                policy = self.policy(spec, algo, seed)
                with self.clock.phase("test"):
                    per_seed.append(
                        self.success(
                            policy,
                            episodes=self.config.test_episodes,
                            seed=TEST_EPISODE_SEED,
                            radius=radius,
                            eta_inv=eta,
                        )
                    )
            rates = np.array([r["success"] for r in per_seed])
            out["algos"][algo] = {
                "per_seed": per_seed,
                "mean": float(rates.mean()),
                "std": float(rates.std()),
                "no_goal_mean": float(np.mean([r["no_goal"] for r in per_seed])),
            }
            if algo in ("irvs", "rvs"):
                out["algos"][algo]["return_agreement"] = self.return_agreement(
                    self.policy(spec, algo, self.config.seeds[0])
                )
        log.info(
            "%s radius %g: %s",
            spec.dataset_id(),
            radius,
            ", ".join(f"{a} {v['mean']:.3f}" for a, v in out["algos"].items()),
        )
        return out


def run_navigation(
    work: Path, docs_dir: Path, config: NavigationConfig, *, command: str = "", progress: bool = False
) -> dict[str, Any]:
    """Run `config.experiments`; each writes `docs_dir/<experiment>.json` (the delta experiment also draws the
    trajectory figure), then the success plot is redrawn from every results file present."""
    docs_dir.mkdir(parents=True, exist_ok=True)
    nav = Navigation(work, config, progress=progress)
    settings = {
        "delta": [(d, LeftmostSpec(dim=2, delta=d), 0.1) for d in config.deltas],
        "dim": [(d, LeftmostSpec(dim=d), 0.1) for d in config.dims],
        "radius": [(r, LeftmostSpec(dim=2), r) for r in config.radii],
    }
    # Every run the experiments need, trained first, `config.jobs` at a time (the quick protocol's seed first).
    needed = []
    seeds = list(config.seeds)
    if config.selection_seed is not None and config.selection_seed not in seeds:
        seeds.append(config.selection_seed)
    for seed in seeds:
        for exp in [e for e in config.experiments if e in EXPERIMENTS]:
            for _, spec, _ in settings[exp]:
                for algo in config.algos:
                    if algo == "irvs" or seed in config.seeds:
                        needed.append((spec, algo, seed))
    marks = [("start", *_usage())]
    nav.train(list(dict.fromkeys(needed)))
    marks.append(("train", *_usage()))
    nav.evaluate_all(
        [
            (spec, radius)
            for exp in config.experiments
            if exp in EXPERIMENTS
            for _, spec, radius in settings[exp]
        ]
    )
    marks.append(("evaluate", *_usage()))
    results: dict[str, Any] = {}
    for exp in [e for e in config.experiments if e in EXPERIMENTS]:
        started = time.perf_counter()
        before = nav.clock.snapshot()
        rows = [{"value": value, **nav.setting(spec, radius)} for value, spec, radius in settings[exp]]
        out: dict[str, Any] = {
            "experiment": exp,
            "command": command,
            "config": asdict(config),
            "train_configs": {a: train_config(a, "<dataset>", 0, config).to_dict() for a in config.algos},
            "rows": rows,
        }
        if exp == "delta" and {"irvs", "rvs"} <= set(config.algos):
            out["trajectories"] = plot_trajectories(nav, docs_dir / "trajectories.png")
        now = nav.clock.snapshot()
        out["timings"] = {k: v - before["wall"].get(k, 0.0) for k, v in now["wall"].items()}
        out["timings"]["total"] = time.perf_counter() - started
        out["cpu_timings"] = {k: v - before["cpu"].get(k, 0.0) for k, v in now["cpu"].items()}
        out["fit_seconds"] = _fit_seconds(
            nav, [(spec, a) for _, spec, _ in settings[exp] for a in config.algos]
        )
        out["machine"] = machine()
        save_results(docs_dir / f"{exp}.json", out)
        results[exp] = out
    marks.append(("experiments", *_usage()))
    # The whole command's wall time and CPU seconds of every process (training and evaluation workers included),
    # phase by phase, in every results file it wrote.
    command_timings = {
        kind: {
            name: after[k] - before[k] for (_, *before), (name, *after) in zip(marks, marks[1:], strict=False)
        }
        for k, kind in ((0, "wall"), (1, "cpu"))
    }
    for part in command_timings.values():
        part["total"] = sum(part.values())
    for exp, out in results.items():
        out["command_timings"] = command_timings
        save_results(docs_dir / f"{exp}.json", out)
    if ABLATION in config.experiments:
        results[ABLATION] = run_ablation(work, docs_dir, config, command=command, progress=progress)
    if any(e in EXPERIMENTS for e in config.experiments):
        plot_success(load_results(docs_dir), docs_dir / "success.png")
    return results


def _usage() -> tuple[float, float]:
    """Wall seconds and the CPU seconds of this process and its finished children (the sweep's workers)."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.perf_counter(), own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def load_results(docs_dir: Path) -> dict[str, dict[str, Any]]:
    """Every experiment's results file present in `docs_dir`."""
    out = {}
    for exp in EXPERIMENTS:
        path = Path(docs_dir) / f"{exp}.json"
        if path.is_file():
            out[exp] = json.loads(path.read_text())
    return out


def _fit_seconds(nav: Navigation, runs: list[tuple[LeftmostSpec, str]]) -> dict[str, dict[str, float]]:
    """Mean training wall and CPU seconds per algorithm over the experiment's runs (every seed)."""
    times: dict[str, list[dict[str, float]]] = {}
    seeds = set(nav.config.seeds) | ({nav.config.selection_seed} - {None})
    for spec, algo in dict.fromkeys(runs):
        for seed in sorted(seeds):  # type: ignore[type-var]
            config, label = nav.run_config(spec, algo, seed)
            recorded = fit_seconds(nav.sweep.run_dir(config, label))
            if recorded:
                times.setdefault(algo, []).append(recorded)
    return {
        algo: {k: float(np.mean([v[k] for v in vs])) for k in ("wall_seconds", "cpu_seconds")}
        for algo, vs in sorted(times.items())
    }


# ------------------------------------------------------------------------------------------------ plots
def rollout_paths(
    policy: TrainedPolicy, goals: np.ndarray, starts: np.ndarray, eta_inv: float | None, seed: int
) -> np.ndarray:
    """Positions [starts, horizon + 1, D] of lockstep roll-outs from given starts towards fixed goals; an episode
    that reaches a goal stays there."""
    env = make_env(LEFTMOST_GOAL, **policy.dataset.env_kwargs)
    horizon = int(env.spec.max_episode_steps) if env.spec and env.spec.max_episode_steps else 5
    envs = [make_env(LEFTMOST_GOAL, **policy.dataset.env_kwargs) for _ in starts]
    obs = np.stack(
        [
            e.reset(seed=seed + i, options={"position": s, "goals": goals})[0]
            for i, (e, s) in enumerate(zip(envs, starts, strict=True))
        ]
    )
    dim = starts.shape[1]
    paths = [obs[:, :dim].copy()]
    alive = np.ones(len(starts), dtype=bool)
    spec = policy_spec(policy, eta_inv=eta_inv)
    generator = torch.Generator().manual_seed(seed)
    for _ in range(horizon):
        actions, _ = act_raw(policy, obs, spec, generator)
        for i, e in enumerate(envs):
            if alive[i]:
                obs[i], _, terminated, truncated, _ = e.step(actions[i])
                alive[i] = not (terminated or truncated)
        paths.append(obs[:, :dim].copy())
    for e in [env, *envs]:
        e.close()
    return np.stack(paths, axis=1)


def plot_trajectories(nav: Navigation, path: Path) -> dict[str, Any]:
    """Paper Figure 4b: IRvS and RvS from the same starts towards two goals a hair apart in x (delta = 1e-4)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    config = nav.config
    spec = LeftmostSpec(dim=2, delta=config.trajectory_delta)
    rng = np.random.default_rng(7)
    goals = np.array([[0.02, 0.07], [0.02 + 0.5 * config.trajectory_delta, -0.06]])
    starts = rng.uniform(-1.0, 1.0, size=(config.trajectory_starts, 2))
    shown = [a for a in ("irvs", "rvs") if a in config.algos]
    fig, axes = plt.subplots(1, len(shown), figsize=(6 * len(shown), 5.4), squeeze=False)
    summary: dict[str, Any] = {"goals": goals.tolist(), "leftmost": 0 if goals[0, 0] < goals[1, 0] else 1}
    for ax, algo in zip(axes[0], shown, strict=True):
        policy = nav.policy(spec, algo, config.seeds[0])
        eta = None
        if algo == "irvs":
            eta = nav.choose_eta(spec)["eta_inv"]
        paths = rollout_paths(policy, goals, starts, eta, seed=3_000_000)
        end = paths[:, -1]
        dist = np.linalg.norm(end[:, None, :] - goals[None], axis=2)
        reach = spec.tolerance * np.sqrt(2)
        reached = np.where(dist.min(axis=1) <= reach, dist.argmin(axis=1), -1)
        summary[algo] = {
            "eta_inv": eta if eta is not None else policy.config.inference.eta_inv,
            "reached_goal": reached.tolist(),
            "end_positions": end.tolist(),
        }
        for p in paths:
            ax.plot(p[:, 0], p[:, 1], "-o", ms=2.5, lw=0.8, color="tab:blue", alpha=0.6)
        ax.scatter(end[:, 0], end[:, 1], s=18, color="tab:purple", zorder=3, label="end positions")
        for k, g in enumerate(goals):
            is_best = k == summary["leftmost"]
            ax.add_patch(plt.Circle(g, reach, color="tab:green" if is_best else "tab:orange", alpha=0.5))
            ax.annotate(f"goal {k + 1}" + (" (left-most)" if is_best else ""), g + [0.01, 0.012], fontsize=8)
        ax.set(
            xlim=(-0.12, 0.16),
            ylim=(-0.12, 0.14),
            aspect="equal",
            title=f"{LABELS[algo]}: {np.mean(reached >= 0):.0%} reach a goal, "
            f"{np.mean(reached == summary['leftmost']):.0%} the left-most",
        )
        ax.legend(loc="lower right", fontsize=8)
        inset = ax.inset_axes([0.02, 0.6, 0.38, 0.38])
        for p in paths:
            inset.plot(p[:, 0], p[:, 1], lw=0.6, color="tab:blue", alpha=0.6)
        inset.scatter(goals[:, 0], goals[:, 1], s=8, color="tab:green")
        inset.set(xlim=(-1.1, 1.1), ylim=(-1.1, 1.1), xticks=[], yticks=[])
    fig.suptitle(
        f"Roll-outs near a discontinuity (D=2, goals {config.trajectory_delta / 2:g} apart in x; zoom on the goals, "
        "inset: whole paths)"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return summary


def plot_success(results: dict[str, dict[str, Any]], path: Path) -> None:
    """Paper Figure 4c: success rate against epsilon, D and delta (mean +- std over seeds)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    titles = {
        "radius": ("extrapolation: test goal radius epsilon (train 0.1)", None),
        "dim": ("dimension D", 2),
        "delta": ("discontinuity delta (D=2)", 10),
    }
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for ax, (exp, (title, log_base)) in zip(axes, titles.items(), strict=True):
        ax.set(title=title, ylabel="success rate", ylim=(-0.02, 1.02))
        ax.grid(alpha=0.3)
        if exp not in results:
            ax.text(0.5, 0.5, "not run", ha="center", transform=ax.transAxes)
            continue
        res = results[exp]
        rows = res["rows"]
        xs = [r["value"] for r in rows]
        for algo in res["config"]["algos"]:
            mean = np.array([r["algos"][algo]["mean"] for r in rows])
            std = np.array([r["algos"][algo]["std"] for r in rows])
            ax.errorbar(xs, mean, yerr=std, marker="o", capsize=3, label=LABELS[algo])
        if log_base:
            ax.set_xscale("log", base=log_base)
        ax.set_xlabel(f"{len(res['config']['seeds'])} seed(s) x {res['config']['test_episodes']} episodes")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------------------------ the doc
VARIABLE = {"delta": "delta", "dim": "D", "radius": "epsilon"}
# At delta <= 1e-3 the first coordinates of the two goals differ by at most 0.001 (a tenth of the reach tolerance),
# which no feature the models learn resolves: every tilt lands on either goal about half the time (the paper's
# delta = 1e-4 claim), so a flat selection score there is the task's, not a flat landscape.
TILT_MIN_DELTA = 0.01
TITLES = {
    "delta": "Discontinuity (D = 2, test goals as in training)",
    "dim": "Dimension (independent goals, test goals as in training)",
    "radius": "Extrapolation (D = 2, trained on goal radius 0.1, tested on radius epsilon)",
}


def _cell(entry: dict[str, Any], seeds: int) -> str:
    return f"{entry['mean']:.3f} ± {entry['std']:.3f}" if seeds > 1 else f"{entry['mean']:.3f}"


def claims(results: dict[str, dict[str, Any]]) -> list[tuple[str, bool, str]]:
    """The paper's claims, each (statement, holds, measured). IRvS >= RvS allows one binomial standard error."""
    out: list[tuple[str, bool, str]] = []
    for exp, label in VARIABLE.items():
        res = results.get(exp)
        if res is None or not {"irvs", "rvs"} <= set(res["config"]["algos"]):
            continue
        n = res["config"]["test_episodes"] * len(res["config"]["seeds"])
        fails, all_rows = [], []
        for r in res["rows"]:
            i, e = r["algos"]["irvs"]["mean"], r["algos"]["rvs"]["mean"]
            se = np.sqrt(max(i * (1 - i) + e * (1 - e), 1e-12) / n)
            all_rows.append(f"{label}={r['value']:g}: {i:.3f} vs {e:.3f}")
            if i < e - se:
                fails.append(f"{label}={r['value']:g}: {i:.3f} < {e:.3f}")
        out.append((f"IRvS >= RvS at every {label}", not fails, "; ".join(fails or all_rows)))
    spreads, indistinct = [], []
    for exp, res in results.items():
        n_sel = res["config"]["selection_episodes"]
        for r in res["rows"]:
            sel = r.get("irvs_selection")
            if not sel or exp == "radius":  # the radius rows reuse the D=2 dataset's selection
                continue
            scores = list(sel["scores"].values())
            name = f"{VARIABLE[exp]}={r['value']:g}"
            if exp == "delta" and r["value"] < TILT_MIN_DELTA:
                indistinct.append(f"{name} (spread {max(scores) - min(scores):.2f})")
                continue
            spreads.append((name, max(scores) - min(scores), max(scores)))
    if spreads:
        # Two binomial standard errors of the best score on the selection episodes.
        flat = [
            f"{name} (spread {d:.2f})"
            for name, d, p in spreads
            if d < 2 * np.sqrt(max(p * (1 - p), 0.01) / n_sel)
        ]
        out.append(
            (
                "the selection scores differ across eta_inv (the tilt matters): best - worst > 2 standard errors "
                f"in every dataset whose goals the state tells apart (independent goals, delta >= {TILT_MIN_DELTA:g})",
                not flat,
                (
                    "flat: " + ", ".join(flat)
                    if flat
                    else ", ".join(f"{name}: {d:.2f}" for name, d, _ in spreads)
                )
                + (f"; not expected to differ: {', '.join(indistinct)}" if indistinct else ""),
            )
        )
    res = results.get("delta")
    if res is None:
        return out
    d4 = next((r for r in res["rows"] if abs(r["value"] - 1e-4) < 1e-12), None)
    traj = res.get("trajectories", {})
    if d4 is not None and "irvs" in d4["algos"] and "rvs" in d4["algos"]:
        i = d4["algos"]["irvs"]["mean"]
        hit = np.mean(np.array(traj["irvs"]["reached_goal"]) == traj["leftmost"]) if traj else float("nan")
        out.append(
            (
                "delta=1e-4: IRvS reaches the correct goal about half the time (0.35-0.65)",
                0.35 <= i <= 0.65,
                f"test success {i:.3f}; of the episodes that reached a goal, "
                f"{i / max(1e-9, 1 - d4['algos']['irvs']['no_goal_mean']):.0%} reached the left-most one; "
                f"{hit:.0%} of the trajectory figure's starts",
            )
        )
        e = d4["algos"]["rvs"]
        any_goal = np.mean(np.array(traj["rvs"]["reached_goal"]) >= 0) if traj else float("nan")
        out.append(
            (
                "delta=1e-4: RvS ends between the goals, rarely reaching either (no goal in >= 50% of episodes)",
                e["no_goal_mean"] >= 0.5,
                f"test success {e['mean']:.3f}, no goal reached in {e['no_goal_mean']:.1%} of test episodes; "
                f"{any_goal:.0%} of the trajectory figure's starts reach a goal",
            )
        )
    return out


def _protocol(res: dict[str, Any]) -> str:
    cfg = res["config"]
    selection = (
        f"separate training seed {cfg['selection_seed']}"
        if cfg["selection_seed"] is not None
        else "the seed-0 run itself"
    )
    head = (
        f"`{res['command']}`: training seed(s) {list(cfg['seeds'])}, {cfg['test_episodes']} test episodes per "
        f"(setting, algorithm, seed); IRvS eta_inv chosen on {selection} with {cfg['selection_episodes']} "
        f"selection episodes per candidate; "
    )
    timed = res.get("command_timings")
    if timed:
        wall, cpu = timed["wall"], timed["cpu"]
        cores = res.get("machine", {}).get("cpu_count")
        loads = res.get("machine", {}).get("load_average")
        load = f" (load average {loads[0]:.1f} at the end)" if loads else ""
        return head + (
            f"the whole command (every experiment it ran, from data to page) took {wall['total'] / 60:.1f} min "
            f"wall time here{f' on {cores} cores' if cores else ''}{load}: {wall['train'] / 60:.1f} min training "
            f"(data included), {wall['evaluate'] / 60:.1f} min evaluation, {cpu['total'] / 60:.1f} CPU-minutes over "
            "all its processes"
        )
    return (
        head
        + f"{res['timings']['total'] / 60:.1f} min wall time here"
        + (
            f" ({sum(res['cpu_timings'].values()) / 60:.1f} CPU-minutes in this process, training processes not "
            "counted)"
            if res.get("cpu_timings")
            else ""
        )
        + (
            f", {res['timings']['train'] / 60:.1f} of them training"
            if res["timings"]["train"]
            else " (evaluation only: every run is trained, or found in the cache, before the experiments; its "
            "CPU seconds are under Models and budgets)"
        )
    )


def _tables(results: dict[str, dict[str, Any]], rel: str, heading: str) -> list[str]:
    """One table per experiment (with its command), the no-goal line and the trajectory figure."""
    lines: list[str] = []
    for exp, title in TITLES.items():
        res = results.get(exp)
        lines += [f"{heading} {title}", ""]
        if res is None:
            lines += ["Not run yet.", ""]
            continue
        algos = res["config"]["algos"]
        seeds = len(res["config"]["seeds"])
        lines += [
            f"Produced by {_protocol(res)}.",
            "",
            "| " + " | ".join([VARIABLE[exp]] + [LABELS[a] for a in algos]) + " | IRvS eta_inv (selection "
            "success per candidate) | G corr. IRvS / RvS |",
            "| --- " * (len(algos) + 3) + "|",
        ]
        for r in res["rows"]:
            cells = [_cell(r["algos"][a], seeds) for a in algos]
            sel = r.get("irvs_selection")
            chosen = (
                f"{sel['eta_inv']:g} (" + ", ".join(f"{k}: {v:.2f}" for k, v in sel["scores"].items()) + ")"
                if sel
                else "-"
            )
            corr = " / ".join(
                f"{r['algos'][a]['return_agreement']['correlation']:.2f}"
                if r["algos"].get(a, {}).get("return_agreement")
                else "-"
                for a in ("irvs", "rvs")
            )
            lines.append(f"| {r['value']:g} | " + " | ".join(cells) + f" | {chosen} | {corr} |")
        no_goal = "; ".join(
            f"{VARIABLE[exp]}={r['value']:g}: "
            + ", ".join(f"{LABELS[a].split(' ')[0]} {r['algos'][a]['no_goal_mean']:.0%}" for a in algos)
            for r in res["rows"]
        )
        lines += [
            "",
            f"Episodes that reached neither goal within 5 steps: {no_goal}. G corr.: correlation of the model's G "
            "(eta_inv = 0) with the data's G at 1,000 dataset states (seed-0 run).",
            "",
        ]
        traj = res.get("trajectories")
        if traj:
            lines += [
                "#### Near a discontinuity (paper Figure 4b)",
                "",
                f"Goals {np.round(traj['goals'], 5).tolist()} (left-most: goal {traj['leftmost'] + 1}); "
                f"{res['config']['trajectory_starts']} starts uniform in [-1, 1]^2; the seed-"
                f"{res['config']['seeds'][0]} models of delta = {res['config']['trajectory_delta']:g}. Purple dots "
                "are where the episodes ended; circles are the reach tolerance.",
                "",
                f"![trajectories]({rel}/trajectories.png)",
                "",
            ]
    return lines


def _models(res: dict[str, Any]) -> str:
    cfg, tc = res["config"], res["train_configs"]
    lines = []
    if "irvs" in tc:
        c = tc["irvs"]
        lines.append(
            f"* **IRvS**: the `cpu` preset (`trainer/config.py` says why each value is what it is): energy net "
            f"{c['network']['width']}x{c['network']['depth']} (residual, "
            f"{'spectral norm' if c['network']['spectral_norm'] else 'plain dense layers'}), "
            f"{c['ebm']['num_counter_examples']} counter-examples from {c['ebm']['train_sampler']['steps']}-step "
            f"Langevin chains, gradient penalty weight {c['ebm']['grad_penalty_weight']:g}, G chains in the data's "
            f"[-1, 1]; inference {c['inference']['num_samples']} chains x {c['inference']['steps']} steps, argmin of "
            f"the tilted energy. eta_inv from {list(cfg['eta_grid'])}, chosen per dataset by success on selection "
            "episodes with training goals (episode seeds from 2,000,000; test episodes use seeds from 1,000,000), "
            "on a separate training seed in the full protocol; the extrapolation settings use the eta_inv chosen "
            "for their dataset."
        )
    if "rvs" in tc:
        c = tc["rvs"]
        lines.append(
            f"* **RvS** (explicit): categorical p(G|s) over {c['rvs']['num_atoms']} atoms and a return-conditioned "
            f"policy, both {c['rvs']['width']}x{c['rvs']['depth']} MLPs; G^ = argmax log p(G|s) + "
            f"{c['inference']['eta_inv']:g}·G (the paper's eta_inv, `trainer.config.default_eta_inv`)."
        )
    if "bc" in tc:
        c = tc["bc"]
        lines.append(f"* **BC**: {c['network']['width']}x{c['network']['depth']} MLP, MSE.")
    steps = {a: (c["optim"]["steps"], c["optim"]["batch_size"]) for a, c in tc.items()}
    fit = res.get("fit_seconds", {})
    spent = ", ".join(
        f"{LABELS[a].split(' ')[0]} {v['cpu_seconds']:.0f} CPU s ({v['wall_seconds']:.0f} s wall)"
        for a, v in fit.items()
        if isinstance(v, dict) and "cpu_seconds" in v
    )
    lines.append(
        "* **Budget**: the same number of training samples for every method ("
        + ", ".join(f"{LABELS[a].split(' ')[0]} {n} steps x batch {b}" for a, (n, b) in steps.items())
        + ")"
        + (f"; mean training time per run: {spent}" if spent else "")
        + ". The energy model spends several times the CPU seconds of the explicit models on the same samples "
        "(its counter-example chains); equal CPU seconds would give the explicit models more steps."
    )
    lines.append(
        "* The paper trains 10,000 steps with a 512x8 spectrally normalised energy net and 100-step chains, and "
        "2048x2 RvS networks with batch 16,384; here everything is sized for a shared 2-core CPU."
    )
    return "\n".join(lines)


def _ablation(res: dict[str, Any] | None, rel: str) -> str:
    if res is None:
        return "Not run yet (`trainer reproduce navigation --experiments ablation`)."
    grid = list(res["rows"][0]["mean_scores"])
    header = ["row", "what it changes", *[f"eta_inv={g}" for g in grid], "best", "G corr.", "grad-E norm +/-"]
    header += ["E range", "CPU s"]
    rows = []
    for r in res["rows"]:
        m = r["per_seed"][0]["metrics"]
        cpu = np.mean([s["fit_seconds"].get("cpu_seconds", np.nan) for s in r["per_seed"]])
        rows.append(
            [r["name"], r["what"], *(f"{r['mean_scores'][g]:.3f}" for g in grid)]
            + [f"{r['best']:.3f} (eta_inv {r['best_eta_inv']:g})", f"{r['correlation']:.2f}"]
            + [f"{m.get('grad_norm_pos', np.nan):.2f} / {m.get('grad_norm_neg', np.nan):.2f}"]
            + [f"{m.get('energy_range', np.nan):.2f}", f"{cpu:.0f}"]
        )
    seeds = ", ".join(str(x) for x in res["seeds"])
    lines = [
        f"Produced by `{res['command']}`. Dataset `{res['dataset']}` (D = 2, independent goals); every row is the "
        f"cpu preset with one change, trained on seed(s) {seeds} for {ABLATION_STEPS} steps (a quarter of the "
        'protocol\'s budget; rows named "full budget" train the protocol\'s steps, and "default, full budget" is '
        "the reported run) and scored by success on "
        f"{res['config']['selection_episodes']} selection episodes per eta_inv (episode seeds from 2,000,000: never "
        "the test episodes). \"G corr.\" is the correlation of the model's G (eta_inv = 0) with the data's G at "
        "1,000 dataset states; the gradient norms and the energy range are the training metrics of the last logged "
        "steps; CPU s is the training time of the row's run (rows without it share the default's runs).",
        "",
        *markdown_table(header, rows),
        "",
        "E over G at the data action (the default and each training change, 4 dataset states):",
        "",
        f"![E over G]({rel}/energy_over_G.png)",
    ]
    return "\n".join(lines)


def _status(results: dict[str, Any], quick: dict[str, Any]) -> str:
    missing = [e for e in EXPERIMENTS if e not in results]
    if not missing:
        return ""
    shown = [e for e in EXPERIMENTS if e in quick]
    if not results:
        where = (
            f"every table, plot and claim below is the --quick protocol's ({', '.join(shown)})"
            if shown
            else "there are no --quick results either"
        )
    else:
        where = 'its sections for them say "Not run yet"'
    return (
        f"**Status.** The full protocol has not been run for: {', '.join(missing)}; {where}. Run it with "
        "`trainer reproduce navigation` (finished runs in the work folder are reused)."
    )


def write_doc(docs_dir: Path, path: Path) -> Path:
    """Render the page from every results file in `docs_dir` (and `docs_dir/quick`); `docs_dir/notes.md`, when
    present (the written analysis), becomes its Notes section."""
    results = load_results(docs_dir)
    quick = load_results(Path(docs_dir) / "quick")
    ablation = load_core_results(docs_dir, [ABLATION]).get(ABLATION)
    if not results and not quick and ablation is None:
        raise ValueError(f"no navigation results in {docs_dir}; run `trainer reproduce navigation` first")
    rel = Path(docs_dir).name
    main = results or quick
    any_res = next(iter(main.values())) if main else None
    quick_lines: list[str] = []
    if quick and results:
        quick_lines = [
            "",
            "## The --quick variant",
            "",
            "The same models' seed-0 runs with the quick protocol (one seed, 300 test episodes, eta_inv chosen on "
            "300 separate selection episodes of the same run):",
            "",
            f"![quick: success against epsilon, D and delta]({rel}/quick/success.png)",
            "",
            *_tables(quick, f"{rel}/quick", "###"),
        ]
    notes = Path(docs_dir) / "notes.md"
    raw = [f"[`{rel}/{e}.json`]({rel}/{e}.json)" for e in results]
    raw += [f"[`{rel}/quick/{e}.json`]({rel}/quick/{e}.json)" for e in quick]
    if ablation is not None:
        raw.append(f"[`{rel}/{ABLATION}.json`]({rel}/{ABLATION}.json)")
    main_rel = rel if results else f"{rel}/quick"
    text = render(
        "navigation.md",
        status=_status(results, quick),
        size=f"{any_res['config']['size']:,}" if any_res else "100,000",
        noise=f"{any_res['config']['noise']:g}" if any_res else "0.1",
        models=_models(any_res) if any_res else "Not run yet.",
        claims="\n".join(claims_table(claims(main), ("paper claim", "holds here", "measured"))),
        rel=main_rel,
        tables="\n".join(_tables(main, main_rel, "###")),
        ablation=_ablation(ablation, rel),
        quick="\n".join(quick_lines),
        notes=notes.read_text().strip() if notes.is_file() else "None written.",
        raw=", ".join(raw) + ".",
    )
    Path(path).write_text(text)
    return Path(path)


# ------------------------------------------------------------------------------------------------ ablation
# Each row changes one setting of the cpu preset (trainer/config.py). Rows are judged on the selection episodes only
# (episode seeds from 2,000,000; never the test episodes), on training seed ABLATION_SEEDS. To fit a 2-core CPU, most
# rows are trained at a quarter of the protocol's steps (ABLATION_STEPS) and compared with the default at the same
# budget; the "full budget" rows train the protocol's steps, and "default, full budget" is the reported seed-0 run
# itself.
ABLATION_SEEDS = (0,)
ABLATION_STEPS = 800
FULL_BUDGET = -1


@dataclass(frozen=True)
class AblationRow:
    name: str
    what: str
    ebm: dict[str, Any] = field(default_factory=dict)
    network: dict[str, Any] = field(default_factory=dict)
    optim: dict[str, Any] = field(default_factory=dict)
    # Gradient steps: None for ABLATION_STEPS, FULL_BUDGET for the protocol's.
    steps: int | None = None
    # Inference overrides (evaluation only: the row shares the default's trained runs).
    inference: dict[str, Any] = field(default_factory=dict)


ABLATION_ROWS: tuple[AblationRow, ...] = (
    AblationRow("default", "the cpu preset: no spectral norm, no gradient penalty"),
    AblationRow("spectral norm", "spectral norm on every dense layer", network={"spectral_norm": True}),
    AblationRow(
        "penalty over a and G, negatives",
        "the old default: penalty weight 1, margin 1, norm over a and G, counter-examples only",
        ebm={"grad_penalty_weight": 1.0, "grad_penalty_coords": "all", "grad_penalty_samples": "negatives"},
    ),
    AblationRow(
        "penalty over a (IBC)",
        "IBC's penalty: weight 1, margin 1, norm over the action only, positives and counter-examples",
        ebm={"grad_penalty_weight": 1.0, "grad_penalty_coords": "action", "grad_penalty_samples": "all"},
    ),
    AblationRow(
        "counter-example chains 20 steps",
        "counter-examples from 20-step Langevin chains instead of 10",
        ebm={"train_sampler": {"steps": 20}},
    ),
    AblationRow(
        "lr decay to 0.2x, full budget",
        "learning rate x0.95 every 100 steps (x0.19 by the end) instead of x0.99 (x0.72), the protocol's steps",
        optim={"lr_decay": 0.95},
        steps=FULL_BUDGET,
    ),
    AblationRow(
        "inference 20x16",
        "inference: 20 Langevin steps x 16 chains (same runs as default)",
        inference={"steps": 20, "num_samples": 16},
    ),
    AblationRow(
        "inference 100x64",
        "inference: 100 Langevin steps x 64 chains (same runs as default)",
        inference={"steps": 100, "num_samples": 64},
    ),
    AblationRow("default, full budget", "the reported run: 4x the ablation's steps", steps=FULL_BUDGET),
)


def ablation_config(config: NavigationConfig, row: AblationRow) -> NavigationConfig:
    return dataclasses.replace(
        config,
        ebm_overrides=dict(row.ebm),
        network_overrides=dict(row.network),
        optim_overrides=dict(row.optim),
        steps=config.steps if row.steps == FULL_BUDGET else (row.steps or ABLATION_STEPS),
        seeds=ABLATION_SEEDS,
        selection_seed=None,
        experiments=(ABLATION,),
    )


def run_ablation(
    work: Path, docs_dir: Path, config: NavigationConfig, *, command: str = "", progress: bool = False
) -> dict[str, Any]:
    """Every ablation row on the D=2 dataset (independent goals, the dimension experiment's D=2): success per
    eta_inv of the grid on the selection episodes, the best of them, the model's G against the data's G, and the
    last logged training diagnostics. Writes `docs_dir/ablation.json` and the energy-over-G figure."""
    spec = LeftmostSpec(dim=2)
    started = time.perf_counter()
    navs = [Navigation(work, ablation_config(config, row), progress=progress) for row in ABLATION_ROWS]
    needed = [nav.run_config(spec, "irvs", seed) for nav in navs for seed in ABLATION_SEEDS]
    with navs[0].clock.phase("train"):
        navs[0].sweep.train(needed)
    rows, curves = [], {}
    from trainer.diagnostics import dataset_sample, energy_over_return, return_agreement

    sample = None
    for nav, row in zip(navs, ABLATION_ROWS, strict=True):
        name, what, inference = row.name, row.what, row.inference
        per_seed = []
        for seed in ABLATION_SEEDS:
            policy = nav.policy(spec, "irvs", seed)
            if sample is None:
                sample = dataset_sample(policy, 1000, seed=0)
            with nav.clock.phase("select"):
                scores = {
                    f"{eta:g}": nav.success(
                        policy,
                        episodes=config.selection_episodes,
                        seed=SELECTION_EPISODE_SEED,
                        radius=spec.goal_radius,
                        eta_inv=eta,
                    )["success"]
                    if not inference
                    else _success_with(nav, policy, config, spec, eta, inference)
                    for eta in config.eta_grid
                }
            metrics = _last_metrics(policy.run_dir)
            per_seed.append(
                {
                    "seed": seed,
                    "scores": scores,
                    "return_agreement": return_agreement(policy, sample, seed=0),
                    "metrics": metrics,
                    "fit_seconds": fit_seconds(policy.run_dir),
                }
            )
            if seed == ABLATION_SEEDS[0] and not inference:
                curves[name] = energy_over_return(policy, sample)
        mean_scores = {k: float(np.mean([s["scores"][k] for s in per_seed])) for k in per_seed[0]["scores"]}
        best = max(mean_scores, key=lambda k: (mean_scores[k], -float(k)))
        rows.append(
            {
                "name": name,
                "what": what,
                "per_seed": per_seed,
                "mean_scores": mean_scores,
                "best_eta_inv": float(best),
                "best": mean_scores[best],
                "best_std": float(np.std([s["scores"][best] for s in per_seed])),
                "correlation": float(np.mean([s["return_agreement"]["correlation"] for s in per_seed])),
            }
        )
        log.info("ablation %s: best %.3f at eta_inv %s", name, mean_scores[best], best)
    from trainer.diagnostics import plot_energy_over_return

    plot_energy_over_return(
        curves,
        docs_dir / "energy_over_G.png",
        title=f"E over G at the data action, D=2, seed {ABLATION_SEEDS[0]}, 4 dataset states (dotted: their data G)",
    )
    out = {
        "experiment": "ablation",
        "command": command,
        "config": asdict(config),
        "seeds": list(ABLATION_SEEDS),
        "dataset": spec.dataset_id(),
        "rows": rows,
        "energy_over_G": curves,
        "timings": {"total": time.perf_counter() - started},
        "cpu_timings": {k: sum(n.clock.cpu.get(k, 0.0) for n in navs) for k in ("train", "select")},
        "machine": machine(),
    }
    save_results(docs_dir / "ablation.json", out)
    return out


def _success_with(
    nav: Navigation,
    policy: TrainedPolicy,
    config: NavigationConfig,
    spec: LeftmostSpec,
    eta: float,
    inference: dict,
) -> float:
    """Selection success with other inference settings (the evaluation cache is keyed by them too)."""
    cache = policy.run_dir / "evaluations.json"
    stored = json.loads(cache.read_text()) if cache.is_file() else {}
    key = f"episodes={config.selection_episodes} seed={SELECTION_EPISODE_SEED} radius={spec.goal_radius:g} eta_inv={eta} inference={sorted(inference.items())}"
    if key not in stored:
        report = evaluate(
            policy,
            env_id=LEFTMOST_GOAL,
            episodes=config.selection_episodes,
            seed=SELECTION_EPISODE_SEED,
            parallel=config.selection_episodes,
            progress=False,
            reset_options={"goal_radius": spec.goal_radius},
            eta_inv=eta,
            **inference,
        )
        stored[key] = report.success_rate
        save_results(cache, stored)
    return float(stored[key])


def _last_metrics(run_dir: Path) -> dict[str, float]:
    """The mean of the last 5 logged training metric lines (loss, ||dE/dy||, energy range, ...)."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.is_file():
        return {}
    lines = [json.loads(line) for line in path.read_text().splitlines() if line.strip()][-5:]
    keys = [k for k in lines[-1] if isinstance(lines[-1][k], (int, float)) and k != "step"]
    return {k: float(np.mean([line.get(k, np.nan) for line in lines])) for k in keys}
