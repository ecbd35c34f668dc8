"""The navigation protocol's datasets, fits and roll-outs, cached under WORK: one dataset per (D, delta) setting,
every run trained once (`Sweep`), every evaluation stored in its run folder, IRvS's eta_inv chosen on the selection
run and selection episodes (`Navigation.choose_eta`), and the roll-outs of each run as one `EvaluationTask` done
in the sweep's processes."""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from clients.envs import LEFTMOST_GOAL
from trainer.config import TrainConfig
from trainer.datagen.leftmost import LeftmostSpec, generate_leftmost
from trainer.diagnostics import dataset_sample, return_agreement
from trainer.evaluate import evaluate
from trainer.experiments.core import Clock, Sweep, cached_fit, is_finished, save_results
from trainer.experiments.navigation.configuration import (
    SELECTION_EPISODE_SEED,
    TEST_EPISODE_SEED,
    NavigationConfig,
    train_config,
)
from trainer.run import TrainedPolicy, load_policy

log = logging.getLogger(__name__)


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
