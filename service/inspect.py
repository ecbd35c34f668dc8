"""`irvs-service inspect model.onnx`: check a model file against the contract and print its card and signature."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import onnx

from service.model import ModelContractError, ServedModel, load_model


def _fmt_shape(shape: tuple, dim_names: list[str]) -> str:
    dims = [name if size is None else str(size) for size, name in zip(shape, dim_names, strict=True)]
    return "[" + ", ".join(dims) + "]"


def _dim_names(model: ServedModel) -> dict[str, list[str]]:
    """Symbolic names of the dynamic axes as the graph records them (e.g. 'batch', 'chains')."""
    graph = onnx.load(str(model.path), load_external_data=False).graph
    names: dict[str, list[str]] = {}
    for value in list(graph.input) + list(graph.output):
        dims = value.type.tensor_type.shape.dim
        names[value.name] = [d.dim_param or "?" for d in dims]
    return names


def signature_lines(model: ServedModel) -> list[str]:
    names = _dim_names(model)
    lines = []
    for kind, table in (("input", model.inputs), ("output", model.outputs)):
        for name, shape in table.items():
            dims = names.get(name, ["?"] * len(shape))
            lines.append(f"  {kind:<6} {name:<14} float32 {_fmt_shape(shape, dims)}")
    return lines


def describe_model(path: str | Path) -> str:
    """A readable summary: file facts, the graph signature, the card (JSON). Raises ModelContractError."""
    model = load_model(path)
    card = model.card
    proto = onnx.load(str(model.path), load_external_data=False)
    opsets = ", ".join(f"{o.domain or 'ai.onnx'} {o.version}" for o in proto.opset_import)
    head = [
        f"model      {model.path} ({model.path.stat().st_size / 1e6:.2f} MB)",
        f"algorithm  {card.algorithm} ({'energy model: Langevin sampling' if card.is_energy_model else 'explicit: forward pass'})",
        f"dims       obs {card.obs_dim}, action {card.act_dim}"
        + (f", energy net {card.width}x{card.depth}" if card.width else ""),
        f"data       {card.dataset_id} (env {card.env_id or 'unknown'})",
        f"training   {card.training.steps} steps, seed {card.training.seed}, exported {card.created_at}",
        f"onnx       IR {proto.ir_version}, opset {opsets}, producer {proto.producer_name or '?'}",
        "signature",
        *signature_lines(model),
        "card",
    ]
    card_json = json.dumps(card.model_dump(mode="json"), indent=2)
    return "\n".join(head) + "\n" + card_json


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="irvs-service inspect",
        description="Check an exported model against the serving contract and print its card and graph "
        "signature. Exits 2 with one sentence naming the problem if the file cannot be served.",
    )
    parser.add_argument("model", type=Path, nargs="?", help="ONNX file written by `trainer export`")
    parser.add_argument(
        "--model",
        dest="model_flag",
        type=Path,
        metavar="PATH",
        help="the same, as irvs-service takes it (IRVS_MODEL)",
    )
    parser.add_argument("--card-json", action="store_true", help="print only the card, as JSON")
    return parser


def main_inspect(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    model = (
        args.model
        or args.model_flag
        or (Path(os.environ["IRVS_MODEL"]) if os.environ.get("IRVS_MODEL") else None)
    )
    if model is None:
        print("irvs-service inspect: error: a model is required: pass PATH or --model PATH", file=sys.stderr)
        return 2
    try:
        text = load_model(model).card.to_json() if args.card_json else describe_model(model)
    except ModelContractError as exc:
        print(f"irvs-service inspect: error: {exc}", file=sys.stderr)
        return 2
    try:
        print(text, flush=True)
    except BrokenPipeError:
        # The reader (`| head`) closed the pipe: not an error. Point stdout at /dev/null so the interpreter's
        # final flush does not raise again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0
