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

from clients.envs import LEFTMOST_GOAL, make_env
from service.protocol.sampler import SamplerSpec
from trainer.config import DataConfig, EBMConfig, NetworkConfig, OptimConfig, RvSConfig, TrainConfig
from trainer.datagen.leftmost import DEFAULT_NOISE, LeftmostSpec, generate_leftmost
from trainer.evaluate import act_raw, evaluate, policy_spec
from trainer.experiments.report import claims_table
from trainer.fit import fit
from trainer.run import CHECKPOINT_FILE, CONFIG_FILE, TrainedPolicy, load_policy

log = logging.getLogger(__name__)

ALGOS = ("irvs", "rvs", "bc")
EXPERIMENTS = ("delta", "dim", "radius")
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
    # Which experiments to run; each writes its own results file, and the doc shows every file present.
    experiments: tuple[str, ...] = ("delta", "dim", "radius")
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
        unknown = sorted(set(self.experiments) - set(EXPERIMENTS))
        if unknown:
            raise ValueError(f"unknown experiment(s) {unknown}; choose from {list(EXPERIMENTS)}")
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
        # One thread: the roll-outs run outside any Trainer (which sets its own), and on a shared small CPU a
        # second spinning thread costs more than it gains for these matrix sizes.
        torch.set_num_threads(1)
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
        seed = self.config.selection_seed if self.config.selection_seed is not None else self.config.seeds[0]
        policy = self.policy(spec, "irvs", seed)
        start = time.perf_counter()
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
    work: Path, docs_dir: Path, config: NavigationConfig, *, command: str = "", progress: bool = False
) -> dict[str, Any]:
    """Run `config.experiments`; each writes `docs_dir/<experiment>.json` (the delta experiment also draws the
    trajectory figure), then the success plot is redrawn from every results file present."""
    docs_dir.mkdir(parents=True, exist_ok=True)
    nav = Navigation(work, config, progress=progress)
    settings = {
        "delta": [(d, LeftmostSpec(dim=2, delta=d), 0.1) for d in config.deltas],
        "dim": [(d, LeftmostSpec(dim=d), 0.1) for d in config.dims],
        "radius": [(r, LeftmostSpec(dim=2), r) for r in config.radii],
    }
    results: dict[str, Any] = {}
    for exp in config.experiments:
        started = time.perf_counter()
        before = dict(nav.timings)
        rows = [{"value": value, **nav.setting(spec, radius)} for value, spec, radius in settings[exp]]
        out: dict[str, Any] = {
            "experiment": exp,
            "command": command,
            "config": asdict(config),
            "train_configs": {a: train_config(a, "<dataset>", 0, config).to_dict() for a in config.algos},
            "rows": rows,
        }
        if exp == "delta" and {"irvs", "rvs"} <= set(config.algos):
            out["trajectories"] = plot_trajectories(nav, docs_dir / "trajectories.png")
        out["timings"] = {k: v - before[k] for k, v in nav.timings.items()}
        out["timings"]["total"] = time.perf_counter() - started
        out["fit_seconds"] = _fit_seconds(work)
        (docs_dir / f"{exp}.json").write_text(json.dumps(out, indent=2) + "\n")
        results[exp] = out
    plot_success(load_results(docs_dir), docs_dir / "success.png")
    return results


def load_results(docs_dir: Path) -> dict[str, dict[str, Any]]:
    """Every experiment's results file present in `docs_dir`."""
    out = {}
    for exp in EXPERIMENTS:
        path = Path(docs_dir) / f"{exp}.json"
        if path.is_file():
            out[exp] = json.loads(path.read_text())
    return out


def _fit_seconds(work: Path) -> dict[str, float]:
    """Mean training time per algorithm over the runs in the work folder."""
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


def plot_success(results: dict[str, dict[str, Any]], path: Path) -> None:
    """Paper Figure 4c: success rate against epsilon, D and delta (mean +- std over seeds)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    titles = {
        "radius": ("extrapolation: test goal radius epsilon (train 0.1)", None),
        "dim": ("dimension D", 2),
        "delta": ("discontinuity delta (D=2)", 10),
    }
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for ax, (exp, (title, log_base)) in zip(axes, titles.items(), strict=True):
        ax.set(title=title, ylabel="success rate", ylim=(-0.02, 1.02))
        ax.grid(alpha=0.3)
        if exp not in results:
            ax.text(0.5, 0.5, "not run", ha="center", transform=ax.transAxes)
            continue
        res = results[exp]
        rows = res["rows"]
        xs = [r["value"] for r in rows]
        for algo in res["config"]["algos"]:
            mean = np.array([r["algos"][algo]["mean"] for r in rows])
            std = np.array([r["algos"][algo]["std"] for r in rows])
            ax.errorbar(xs, mean, yerr=std, marker="o", capsize=3, label=LABELS[algo])
        if log_base:
            ax.set_xscale("log", base=log_base)
        ax.set_xlabel(f"{len(res['config']['seeds'])} seed(s) x {res['config']['test_episodes']} episodes")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------------------------ the doc
VARIABLE = {"delta": "delta", "dim": "D", "radius": "epsilon"}
TITLES = {
    "delta": "Discontinuity (D = 2, test goals as in training)",
    "dim": "Dimension (independent goals, test goals as in training)",
    "radius": "Extrapolation (D = 2, trained on goal radius 0.1, tested on radius epsilon)",
}


def _cell(entry: dict[str, Any], seeds: int) -> str:
    return f"{entry['mean']:.3f} ± {entry['std']:.3f}" if seeds > 1 else f"{entry['mean']:.3f}"


def claims(results: dict[str, dict[str, Any]]) -> list[tuple[str, bool, str]]:
    """The paper's claims, each (statement, holds, measured). IRvS >= RvS allows one binomial standard error."""
    out: list[tuple[str, bool, str]] = []
    for exp, label in VARIABLE.items():
        res = results.get(exp)
        if res is None or not {"irvs", "rvs"} <= set(res["config"]["algos"]):
            continue
        n = res["config"]["test_episodes"] * len(res["config"]["seeds"])
        fails, all_rows = [], []
        for r in res["rows"]:
            i, e = r["algos"]["irvs"]["mean"], r["algos"]["rvs"]["mean"]
            se = np.sqrt(max(i * (1 - i) + e * (1 - e), 1e-12) / n)
            all_rows.append(f"{label}={r['value']:g}: {i:.3f} vs {e:.3f}")
            if i < e - se:
                fails.append(f"{label}={r['value']:g}: {i:.3f} < {e:.3f}")
        out.append((f"IRvS >= RvS at every {label}", not fails, "; ".join(fails or all_rows)))
    res = results.get("delta")
    if res is None:
        return out
    d4 = next((r for r in res["rows"] if abs(r["value"] - 1e-4) < 1e-12), None)
    traj = res.get("trajectories", {})
    if d4 is not None and "irvs" in d4["algos"] and "rvs" in d4["algos"]:
        i = d4["algos"]["irvs"]["mean"]
        hit = np.mean(np.array(traj["irvs"]["reached_goal"]) == traj["leftmost"]) if traj else float("nan")
        out.append(
            (
                "delta=1e-4: IRvS reaches the correct goal about half the time (0.35-0.65)",
                0.35 <= i <= 0.65,
                f"test success {i:.3f}; of the episodes that reached a goal, "
                f"{i / max(1e-9, 1 - d4['algos']['irvs']['no_goal_mean']):.0%} reached the left-most one; "
                f"{hit:.0%} of the trajectory figure's starts",
            )
        )
        e = d4["algos"]["rvs"]
        any_goal = np.mean(np.array(traj["rvs"]["reached_goal"]) >= 0) if traj else float("nan")
        out.append(
            (
                "delta=1e-4: RvS ends between the goals, rarely reaching either (no goal in >= 50% of episodes)",
                e["no_goal_mean"] >= 0.5,
                f"test success {e['mean']:.3f}, no goal reached in {e['no_goal_mean']:.1%} of test episodes; "
                f"{any_goal:.0%} of the trajectory figure's starts reach a goal",
            )
        )
    return out


def _protocol(res: dict[str, Any]) -> str:
    cfg = res["config"]
    selection = (
        f"separate training seed {cfg['selection_seed']}"
        if cfg["selection_seed"] is not None
        else "the seed-0 run itself"
    )
    return (
        f"`{res['command']}`: training seed(s) {list(cfg['seeds'])}, {cfg['test_episodes']} test episodes per "
        f"(setting, algorithm, seed); IRvS eta_inv chosen on {selection} with {cfg['selection_episodes']} "
        f"selection episodes per candidate; {res['timings']['total'] / 60:.1f} min wall time here"
        + (
            f", {res['timings']['train'] / 60:.1f} of them training"
            if res["timings"]["train"]
            else " (evaluation only: the trained runs were reused from an earlier run with the same configs)"
        )
    )


def _tables(results: dict[str, dict[str, Any]], rel: str, heading: str) -> list[str]:
    """One table per experiment (with its command), the no-goal line and the trajectory figure."""
    lines: list[str] = []
    for exp, title in TITLES.items():
        res = results.get(exp)
        lines += [f"{heading} {title}", ""]
        if res is None:
            lines += ["Not run yet.", ""]
            continue
        algos = res["config"]["algos"]
        seeds = len(res["config"]["seeds"])
        lines += [
            f"Produced by {_protocol(res)}.",
            "",
            "| " + " | ".join([VARIABLE[exp]] + [LABELS[a] for a in algos]) + " | IRvS eta_inv (selection "
            "success per candidate) |",
            "| --- " * (len(algos) + 2) + "|",
        ]
        for r in res["rows"]:
            cells = [_cell(r["algos"][a], seeds) for a in algos]
            sel = r.get("irvs_selection")
            chosen = (
                f"{sel['eta_inv']:g} (" + ", ".join(f"{k}: {v:.2f}" for k, v in sel["scores"].items()) + ")"
                if sel
                else "-"
            )
            lines.append(f"| {r['value']:g} | " + " | ".join(cells) + f" | {chosen} |")
        no_goal = "; ".join(
            f"{VARIABLE[exp]}={r['value']:g}: "
            + ", ".join(f"{LABELS[a].split(' ')[0]} {r['algos'][a]['no_goal_mean']:.0%}" for a in algos)
            for r in res["rows"]
        )
        lines += ["", f"Episodes that reached neither goal within 5 steps: {no_goal}.", ""]
        traj = res.get("trajectories")
        if traj:
            lines += [
                "#### Near a discontinuity (paper Figure 4b)",
                "",
                f"Goals {np.round(traj['goals'], 5).tolist()} (left-most: goal {traj['leftmost'] + 1}); "
                f"{res['config']['trajectory_starts']} starts uniform in [-1, 1]^2; the seed-"
                f"{res['config']['seeds'][0]} models of delta = {res['config']['trajectory_delta']:g}. Purple dots "
                "are where the episodes ended; circles are the reach tolerance.",
                "",
                f"![trajectories]({rel}/trajectories.png)",
                "",
            ]
    return lines


def write_doc(docs_dir: Path, path: Path) -> Path:
    """Rewrite the doc from every experiment's results file in `docs_dir`; `docs_dir/notes.md`, when present
    (the written analysis), becomes its Notes section."""
    results = load_results(docs_dir)
    if not results:
        raise ValueError(f"no navigation results in {docs_dir}; run `trainer reproduce navigation` first")
    any_res = next(iter(results.values()))
    cfg = any_res["config"]
    tc = any_res["train_configs"]
    rel = Path(docs_dir).name
    lines = [
        "# Navigation: implicit vs explicit RvS on discontinuity, dimension and extrapolation (paper section 5.1)",
        "",
        "Every number, table and plot on this page was written by `trainer reproduce navigation` (module "
        "`trainer/experiments/navigation.py`); each experiment below names the exact command that produced it. "
        "`--quick` is one training seed and 300 test episodes; the full protocol is 3 seeds and 1,000 test episodes "
        "(add `--experiments delta` etc. to run one experiment).",
        "",
        "## The task, an episode and a success",
        "",
        "`irvs/LeftmostGoal-v0` (`clients/envs/leftmost_goal.py`): a point in D dimensions, start uniform in "
        "[-1, 1]^D, two goals uniform in [-r, r]^D (r = 0.1 in training), linear dynamics s' = s + a with "
        "a in [-2, 2]^D. The state is (position, goal 1, goal 2), 3·D numbers; the optimal action is g* - s, g* the "
        "goal with the smaller first coordinate. With discontinuity delta, goal 2's first coordinate is goal 1's "
        "plus U(-delta, delta).",
        "",
        "* A goal is **reached** when, after a step, the position is within 0.01·sqrt(D) (Euclidean) of it: 0.01 "
        "per coordinate in every dimension. Within reach of both goals, the nearer one counts.",
        "* Reaching a goal **ends the episode**; otherwise it is truncated after **5 steps**.",
        "* Reward 1 when the reached goal is the left-most one, else 0; **success** = the left-most goal was reached.",
        "  The same rule, tolerance and time limit hold for every method and every setting.",
        "",
        f"**Data** (`trainer datagen leftmost`, `trainer/datagen/leftmost.py`): {cfg['size']:,} demonstrations "
        "(episodes) per dataset, one dataset per (D, delta). The behaviour policy picks one of the two goals with "
        "probability 1/2 per episode and jumps to it with Gaussian noise of relative size "
        f"{cfg['noise']:g} (each jump misses by about {cfg['noise']:g} x the distance left), repeating until it "
        "reaches a goal (2-3 jumps), so half the demonstrations are sub-optimal and G, the cumulative "
        "return-to-go (0 or 1), tells which. The experiment writes each dataset as one flat D4RL-style HDF5 file "
        "(`--out x.hdf5`): the same episodes as the Minari writer, but 100,000 tiny episodes load in seconds "
        "(Minari's one group per episode took 32 s to write and 22 s to read back for 20,000 episodes in a "
        "timing probe here: `generate_leftmost` into a folder, then `load_offline_dataset`, on the shared box).",
        "",
        "## Models (the same for every experiment and seed)",
        "",
    ]
    if "irvs" in tc:
        c = tc["irvs"]
        lines.append(
            f"* **IRvS**: energy net {c['network']['width']}x{c['network']['depth']} (residual, plain dense "
            f"layers), batch {c['optim']['batch_size']}, {c['optim']['steps']} steps, lr {c['optim']['lr']:g}, "
            f"{c['ebm']['num_counter_examples']} counter-examples from {c['ebm']['train_sampler']['steps']}-step "
            f"Langevin chains, gradient penalty as in the paper; inference {c['inference']['num_samples']} chains "
            f"x {c['inference']['steps']} steps, argmin of the tilted energy. eta_inv from "
            f"{list(cfg['eta_grid'])}, chosen per dataset by success on selection episodes with training goals "
            "(episode seeds from 2,000,000; test episodes use seeds from 1,000,000); the extrapolation settings use "
            "the eta_inv chosen for their dataset."
        )
    if "rvs" in tc:
        c = tc["rvs"]
        lines.append(
            f"* **RvS** (explicit): categorical p(G|s) over {c['rvs']['num_atoms']} atoms and a return-conditioned "
            f"policy, both {c['rvs']['width']}x{c['rvs']['depth']} MLPs, {c['optim']['steps']} steps, batch "
            f"{c['optim']['batch_size']}; G^ = argmax log p(G|s) + {cfg['rvs_eta_inv']:g}·G (the paper's "
            "eta_inv = 10)."
        )
    if "bc" in tc:
        c = tc["bc"]
        lines.append(
            f"* **BC**: {c['network']['width']}x{c['network']['depth']} MLP, MSE, {c['optim']['steps']} steps, "
            f"batch {c['optim']['batch_size']}."
        )
    lines += [
        "* The paper trains 10,000 steps with a 512x8 spectrally normalised energy net and 100-step chains, and "
        "2048x2 RvS networks with batch 16,384. Here everything is sized for a shared 2-core CPU (see the notes).",
        "",
        "## Claims",
        "",
        *claims_table(claims(results), ("paper claim", "holds here", "measured")),
    ]
    lines += [
        "",
        "IRvS >= RvS is read with one binomial standard error of slack.",
        "",
        "## Success rate",
        "",
        f"![success against epsilon, D and delta]({rel}/success.png)",
        "",
    ]
    lines += _tables(results, rel, "###")
    quick = load_results(Path(docs_dir) / "quick")
    if quick:
        lines += [
            "## The --quick variant",
            "",
            "The same models' seed-0 runs with the quick protocol (one seed, 300 test episodes, eta_inv chosen on "
            "separate episodes of the same run):",
            "",
            f"![quick: success against epsilon, D and delta]({rel}/quick/success.png)",
            "",
        ]
        lines += _tables(quick, f"{rel}/quick", "###")
    notes = Path(docs_dir) / "notes.md"
    if notes.is_file():
        lines += ["## Notes", "", notes.read_text().strip(), ""]
    lines += [
        "Raw results: " + ", ".join(f"[`{rel}/{exp}.json`]({rel}/{exp}.json)" for exp in results) + ".",
        "",
    ]
    path.write_text("\n".join(lines))
    return path
