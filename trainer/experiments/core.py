"""What every experiment shares: cached fits keyed by their config, a (dataset x algorithm x seed) sweep that
trains the missing runs in parallel processes, results JSON in and out, the one meaning of `--quick`, and pages
rendered from results by templates.

* **Cached fits.** A run lives in `WORK/runs/<label>/<key>`, `key` a hash of the resolved training config (with
  the dataset path written relative to WORK, so a work folder can move). A finished run (its checkpoint at
  `optim.steps`, its saved config equal to the requested one) is reused; an interrupted one resumes from its last
  checkpoint. Nothing is keyed by position in a sweep, so adding a seed or a setting never retrains the others.
* **Sweeps.** `Sweep.train(configs)` fits every missing run, `jobs` processes at a time (each with the config's
  own torch thread count; energy models first, as they take longest), and records each run's wall and CPU
  seconds beside it (`fit_seconds.json`); `Sweep.map(job, items)` spreads other work (evaluations) the same way.
* **--quick.** One meaning everywhere: the experiment's full training configs (so the full protocol reuses the
  quick runs) on one training seed, with eta_inv chosen on separate episodes of that run, and fewer episodes.
  Its results go to `<results>/quick/`, beside and never over the full protocol's.
* **Task graphs.** `run_graph(tasks, jobs)`: tasks whose follow-ups start as soon as what they need is done
  (a dataset's fits while the next dataset is still being generated), the costliest ready one first (each
  task's `cost` estimate), so a long experiment's processes idle only at its very end, and briefly.
* **Results.** `save_results` / `load_results`: one JSON file per experiment part, with the command, the config,
  the timings and the CPU flags of the machine; pages are rendered from these files only (`--doc-only`).
* **Templates.** `render(template, **values)`: `string.Template` pages (`$name` placeholders) in
  `trainer/experiments/templates/`; the experiment module computes the values (tables, claims) from results.
"""

from __future__ import annotations

import hashlib
import heapq
import json
import logging
import multiprocessing
import os
import resource
import string
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trainer.config import TrainConfig, merge, without_placement

log = logging.getLogger(__name__)

TEMPLATES = Path(__file__).parent / "templates"
FIT_SECONDS_FILE = "fit_seconds.json"


# ------------------------------------------------------------------------------------------------ cached fits
def config_key(config: TrainConfig, work: Path) -> str:
    """12 hex digits naming `config` (dataset written relative to `work` when inside it)."""
    # Where a run computes is not part of what it is (and keys of runs from before devices stay the same).
    raw = without_placement(config.to_dict())
    raw["dataset"] = relative_path(raw["dataset"], work)
    return payload_key(raw)


def payload_key(payload: Any) -> str:
    """12 hex digits naming a JSON-able `payload` (what a cached fit or evaluation depends on)."""
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:12]


def relative_path(path: str, root: Path) -> str:
    """`path` relative to `root` when inside it, else as given."""
    try:
        return str(Path(path).resolve().relative_to(Path(root).resolve()))
    except ValueError:
        return path


def _comparable(raw: dict[str, Any]) -> dict[str, Any]:
    """A config dict with its dataset path resolved, so the same file reached by another path (a relative work
    folder, a link) is the same config."""
    out = without_placement(raw)
    if out.get("dataset") and Path(out["dataset"]).exists():
        out["dataset"] = str(Path(out["dataset"]).resolve())
    return out


def run_dir_for(config: TrainConfig, work: Path, label: str) -> Path:
    """Where the run of `config` lives in `work`."""
    return Path(work) / "runs" / label / f"{config.algo}-s{config.seed}-{config_key(config, work)}"


def is_finished(run_dir: Path, config: TrainConfig) -> bool:
    """Whether `run_dir` holds a finished run of exactly `config`."""
    # torch (here and in cached_fit) only where a run is read or trained: the command line imports this module
    # while it parses (QUICK_HELP), and the results and page helpers need no torch.
    import torch

    from trainer.run import CHECKPOINT_FILE, CONFIG_FILE

    if not (run_dir / CHECKPOINT_FILE).is_file() or not (run_dir / CONFIG_FILE).is_file():
        return False
    if _comparable(TrainConfig.load(run_dir / CONFIG_FILE).to_dict()) != _comparable(config.to_dict()):
        return False
    step = torch.load(run_dir / CHECKPOINT_FILE, map_location="cpu", weights_only=True)["step"]
    return int(step) == config.optim.steps


def cached_fit(config: TrainConfig, run_dir: Path, *, progress: bool = False) -> dict[str, float]:
    """Train `config` into `run_dir` unless it is finished there (resuming a partial run); returns the recorded
    {"wall_seconds", "cpu_seconds"} of the training (summed over resumed pieces)."""
    # torch: as in is_finished.
    from trainer.fit import fit
    from trainer.run import CHECKPOINT_FILE, CONFIG_FILE

    run_dir = Path(run_dir)
    seconds_file = run_dir / FIT_SECONDS_FILE
    if is_finished(run_dir, config):
        return json.loads(seconds_file.read_text()) if seconds_file.is_file() else {}
    resume = (run_dir / CHECKPOINT_FILE).is_file() and (run_dir / CONFIG_FILE).is_file()
    if resume:
        saved = _comparable(TrainConfig.load(run_dir / CONFIG_FILE).to_dict())
        saved["optim"] = {k: v for k, v in saved["optim"].items() if k != "steps"}
        current = _comparable(config.to_dict())
        current["optim"] = {k: v for k, v in current["optim"].items() if k != "steps"}
        resume = saved == current
        if resume:
            # The same dataset may be named by another path: continue under the saved config's name for it.
            config = merge(config, {"dataset": TrainConfig.load(run_dir / CONFIG_FILE).dataset})
    before = json.loads(seconds_file.read_text()) if resume and seconds_file.is_file() else {}
    wall, cpu = time.perf_counter(), _cpu_seconds()
    fit(config, run_dir, resume=resume, progress=progress)
    seconds = {
        "wall_seconds": before.get("wall_seconds", 0.0) + time.perf_counter() - wall,
        "cpu_seconds": before.get("cpu_seconds", 0.0) + _cpu_seconds() - cpu,
    }
    seconds_file.write_text(json.dumps(seconds) + "\n")
    return seconds


def _cpu_seconds() -> float:
    """User + system CPU seconds of this process (all its threads)."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def cpu_with_children() -> float:
    """CPU seconds of this process and of its ended child processes (the workers, once they exit)."""
    usage = [resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
    return sum(u.ru_utime + u.ru_stime for u in usage)


def _fit_job(job: tuple[dict[str, Any], str]) -> tuple[str, dict[str, float]]:
    raw, run_dir = job
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    config = TrainConfig.from_dict(raw)
    seconds = cached_fit(config, Path(run_dir))
    log.info("trained %s seed %d into %s: %s", config.algo, config.seed, run_dir, seconds)
    return run_dir, seconds


@dataclass
class Sweep:
    """Runs of one experiment in `work`, trained `jobs` processes at a time."""

    work: Path
    jobs: int = 1
    progress: bool = False

    def run_dir(self, config: TrainConfig, label: str) -> Path:
        return run_dir_for(config, self.work, label)

    def train(self, runs: Iterable[tuple[TrainConfig, str]]) -> dict[Path, dict[str, float]]:
        """Fit every (config, label) not finished yet; returns each run's recorded training seconds."""
        todo, out = [], {}
        for config, label in runs:
            run_dir = self.run_dir(config, label)
            if is_finished(run_dir, config):
                out[run_dir] = fit_seconds(run_dir)
            elif run_dir not in {Path(d) for _, d in todo}:
                todo.append((config.to_dict(), str(run_dir)))
        if not todo:
            return out
        # Longest first: the energy models' runs (Langevin counter-examples) cost several times an explicit
        # model's, and a long run started last would leave the other processes idle at the end.
        todo.sort(key=lambda job: not TrainConfig.from_dict(job[0]).is_energy_model)
        log.info("training %d run(s), %d at a time", len(todo), self.jobs)
        if self.jobs <= 1 or len(todo) == 1:
            for raw, run_dir in todo:
                out[Path(run_dir)] = cached_fit(
                    TrainConfig.from_dict(raw), Path(run_dir), progress=self.progress
                )
            return out
        # Spawned workers: a clean interpreter each (no inherited torch thread pools).
        with multiprocessing.get_context("spawn").Pool(min(self.jobs, len(todo))) as pool:
            for run_dir, seconds in pool.imap_unordered(_fit_job, todo):
                out[Path(run_dir)] = seconds
            _finish(pool)
        return out

    def map(self, job: Callable[[Any], Any], items: Sequence[Any]) -> list[Any]:
        """`job(item)` for every item, `jobs` spawned processes at a time (in this process when jobs is 1), in the
        items' order; `job` must be a module-level function. Callers put the costliest items first."""
        if self.jobs <= 1 or len(items) <= 1:
            return [job(item) for item in items]
        with multiprocessing.get_context("spawn").Pool(min(self.jobs, len(items))) as pool:
            results = list(pool.imap(job, items, chunksize=1))
            _finish(pool)
        return results


def _finish(pool: Any) -> None:
    """Let the workers exit on their own (leaving the pool's `with` would kill them, and their semaphores would
    be reported as leaked at shutdown)."""
    pool.close()
    pool.join()


def fit_seconds(run_dir: Path) -> dict[str, float]:
    path = Path(run_dir) / FIT_SECONDS_FILE
    return json.loads(path.read_text()) if path.is_file() else {}


# ------------------------------------------------------------------------------------------------ task graphs
@dataclass
class Task:
    """`fn(*args)` in a worker process (a module-level function, its arguments picklable); `then(result)` runs in
    the calling process and returns the tasks that can start now that this one is done. `cost`: a rough estimate
    of its seconds with what it releases (any unit, only compared): of the ready tasks the costliest starts
    first, so the long ones do not end up last, each alone on one process while the others idle."""

    fn: Callable[..., Any]
    args: tuple[Any, ...]
    then: Callable[[Any], list[Task]]
    cost: float = 0.0


class _Ready:
    """Ready tasks, costliest first; among equal costs, in the order they became ready."""

    def __init__(self, tasks: Iterable[Task]) -> None:
        self._heap: list[tuple[float, int, Task]] = []
        self._count = 0
        self.extend(tasks)

    def extend(self, tasks: Iterable[Task]) -> None:
        for task in tasks:
            heapq.heappush(self._heap, (-task.cost, self._count, task))
            self._count += 1

    def pop(self) -> Task:
        return heapq.heappop(self._heap)[2]

    def __bool__(self) -> bool:
        return bool(self._heap)


def run_graph(tasks: Iterable[Task], jobs: int = 1) -> None:
    """Run `tasks` and every task their `then` returns, `jobs` spawned processes at a time (in this process when
    jobs is 1), the costliest ready task first (see `Task.cost`). An exception in a task cancels the tasks not
    yet started and is raised here once the running ones end."""
    ready = _Ready(tasks)
    if jobs <= 1:
        while ready:
            task = ready.pop()
            ready.extend(task.then(task.fn(*task.args)))
        return
    # Spawned workers: a clean interpreter each (no inherited torch thread pools). A task is handed to the pool
    # only when a process is free, so the choice of what runs next is made then, among everything ready.
    with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        running: dict[Any, tuple[int, Task]] = {}
        submitted = 0
        try:
            while ready or running:
                while ready and len(running) < jobs:
                    task = ready.pop()
                    running[pool.submit(task.fn, *task.args)] = (submitted, task)
                    submitted += 1
                done, _ = wait(running, return_when=FIRST_COMPLETED)
                # In submission order, so what becomes ready next does not depend on which finished first.
                for future in sorted(done, key=lambda f: running[f][0]):
                    _, task = running.pop(future)
                    ready.extend(task.then(future.result()))
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise


# ------------------------------------------------------------------------------------------------ --quick
QUICK_HELP = (
    "one training seed (eta_inv chosen on separate episodes of that run) and fewer episodes, with the full "
    "protocol's training configs (a later full run reuses these runs); results go to <results>/quick/, beside the "
    "full protocol's"
)


def results_dir(base: Path, quick: bool) -> Path:
    """Where an experiment's results go: `base`, or `base/quick` for --quick (never over the full results)."""
    return Path(base) / "quick" if quick else Path(base)


# ------------------------------------------------------------------------------------------------ results
def cpu_flags() -> dict[str, bool]:
    """The CPU's AMX/AVX-512 BF16 flags, recorded beside every measured figure."""
    try:
        flags = set(Path("/proc/cpuinfo").read_text().split())
    except OSError:
        flags = set()
    return {name: name in flags for name in ("amx_bf16", "amx_int8", "avx512_bf16")}


def mean_and_se(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error of the mean (over seeds, or over episodes); the SE of one value is 0."""
    arr = np.asarray(values, dtype=float)
    se = float(arr.std(ddof=1) / np.sqrt(len(arr))) if len(arr) > 1 else 0.0
    return float(arr.mean()), se


def machine() -> dict[str, Any]:
    return {"cpu_count": os.cpu_count(), "load_average": list(os.getloadavg()), "cpu_flags": cpu_flags()}


def save_results(path: Path, results: dict[str, Any]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(results, indent=2) + "\n")
    tmp.replace(path)
    return path


def load_results(directory: Path, names: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Every `<name>.json` present in `directory`."""
    out = {}
    for name in names:
        path = Path(directory) / f"{name}.json"
        if path.is_file():
            out[name] = json.loads(path.read_text())
    return out


class Clock:
    """Wall and CPU seconds spent per phase (datagen, train, select, test, ...) of one experiment."""

    def __init__(self) -> None:
        self.wall: dict[str, float] = {}
        self.cpu: dict[str, float] = {}

    def add(self, phase: str, wall: float, cpu: float) -> None:
        self.wall[phase] = self.wall.get(phase, 0.0) + wall
        self.cpu[phase] = self.cpu.get(phase, 0.0) + cpu

    def phase(self, name: str) -> _Phase:
        return _Phase(self, name)

    def snapshot(self) -> dict[str, dict[str, float]]:
        return {"wall": dict(self.wall), "cpu": dict(self.cpu)}


class _Phase:
    def __init__(self, clock: Clock, name: str) -> None:
        self.clock, self.name = clock, name

    def __enter__(self) -> _Phase:
        self.wall, self.cpu = time.perf_counter(), _cpu_seconds()
        return self

    def __exit__(self, *exc: object) -> None:
        self.clock.add(self.name, time.perf_counter() - self.wall, _cpu_seconds() - self.cpu)


# ------------------------------------------------------------------------------------------------ templates
def render(template: str, **values: Any) -> str:
    """Fill `templates/<template>` ($name placeholders); a missing value is an error, not a blank."""
    text = (TEMPLATES / template).read_text()
    return string.Template(text).substitute({k: str(v) for k, v in values.items()})


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return lines
