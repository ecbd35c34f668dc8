"""The paper's left-most-goal navigation experiments (section 5.1, Figure 4): IRvS against explicit RvS and BC on
discontinuity (delta), dimension (D) and extrapolation (test goal radius epsilon).

`trainer reproduce navigation` generates one dataset per (D, delta) setting, trains every algorithm on every seed,
chooses IRvS's eta_inv on a separate training seed and separate episodes (never the test episodes), rolls the test
episodes out in lockstep (one batched sampler call per step for all live episodes), draws the plots and rewrites
docs/results/navigation.md. Runs are cached in the work folder by their resolved config: a rerun with the same
settings re-evaluates without retraining, so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from service.sampler_spec import SamplerSpec
from trainer.config import DataConfig, EBMConfig, NetworkConfig, OptimConfig, RvSConfig, TrainConfig
from trainer.datagen.leftmost import DEFAULT_NOISE, LeftmostSpec, generate_leftmost
from trainer.envs import LEFTMOST_GOAL, make_env
from trainer.evaluate import act_raw, evaluate, policy_spec
from trainer.fit import fit
from trainer.run import CHECKPOINT_FILE, CONFIG_FILE, TrainedPolicy, load_policy

log = logging.getLogger(__name__)

ALGOS = ("irvs", "rvs", "bc")
LABELS = {"irvs": "IRvS", "rvs": "RvS (eta_inv=10)", "bc": "BC"}
# Episode seeds: test episodes and selection episodes never overlap (and neither overlaps the data's rng).
TEST_EPISODE_SEED = 1_000_000
SELECTION_EPISODE_SEED = 2_000_000


@dataclass
class NavigationConfig:
    # Demonstrations (behaviour episodes) per dataset, as the paper.
    size: int = 100_000
    # Relative behaviour noise of the data-collecting policy.
    noise: float = DEFAULT_NOISE
    # Training seeds of the reported runs (mean +- std over them).
    seeds: tuple[int, ...] = (0, 1, 2)
    # Training seed of the IRvS run that chooses eta_inv; None chooses on the first reported seed's run (still on
    # separate selection episodes, never the test episodes).
    selection_seed: int | None = 100
    # Test episodes per (setting, algorithm, seed).
    test_episodes: int = 1000
    # Episodes per eta_inv candidate when choosing it.
    selection_episodes: int = 300
    # IRvS eta_inv candidates, and the explicit RvS tilt (the paper's 10).
    eta_grid: tuple[float, ...] = (1.0, 3.0, 5.0, 10.0)
    rvs_eta_inv: float = 10.0
    # The three experiments: delta at D=2, D with independent goals, test radius at D=2 (models of D=2).
    deltas: tuple[float, ...] = (1e-1, 1e-2, 1e-3, 1e-4)
    dims: tuple[int, ...] = (1, 2, 4, 8, 16)
    radii: tuple[float, ...] = (0.1, 0.2, 0.4, 0.7, 1.0)
    # Gradient steps for the energy model and for the explicit models (the explicit ones are ~10x cheaper per step
    # and get more, so the baselines are not short-changed).
    irvs_steps: int = 800
    explicit_steps: int = 2000
    # Trajectory figure (paper Figure 4b): delta and number of start states.
    trajectory_delta: float = 1e-4
    trajectory_starts: int = 12
    algos: tuple[str, ...] = ALGOS

    def __post_init__(self) -> None:
        unknown = sorted(set(self.algos) - set(ALGOS))
        if unknown:
            raise ValueError(f"unknown algorithm(s) {unknown}; choose from {list(ALGOS)}")
        if not self.seeds:
            raise ValueError("seeds must name at least one training seed")
        if self.test_episodes < 1 or self.selection_episodes < 1 or self.size < 1:
            raise ValueError(
                f"size, test_episodes and selection_episodes must be >= 1, got {self.size}, "
                f"{self.test_episodes}, {self.selection_episodes}"
            )


def quick_config() -> NavigationConfig:
    """The --quick variant: one seed (eta_inv chosen on separate episodes of that run) and fewer episodes. Its
    runs are the full protocol's seed-0 runs (same training configs), so a full run after it reuses them."""
    return NavigationConfig(seeds=(0,), selection_seed=None, test_episodes=300, selection_episodes=100)


def train_config(algo: str, dataset: str, seed: int, config: NavigationConfig) -> TrainConfig:
    """One run's config. Sized for a 2-core CPU: the counter-example chain (steps x counter-examples x batch) is
    the cost of IRvS training, so the energy net is 128x2 with 10-step chains and batch 128; RvS/BC use 256x2
    MLPs and batch 256. The energy net uses plain dense layers (the paper sweeps plain and spectral norm): with
    spectral norm the energy cannot get sharp enough for the 0.01 reach tolerance at this budget (pilot on
    separate seeds, D=2: 18% success with spectral norm after 2000 steps, 58% without after 1000)."""
    energy = algo in ("irvs", "ibc")
    return TrainConfig(
        algo=algo,  # type: ignore[arg-type]
        dataset=dataset,
        seed=seed,
        threads=1,
        log_every=50,
        checkpoint_every=10**9,
        # G in {0, 1}: whether the episode reached the left-most goal.
        data=DataConfig(return_definition="cumulative"),
        network=NetworkConfig(width=128, depth=2, spectral_norm=False)
        if energy
        else NetworkConfig(width=256, depth=2),
        optim=OptimConfig(
            batch_size=128 if energy else 256,
            steps=config.irvs_steps if energy else config.explicit_steps,
            lr=1e-3,
        ),
        ebm=EBMConfig(num_counter_examples=8, train_sampler=SamplerSpec(steps=10)),
        rvs=RvSConfig(num_atoms=101, width=256, depth=2),
        inference=SamplerSpec(steps=50, num_samples=32, eta_inv=config.rvs_eta_inv if algo == "rvs" else 1.0),
    )


# ------------------------------------------------------------------------------------------------ pipeline
class Navigation:
    """Datasets, runs and evaluations of one reproduction, cached under `work`."""

    def __init__(self, work: Path, config: NavigationConfig, *, progress: bool = False) -> None:
        self.work = Path(work)
        self.config = config
        self.progress = progress
        self.timings: dict[str, float] = {"datagen": 0.0, "train": 0.0, "select": 0.0, "test": 0.0}
        self._policies: dict[tuple[str, str, int], TrainedPolicy] = {}
        self._etas: dict[str, dict[str, Any]] = {}

    def dataset(self, spec: LeftmostSpec) -> str:
        """The setting's dataset as a D4RL-style HDF5 file (generated once; same seed for every setting)."""
        path = self.work / "data" / (spec.dataset_id().split("/")[-1] + f"-n{self.config.size}.hdf5")
        if not path.is_file():
            start = time.perf_counter()
            generate_leftmost(str(path), spec=spec, size=self.config.size, noise=self.config.noise, seed=0)
            self.timings["datagen"] += time.perf_counter() - start
        return str(path)

    def policy(self, spec: LeftmostSpec, algo: str, seed: int) -> TrainedPolicy:
        """Train (or reuse a finished run with the same config) and load."""
        key = (spec.dataset_id(), algo, seed)
        if key in self._policies:
            return self._policies[key]
        config = train_config(algo, self.dataset(spec), seed, self.config)
        run_dir = self.work / "runs" / spec.dataset_id().split("/")[-1] / f"{algo}-s{seed}"
        if not self._finished(run_dir, config):
            start = time.perf_counter()
            fit(config, run_dir, progress=self.progress)
            seconds = time.perf_counter() - start
            self.timings["train"] += seconds
            (run_dir / "fit_seconds.json").write_text(json.dumps({"seconds": seconds}) + "\n")
            log.info("trained %s seed %d on %s in %.0f s", algo, seed, spec.dataset_id(), seconds)
        policy = load_policy(run_dir)
        # The flat HDF5 file records the env id but not its kwargs: restore them for the roll-outs.
        policy.dataset.env_kwargs = spec.env_kwargs()
        self._policies[key] = policy
        return policy

    @staticmethod
    def _finished(run_dir: Path, config: TrainConfig) -> bool:
        if not (run_dir / CHECKPOINT_FILE).is_file() or not (run_dir / CONFIG_FILE).is_file():
            return False
        saved = TrainConfig.load(run_dir / CONFIG_FILE).to_dict()
        if saved != config.to_dict():
            return False
        step = torch.load(run_dir / CHECKPOINT_FILE, map_location="cpu", weights_only=True)["step"]
        return int(step) == config.optim.steps

    def success(
        self, policy: TrainedPolicy, *, episodes: int, seed: int, radius: float, eta_inv: float | None
    ) -> dict[str, Any]:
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
        return {
            "success": report.success_rate,
            "no_goal": float(np.mean(outcomes < 0)),
            "mean_steps": report.mean_steps,
        }

    def choose_eta(self, spec: LeftmostSpec) -> dict[str, Any]:
        """IRvS eta_inv for a dataset: best success on the selection run and selection episodes with training goals
        (ties: the smaller eta_inv). The extrapolation settings reuse it: the test radius is not known in training."""
        if spec.dataset_id() in self._etas:
            return self._etas[spec.dataset_id()]
        start = time.perf_counter()
        seed = self.config.selection_seed if self.config.selection_seed is not None else self.config.seeds[0]
        policy = self.policy(spec, "irvs", seed)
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
        self.timings["select"] += time.perf_counter() - start
        chosen = {"eta_inv": best, "selection_seed": seed, "scores": {f"{k:g}": v for k, v in scores.items()}}
        self._etas[spec.dataset_id()] = chosen
        return chosen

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
                start = time.perf_counter()
                per_seed.append(
                    self.success(
                        policy,
                        episodes=self.config.test_episodes,
                        seed=TEST_EPISODE_SEED,
                        radius=radius,
                        eta_inv=eta,
                    )
                )
                self.timings["test"] += time.perf_counter() - start
            rates = np.array([r["success"] for r in per_seed])
            out["algos"][algo] = {
                "per_seed": per_seed,
                "mean": float(rates.mean()),
                "std": float(rates.std()),
                "no_goal_mean": float(np.mean([r["no_goal"] for r in per_seed])),
            }
        log.info(
            "%s radius %g: %s",
            spec.dataset_id(),
            radius,
            ", ".join(f"{a} {v['mean']:.3f}" for a, v in out["algos"].items()),
        )
        return out


def run_navigation(
    work: Path, docs_dir: Path, config: NavigationConfig, *, progress: bool = False
) -> dict[str, Any]:
    """All three experiments, the plots, and the raw results JSON in `docs_dir`."""
    started = time.perf_counter()
    docs_dir.mkdir(parents=True, exist_ok=True)
    nav = Navigation(work, config, progress=progress)
    results: dict[str, Any] = {"config": asdict(config), "experiments": {}}
    results["experiments"]["delta"] = [
        {"value": delta, **nav.setting(LeftmostSpec(dim=2, delta=delta), 0.1)} for delta in config.deltas
    ]
    results["experiments"]["dim"] = [
        {"value": dim, **nav.setting(LeftmostSpec(dim=dim), 0.1)} for dim in config.dims
    ]
    results["experiments"]["radius"] = [
        {"value": radius, **nav.setting(LeftmostSpec(dim=2), radius)} for radius in config.radii
    ]
    results["trajectories"] = plot_trajectories(nav, docs_dir / "trajectories.png")
    plot_success(results, docs_dir / "success.png")
    results["train_configs"] = {
        algo: train_config(algo, "<dataset>", 0, config).to_dict() for algo in config.algos
    }
    results["timings"] = {**nav.timings, "total": time.perf_counter() - started}
    results["fit_seconds"] = _fit_seconds(work)
    (docs_dir / "navigation.json").write_text(json.dumps(results, indent=2) + "\n")
    return results


def _fit_seconds(work: Path) -> dict[str, float]:
    """Mean training time per algorithm over the runs in the work folder that this process or an earlier one trained."""
    times: dict[str, list[float]] = {}
    for path in (Path(work) / "runs").glob("*/*/fit_seconds.json"):
        algo = path.parent.name.split("-s")[0]
        times.setdefault(algo, []).append(json.loads(path.read_text())["seconds"])
    return {algo: float(np.mean(v)) for algo, v in sorted(times.items())}


# ------------------------------------------------------------------------------------------------ plots
def rollout_paths(
    policy: TrainedPolicy, goals: np.ndarray, starts: np.ndarray, eta_inv: float | None, seed: int
) -> np.ndarray:
    """Positions [starts, horizon + 1, D] of lockstep roll-outs from given starts towards fixed goals; an episode
    that reaches a goal stays there."""
    env = make_env(LEFTMOST_GOAL, **policy.dataset.env_kwargs)
    horizon = int(env.spec.max_episode_steps) if env.spec and env.spec.max_episode_steps else 5
    envs = [make_env(LEFTMOST_GOAL, **policy.dataset.env_kwargs) for _ in starts]
    obs = np.stack(
        [
            e.reset(seed=seed + i, options={"position": s, "goals": goals})[0]
            for i, (e, s) in enumerate(zip(envs, starts, strict=True))
        ]
    )
    dim = starts.shape[1]
    paths = [obs[:, :dim].copy()]
    alive = np.ones(len(starts), dtype=bool)
    spec = policy_spec(policy, eta_inv=eta_inv)
    generator = torch.Generator().manual_seed(seed)
    for _ in range(horizon):
        actions, _ = act_raw(policy, obs, spec, generator)
        for i, e in enumerate(envs):
            if alive[i]:
                obs[i], _, terminated, truncated, _ = e.step(actions[i])
                alive[i] = not (terminated or truncated)
        paths.append(obs[:, :dim].copy())
    for e in [env, *envs]:
        e.close()
    return np.stack(paths, axis=1)


def plot_trajectories(nav: Navigation, path: Path) -> dict[str, Any]:
    """Paper Figure 4b: IRvS and RvS from the same starts towards two goals a hair apart in x (delta = 1e-4)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    config = nav.config
    spec = LeftmostSpec(dim=2, delta=config.trajectory_delta)
    rng = np.random.default_rng(7)
    goals = np.array([[0.02, 0.07], [0.02 + 0.5 * config.trajectory_delta, -0.06]])
    starts = rng.uniform(-1.0, 1.0, size=(config.trajectory_starts, 2))
    shown = [a for a in ("irvs", "rvs") if a in config.algos]
    fig, axes = plt.subplots(1, len(shown), figsize=(6 * len(shown), 5.4), squeeze=False)
    summary: dict[str, Any] = {"goals": goals.tolist(), "leftmost": 0 if goals[0, 0] < goals[1, 0] else 1}
    for ax, algo in zip(axes[0], shown, strict=True):
        policy = nav.policy(spec, algo, config.seeds[0])
        eta = None
        if algo == "irvs":
            eta = nav.choose_eta(spec)["eta_inv"]
        paths = rollout_paths(policy, goals, starts, eta, seed=3_000_000)
        end = paths[:, -1]
        dist = np.linalg.norm(end[:, None, :] - goals[None], axis=2)
        reach = spec.tolerance * np.sqrt(2)
        reached = np.where(dist.min(axis=1) <= reach, dist.argmin(axis=1), -1)
        summary[algo] = {
            "eta_inv": eta if eta is not None else config.rvs_eta_inv,
            "reached_goal": reached.tolist(),
            "end_positions": end.tolist(),
        }
        for p in paths:
            ax.plot(p[:, 0], p[:, 1], "-o", ms=2.5, lw=0.8, color="tab:blue", alpha=0.6)
        ax.scatter(end[:, 0], end[:, 1], s=18, color="tab:purple", zorder=3, label="end positions")
        for k, g in enumerate(goals):
            is_best = k == summary["leftmost"]
            ax.add_patch(plt.Circle(g, reach, color="tab:green" if is_best else "tab:orange", alpha=0.5))
            ax.annotate(f"goal {k + 1}" + (" (left-most)" if is_best else ""), g + [0.01, 0.012], fontsize=8)
        ax.set(
            xlim=(-0.12, 0.16),
            ylim=(-0.12, 0.14),
            aspect="equal",
            title=f"{LABELS[algo]}: {np.mean(reached >= 0):.0%} reach a goal, "
            f"{np.mean(reached == summary['leftmost']):.0%} the left-most",
        )
        ax.legend(loc="lower right", fontsize=8)
        inset = ax.inset_axes([0.02, 0.6, 0.38, 0.38])
        for p in paths:
            inset.plot(p[:, 0], p[:, 1], lw=0.6, color="tab:blue", alpha=0.6)
        inset.scatter(goals[:, 0], goals[:, 1], s=8, color="tab:green")
        inset.set(xlim=(-1.1, 1.1), ylim=(-1.1, 1.1), xticks=[], yticks=[])
    fig.suptitle(
        f"Roll-outs near a discontinuity (D=2, goals {config.trajectory_delta / 2:g} apart in x; zoom on the goals, "
        "inset: whole paths)"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return summary


def plot_success(results: dict[str, Any], path: Path) -> None:
    """Paper Figure 4c: success rate against delta, D and epsilon."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    titles = {
        "radius": ("extrapolation: test goal radius epsilon (train 0.1)", False),
        "dim": ("dimension D", True),
        "delta": ("discontinuity delta (D=2)", True),
    }
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for ax, (name, (title, logx)) in zip(axes, titles.items(), strict=True):
        rows = results["experiments"][name]
        xs = [r["value"] for r in rows]
        for algo in results["config"]["algos"]:
            mean = np.array([r["algos"][algo]["mean"] for r in rows])
            std = np.array([r["algos"][algo]["std"] for r in rows])
            ax.errorbar(xs, mean, yerr=std, marker="o", capsize=3, label=LABELS[algo])
        if logx:
            ax.set_xscale("log", base=2 if name == "dim" else 10)
        ax.set(title=title, ylabel="success rate", ylim=(-0.02, 1.02))
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------------------------ the doc
def _cell(entry: dict[str, Any], seeds: int) -> str:
    return f"{entry['mean']:.3f} ± {entry['std']:.3f}" if seeds > 1 else f"{entry['mean']:.3f}"


def claims(results: dict[str, Any]) -> list[tuple[str, bool, str]]:
    """The paper's claims, each (statement, holds, measured). IRvS >= RvS allows one binomial standard error."""
    cfg = results["config"]
    n = cfg["test_episodes"] * len(cfg["seeds"])
    out: list[tuple[str, bool, str]] = []
    if not {"irvs", "rvs"} <= set(cfg["algos"]):
        return out
    names = {"delta": "delta", "dim": "D", "radius": "epsilon"}
    for exp, label in names.items():
        rows = results["experiments"][exp]
        fails = []
        for r in rows:
            i, e = r["algos"]["irvs"]["mean"], r["algos"]["rvs"]["mean"]
            se = np.sqrt(max(i * (1 - i) + e * (1 - e), 1e-12) / n)
            if i < e - se:
                fails.append(f"{label}={r['value']:g}: {i:.3f} < {e:.3f}")
        measured = (
            "; ".join(fails)
            if fails
            else "; ".join(
                f"{label}={r['value']:g}: {r['algos']['irvs']['mean']:.3f} vs {r['algos']['rvs']['mean']:.3f}"
                for r in rows
            )
        )
        out.append((f"IRvS >= RvS at every {label}", not fails, measured))
    traj = results.get("trajectories", {})
    if "irvs" in traj and "rvs" in traj:
        best = traj["leftmost"]
        irvs_hit = np.mean(np.array(traj["irvs"]["reached_goal"]) == best)
        rvs_any = np.mean(np.array(traj["rvs"]["reached_goal"]) >= 0)
        d4 = next((r for r in results["experiments"]["delta"] if abs(r["value"] - 1e-4) < 1e-12), None)
        if d4 is not None:
            i = d4["algos"]["irvs"]["mean"]
            out.append(
                (
                    "delta=1e-4: IRvS reaches the correct goal about half the time (0.35-0.65)",
                    0.35 <= i <= 0.65,
                    f"test success {i:.3f}; trajectory figure {irvs_hit:.0%} of starts",
                )
            )
            e = d4["algos"]["rvs"]["mean"]
            out.append(
                (
                    "delta=1e-4: RvS lands between the goals (rarely reaches either)",
                    rvs_any <= 0.25 and d4["algos"]["rvs"]["no_goal_mean"] >= 0.5,
                    f"test success {e:.3f}, no goal reached in {d4['algos']['rvs']['no_goal_mean']:.1%} of test "
                    f"episodes; trajectory figure {rvs_any:.0%} of starts reach a goal",
                )
            )
    return out


def write_doc(results: dict[str, Any], path: Path, *, command: str, notes: list[str] | None = None) -> Path:
    cfg = results["config"]
    seeds = len(cfg["seeds"])
    algos = cfg["algos"]
    tc = results["train_configs"]
    irvs_cfg = tc.get("irvs")
    rvs_cfg = tc.get("rvs")
    header = (
        "| "
        + " | ".join(["{x}"] + [LABELS[a] for a in algos])
        + " | IRvS eta_inv (selection success per eta_inv) |"
    )
    sep = "| --- " * (len(algos) + 2) + "|"
    timings = results["timings"]
    fit_seconds = results.get("fit_seconds", {})
    lines = [
        "# Navigation: implicit vs explicit RvS on discontinuity, dimension and extrapolation (paper section 5.1)",
        "",
        f"Regenerate this page (tables, JSON, PNGs) with `{command}`. "
        f"This page's numbers come from that command: {seeds} training seed(s) "
        f"{list(cfg['seeds'])}, {cfg['test_episodes']} test episodes per (setting, algorithm, seed); the whole "
        f"command took {timings['total'] / 60:.1f} min here.",
        "",
        "## The task, an episode and a success",
        "",
        "`irvs/LeftmostGoal-v0` (`trainer/envs/leftmost_goal.py`): a point in D dimensions, start uniform in "
        "[-1, 1]^D, two goals uniform in [-r, r]^D (r = 0.1 in training), linear dynamics s' = s + a with "
        "a in [-2, 2]^D. The state is (position, goal 1, goal 2), 3·D numbers; the optimal action is g* - s, g* the "
        "goal with the smaller first coordinate. With discontinuity delta, goal 2's first coordinate is goal 1's "
        "plus U(-delta, delta).",
        "",
        "* A goal is **reached** when, after a step, the position is within 0.01·sqrt(D) (Euclidean) of it: 0.01 "
        "per coordinate in every dimension. Within reach of both goals, the nearer one counts.",
        "* Reaching a goal **ends the episode**; otherwise it is truncated after **5 steps**.",
        "* Reward 1 when the reached goal is the left-most one, else 0; **success** = the left-most goal was reached.",
        "  The same rule, tolerance and time limit apply to every method and every setting.",
        "",
        f"**Data** (`trainer datagen leftmost`, `trainer/datagen/leftmost.py`): {cfg['size']:,} demonstrations "
        "(episodes) per dataset. The behaviour policy picks one of the two goals with probability 1/2 per episode "
        f"and jumps to it with Gaussian noise of relative size {cfg['noise']:g} (each jump misses by about "
        f"{cfg['noise']:g} x the distance left), repeating until it reaches a goal (2-3 jumps), so half the "
        "demonstrations are sub-optimal and G, the cumulative return-to-go (0 or 1), tells which. The experiment "
        "writes the datasets as flat D4RL-style HDF5 files (`--out x.hdf5`): the same episodes as the Minari "
        "writer, but 100,000 tiny episodes load in seconds instead of minutes.",
        "",
        "## What was run",
        "",
    ]
    if irvs_cfg is not None:
        lines.append(
            f"* **IRvS**: energy net {irvs_cfg['network']['width']}x{irvs_cfg['network']['depth']} (residual, "
            f"spectral norm), batch {irvs_cfg['optim']['batch_size']}, {irvs_cfg['optim']['steps']} steps, "
            f"{irvs_cfg['ebm']['num_counter_examples']} counter-examples from "
            f"{irvs_cfg['ebm']['train_sampler']['steps']}-step Langevin chains; inference "
            f"{irvs_cfg['inference']['num_samples']} chains x {irvs_cfg['inference']['steps']} steps, argmin of "
            f"the tilted energy. eta_inv chosen from {list(cfg['eta_grid'])} per dataset (training goals) by success on "
            + (
                f"a separate training seed ({cfg['selection_seed']})"
                if cfg["selection_seed"] is not None
                else "the same run"
            )
            + f" and {cfg['selection_episodes']} separate selection episodes (episode seeds from "
            f"{SELECTION_EPISODE_SEED:,}; test episodes use seeds from {TEST_EPISODE_SEED:,})."
        )
    if rvs_cfg is not None:
        lines.append(
            f"* **RvS** (explicit): categorical p(G|s) over {rvs_cfg['rvs']['num_atoms']} atoms + return-"
            f"conditioned policy, both {rvs_cfg['rvs']['width']}x{rvs_cfg['rvs']['depth']} MLPs, "
            f"{rvs_cfg['optim']['steps']} steps, batch {rvs_cfg['optim']['batch_size']}; "
            f"G^ = argmax log p(G|s) + {cfg['rvs_eta_inv']:g}·G (the paper's eta_inv = 10)."
        )
    if "bc" in tc:
        lines.append(
            f"* **BC**: {tc['bc']['network']['width']}x{tc['bc']['network']['depth']} MLP, MSE, "
            f"{tc['bc']['optim']['steps']} steps."
        )
    lines += [
        "* The paper trains 10,000 steps with a 512x8 energy net and 100-step chains, and 2048x2 RvS networks with "
        "batch 16,384. Here every setting is sized for a shared 2-core CPU; see the notes for what that costs.",
        "* Measured: data generation {:.0f} s, training {:.0f} s, eta_inv selection {:.0f} s, test roll-outs "
        "{:.0f} s{}.".format(
            timings["datagen"],
            timings["train"],
            timings["select"],
            timings["test"],
            (
                "; mean training time per run: "
                + ", ".join(f"{LABELS.get(a, a)} {s:.0f} s" for a, s in fit_seconds.items())
            )
            if fit_seconds
            else "",
        ),
        "",
        "## Claims",
        "",
        "| paper claim | holds here | measured |",
        "| --- | --- | --- |",
    ]
    for statement, holds, measured in claims(results):
        lines.append(f"| {statement} | {'yes' if holds else '**no**'} | {measured} |")
    lines += [
        "",
        "IRvS >= RvS is read with one binomial standard error of slack.",
        "",
        "## Success rate",
        "",
        "![success against epsilon, D and delta](navigation/success.png)",
        "",
    ]
    sections = {
        "delta": ("Discontinuity (D = 2, test radius 0.1)", "delta"),
        "dim": ("Dimension (independent goals, test radius 0.1)", "D"),
        "radius": ("Extrapolation (D = 2, trained on radius 0.1, tested on radius epsilon)", "epsilon"),
    }
    for exp, (title, x) in sections.items():
        lines += [f"### {title}", "", header.replace("{x}", x), sep]
        for r in results["experiments"][exp]:
            cells = [_cell(r["algos"][a], seeds) for a in algos]
            sel = r.get("irvs_selection")
            chosen = (
                f"{sel['eta_inv']:g} (" + ", ".join(f"{k}: {v:.2f}" for k, v in sel["scores"].items()) + ")"
                if sel
                else "-"
            )
            lines.append(f"| {r['value']:g} | " + " | ".join(cells) + f" | {chosen} |")
        lines.append("")
        no_goal = "; ".join(
            f"{x}={r['value']:g}: "
            + ", ".join(f"{LABELS[a].split(' ')[0]} {r['algos'][a]['no_goal_mean']:.0%}" for a in algos)
            for r in results["experiments"][exp]
        )
        lines += [f"Episodes that reached neither goal in 5 steps: {no_goal}.", ""]
    traj = results.get("trajectories", {})
    if traj:
        lines += [
            "## Near a discontinuity (paper Figure 4b)",
            "",
            f"Goals {traj['goals']} (left-most: goal {traj['leftmost'] + 1}); "
            f"{cfg['trajectory_starts']} starts uniform in [-1, 1]^2; models trained at delta = "
            f"{cfg['trajectory_delta']:g}, seed {cfg['seeds'][0]}. Purple dots are where the episodes ended.",
            "",
            "![trajectories](navigation/trajectories.png)",
            "",
        ]
    if notes:
        lines += ["## Notes", "", *notes, ""]
    lines += ["Raw results: [`navigation/navigation.json`](navigation/navigation.json).", ""]
    path.write_text("\n".join(lines))
    return path
