"""The training loop: a generator of (step, metrics); the progress bar, metric lines and checkpoints hang off it.

A checkpoint holds the networks, the optimiser, the learning-rate schedule, the step count and the batch/noise
generator's state, so `--resume` continues exactly where an uninterrupted run would have been.

Across processes: under `torchrun --nproc-per-node N -m trainer fit ...` every rank builds the same networks, draws
its own shard (optim.batch_size / N transitions, its own generator) of each batch, and DistributedDataParallel
averages the gradients, so one step still covers optim.batch_size transitions. Rank 0 alone writes config.json,
metrics.jsonl (metrics averaged over the ranks) and checkpoints (holding every rank's generator state). A single
process (no torchrun) runs exactly as before.

Devices (`device`: auto, cpu, cuda, cuda:N; trainer.device): the networks, the data and the Langevin chains live
on the device, the random draws stay on the run's CPU generator (so a CPU run is what it always was), a CUDA step
runs its forward pass under bf16 autocast where the GPU supports it, and torchrun ranks on GPUs average over NCCL
(gloo on CPUs), each rank on its LOCAL_RANK GPU. Checkpoints hold CPU tensors, so they load on either device.
config.json records the device the run resolved to and its name.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import re
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from clients.console import progress as progress_bar
from trainer.algos import Algorithm, build_algorithm
from trainer.config import TrainConfig, without_placement
from trainer.data.loaders import OfflineDataset, load_offline_dataset
from trainer.data.transitions import Transitions, build_transitions
from trainer.device import Device, DeviceUnavailable, resolve_device
from trainer.memory import keep_freed_memory
from trainer.precision import TrainPrecision, autocast, resolve_precision
from trainer.process_group import DIST_TIMEOUT_S, RanksLost
from trainer.run import (
    CHECKPOINT_FILE,
    CONFIG_FILE,
    DATASET_FILE,
    METRICS_FILE,
    DatasetInfo,
    save_json,
)
from trainer.run_folder import check_resumable
from trainer.schedule import LearningRateSchedule
from trainer.summary import Check, read_metrics, summarize
from trainer.threads import net_width, threads_for

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DistributedContext:
    """Where this process sits in a torchrun job; world_size 1 is a plain single process."""

    rank: int = 0
    world_size: int = 1
    # This worker's index on its machine (torchrun's LOCAL_RANK): the GPU it trains on.
    local_rank: int = 0

    @classmethod
    def from_env(cls) -> DistributedContext:
        # torchrun sets WORLD_SIZE and RANK for every worker it starts.
        world_size = int(os.environ.get("WORLD_SIZE", "1"))
        rank = int(os.environ.get("RANK", "0"))
        if world_size < 1 or not 0 <= rank < world_size:
            raise ValueError(f"RANK={rank} and WORLD_SIZE={world_size} do not describe a torchrun job")
        return cls(rank=rank, world_size=world_size, local_rank=int(os.environ.get("LOCAL_RANK", "0")))

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def split_episodes(
    dataset: OfflineDataset, fraction: float, seed: int
) -> tuple[OfflineDataset, OfflineDataset | None]:
    """(training, held-out) by whole episodes: `fraction` of them, drawn by `seed`, held out (None when 0)."""
    count = int(round(fraction * len(dataset.episodes)))
    if count == 0:
        return dataset, None
    if count >= len(dataset.episodes):
        raise ValueError(
            f"data.validation_fraction {fraction} holds out all {len(dataset.episodes)} episodes; lower it"
        )
    order = torch.randperm(len(dataset.episodes), generator=torch.Generator().manual_seed(seed)).tolist()
    held = set(order[:count])
    pick = lambda keep: [e for i, e in enumerate(dataset.episodes) if (i in held) != keep]  # noqa: E731
    return dataclasses.replace(dataset, episodes=pick(True)), dataclasses.replace(
        dataset, episodes=pick(False)
    )


class _LossModule(nn.Module):
    """DistributedDataParallel hooks gradient averaging into forward(); this routes Algorithm.loss through it."""

    def __init__(self, algorithm: Algorithm) -> None:
        super().__init__()
        self.algorithm = algorithm

    def forward(
        self, obs: torch.Tensor, action: torch.Tensor, ret: torch.Tensor, generator: torch.Generator
    ) -> tuple[torch.Tensor, dict[str, float]]:
        return self.algorithm.loss(obs, action, ret, generator)


def run_device(config: TrainConfig, dist_context: DistributedContext) -> Device:
    """The device a run (or one torchrun rank of it) trains on; refuses one GPU named for several ranks."""
    if dist_context.enabled and config.device.startswith("cuda:"):
        raise DeviceUnavailable(
            f"--device {config.device} puts all {dist_context.world_size} torchrun processes on one GPU; "
            "use --device cuda (each process on its LOCAL_RANK GPU)"
        )
    return resolve_device(config.device, local_rank=dist_context.local_rank)


def _cpu_state(value: Any) -> Any:
    """A state dict with every tensor on the CPU (a checkpoint that loads on any device)."""
    if isinstance(value, torch.Tensor):
        return value.detach().cpu()
    if isinstance(value, dict):
        return {k: _cpu_state(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(_cpu_state(v) for v in value)
    return value


class Trainer:
    """Holds the state of one run: data, algorithm, optimiser, schedule, generator, step."""

    def __init__(
        self,
        config: TrainConfig,
        run_dir: Path,
        precision: TrainPrecision = "fp32",
        dist_timeout_s: float = DIST_TIMEOUT_S,
    ) -> None:
        """`dist_timeout_s`: under torchrun, how long a rank waits for the others at a collective (a timed-out
        collective raises torch's DistBackendError; `fit` turns it into RanksLost)."""
        self.config = config
        self.dist_timeout_s = dist_timeout_s
        self.run_dir = Path(run_dir)
        # fp32, or bf16 autocast of the forward and loss (trainer.precision; not part of the config: the same
        # run at another precision is the same experiment).
        self.precision = precision
        self.dist = DistributedContext.from_env()
        self.device = run_device(config, self.dist)
        if self.device.type == "cuda":
            torch.cuda.set_device(self.device.torch)  # NCCL and the default stream of this rank's GPU
        self.threads, why = threads_for(config.threads, net_width(config), processes=self.dist.world_size)
        torch.set_num_threads(self.threads)
        keep_freed_memory()  # a step's activations reuse freed memory instead of faulting fresh pages in
        torch.manual_seed(config.seed)
        dataset = load_offline_dataset(config.dataset)
        train_set, heldout_set = split_episodes(dataset, config.data.validation_fraction, config.seed)
        self.data: Transitions = build_transitions(train_set, config.data).to(self.device.torch)
        # Held-out episodes (data.validation_fraction), in the training set's units; None without a split.
        self.heldout: Transitions | None = (
            build_transitions(
                heldout_set, config.data, normalization=self.data.normalization, horizon=self.data.horizon
            ).to(self.device.torch)
            if heldout_set is not None
            else None
        )
        if self.dist.is_main:
            log.info("%d torch thread%s (%s)", self.threads, "s" if self.threads != 1 else "", why)
            log.info(
                "device %s (%s), %s: %s",
                self.device.torch,
                self.device.name,
                self.device.precision,
                self.device.why,
            )
        self.dataset_info = DatasetInfo.from_dataset(
            dataset, config.data.return_definition, self.data.horizon
        )
        self.algorithm: Algorithm = build_algorithm(
            config, dataset.obs_dim, dataset.act_dim, self.data.normalization
        ).to(self.device.torch)
        # What config.json records: the device this run resolved to, and its name.
        self.config = config = dataclasses.replace(
            config, device=str(self.device.torch), device_name=self.device.name
        )
        self.optimizer = torch.optim.Adam(self.algorithm.parameters(), lr=config.optim.lr)
        self.schedule = LearningRateSchedule(
            config.optim.lr_schedule, config.optim.lr, config.optim.lr_decay, config.optim.lr_decay_steps
        )
        # The weights' moving average (optim.ema_decay): a copy of the algorithm that follows it, buffers too.
        self.ema: AveragedModel | None = None
        if config.optim.ema_decay is not None:
            self.ema = AveragedModel(
                self.algorithm, multi_avg_fn=get_ema_multi_avg_fn(config.optim.ema_decay), use_buffers=True
            )
        # Each rank draws its own shard of every batch from its own stream; rank 0's is the single-process one.
        self.generator = torch.Generator().manual_seed(config.seed + self.dist.rank)
        self.step = 0
        self.summary: Any = None  # trainer.summary.Summary once fit() has finished
        self.batch_size = config.optim.batch_size
        self._loss = self.algorithm.loss
        self._owns_process_group = False
        if self.dist.enabled:
            self._setup_distributed()

    def _setup_distributed(self) -> None:
        world = self.dist.world_size
        if self.config.optim.batch_size % world:
            raise ValueError(
                f"optim.batch_size {self.config.optim.batch_size} does not split evenly over {world} processes; "
                "choose a batch size divisible by --nproc-per-node"
            )
        self.batch_size = self.config.optim.batch_size // world
        if not dist.is_initialized():
            # NCCL for networks on GPUs, gloo on CPUs.
            dist.init_process_group(
                backend="nccl" if self.device.type == "cuda" else "gloo",
                timeout=timedelta(seconds=self.dist_timeout_s),
            )
            self._owns_process_group = True
        on_gpu = [self.device.torch.index] if self.device.type == "cuda" else None
        self._loss = DistributedDataParallel(_LossModule(self.algorithm), device_ids=on_gpu)
        log.info("rank %d of %d: %d transitions per step", self.dist.rank, world, self.batch_size)

    def close(self) -> None:
        """Leave the process group this trainer joined (a no-op for a single process)."""
        if self._owns_process_group and dist.is_initialized():
            dist.destroy_process_group()
            self._owns_process_group = False

    def barrier(self) -> None:
        if self.dist.enabled:
            dist.barrier()

    def average_metrics(self, metrics: dict[str, float]) -> dict[str, float]:
        """The mean of each metric over the ranks (a collective: every rank calls it at the same step)."""
        if not self.dist.enabled:
            return metrics
        # float64 on the device: NCCL reduces GPU tensors only.
        values = torch.tensor(list(metrics.values()), dtype=torch.float64, device=self.device.torch)
        dist.all_reduce(values)
        return dict(zip(metrics, (values / self.dist.world_size).tolist(), strict=True))

    # ------------------------------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        # "model" holds the weights a loaded policy uses: the moving average where there is one, with the
        # trained weights beside it (a resumed run goes on from those).
        averaged = {}
        if self.ema is not None:
            averaged = {
                "trained_model": _cpu_state(self.algorithm.state_dict()),
                "ema_count": int(self.ema.n_averaged),
            }
        return {
            "model": _cpu_state((self.ema.module if self.ema is not None else self.algorithm).state_dict()),
            **averaged,
            "optimizer": _cpu_state(self.optimizer.state_dict()),
            # The learning rate is a function of the step and the budget spent (trainer.schedule): no state.
            "schedule": {"kind": self.schedule.kind},
            "generator": self.generator.get_state(),
            "step": self.step,
            "normalization": self.data.normalization.to_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if self.ema is not None:
            if "trained_model" not in state:
                raise ValueError(
                    "the checkpoint has no moving average of the weights (optim.ema_decay was off when it was "
                    "saved); resume with the same settings or use a new --out"
                )
            self.algorithm.load_state_dict(state["trained_model"])
            self.ema.module.load_state_dict(state["model"])
            self.ema.n_averaged.fill_(int(state["ema_count"]))
        else:
            self.algorithm.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.step = int(state["step"])
        if not self.dist.enabled:
            self.generator.set_state(state["generator"])
        elif len(state.get("rank_generators", ())) == self.dist.world_size:
            self.generator.set_state(state["rank_generators"][self.dist.rank])
        else:
            # Another process count than the checkpoint's: fresh per-rank streams, so not bit-exact.
            self.generator.manual_seed(hash((self.config.seed, self.dist.rank, self.step)) % 2**63)
            log.warning(
                "resuming on %d processes from a checkpoint of %s; batches continue from fresh per-rank streams",
                self.dist.world_size,
                len(state.get("rank_generators", ())) or 1,
            )

    def save_checkpoint(self) -> Path:
        """Write the checkpoint (under torchrun a collective: every rank calls it, rank 0 writes)."""
        path = self.run_dir / CHECKPOINT_FILE
        state = self.state_dict()
        if self.dist.enabled:
            generators: list[Any] = [None] * self.dist.world_size
            dist.all_gather_object(generators, self.generator.get_state())
            state["rank_generators"] = generators
            if not self.dist.is_main:
                return path
        tmp = path.with_suffix(".tmp")
        torch.save(state, tmp)
        tmp.replace(path)  # atomic: a crash never leaves half a checkpoint
        return path

    def resume(self) -> None:
        path = self.run_dir / CHECKPOINT_FILE
        check_resumable(self.run_dir)
        saved = TrainConfig.load(self.run_dir / CONFIG_FILE).to_dict()
        current = self.config.to_dict()
        saved["optim"].pop("steps")
        current["optim"].pop("steps")
        # A checkpoint resumes on any device: where the run computed is not compared.
        saved, current = without_placement(saved), without_placement(current)
        if saved != current:
            raise ValueError(
                f"--resume: the config differs from the one saved in {self.run_dir / CONFIG_FILE} "
                "(only optim.steps and the device may change); resume with the same settings or use a new --out"
            )
        self.load_state_dict(torch.load(path, map_location="cpu", weights_only=False))

    # ------------------------------------------------------------------------------------------ loop
    def train_step(self, progress: float | None = None) -> dict[str, float]:
        """One gradient step. `progress`: the fraction of the run's budget spent before it, which sets the
        learning rate (default: steps done over optim.steps; a CPU-second budget passes its own)."""
        if progress is None:
            progress = self.step / max(self.config.optim.steps, 1)
        lr = self.schedule.at(self.step, progress)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.algorithm.train()
        obs, action, ret = self.data.sample(self.batch_size, self.generator)
        # The CPU runs --precision (trainer.precision); a CUDA device its own bf16 autocast where supported.
        with autocast(self.precision) if self.device.type == "cpu" else self.device.autocast_context():
            loss, metrics = self._loss(obs, action, ret, self.generator)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.config.optim.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(self.algorithm.parameters(), self.config.optim.grad_clip)
        self.optimizer.step()
        if self.ema is not None:
            self.ema.update_parameters(self.algorithm)
        self.step += 1
        metrics["lr"] = self.optimizer.param_groups[0]["lr"]
        return metrics

    def fitter(self) -> Iterator[tuple[int, dict[str, float]]]:
        """Train until optim.steps, yielding (step, metrics) after every step."""
        while self.step < self.config.optim.steps:
            start = time.perf_counter()
            metrics = self.train_step()
            metrics["step_seconds"] = time.perf_counter() - start
            yield self.step, metrics


# What gloo says when a collective's peer does not answer in time or has gone.
_GLOO_LOST = ("Timed out waiting", "Connection closed by peer", "Connection reset by peer", "gloo/transport")


@contextmanager
def _ranks_answer(context: DistributedContext, timeout_s: float, step: Callable[[], int]) -> Iterator[None]:
    """A collective that timed out or lost its peer as RanksLost: torch's DistBackendError, or the RuntimeError
    gloo's message reaches the caller in when the collective ran inside autograd (DDP's gradient average)."""
    try:
        yield
    except RuntimeError as exc:
        lost = isinstance(exc, dist.DistBackendError) or any(marker in str(exc) for marker in _GLOO_LOST)
        if not context.enabled or not lost:
            raise
        # gloo's first line, without the source path it starts with.
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        reason = re.sub(r"^\[[^\]]*\]\s*", "", first)[:160]
        raise RanksLost(context.rank, context.world_size, timeout_s, step(), reason) from exc


def fit(
    config: TrainConfig,
    run_dir: Path,
    *,
    resume: bool = False,
    progress: bool = True,
    precision: str = "fp32",
    dist_timeout_s: float = DIST_TIMEOUT_S,
) -> Trainer:
    """Train `config` into `run_dir` (created), with a progress bar, metric lines, checkpoints and, at the end,
    the learning check's summary (RUN/summary.json, RUN/learning-curve.png; see trainer/summary.py).
    `precision`: fp32, bf16 (refused on a CPU without bf16 instructions) or auto (`trainer.precision`).
    `dist_timeout_s`: under torchrun, the most a rank waits for the others; past it RanksLost (one sentence)."""
    if run_device(config, DistributedContext.from_env()).type == "cpu":
        chosen, why = resolve_precision(precision)
    else:  # a CUDA device trains at its own precision (bf16 autocast where supported: trainer.device)
        chosen, why = "fp32", "the CPU precision does not apply: a CUDA device chooses its own"
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    context = DistributedContext.from_env()
    with _ranks_answer(context, dist_timeout_s, lambda: 0):
        trainer = Trainer(config, run_dir, chosen, dist_timeout_s)
    main = trainer.dist.is_main
    if main:
        log.info("precision %s (%s)", chosen, why)
    check = Check(
        trainer.heldout if trainer.heldout is not None else trainer.data,
        trainer.algorithm,
        config,
        heldout=trainer.heldout is not None,
    )
    # A collective that times out, or loses a rank, ends the run with one sentence instead of a gloo traceback.
    with _ranks_answer(context, dist_timeout_s, lambda: trainer.step):
        try:
            if resume:
                trainer.resume()
            elif main:
                (run_dir / METRICS_FILE).unlink(missing_ok=True)
            trainer.barrier()  # every rank has read config.json before rank 0 rewrites it
            if main:
                trainer.config.save(run_dir / CONFIG_FILE)  # with the device it resolved to
                save_json(run_dir / DATASET_FILE, trainer.dataset_info.__dict__)

            started = time.perf_counter()
            first_step = trainer.step
            bar = progress_bar(
                total=config.optim.steps,
                initial=trainer.step,
                desc=f"fit {config.algo}",
                disable=not (progress and main),
                unit="step",
            )
            with open(run_dir / METRICS_FILE if main else os.devnull, "a") as metrics_file:
                if trainer.step == 0:  # the untrained net, the first point of the learning curve
                    metrics_file.write(json.dumps({"step": 0, **check.measure(trainer.algorithm)}) + "\n")
                for step, metrics in trainer.fitter():
                    bar.update(1)
                    if step % config.log_every == 0 or step == config.optim.steps:
                        metrics.update(check.measure(trainer.algorithm))
                        metrics = trainer.average_metrics(metrics)
                        metrics_file.write(json.dumps({"step": step, **metrics}) + "\n")
                        metrics_file.flush()
                        bar.set_postfix(loss=f"{metrics['loss']:.4f}")
                    if step % config.checkpoint_every == 0:
                        trainer.save_checkpoint()
            bar.close()
            trainer.save_checkpoint()
            trainer.barrier()  # the checkpoint is on disk before any rank returns
            seconds = time.perf_counter() - started
        finally:
            trainer.close()
    if main:
        summary = summarize(
            run_dir,
            read_metrics(run_dir / METRICS_FILE),
            config=trainer.config,
            steps=trainer.step,
            trained=trainer.step - first_step,
            seconds=seconds,
            threads=trainer.threads,
            check=check,
        )
        trainer.summary = summary
        log.info("%s into %s", summary.lines()[0], run_dir)
        rate = (trainer.step - first_step) / seconds if seconds > 0 else 0.0
        log.info("precision %s: %.2f steps/s", chosen, rate)
    return trainer
