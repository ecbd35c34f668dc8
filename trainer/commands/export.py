"""`trainer export`: write a trained run as one ONNX file (graph + model card) that irvs-service serves."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from service.protocol.keys import check_name
from service.protocol.repository import publish_version


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "export",
        help="export a trained policy to ONNX (graph + model card) for irvs-service",
        description="Export the policy of a run folder to one ONNX file. Energy models (irvs, ibc) export the "
        "energy and its input gradients (obs [B, obs_dim] raw, action [B, N, act_dim], ret [B, N, 1] -> "
        "energy, grad_action, grad_ret); explicit models (bc, rvs, rvs-target) export their forward pass. "
        "The model card (JSON in metadata_props['irvs']) records units, sampler defaults and provenance.",
    )
    parser.add_argument("run", type=Path, help="run folder written by `trainer fit`")
    target = parser.add_mutually_exclusive_group(required=True)
    target.add_argument("-o", "--out", type=Path, help="ONNX file to write")
    target.add_argument(
        "--repository",
        type=Path,
        metavar="DIR",
        help="write the next version of --name into this model repository (DIR/NAME/N/model.onnx, N one past "
        "the largest version there): written and checked in a hidden folder, then renamed into place, so an "
        "irvs-service following DIR (--model-control-mode poll) never sees half a file",
    )
    parser.add_argument("--name", help="the model's name in --repository (default: the run folder's name)")
    parser.add_argument("--opset", type=int, default=None, help="ONNX opset (default 17)")
    parser.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    parser.add_argument(
        "--check",
        action="store_true",
        help="also run the exported graph in ONNX Runtime against the training module (energy models: torch "
        "autograd of the energy) and print the largest relative error",
    )
    parser.add_argument(
        "--precision",
        action="append",
        choices=["bf16", "int8"],
        default=[],
        help="check a reduced precision against fp32 on 256 of the dataset's states, through the service's own "
        "engine (energy ranking agreement >= 0.95; chosen-action error under the same chains and noise no larger "
        "than two fp32 runs with different noise differ, at the 90th percentile) and record it in the card if it passes, so `irvs-service --precision auto` may serve it (repeatable). A failing "
        "precision is not recorded and the command exits 1",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # torch (and the environments) only once the command runs: `trainer --help` builds every parser.
    from trainer.export import DEFAULT_OPSET, export_policy, parity_error, validate_precisions
    from trainer.run import load_policy

    if args.repository is None and args.name is not None:
        raise ValueError("--name names the model in --repository; with -o the file's name is the model's")
    if args.out is not None and args.out.exists() and not args.force:
        raise FileExistsError(f"{args.out} exists; pass --force to overwrite it or choose another -o")
    policy = load_policy(args.run)
    checks, failed = [], []

    def write(out: Path) -> Path:
        # Everything that writes the file (the export, the precisions its card records) happens before a
        # repository version is renamed into place.
        written = export_policy(policy, out, opset=args.opset or DEFAULT_OPSET)
        if args.precision:
            found = validate_precisions(policy, written, args.precision)
            checks.extend(found[0])
            failed.extend(found[1])
        return written

    if args.repository is not None:
        name = check_name(args.name or args.run.resolve().name, hint="pass --name with a name that does; ")
        path = publish_version(args.repository, name, write)
        where = f"{path} (model {name}, version {path.parent.name})"
    else:
        path = write(args.out)
        where = str(path)
    print(
        f"exported {policy.config.algo} ({policy.step} steps) from {args.run} to {where} "
        f"({path.stat().st_size / 1e6:.2f} MB)"
    )
    if args.check:
        error = parity_error(policy, path)
        print(f"max relative error against the training module (B in 1, 7; N in 1, 16): {error:.2e}")
    if args.precision:
        for check in checks:
            print(
                f"{check.precision} recorded ({check.runtime}, CPU {check.cpu}): ranking agreement "
                f"{check.ranking_agreement:.3f}, action error median {check.action_error_median:.4f} / p90 "
                f"{check.action_error_p90:.4f} of the box (fp32 spread p90 {check.fp32_spread_p90:.4f}) on "
                f"{check.states} dataset states"
            )
        for sentence in failed:
            print(f"trainer export: error: {sentence}", file=sys.stderr)
        if failed:
            return 1
    return 0
