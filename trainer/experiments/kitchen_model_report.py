"""The kitchen model's page: docs/results/kitchen-model.md, its JSON and the selection plot."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from trainer.config import ACTIVATION_LABELS
from trainer.experiments.core import markdown_table, render, save_results
from trainer.figures import pyplot

PAGE = "kitchen-model.md"


def plot_selection(results: dict[str, Any], path: Path) -> Path:
    """Selection mean tasks per episode against the CPU hours of each snapshot, one line per eta_inv."""
    plt = pyplot()

    table = results["selection"]["table"]
    hours = [row["cpu_seconds"] / 3600 for row in table]
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for eta in table[0]["means"]:
        means = [row["means"][eta] for row in table]
        errors = [row["errors"][eta] for row in table]
        ax.errorbar(hours, means, yerr=errors, marker="o", capsize=3, label=f"eta_inv {float(eta):g}")
    ax.set_xlabel("training CPU hours")
    ax.set_ylabel("tasks per selection episode")
    ax.set_ylim(0, 4)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_page(results: dict[str, Any], docs: Path) -> Path:
    cfg, test, choice = results["config"], results["test"], results["selection"]
    save_results(docs / "kitchen-model" / "results.json", results)
    plot_selection(results, docs / "kitchen-model" / "selection.png")
    etas = list(choice["table"][0]["means"])
    rows = []
    for row in choice["table"]:
        cells = []
        for eta in etas:
            cell = f"{row['means'][eta]:.2f} ± {row['errors'][eta]:.2f}"
            chosen = row["fraction"] == choice["fraction"] and float(eta) == choice["eta_inv"]
            cells.append(f"**{cell}**" if chosen else cell)
        rows.append([f"{row['fraction']:g}", f"{row['cpu_seconds'] / 3600:.2f}", f"{row['steps']:,}", *cells])
    header = ["snapshot", "CPU h", "steps", *[f"eta_inv {float(e):g}" for e in etas]]
    histogram = markdown_table(
        ["tasks", *[str(k) for k in range(5)]], [["episodes", *test["tasks_histogram"]]]
    )
    train = cfg["train"]
    net = train["network"]
    invocation = results["this_invocation"]
    page = render(
        PAGE,
        dataset=f"{cfg['dataset']['name']} ({cfg['dataset']['episodes']} episodes)",
        cpu_hours=f"{cfg['cpu_hours']:g}",
        command=results["command"],
        test_line=f"**{test['mean_tasks']:.2f} ± {test['se_tasks']:.2f} tasks per episode** (normalised score "
        f"{test['normalized_score']:.1f}) at snapshot {choice['fraction']:g} ({results['steps']:,} steps), "
        f"eta_inv {choice['eta_inv']:g}.",
        test_episodes=test["episodes"],
        test_seeds=f"{test['env_seeds'][0]:,}-{test['env_seeds'][1]:,}",
        histogram="\n".join(histogram),
        snapshots=", ".join(f"{f:g}" for f in cfg["snapshots"]),
        selection_episodes=cfg["selection_episodes"],
        rule=cfg["selection_rule"],
        selection_table="\n".join(markdown_table(header, rows)),
        data_line=f"`trainer datagen kitchen --variant {cfg['dataset']['variant']} --episodes "
        f"{cfg['dataset']['episodes']}`, made in {results['data_cpu_seconds']:.0f} CPU s",
        train_line=f"IRvS, {net['width']}x{net['depth']} {ACTIVATION_LABELS[net.get('activation', 'relu')]} energy net, "
        f"batch {train['optim']['batch_size']}, Adam lr "
        f"{train['optim']['lr']} ({train['optim']['lr_schedule']} schedule over the budget), training seed "
        f"{cfg['seed']}, {results['fit']['steps']:,} steps in all",
        inference_line=", ".join(f"{k} {v}" for k, v in sorted(results["inference"].items()))
        or "the run's own",
        machine=results["machine"],
        invocation=f"{invocation['wall_seconds'] / 3600:.2f} h of wall, {invocation['cpu_seconds'] / 3600:.2f} "
        "CPU h in this process (a resumed run counts only its last piece here; the training budget is above)",
    )
    out = docs / PAGE
    out.write_text(page)
    return out
