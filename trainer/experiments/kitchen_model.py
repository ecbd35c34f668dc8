"""The served kitchen model: one long IRvS run on a kitchen dataset, kept apart from the equal-budget table.

`trainer reproduce kitchen-model` (1) generates the dataset (the robotic protocol's generator and cache),
(2) trains IRvS for `cpu_hours` of process time on one thread, resumable at any point (a checkpoint and the CPU
seconds spent so far every `checkpoint_minutes`), saving a snapshot at each of `snapshots` (fractions of the
budget), (3) scores every snapshot at every eta_inv of the grid on the selection episodes (never the test ones),
picks the snapshot with the highest selection mean and, in it, eta_inv by the protocol's selection rule, (4) scores
that choice once on `test_episodes` test episodes of their own range, and (5) exports it with the choice and the
test score in its card, and writes docs/results/kitchen-model.md with its JSON and a plot.

Every piece is cached under WORK, so a stopped run goes on from its last checkpoint.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trainer.config import TrainConfig, merge, without_placement
from trainer.experiments.core import mean_and_se, payload_key
from trainer.experiments.kitchen_model_report import write_page
from trainer.experiments.robotic.configuration import SELECTION_SEED_BASE, DatasetSpec, RoboticConfig
from trainer.experiments.robotic.data import generate
from trainer.experiments.robotic.protocol import evaluate_cached, machine, pick_eta
from trainer.export import export_policy
from trainer.fit import Trainer
from trainer.run import CHECKPOINT_FILE, CONFIG_FILE, DATASET_FILE, load_policy, save_json

log = logging.getLogger(__name__)

# Test episodes of the kitchen model: env seeds of their own, apart from the data's (0 .. episodes), the
# protocol's test seeds (100,000 + 1,000 s) and the selection episodes (900,000 + i).
KITCHEN_MODEL_TEST_BASE = 700_000
RUN_STATE = "long-run.json"


@dataclass
class KitchenModelConfig:
    # The dataset (partial or mixed: the paper's kitchen datasets), made by the robotic protocol's generator.
    dataset: DatasetSpec = field(
        default_factory=lambda: DatasetSpec("kitchen-partial", "kitchen", "partial", 600)
    )
    # Training budget: CPU hours of process time on one torch thread.
    cpu_hours: float = 2.0
    # Fractions of the budget at which a snapshot is saved and scored on the selection episodes.
    snapshots: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0)
    # CPU minutes between resume checkpoints.
    checkpoint_minutes: float = 5.0
    # Training seed.
    seed: int = 0
    # eta_inv candidates, least tilt first (the selection rule reads that order).
    eta_grid: tuple[float, ...] = (0.0, 1.0, 3.0, 10.0)
    # Selection episodes per candidate and the rule that picks eta_inv within the chosen snapshot.
    selection_episodes: int = 20
    selection_rule: str = "one_se"
    # Test episodes of the chosen model.
    test_episodes: int = 50
    # Overrides of the robotic protocol's IRvS settings (nested dicts, as trainer.config.merge takes them).
    train_overrides: dict[str, Any] = field(default_factory=dict)
    # Inference settings (SamplerSpec fields) at every evaluation and in the card; None: the protocol's IRvS ones.
    inference: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        if self.dataset.kind != "kitchen" or self.dataset.variant not in ("partial", "mixed"):
            raise ValueError(
                f"the kitchen model trains on kitchen partial or mixed data, got {self.dataset.kind} "
                f"{self.dataset.variant}"
            )
        if self.cpu_hours <= 0:
            raise ValueError(f"cpu_hours must be > 0, got {self.cpu_hours}")
        if not self.snapshots or sorted(self.snapshots) != list(self.snapshots) or self.snapshots[-1] != 1.0:
            raise ValueError(f"snapshots must rise and end at 1.0, got {self.snapshots}")

    @property
    def cpu_seconds(self) -> float:
        return self.cpu_hours * 3600.0

    def train_config(self, dataset: Path) -> TrainConfig:
        protocol = RoboticConfig()
        config = protocol.train_config("irvs", dataset, self.seed, "kitchen")
        return merge(config, self.train_overrides)

    def inference_settings(self) -> dict[str, Any]:
        if self.inference is not None:
            return dict(self.inference)
        return RoboticConfig().inference_for("irvs") or {}


def _snapshot_name(fraction: float) -> str:
    return f"at-{fraction:g}"


def train_long(cfg: KitchenModelConfig, config: TrainConfig, work: Path) -> dict[str, Any]:
    """Train (or go on with, or find) the long run; its folder is keyed by everything the fit depends on."""
    payload = {
        "train": without_placement(config.to_dict()),
        "cpu_seconds": cfg.cpu_seconds,
        "snapshots": list(cfg.snapshots),
    }
    run_dir = work / "kitchen-model" / f"seed{cfg.seed}-{payload_key(payload)}"
    done = run_dir / "fit.json"
    if done.is_file():
        return json.loads(done.read_text())
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    trainer = Trainer(config, run_dir)
    state_file = run_dir / RUN_STATE
    state: dict[str, Any] = {"cpu_seconds": 0.0, "points": []}
    if state_file.is_file() and (run_dir / CHECKPOINT_FILE).is_file():
        state = json.loads(state_file.read_text())
        trainer.load_state_dict(torch.load(run_dir / CHECKPOINT_FILE, map_location="cpu", weights_only=False))
        log.info("kitchen model: resuming at step %d, %.0f CPU s spent", trainer.step, state["cpu_seconds"])
    marks = [f for f in cfg.snapshots if f not in {p["fraction"] for p in state["points"]}]
    budget, every = cfg.cpu_seconds, cfg.checkpoint_minutes * 60.0
    spent = float(state["cpu_seconds"])
    last_save = last_log = spent
    clock = time.process_time()

    def save(checkpoint: Path) -> None:
        tmp = checkpoint.with_suffix(".tmp")
        torch.save(trainer.state_dict(), tmp)
        tmp.replace(checkpoint)

    while marks:
        metrics = trainer.train_step(spent / budget)
        now = time.process_time()
        spent, clock = spent + now - clock, now
        while marks and spent >= marks[0] * budget:
            fraction = marks.pop(0)
            point = run_dir / _snapshot_name(fraction)
            point.mkdir(parents=True, exist_ok=True)
            saved = config.to_dict()
            saved["optim"]["steps"] = trainer.step
            (point / CONFIG_FILE).write_text(json.dumps(saved, indent=2) + "\n")
            save_json(point / DATASET_FILE, trainer.dataset_info.__dict__)
            save(point / CHECKPOINT_FILE)
            state["points"].append({"fraction": fraction, "steps": trainer.step, "cpu_seconds": spent})
            log.info("kitchen model: snapshot at %g of the budget (step %d)", fraction, trainer.step)
        if spent - last_save >= every or not marks:
            save(run_dir / CHECKPOINT_FILE)
            state["cpu_seconds"] = spent
            state_file.write_text(json.dumps(state, indent=2) + "\n")
            last_save = spent
        if spent - last_log >= 60.0:
            log.info(
                "kitchen model: step %d, %.2f of %.1f CPU h, loss %.4f, lr %.2e",
                trainer.step,
                spent / 3600,
                cfg.cpu_hours,
                metrics.get("loss", float("nan")),
                metrics["lr"],
            )
            last_log = spent
    info = {
        "algo": "irvs",
        "seed": cfg.seed,
        "run_dir": str(run_dir),
        "steps": trainer.step,
        "batch_size": config.optim.batch_size,
        "samples": trainer.step * config.optim.batch_size,
        "budget_cpu_seconds": budget,
        "points": state["points"],
    }
    done.write_text(json.dumps(info, indent=2) + "\n")
    trainer.close()
    return info


def _evaluate(fit: dict, fraction: float, seed: int, episodes: int, eta: float, cfg, work: Path) -> dict:
    # evaluate_cached loads RUN/at-<fraction>: the snapshots use the same layout as the protocol's curve points.
    return evaluate_cached(
        fit, fraction, seed=seed, episodes=episodes, eta_inv=eta, work=work, sampler=cfg.inference_settings()
    )


def select(cfg: KitchenModelConfig, fit: dict, work: Path) -> dict[str, Any]:
    """Every snapshot at every tilt on the selection episodes; the snapshot with the highest mean at its best
    tilt, and in it eta_inv by `cfg.selection_rule`."""
    table = []
    for point in fit["points"]:
        got = {
            str(eta): _evaluate(
                fit, point["fraction"], SELECTION_SEED_BASE, cfg.selection_episodes, eta, cfg, work
            )["returns"]
            for eta in cfg.eta_grid
        }
        stats = {eta: mean_and_se(r) for eta, r in got.items()}
        table.append(
            {
                **point,
                "means": {eta: m for eta, (m, _) in stats.items()},
                "errors": {eta: se for eta, (_, se) in stats.items()},
            }
        )
    best = max(table, key=lambda row: max(row["means"].values()))
    eta = pick_eta(cfg.eta_grid, best["means"], best["errors"], cfg.selection_rule)
    return {"fraction": best["fraction"], "eta_inv": eta, "table": table}


def run_kitchen_model(
    cfg: KitchenModelConfig, work: Path, docs: Path, out: Path | None, command: str
) -> dict[str, Any]:
    """The whole run: data, the long fit, selection, the test, the export and the page."""
    work = Path(work)
    started_wall, started_cpu = time.time(), time.process_time()
    path, data_cpu = generate(cfg.dataset, work / "data")
    config = cfg.train_config(path)
    fit = train_long(cfg, config, work)
    choice = select(cfg, fit, work)
    test = _evaluate(
        fit, choice["fraction"], KITCHEN_MODEL_TEST_BASE, cfg.test_episodes, choice["eta_inv"], cfg, work
    )
    point = next(p for p in fit["points"] if p["fraction"] == choice["fraction"])
    mean, se = mean_and_se([float(r) for r in test["returns"]])
    results = {
        "command": command,
        "machine": machine(),
        "config": {**asdict(cfg), "train": config.to_dict()},
        "inference": cfg.inference_settings(),
        "data_cpu_seconds": data_cpu,
        "fit": {k: v for k, v in fit.items() if k != "run_dir"},
        "selection": choice,
        "test": {
            "env_seeds": [KITCHEN_MODEL_TEST_BASE, KITCHEN_MODEL_TEST_BASE + cfg.test_episodes - 1],
            "episodes": cfg.test_episodes,
            "mean_tasks": mean,
            "se_tasks": se,
            "normalized_score": test["normalized_score"],
            "returns": test["returns"],
            "tasks_histogram": np.bincount(np.asarray(test["returns"], dtype=int), minlength=5).tolist(),
        },
        "steps": point["steps"],
        "this_invocation": {
            "wall_seconds": time.time() - started_wall,
            "cpu_seconds": time.process_time() - started_cpu,
        },
    }
    if out is not None:
        results["exported"] = str(export(results, fit, choice, cfg, out))
    write_page(results, Path(docs))
    return results


def export(results: dict, fit: dict, choice: dict, cfg: KitchenModelConfig, out: Path) -> Path:
    """The chosen snapshot to `out`, its card's sampler the evaluated one and its `evaluation` the record."""
    policy = load_policy(Path(fit["run_dir"]) / _snapshot_name(choice["fraction"]))
    policy.config.inference = policy.config.inference.replace(
        **cfg.inference_settings(), eta_inv=choice["eta_inv"]
    )
    test = results["test"]
    evaluation = {
        "protocol": results["command"],
        "dataset": cfg.dataset.name,
        "budget_cpu_seconds": fit["budget_cpu_seconds"],
        "snapshot_fraction": choice["fraction"],
        "steps": results["steps"],
        "seed": cfg.seed,
        "eta_inv": choice["eta_inv"],
        "chosen_by": "the snapshot with the highest mean return on the selection episodes, eta_inv by the "
        f"{cfg.selection_rule} rule within it",
        "selection_return": choice["table"][
            [p["fraction"] for p in choice["table"]].index(choice["fraction"])
        ]["means"][str(choice["eta_inv"])],
        "test_episodes": test["episodes"],
        "test_env_seeds": test["env_seeds"],
        "test_return": test["mean_tasks"],
        "test_normalized_score": test["normalized_score"],
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp.onnx")
    export_policy(policy, tmp, evaluation=evaluation)
    shutil.move(tmp, out)
    return out
