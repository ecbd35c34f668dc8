"""The whole robotic run as one task graph (`trainer.experiments.core.run_graph`): the controller check, then per
dataset its data, the selection of each tuned method and every test row, each task started as soon as what it
needs is done, the costliest ready one first (`estimated_seconds`); each invocation's wall and CPU seconds in
WORK/timings.jsonl (`Timing`)."""

from __future__ import annotations

import fcntl
import json
import os
import time
import uuid
from dataclasses import asdict
from pathlib import Path
from typing import Any

from clients.console import progress as progress_bar
from trainer.experiments.core import Task, cpu_with_children, run_graph
from trainer.experiments.robotic.configuration import DATA_VERSION, DatasetSpec, NotCached, RoboticConfig
from trainer.experiments.robotic.data import (
    CONTROLLER_VERSION,
    check_kitchen_controller,
    dataset_stats,
    generate,
)
from trainer.experiments.robotic.protocol import machine, select_eta, test_row


def _or_missing(fn: Any, *args: Any) -> Any:
    """fn(*args), or the NotCached sentence of a cached-only run."""
    try:
        return fn(*args)
    except NotCached as missing:
        return missing


def _generate(spec: DatasetSpec, root: Path, cached_only: bool) -> tuple[Path, float]:
    """`generate` as a task (no progress bar in a worker process: the run's own bar counts tasks)."""
    return generate(spec, root, progress=False, cached_only=cached_only)


def _check_controller(episodes: int) -> dict[str, Any]:
    return check_kitchen_controller(episodes, progress=False)


# Rough seconds per environment step, of the simulation and of one policy call's share in a batched evaluation,
# as measured on a 2-core AVX2 machine (kitchen physics about 4 ms a step; energy models' 20-step Langevin chains
# about 5 ms). They only order the tasks (`Task.cost`): no result depends on them.
SIM_STEP_SECONDS = {"kitchen": 4e-3, "pointmaze": 2e-4}
POLICY_STEP_SECONDS = {"irvs": 5e-3, "ibc": 3e-3}
OTHER_POLICY_STEP_SECONDS = 2e-4
# Environment steps of an episode (the registered time limits), for the estimates only.
EPISODE_STEPS = {"kitchen": 280, "umaze": 300, "medium": 600}


def _episode_steps(spec: DatasetSpec) -> int:
    return EPISODE_STEPS["kitchen" if spec.kind == "kitchen" else spec.maze]


def estimated_seconds(cfg: RoboticConfig, spec: DatasetSpec, algo: str | None, task: str) -> float:
    """A rough CPU-second estimate of one task of the run (`Task.cost`): "data", "selection" (with a test row it
    releases) or "test"."""
    steps, sim = _episode_steps(spec), SIM_STEP_SECONDS.get(spec.kind, 0.0)
    if task == "data":
        return spec.episodes * steps * sim
    per_episode = steps * (sim + POLICY_STEP_SECONDS.get(algo or "", OTHER_POLICY_STEP_SECONDS))
    test_episodes = cfg.test_episodes + len(cfg.curve_fractions) * cfg.curve_episodes
    if algo == "irvs" and spec.kind == "kitchen":
        test_episodes += cfg.selection_episodes  # the score kitchen.onnx is chosen by
    test = cfg.cpu_seconds + test_episodes * per_episode
    if task == "test":
        return test
    grid = len(cfg.eta_grid.get(algo or "", ()))
    return cfg.cpu_seconds + grid * cfg.selection_episodes * per_episode + test


class _DatasetRun:
    """One dataset's part of the run as tasks: its data; then the selection of each tuned method and the test
    rows of the untuned ones; then the tuned methods' test rows once their eta_inv is chosen. `on_finished` is
    called once everything of the dataset is in."""

    def __init__(
        self, cfg: RoboticConfig, spec: DatasetSpec, work: Path, on_task: Any, on_finished: Any
    ) -> None:
        self.cfg, self.spec, self.work = cfg, spec, work
        self.on_task, self.on_finished = on_task, on_finished
        self.tuned = [algo for algo in cfg.algos if cfg.eta_grid.get(algo)]
        self.path: Path | None = None
        self.info: dict[str, Any] | None = None
        self.selection: dict[str, dict[str, Any]] = {}
        self.rows: dict[tuple[str, int], dict[str, Any]] = {}
        self.missing: dict[tuple[str, int], str] = {}
        self.pending = 0
        self.finished = False

    @property
    def tasks(self) -> int:
        """How many tasks the dataset has in all (the progress bar's share)."""
        return 1 + len(self.tuned) + len(self.cfg.algos) * len(self.cfg.seeds)

    def start(self) -> Task:
        # The data releases everything else of the dataset: its cost counts its longest follow-up too.
        follow = max(
            (
                estimated_seconds(self.cfg, self.spec, algo, "selection" if algo in self.tuned else "test")
                for algo in self.cfg.algos
            ),
            default=0.0,
        )
        return self._task(
            _generate,
            self.spec,
            self.work / "data",
            self.cfg.cached_only,
            then=self._generated,
            cost=estimated_seconds(self.cfg, self.spec, None, "data") + follow,
        )

    def _task(self, fn: Any, *args: Any, then: Any, cost: float) -> Task:
        self.pending += 1

        def after(got: Any) -> list[Task]:
            follow = then(got)
            self.pending -= 1
            self.on_task(1)
            if self.pending == 0:
                self.finished = True
                self.on_finished()
            return follow

        return Task(_or_missing, (fn, *args), after, cost)

    def _generated(self, got: Any) -> list[Task]:
        if isinstance(got, NotCached):
            self.missing[("", -1)] = str(got)
            self.on_task(self.tasks - 1)
            return []
        self.path, cpu = got
        self.info = {
            **asdict(self.spec),
            "data_version": DATA_VERSION[self.spec.kind],
            "cpu_seconds": cpu,
            **dataset_stats(self.path),
        }
        name, cfg = self.spec.name, self.cfg
        selections = [
            self._task(
                select_eta,
                cfg,
                name,
                self.path,
                algo,
                self.work,
                then=self._selected(algo),
                cost=estimated_seconds(cfg, self.spec, algo, "selection"),
            )
            for algo in self.tuned
        ]
        untuned = [t for algo in cfg.algos if algo not in self.tuned for t in self._tests(algo, None)]
        return selections + untuned

    def _selected(self, algo: str) -> Any:
        def then(got: Any) -> list[Task]:
            if isinstance(got, NotCached):
                self.missing[(algo, -1)] = f"{self.spec.name} {algo} selection"
                self.on_task(len(self.cfg.seeds))
                return []
            eta, scores, errors = got
            self.selection[algo] = {"eta_inv": eta, "selection_returns": scores, "selection_se": errors}
            return self._tests(algo, eta)

        return then

    def _tests(self, algo: str, eta: float | None) -> list[Task]:
        return [
            self._task(
                test_row,
                self.cfg,
                self.spec,
                self.path,
                algo,
                seed,
                eta,
                self.work,
                then=self._tested(algo, seed),
                cost=estimated_seconds(self.cfg, self.spec, algo, "test"),
            )
            for seed in self.cfg.seeds
        ]

    def _tested(self, algo: str, seed: int) -> Any:
        def then(got: Any) -> list[Task]:
            if isinstance(got, NotCached):
                self.missing[(algo, seed)] = f"{self.spec.name} {algo} seed {seed}"
            else:
                self.rows[(algo, seed)] = got
            return []

        return then

    def results(self) -> dict[str, Any]:
        """rows, selection and missing cells in the protocol's order (methods, then seeds), whatever order the
        tasks ended in."""
        order = [(algo, seed) for algo in self.cfg.algos for seed in self.cfg.seeds]
        missing = [
            self.missing[k] for k in [("", -1)] + [(a, -1) for a in self.tuned] + order if k in self.missing
        ]
        return {
            "rows": [self.rows[k] for k in order if k in self.rows],
            "selection": {a: self.selection[a] for a in self.tuned if a in self.selection},
            "missing": missing,
        }


def run_robotic(
    work: Path,
    config: RoboticConfig,
    *,
    progress: bool = True,
    skip_controller: bool = False,
    command: str = "trainer reproduce robotic",
    on_dataset: Any = None,
) -> dict[str, Any]:
    """The whole protocol as one task graph (`config.jobs` processes): the controller check, every dataset's
    data, selections and test rows, each started as soon as what it needs is there; `on_dataset(results)` after
    each dataset is complete (results holds the complete ones, in the config's order). Each invocation's wall
    and CPU seconds are appended to WORK/timings.jsonl and given in results["timings"]."""
    work.mkdir(parents=True, exist_ok=True)
    timing = Timing(work, config)
    results: dict[str, Any] = {
        "command": command,
        "config": config.to_dict(),
        "machine": machine(),
        "controller": None,
        "datasets": {},
        "selection": {},
        "rows": [],
        "missing": [],
    }
    tasks: list[Task] = []
    controller_file = work / f"controller-{config.controller_episodes}-v{CONTROLLER_VERSION}.json"
    if not skip_controller:
        if controller_file.is_file():
            results["controller"] = json.loads(controller_file.read_text())
        elif config.cached_only:
            results["missing"].append("kitchen controller check")
        else:

            def checked(report: dict[str, Any]) -> list[Task]:
                controller_file.write_text(json.dumps(report))
                results["controller"] = report
                advance(1)
                return []

            cost = config.controller_episodes * EPISODE_STEPS["kitchen"] * SIM_STEP_SECONDS["kitchen"]
            tasks.append(Task(_check_controller, (config.controller_episodes,), checked, cost))
    runs: list[_DatasetRun] = []

    def assemble() -> dict[str, Any]:
        out = {**results, "datasets": {}, "selection": {}, "rows": [], "missing": list(results["missing"])}
        for run in runs:
            if not run.finished:
                continue
            got = run.results()
            if run.info is not None:
                out["datasets"][run.spec.name] = run.info
                out["selection"][run.spec.name] = got["selection"]
            out["rows"] += got["rows"]
            out["missing"] += got["missing"]
        out["timings"] = timing.history()
        return out

    def finished() -> None:
        if on_dataset is not None:
            on_dataset(assemble())

    def advance(tasks: int) -> None:
        bar.update(tasks)
        timing.tasks += tasks
        timing.record(complete=False)

    runs = [_DatasetRun(config, spec, work, advance, finished) for spec in config.datasets]
    tasks += [run.start() for run in runs]
    total = len(tasks) - len(runs) + sum(run.tasks for run in runs)
    with progress_bar(total=total, desc="robotic tasks", unit="task", disable=not progress) as bar:
        run_graph(tasks, config.jobs)
    timing.record(complete=True)
    return assemble()


class Timing:
    """Wall and CPU seconds of each invocation on a work folder, one line each in WORK/timings.jsonl, rewritten
    after every finished task: a run that is killed keeps its line (`complete` false, its wall up to its last
    finished task; its workers' CPU seconds are counted only once they exit), so the time a run from an empty
    folder took is the sum of its lines even when it was stopped and resumed. Invocations running side by side
    on one folder each keep their own line."""

    FILE = "timings.jsonl"

    def __init__(self, work: Path, config: RoboticConfig) -> None:
        self.file = work / self.FILE
        own = {self.FILE, f"{self.FILE}.lock", self.file.with_suffix(".tmp").name}
        self.from_nothing = not any(p.name not in own for p in work.iterdir()) and not self.history()
        self.config = config
        self.started = time.time()
        self.id = uuid.uuid4().hex
        self.wall = time.perf_counter()
        self.cpu = cpu_with_children()
        self.load = os.getloadavg()[0]
        self.tasks = 0

    def record(self, complete: bool) -> None:
        entry = {
            "id": self.id,
            "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(self.started)),
            "wall_seconds": round(time.perf_counter() - self.wall, 3),
            "cpu_seconds": round(cpu_with_children() - self.cpu, 3),
            "complete": complete,
            "tasks_done": self.tasks,
            "from_empty_work": self.from_nothing,
            "cached_only": self.config.cached_only,
            "jobs": self.config.jobs,
            "cpu_count": os.cpu_count(),
            "datasets": [d.name for d in self.config.datasets],
            "load_average_start": round(self.load, 2),
            "load_average_end": round(os.getloadavg()[0], 2),
        }
        # Another invocation on the same folder may be writing its own line: read, replace ours, write, locked.
        with (self.file.parent / f"{self.FILE}.lock").open("w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            lines = [e for e in self.history() if e.get("id") != self.id]
            tmp = self.file.with_suffix(".tmp")
            tmp.write_text("".join(json.dumps(e) + "\n" for e in [*lines, entry]))
            tmp.replace(self.file)

    def history(self) -> list[dict[str, Any]]:
        if not self.file.is_file():
            return []
        return [json.loads(line) for line in self.file.read_text().splitlines() if line.strip()]
