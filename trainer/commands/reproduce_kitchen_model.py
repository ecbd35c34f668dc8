"""`trainer reproduce kitchen-model`: the served kitchen model, one long IRvS run chosen on selection episodes."""

from __future__ import annotations

import argparse
from pathlib import Path

from trainer.commands.common import add_list
from trainer.config import ACTIVATIONS
from trainer.experiments.robotic.configuration import DatasetSpec


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "kitchen-model",
        help="the served kitchen model: one long IRvS run (docs/results/kitchen-model.md, models/kitchen.onnx)",
        description="Generate a kitchen dataset (partial or mixed), train IRvS on it for --cpu-hours of process "
        "time on one thread (checkpointed: a stopped run goes on where it was), score snapshots at every eta_inv "
        "on selection episodes, pick one, score it on its own test episodes, export it with the choice and the "
        "score in its card, and write docs/results/kitchen-model.md. Kept apart from `trainer reproduce "
        "robotic`'s equal-budget table.",
    )
    parser.add_argument(
        "--work", type=Path, default=Path("runs/kitchen-model"), help="cache of data, runs, evals"
    )
    parser.add_argument("--docs", type=Path, default=Path("docs/results"), help="where kitchen-model.md goes")
    parser.add_argument("--out", type=Path, help="write the chosen model here (e.g. models/kitchen.onnx)")
    parser.add_argument(
        "--variant", choices=("partial", "mixed"), default="partial", help="the kitchen dataset"
    )
    parser.add_argument("--episodes", type=int, default=600, help="episodes of data (default 600)")
    parser.add_argument("--cpu-hours", type=float, default=2.0, help="training budget (default 2)")
    parser.add_argument("--seed", type=int, default=0, help="training seed (default 0)")
    add_list(
        parser,
        "--snapshots",
        convert=float,
        metavar="FRACTION",
        help="fractions of the budget scored on the selection episodes, ending at 1 (default 0.25 0.5 0.75 1)",
    )
    parser.add_argument("--selection-episodes", type=int, default=20, help="per candidate (default 20)")
    parser.add_argument("--test-episodes", type=int, default=50, help="of the chosen model (default 50)")
    parser.add_argument(
        "--width", type=int, help="energy net width (default: the robotic protocol's IRvS setting)"
    )
    parser.add_argument("--depth", type=int, help="energy net depth (default: the protocol's)")
    parser.add_argument(
        "--activation",
        choices=ACTIVATIONS,
        default="relu",
        help="the energy net's nonlinearity (default relu, the paper's: E piecewise linear in (a, G); silu: "
        "a smooth E with curved minima)",
    )
    parser.add_argument(
        "--lr-schedule",
        choices=("cosine", "step", "constant"),
        default="cosine",
        help="learning rate over the budget (default cosine: half a cosine to 0 over the CPU hours)",
    )
    parser.add_argument(
        "--chain-steps",
        type=int,
        default=10,
        help="Langevin steps of the counter-example chains in training (default 10, the committed model's and "
        "the robotic protocol's on the kitchen; with 3 the kitchen's counter-examples stay easy and the net "
        "learns nothing usable)",
    )
    parser.add_argument(
        "--conditional-counter-examples",
        type=int,
        default=0,
        metavar="N",
        help="of the counter-examples (the protocol's 8), how many keep the positive's G and move only the action (default 0: all "
        "move a and G; on kitchen, 3-step chains over both leave the net telling them apart by G alone)",
    )
    parser.add_argument(
        "--proposal-scale",
        type=float,
        default=0.0,
        metavar="STD",
        help="above 0: counter-examples drawn from a Gaussian mixture of this std (normalised units) around the "
        "chains' ends, with ranking NCE's -log q correction, so E learns -log p and not a landscape flattened by "
        "counter-examples that sit at the mode (default 0: the chains' ends, plain InfoNCE; on the kitchen's "
        "learnability check it sharpened E but its rollouts scored 0.90 tasks against plain InfoNCE's 1.38)",
    )
    parser.add_argument(
        "--proposal-samples",
        type=int,
        default=32,
        metavar="N",
        help="draws from the proposal per positive, with --proposal-scale (default 32)",
    )
    parser.add_argument(
        "--obs-std-floor",
        type=float,
        default=0.01,
        help="least std used to standardise an observation feature (default 0.01: a near-constant feature "
        "would otherwise blow up off the data)",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # torch (and the environments) only once the command runs: `trainer --help` builds every parser.
    from trainer.experiments.kitchen_model import KitchenModelConfig, run_kitchen_model

    network = {k: v for k, v in (("width", args.width), ("depth", args.depth)) if v is not None}
    if args.activation != "relu":
        network["activation"] = args.activation
    overrides: dict = {
        "optim": {"lr_schedule": args.lr_schedule},
        "data": {"obs_std_floor": args.obs_std_floor},
        "ebm": {
            "train_sampler": {"steps": args.chain_steps},
            "conditional_counter_examples": args.conditional_counter_examples,
            **(
                {"proposal_scale": args.proposal_scale, "proposal_samples": args.proposal_samples}
                if args.proposal_scale
                else {}
            ),
        },
        **({"network": network} if network else {}),
    }
    cfg = KitchenModelConfig(
        dataset=DatasetSpec(f"kitchen-{args.variant}", "kitchen", args.variant, args.episodes),
        cpu_hours=args.cpu_hours,
        seed=args.seed,
        selection_episodes=args.selection_episodes,
        test_episodes=args.test_episodes,
        train_overrides=overrides,
        **({"snapshots": tuple(args.snapshots)} if args.snapshots else {}),
    )
    results = run_kitchen_model(cfg, args.work, args.docs, args.out, _command(args))
    test = results["test"]
    print(
        f"kitchen model: {test['mean_tasks']:.2f} ± {test['se_tasks']:.2f} tasks per episode over "
        f"{test['episodes']} test episodes; wrote {args.docs / 'kitchen-model.md'}"
        + (f" and {results['exported']}" if "exported" in results else "")
    )
    return 0


def _command(args: argparse.Namespace) -> str:
    parts = [f"trainer reproduce kitchen-model --variant {args.variant} --episodes {args.episodes}"]
    parts.append(f"--cpu-hours {args.cpu_hours:g} --seed {args.seed}")
    if args.snapshots:
        parts.append("--snapshots " + " ".join(f"{f:g}" for f in args.snapshots))
    if args.selection_episodes != 20:
        parts.append(f"--selection-episodes {args.selection_episodes}")
    if args.test_episodes != 50:
        parts.append(f"--test-episodes {args.test_episodes}")
    for flag in ("width", "depth"):
        if getattr(args, flag) is not None:
            parts.append(f"--{flag} {getattr(args, flag)}")
    if args.activation != "relu":
        parts.append(f"--activation {args.activation}")
    parts.append(f"--lr-schedule {args.lr_schedule} --obs-std-floor {args.obs_std_floor:g}")
    if args.chain_steps != 10:
        parts.append(f"--chain-steps {args.chain_steps}")
    if args.conditional_counter_examples:
        parts.append(f"--conditional-counter-examples {args.conditional_counter_examples}")
    if args.proposal_scale:
        parts.append(f"--proposal-scale {args.proposal_scale:g} --proposal-samples {args.proposal_samples}")
    if args.out is not None:
        parts.append(f"--out {args.out}")
    return " ".join(parts)
