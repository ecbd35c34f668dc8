"""Did the run learn? A fixed check measured during training, a summary at the end, and a learning-curve PNG.

The InfoNCE loss of an energy model need not fall while it learns: its counter-examples are Langevin samples of
the model itself, which get harder as the model gets better. So the check compares against something fixed:

- energy models (irvs, ibc): `check_accuracy`, the fraction of check states whose data (a, G) has a lower energy
  than all of `CHECK_NEGATIVES` fixed uniform draws in the sampler's box (chance: 1 / (1 + CHECK_NEGATIVES),
  about 6%), and `check_energy_gap`, the mean energy of those draws minus the data's (> 0: data sits lower);
- explicit models (bc, rvs, rvs-target): `check_loss`, the training loss on the check states, beside the error of
  always predicting the mean training action.

The check states are `CHECK_STATES` transitions of held-out episodes (`data.validation_fraction` > 0) or, without
a split, of the training data. The numbers are written to metrics.jsonl with the training metrics (step 0 is
the untrained net), RUN/summary.json and RUN/learning-curve.png.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from trainer.algos import Algorithm
from trainer.config import TrainConfig
from trainer.data.transitions import Transitions
from trainer.figures import pyplot
from trainer.langevin import uniform_init

SUMMARY_FILE = "summary.json"
CURVE_FILE = "learning-curve.png"
CHECK_STATES = 512
CHECK_NEGATIVES = 16
# The verdict: energy models learned when the check accuracy ends at least this high and at least twice its
# step-0 value with a positive gap; explicit models when the check loss ends below this fraction of both the
# mean-action error and its step-0 value.
LEARNED_ACCURACY = 0.5
LEARNED_LOSS_FRACTION = 0.8


class Check:
    """Fixed check states (and, for energy models, fixed uniform counter-examples) measured on any step."""

    def __init__(self, data: Transitions, algorithm: Algorithm, config: TrainConfig, heldout: bool) -> None:
        generator = torch.Generator().manual_seed(config.seed + 7919)
        count = min(CHECK_STATES, len(data))
        index = torch.randperm(len(data), generator=generator)[:count].to(data.obs.device)
        self.obs, self.action, self.ret = data.obs[index], data.actions[index], data.returns[index]
        self.heldout = heldout
        self.states = count
        self.generator_seed = config.seed + 7919
        self.negatives: torch.Tensor | None = None
        self.mean_action_error: float | None = None
        if algorithm.is_energy_model:
            y_dim = self.action.shape[1] + (1 if algorithm.uses_return else 0)
            self.negatives = uniform_init(
                count, CHECK_NEGATIVES, y_dim, config.ebm.train_sampler, generator, device=data.obs.device
            )
        else:
            mean = data.actions.mean(dim=0, keepdim=True)
            self.mean_action_error = float(((self.action - mean) ** 2).mean())

    @torch.no_grad()
    def measure(self, algorithm: Algorithm) -> dict[str, float]:
        was_training = algorithm.training
        algorithm.eval()
        try:
            if self.negatives is not None:
                net = algorithm.net  # type: ignore[attr-defined]
                y_pos = torch.cat([self.action, self.ret], dim=1) if algorithm.uses_return else self.action
                y = torch.cat([y_pos.unsqueeze(1), self.negatives], dim=1)
                energy = net.energy(net.encode_obs(self.obs), y)
                positive, negative = energy[:, 0], energy[:, 1:]
                return {
                    "check_accuracy": float((positive.unsqueeze(1) < negative).all(dim=1).float().mean()),
                    "check_energy_gap": float((negative.mean(dim=1) - positive).mean()),
                }
            generator = torch.Generator().manual_seed(self.generator_seed)
            _, metrics = algorithm.loss(self.obs, self.action, self.ret, generator)
            return {"check_loss": metrics["loss"]}
        finally:
            algorithm.train(was_training)


@dataclass
class Summary:
    algo: str
    steps: int
    seconds: float
    steps_per_s: float
    threads: int
    # The device trained on ("cpu", "cuda:0") and its name.
    device: str
    device_name: str
    check_states: int
    check_heldout: bool
    loss_first: float | None
    loss_last: float | None
    check_first: dict[str, float]
    check_last: dict[str, float]
    mean_action_error: float | None
    learned: bool | None
    verdict: str

    def lines(self) -> list[str]:
        where = (
            "held-out states"
            if self.check_heldout
            else "training states (none held out: data.validation_fraction is 0)"
        )
        out = [
            f"trained {self.algo} for {self.steps} steps in {_duration(self.seconds)} "
            f"({self.steps_per_s:.2f} steps/s, {self.threads} thread{'s' if self.threads != 1 else ''})"
        ]
        if self.loss_first is not None and self.loss_last is not None:
            out.append(f"  training loss {self.loss_first:.3f} -> {self.loss_last:.3f}")
        first, last = self.check_first, self.check_last
        if "check_accuracy" in last:
            chance = 1 / (1 + CHECK_NEGATIVES)
            out.append(
                f"  check on {self.check_states} {where}: data below all {CHECK_NEGATIVES} random (a, G) "
                f"{_pct(first.get('check_accuracy'))} -> {_pct(last['check_accuracy'])} (chance {chance:.0%}), "
                f"energy gap {_num(first.get('check_energy_gap'))} -> {_num(last['check_energy_gap'])}"
            )
        elif "check_loss" in last:
            out.append(
                f"  check on {self.check_states} {where}: loss {_num(first.get('check_loss'))} -> "
                f"{_num(last['check_loss'])} (always the mean action: {_num(self.mean_action_error)})"
            )
        out.append(f"  {self.verdict}")
        return out


def verdict(
    check_first: dict[str, float], check_last: dict[str, float], mean_action_error: float | None
) -> tuple[bool | None, str]:
    if "check_accuracy" in check_last:
        first, last = check_first.get("check_accuracy", 0.0), check_last["check_accuracy"]
        gap = check_last["check_energy_gap"]
        learned = last >= LEARNED_ACCURACY and last >= 2 * first and gap > 0
        return learned, (
            "learned: the data sits clearly below random (a, G)"
            if learned
            else "did not clearly learn: the data is not clearly below random (a, G); train longer or check the data"
        )
    if "check_loss" in check_last and mean_action_error is not None:
        first, last = check_first.get("check_loss", math.inf), check_last["check_loss"]
        learned = last < LEARNED_LOSS_FRACTION * min(first, mean_action_error)
        return learned, (
            "learned: the check loss fell well below the untrained net's and the mean action's"
            if learned
            else "did not clearly learn: the check loss is not well below the untrained net's or the mean action's"
        )
    return None, "no check measured"


def summarize(
    run_dir: Path,
    rows: list[dict[str, Any]],
    *,
    config: TrainConfig,
    steps: int,
    trained: int,
    seconds: float,
    threads: int,
    check: Check,
) -> Summary:
    """Write RUN/summary.json and RUN/learning-curve.png from the metric rows; return the summary."""
    checked = [r for r in rows if any(k.startswith("check_") for k in r)]
    losses = [r for r in rows if "loss" in r]
    check_first = {k: v for k, v in (checked[0] if checked else {}).items() if k.startswith("check_")}
    check_last = {k: v for k, v in (checked[-1] if checked else {}).items() if k.startswith("check_")}
    learned, text = verdict(check_first, check_last, check.mean_action_error)
    summary = Summary(
        algo=config.algo,
        steps=steps,
        seconds=seconds,
        steps_per_s=trained / seconds if seconds > 0 else 0.0,
        threads=threads,
        device=config.device,
        device_name=config.device_name,
        check_states=check.states,
        check_heldout=check.heldout,
        loss_first=losses[0]["loss"] if losses else None,
        loss_last=losses[-1]["loss"] if losses else None,
        check_first=check_first,
        check_last=check_last,
        mean_action_error=check.mean_action_error,
        learned=learned,
        verdict=text,
    )
    (run_dir / SUMMARY_FILE).write_text(json.dumps(asdict(summary), indent=2) + "\n")
    plot_curve(rows, run_dir / CURVE_FILE, summary)
    return summary


def plot_curve(rows: list[dict[str, Any]], path: Path, summary: Summary) -> Path:
    plt = pyplot()

    panels = [("loss", "training loss")]
    if "check_accuracy" in summary.check_last:
        panels += [
            ("check_accuracy", "check: data below all random (a, G)"),
            ("check_energy_gap", "energy gap"),
        ]
    elif "check_loss" in summary.check_last:
        panels += [("check_loss", "check loss")]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.2), squeeze=False)
    for ax, (key, title) in zip(axes[0], panels, strict=True):
        points = [(r["step"], r[key]) for r in rows if key in r]
        if points:
            ax.plot(*zip(*points, strict=True), marker="." if len(points) < 40 else None)
        if key == "check_accuracy":
            ax.axhline(1 / (1 + CHECK_NEGATIVES), color="grey", ls=":", label="chance")
            ax.set_ylim(0, 1)
            ax.legend(loc="lower right")
        if key == "check_loss" and summary.mean_action_error is not None:
            ax.axhline(summary.mean_action_error, color="grey", ls=":", label="mean action")
            ax.legend(loc="upper right")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("step")
    fig.suptitle(f"{summary.algo}: {summary.verdict.split(':')[0]}", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def read_metrics(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _pct(value: float | None) -> str:
    return "?" if value is None else f"{value:.0%}"


def _num(value: float | None) -> str:
    return "?" if value is None else f"{value:.3g}"


def _duration(seconds: float) -> str:
    minutes, secs = divmod(int(round(seconds)), 60)
    return f"{minutes} min {secs:02d} s" if minutes else f"{seconds:.1f} s"
