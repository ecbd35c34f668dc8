"""`trainer eval`: roll out a trained policy in its environment."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from clients.policy import add_sampler_arguments, sampler_arguments
from trainer.threads import use_default_threads


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "eval",
        help="roll out a trained policy and report return, success and normalised score",
        description="Roll out the policy of a run folder for --episodes episodes (seeds --seed, --seed+1, ...), "
        "all in lockstep so each step is one batched policy call. Prints mean return, success rate and, "
        "where reference scores are known, the D4RL normalised score; writes RUN/eval.json.",
    )
    parser.add_argument("run", type=Path, help="run folder written by `trainer fit`")
    parser.add_argument("--env", help="gymnasium id (default: the environment recorded with the dataset)")
    parser.add_argument("--episodes", type=int, default=20, help="episodes to roll out (default 20)")
    parser.add_argument("--seed", type=int, default=0, help="first episode seed; also seeds the sampler")
    add_sampler_arguments(parser, "the run's")
    parser.add_argument("--out", type=Path, help="report file (default RUN/eval.json)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument(
        "--no-diagnostics",
        action="store_true",
        help="skip the return diagnostics (return-aware models: the model's G against the data's G at 1,000 "
        "dataset states, and E over G at the data action, drawn to RUN/eval_energy_over_G.png)",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # torch (and the environments) only once the command runs: `trainer --help` builds every parser.
    from clients.envs import check_env_id
    from trainer.diagnostics import diagnose, plot_energy_over_return
    from trainer.evaluate import evaluate
    from trainer.run import load_policy

    if args.env:
        check_env_id(args.env)  # before the run loads
    policy = load_policy(args.run)
    use_default_threads(policy.config)
    report = evaluate(
        policy,
        env_id=args.env,
        episodes=args.episodes,
        seed=args.seed,
        progress=not args.quiet,
        **sampler_arguments(args).to_payload(),
    )
    out = args.out or args.run / "eval.json"
    payload, summary = json.loads(report.to_json()), report.summary()
    if not args.no_diagnostics and policy.algorithm.uses_return and policy.config.algo != "rvs-target":
        # The action error at the evaluation's chains and steps (its tilt is always 0).
        chosen = {
            k: v for k, v in sampler_arguments(args).to_payload().items() if k in ("num_samples", "steps")
        }
        diagnostics = diagnose(policy, sampler=chosen)
        payload["diagnostics"] = summary["diagnostics"] = diagnostics
        curves = diagnostics["energy_over_return"]
        if curves:
            figure = out.with_name(out.stem + "_energy_over_G.png")
            plot_energy_over_return({policy.config.algo: curves}, figure, title=f"{args.run}")
            summary["diagnostics"] = {
                "return_agreement": diagnostics["return_agreement"],
                "action_mse": diagnostics["action_error"]["mse"],
                "energy_range_over_G": curves["range"],
                "figure": str(figure),
            }
    out.write_text(json.dumps(payload, indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    return 0
