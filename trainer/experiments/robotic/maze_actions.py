"""What a PointMaze policy asks for on the selection episodes: its actions and predicted returns, step by step.

The paths (`maze_paths`) show where an episode ended; this replays the same episodes (the same env seeds and
sampler seeds, so the same returns as the cached evaluation) and keeps every call's observations, actions and,
for IRvS, the chosen chain's return G-hat, to tell a policy that pushes into a wall from one that stands still:

    python -m trainer.experiments.robotic.maze_actions RUN/at-1 --eta 10 --samples 64

prints one line per episode: its outcome, and over its last `PINNED_STEPS` steps the speed, the action's size,
its direction against the straight line to the goal (cosine), the walls the agent touches and G-hat (as a
fraction of the return scale's top, 1 = the highest G the model was trained on).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from clients.policy import ActResult
from clients.rollout import RolloutSettings, run_episodes
from trainer.evaluate import TorchPolicy, reported_sampler
from trainer.experiments.robotic.configuration import SELECTION_SEED_BASE
from trainer.experiments.robotic.maze_paths import PINNED_STEPS, Maze, episode_outcomes, load_maze
from trainer.run import load_policy

# A wall counts as touched within this distance of the agent's centre (PointMaze's ball has radius 0.1).
TOUCH = 0.2


@dataclass
class _Recorder:
    """A policy that keeps what every call saw and answered (rows in the order the runner asked)."""

    inner: TorchPolicy
    calls: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]] = field(default_factory=list)

    def card(self) -> dict[str, Any]:
        return self.inner.card()

    def reset(self) -> None:
        self.inner.reset()

    def infer(self, observations: Any, **settings: Any) -> ActResult:
        out = self.inner.infer(observations, **settings)
        self.calls.append((np.array(observations), out.actions.copy(), out.returns))
        return out


def replay(run: Path, *, eta: float, sampler: dict[str, Any], episodes: int, seed: int) -> dict[str, Any]:
    """The episodes of one saved model, all in lockstep (as `evaluate_cached` rolls them out), with their
    observations [T, B, obs], actions [T, B, act], G-hat [T, B] (as a fraction of the return scale's top) and
    returns."""
    # One thread, as the cached evaluations: the same arithmetic, so the same episodes.
    torch.set_num_threads(1)
    policy = load_policy(run)
    local = TorchPolicy(policy, **{**sampler, "eta_inv": eta})
    recorder = _Recorder(local)
    spec = local.spec
    settings = RolloutSettings(
        episodes=episodes,
        seed=seed,
        parallel=episodes,
        transport="trainer",
        record_paths=True,
        progress=False,
        sampler=reported_sampler(spec),
    )
    report = run_episodes(recorder, policy.dataset.env_id, local.card(), settings)
    if any(len(obs) != episodes for obs, _, _ in recorder.calls):
        raise ValueError(
            "an episode ended early: rows no longer follow episodes (PointMaze episodes run to the limit)"
        )
    norm = policy.normalization
    top = norm.denormalize_return(np.array([1.0]))[0]
    g_hat = (
        np.stack([ret for _, _, ret in recorder.calls]) / top if recorder.calls[0][2] is not None else None
    )
    return {
        "env_id": policy.dataset.env_id,
        "keys": policy.dataset.obs_keys,
        "obs": np.stack([obs for obs, _, _ in recorder.calls]),
        "actions": np.stack([act for _, act, _ in recorder.calls]),
        "g_hat": g_hat,
        "returns": [r.total_return for r in report.results],
        "paths": [r.path for r in report.results],
    }


def _columns(keys: list[str]) -> dict[str, slice]:
    """Where each PointMaze observation key sits in the flattened observation (sorted keys, as the data)."""
    sizes = {"achieved_goal": 2, "desired_goal": 2, "observation": 4}
    out, start = {}, 0
    for key in keys:
        out[key] = slice(start, start + sizes[key])
        start += sizes[key]
    return out


def touched_walls(xy: np.ndarray, maze: Maze) -> list[str]:
    """The sides (N, S, W, E) of the agent's cell that are walls within TOUCH of it."""
    geometry = maze.geometry
    row, col = geometry.xy_to_cell(xy)
    cx, cy = geometry.cell_to_xy((row, col))
    half = geometry.scaling / 2
    sides = {
        "N": ((row - 1, col), cy + half - xy[1]),
        "S": ((row + 1, col), xy[1] - (cy - half)),
        "W": ((row, col - 1), xy[0] - (cx - half)),
        "E": ((row, col + 1), cx + half - xy[0]),
    }
    return [name for name, ((r, c), gap) in sides.items() if geometry.maze_map[r][c] == 1 and gap < TOUCH]


def episode_actions(record: dict[str, Any], maze: Maze) -> list[dict[str, Any]]:
    """Per episode, over its last PINNED_STEPS steps: speed, |action|, cos(action, straight line to the goal),
    touched walls, mean G-hat; with its outcome (`maze_paths.episode_outcomes`)."""
    cols = _columns(record["keys"])
    obs, actions = record["obs"], record["actions"]
    outcomes = episode_outcomes(record, maze)
    out = []
    for b, outcome in enumerate(outcomes):
        tail = slice(len(obs) - PINNED_STEPS, len(obs))
        xy, goal = obs[-1, b, cols["observation"]][:2], obs[-1, b, cols["desired_goal"]]
        mean_action = actions[tail, b].mean(axis=0)
        to_goal = goal - xy
        cosine = float(mean_action @ to_goal / (np.linalg.norm(mean_action) * np.linalg.norm(to_goal) + 1e-9))
        out.append(
            {
                **outcome,
                "speed": float(np.linalg.norm(obs[tail, b, cols["observation"]][:, 2:4], axis=1).mean()),
                "action_size": float(np.linalg.norm(actions[tail, b], axis=1).mean()),
                "cos_to_goal": cosine,
                "walls": touched_walls(xy, maze),
                "g_hat": None if record["g_hat"] is None else float(record["g_hat"][tail, b].mean()),
            }
        )
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a saved model folder (RUN/at-1)")
    parser.add_argument("--eta", type=float, default=10.0, help="eta_inv (default 10)")
    parser.add_argument("--samples", type=int, default=64, help="inference chains (default 64, IRvS's)")
    parser.add_argument("--episodes", type=int, default=20, help="selection episodes (default 20)")
    parser.add_argument("--json", type=Path, help="also write the per-episode lines here")
    args = parser.parse_args(argv)
    record = replay(
        args.run,
        eta=args.eta,
        sampler={"num_samples": args.samples},
        episodes=args.episodes,
        seed=SELECTION_SEED_BASE,
    )
    rows = episode_actions(record, load_maze(record["env_id"], SELECTION_SEED_BASE, args.episodes))
    print(f"mean return {np.mean(record['returns']):.1f} over {args.episodes} selection episodes")
    for i, r in enumerate(rows):
        print(
            f"{i:2d} return {r['return']:5.0f}  {r['outcome']:<24} speed {r['speed']:.2f}  |a| {r['action_size']:.2f}"
            f"  cos(a, goal) {r['cos_to_goal']:+.2f}  walls {''.join(r['walls']) or '-':<2}  G-hat "
            + ("-" if r["g_hat"] is None else f"{r['g_hat']:.2f}")
        )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
