"""Path plots of an `irvs-sim` run (the episode runner itself is `clients.rollout`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from clients.rollout import RolloutReport


def plot_paths(report: RolloutReport, out: Path) -> Path:
    """Draw every recorded episode path (first two observation coordinates), success in green, into a PNG."""
    try:
        # matplotlib is in the trainer extra, not the sim one: only plotting needs it.
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ValueError("plotting needs matplotlib: pip install matplotlib (or the trainer extra)") from None
    fig, ax = plt.subplots(figsize=(5, 5))
    for result in report.results:
        if not result.path:
            continue
        xy = np.asarray(result.path)
        ax.plot(xy[:, 0], xy[:, 1], color="tab:green" if result.success else "tab:red", alpha=0.6, lw=1)
        ax.plot(xy[0, 0], xy[0, 1], "k.", ms=3)
    ax.set_title(
        f"{report.env_id} via {report.transport}: success {report.success_rate:.0%} "
        f"({report.episodes} episodes)",
        fontsize=9,
    )
    ax.set_xlabel("obs[0]")
    ax.set_ylabel("obs[1]")
    ax.set_aspect("equal", adjustable="datalim")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return out
