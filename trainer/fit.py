"""The training loop: a generator of (step, metrics); the progress bar, metric lines and checkpoints hang off it.

A checkpoint holds the networks, the optimiser, the learning-rate schedule, the step count and the batch/noise
generator's state, so `--resume` continues exactly where an uninterrupted run would have been.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

from trainer.algos import Algorithm, build_algorithm
from trainer.config import TrainConfig
from trainer.data.loaders import load_offline_dataset
from trainer.data.transitions import Transitions, build_transitions
from trainer.run import (
    CHECKPOINT_FILE,
    CONFIG_FILE,
    DATASET_FILE,
    METRICS_FILE,
    DatasetInfo,
    save_json,
)

log = logging.getLogger(__name__)


class Trainer:
    """Holds the state of one run: data, algorithm, optimiser, schedule, generator, step."""

    def __init__(self, config: TrainConfig, run_dir: Path) -> None:
        self.config = config
        self.run_dir = Path(run_dir)
        if config.threads:
            torch.set_num_threads(config.threads)
        torch.manual_seed(config.seed)
        dataset = load_offline_dataset(config.dataset)
        self.data: Transitions = build_transitions(dataset, config.data)
        self.dataset_info = DatasetInfo.from_dataset(
            dataset, config.data.return_definition, self.data.horizon
        )
        self.algorithm: Algorithm = build_algorithm(
            config, dataset.obs_dim, dataset.act_dim, self.data.normalization
        )
        self.optimizer = torch.optim.Adam(self.algorithm.parameters(), lr=config.optim.lr)
        self.schedule = torch.optim.lr_scheduler.StepLR(
            self.optimizer, step_size=config.optim.lr_decay_steps, gamma=config.optim.lr_decay
        )
        self.generator = torch.Generator().manual_seed(config.seed)
        self.step = 0

    # ------------------------------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        return {
            "model": self.algorithm.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "schedule": self.schedule.state_dict(),
            "generator": self.generator.get_state(),
            "step": self.step,
            "normalization": self.data.normalization.to_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.algorithm.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.schedule.load_state_dict(state["schedule"])
        self.generator.set_state(state["generator"])
        self.step = int(state["step"])

    def save_checkpoint(self) -> Path:
        path = self.run_dir / CHECKPOINT_FILE
        tmp = path.with_suffix(".tmp")
        torch.save(self.state_dict(), tmp)
        tmp.replace(path)  # atomic: a crash never leaves half a checkpoint
        return path

    def resume(self) -> None:
        path = self.run_dir / CHECKPOINT_FILE
        if not path.is_file():
            raise FileNotFoundError(f"--resume: {path} does not exist; start the run without --resume")
        saved = TrainConfig.load(self.run_dir / CONFIG_FILE).to_dict()
        current = self.config.to_dict()
        saved["optim"].pop("steps")
        current["optim"].pop("steps")
        if saved != current:
            raise ValueError(
                f"--resume: the config differs from the one saved in {self.run_dir / CONFIG_FILE} "
                "(only optim.steps may change); resume with the same settings or use a new --out"
            )
        self.load_state_dict(torch.load(path, map_location="cpu", weights_only=False))

    # ------------------------------------------------------------------------------------------ loop
    def train_step(self) -> dict[str, float]:
        self.algorithm.train()
        obs, action, ret = self.data.sample(self.config.optim.batch_size, self.generator)
        loss, metrics = self.algorithm.loss(obs, action, ret, self.generator)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.config.optim.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(self.algorithm.parameters(), self.config.optim.grad_clip)
        self.optimizer.step()
        self.schedule.step()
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


def fit(config: TrainConfig, run_dir: Path, *, resume: bool = False, progress: bool = True) -> Trainer:
    """Train `config` into `run_dir` (created), with a progress bar, metric lines and checkpoints."""
    from tqdm import tqdm

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    trainer = Trainer(config, run_dir)
    if resume:
        trainer.resume()
    else:
        (run_dir / METRICS_FILE).unlink(missing_ok=True)
    config.save(run_dir / CONFIG_FILE)
    save_json(run_dir / DATASET_FILE, trainer.dataset_info.__dict__)

    bar = tqdm(
        total=config.optim.steps,
        initial=trainer.step,
        desc=f"fit {config.algo}",
        disable=not progress,
        unit="step",
    )
    with (run_dir / METRICS_FILE).open("a") as metrics_file:
        for step, metrics in trainer.fitter():
            bar.update(1)
            if step % config.log_every == 0 or step == config.optim.steps:
                metrics_file.write(json.dumps({"step": step, **metrics}) + "\n")
                metrics_file.flush()
                bar.set_postfix(loss=f"{metrics['loss']:.4f}")
            if step % config.checkpoint_every == 0:
                trainer.save_checkpoint()
    bar.close()
    trainer.save_checkpoint()
    log.info("trained %s for %d steps into %s", config.algo, trainer.step, run_dir)
    return trainer
