"""Loading an exported model: the ONNX graph, its card, and the check that the two agree.

The graph contract, per algorithm (B and N are dynamic; every tensor is float32):

    irvs        obs [B, obs_dim], action [B, N, act_dim], ret [B, N, 1]  ->  energy [B, N],
                grad_action [B, N, act_dim], grad_ret [B, N, 1]
    ibc         obs [B, obs_dim], action [B, N, act_dim]                 ->  energy [B, N], grad_action [B, N, act_dim]
    bc          obs [B, obs_dim]                                         ->  action [B, act_dim]
    rvs         obs [B, obs_dim], eta_inv [1]                            ->  action [B, act_dim], ret [B],
                                                                             return_logits [B, num_atoms]
    rvs-target  obs [B, obs_dim]                                         ->  action [B, act_dim], ret [B]

`obs` is raw (the standardisation is inside the graph); actions and returns are in the normalised space, which
`card.normalization` maps back to raw units.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import onnx
import onnxruntime as ort
from google.protobuf.message import DecodeError
from pydantic import ValidationError

from service.backends import (
    CPU_PROVIDERS,
    Choice,
    DeviceChoice,
    DeviceUnavailable,
    Engine,
    OrtEngine,
    Precision,
    choose_device,
    choose_precision,
    fastest_choice,
    open_engine,
    ort_session,
    step_times,
)
from service.device_steps import StepEngine, step_graph
from service.protocol.card import CARD_KEY, SCHEMA_VERSION, ModelCard
from service.protocol.host import available_cores

log = logging.getLogger(__name__)

# A dimension in a signature: an int (fixed), DYNAMIC (must be symbolic: batch or chains) or ANY (fixed, any size).
DYNAMIC = "dynamic"
ANY = "any"
Dim = int | str
Signature = dict[str, tuple[Dim, ...]]


class ModelContractError(ValueError):
    """A model file the service cannot serve; the message is one sentence naming the problem."""


@dataclass
class ServedModel:
    path: Path
    card: ModelCard
    # Runs a whole batch in one call, on `threads` intra-op threads.
    session: ort.InferenceSession
    # Name -> shape, None for dynamic dimensions.
    inputs: dict[str, tuple]
    outputs: dict[str, tuple]
    # Threads the model may use: ORT's intra-op threads, or the sampler's tile workers.
    threads: int = 1
    # Energy models: the graph at the served precision (service.backends), on `threads` threads.
    engine: Engine | None = None
    # A one-thread engine of the same graph (`engine` itself when threads == 1) for ONNX Runtime engines: the
    # sampler splits a large [B, N] block into row tiles and runs them on it, concurrently when threads > 1, one
    # tile per core (see service.sampler). None for OpenVINO, which runs a block on its own threads.
    tile_engine: Engine | None = None
    # fp32 ONNX Runtime on `threads` threads beside a reduced-precision engine: the sampler's last steps and final
    # energies that select the chain (see service.sampler); None when `engine` is fp32.
    reference_engine: Engine | None = None
    # The precision the energy graph is served at and why (explicit models are always fp32).
    precision: Precision = "fp32"
    precision_reason: str = "fp32"
    # `auto` on the CPU: the seconds per Langevin step each candidate measured at load (service.backends.step_times);
    # `precision` is the fastest of them. Empty when nothing was timed.
    precision_times: dict[str, float] = field(default_factory=dict)
    # Where the graph runs ("cpu", or "cuda": ONNX Runtime's GPU providers) and why.
    device: str = "cpu"
    device_reason: str = "cpu"
    # Energy models on a GPU: the step graph (energy, gradient and update) that keeps the chains on the device
    # (service.device_steps); None on the CPU, where the sampler updates the chains in numpy.
    step_engine: StepEngine | None = None


def expected_signature(card: ModelCard) -> tuple[Signature, Signature]:
    """The (inputs, outputs) the graph of a model with this card must have."""
    obs, act = card.obs_dim, card.act_dim
    b, n = DYNAMIC, DYNAMIC
    if card.algorithm == "irvs":
        return (
            {"obs": (b, obs), "action": (b, n, act), "ret": (b, n, 1)},
            {"energy": (b, n), "grad_action": (b, n, act), "grad_ret": (b, n, 1)},
        )
    if card.algorithm == "ibc":
        return {"obs": (b, obs), "action": (b, n, act)}, {"energy": (b, n), "grad_action": (b, n, act)}
    if card.algorithm == "bc":
        return {"obs": (b, obs)}, {"action": (b, act)}
    if card.algorithm == "rvs":
        return (
            {"obs": (b, obs), "eta_inv": (1,)},
            {"action": (b, act), "ret": (b,), "return_logits": (b, ANY)},
        )
    if card.algorithm == "rvs-target":
        return {"obs": (b, obs)}, {"action": (b, act), "ret": (b,)}
    raise ModelContractError(f"the card names an unknown algorithm {card.algorithm!r}")


def load_model(
    path: str | Path, *, threads: int | None = None, precision: str = "fp32", device: str = "cpu"
) -> ServedModel:
    """Read, check and open a model file; raise ModelContractError saying what is wrong with it.

    `precision` (fp32, bf16, int8 or auto) picks the energy graph's engine through
    `service.backends.choose_precision`, which falls back to fp32 where the machine cannot run the request; for
    `auto` on the CPU every candidate it names (fp32 and each validated reduced precision this machine runs) is
    opened and timed here, and the fastest measured is served (`precision_times` keeps the timings).
    `device` (cpu, cuda, auto: `service.backends.choose_device`) picks ONNX Runtime's execution providers; a GPU
    serves fp32 on one engine (no CPU row tiles), and `cuda` where it cannot raises DeviceUnavailable."""
    placement = choose_device(device)
    path = Path(path)
    if path.is_dir():
        raise ModelContractError(
            f"model path {path} is a directory, not a model file; pass the .onnx file written by `trainer export`"
            + (
                f" (this folder holds {', '.join(sorted(p.name for p in path.glob('*.onnx'))[:5])})"
                if any(path.glob("*.onnx"))
                else ""
            )
        )
    if not path.is_file():
        raise ModelContractError(
            f"model file {path} does not exist; export one with `trainer export RUN -o {path}`"
        )
    if threads is not None and threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    data = path.read_bytes()
    proto = _parse(path, data)
    card = read_card(proto, path)
    threads = threads if threads is not None else available_cores()
    try:
        session = _open_session(path, data, threads, placement.providers)
    except DeviceUnavailable:
        if device != "auto":
            raise
        # onnxruntime-gpu on a machine without a usable GPU: auto serves on the CPU (the reason says so).
        placement = DeviceChoice(
            "cpu",
            CPU_PROVIDERS,
            "auto: ONNX Runtime offers CUDA but could not open it here (see its log): cpu",
        )
        session = _open_session(path, data, threads, placement.providers)
    inputs = {arg.name: _shape(arg.shape) for arg in session.get_inputs()}
    outputs = {arg.name: _shape(arg.shape) for arg in session.get_outputs()}
    _check_types(path, session)
    want_in, want_out = expected_signature(card)
    _check_signature(path, "input", inputs, want_in, card)
    _check_signature(path, "output", outputs, want_out, card)
    engine = tile_engine = step_engine = None
    choice = choose_precision(precision, validated=card.validated_precisions(), openvino=True)
    served, reason = choice.precision, choice.reason
    times: dict[str, float] = {}
    if placement.device == "cuda":
        # bf16 and int8 are CPU engines (OpenVINO, ORT's CPU kernels); the GPU runs the graph as exported.
        served, reason = "fp32", f"fp32 on the GPU (asked {precision}; bf16 and int8 are CPU engines)"
        if card.is_energy_model:
            engine = OrtEngine(session, threads)
            step_session = _open_session(path, step_graph(data), threads, placement.providers)
            step_engine = StepEngine(step_session, "cuda")
    elif not card.is_energy_model:
        served, reason = (
            "fp32",
            f"fp32: {card.algorithm} is an explicit model (no Langevin steps to speed up)",
        )
    else:
        if choice.measured:
            # auto: fastest means measured here (AVX512_BF16 without AMX runs int8 faster than bf16; a small
            # net's GEMMs are too small for the matrix units to pay off at all).
            served, engine, reason, times = _fastest_engine(data, session, card, threads, choice)
            tile_engine = _tile_engine(path, data, card, engine, threads)
        elif served != "fp32":
            try:
                engine = open_engine(data, served, threads, card=card)
                tile_engine = _tile_engine(path, data, card, engine, threads)
            except Exception as exc:  # a runtime that cannot compile the graph: say so and serve fp32
                reason = f"{served} failed to open ({_why(exc)}): serving fp32"
                served, engine = "fp32", None
        if engine is None:
            engine = OrtEngine(session, threads)
            tile_engine = _tile_engine(path, data, card, engine, threads)
    log.info(
        "loaded %s model %s (obs_dim %d, act_dim %d, %d threads); device %s; precision %s",
        card.algorithm, path, card.obs_dim, card.act_dim, threads, placement.reason, reason,
    )  # fmt: skip
    return ServedModel(
        path=path,
        card=card,
        session=session,
        inputs=inputs,
        outputs=outputs,
        threads=threads,
        engine=engine,
        tile_engine=tile_engine,
        precision=served,
        precision_reason=reason,
        precision_times=times,
        device=placement.device,
        device_reason=placement.reason,
        step_engine=step_engine,
        reference_engine=OrtEngine(session, threads) if served != "fp32" and engine is not None else None,
    )


def _fastest_engine(
    data: bytes, session: ort.InferenceSession, card: ModelCard, threads: int, choice: Choice
) -> tuple[Precision, Engine, str, dict[str, float]]:
    """`auto`: open every candidate of `choice` (a candidate that fails to open is skipped, the reason says why),
    time them all against fp32 here and keep the fastest; the others are dropped. (precision, engine, reason,
    seconds per step of each candidate timed)."""
    engines: dict[str, Engine] = {"fp32": OrtEngine(session, threads)}
    failed: dict[str, str] = {}
    for candidate in choice.candidates:
        if candidate == "fp32":
            continue
        try:
            engines[candidate] = open_engine(data, candidate, threads, card=card)
        except Exception as exc:  # a runtime that cannot compile the graph: the others still compete
            failed[candidate] = _why(exc)
    times = step_times(engines, card)
    fastest = fastest_choice(choice, times, failed)
    return fastest.precision, engines[fastest.precision], fastest.reason, times


def _tile_engine(path: Path, data: bytes, card: ModelCard, engine: Engine, threads: int) -> Engine | None:
    """The one-thread engine of `engine`'s graph for the sampler's row tiles (ONNX Runtime engines only)."""
    if not isinstance(engine, OrtEngine):
        return None
    if threads == 1:
        return engine
    if engine.precision == "fp32":
        return OrtEngine(_open_session(path, data, 1), 1)
    return open_engine(data, engine.precision, 1, card=card)


def _why(exc: Exception) -> str:
    first = str(exc).splitlines()[0][:200] if str(exc) else ""
    return f"{type(exc).__name__}: {first}" if first else type(exc).__name__


def read_card(proto: onnx.ModelProto, path: Path | str = "model") -> ModelCard:
    """The card in `metadata_props[CARD_KEY]`, validated."""
    props = {p.key: p.value for p in proto.metadata_props}
    if CARD_KEY not in props:
        raise ModelContractError(
            f"{path} has no model card (metadata_props key {CARD_KEY!r}); export it with `trainer export`"
        )
    try:
        return ModelCard.from_json(props[CARD_KEY])
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "card"
        message = str(first["msg"]).removeprefix("Value error, ")
        if "schema version" in message:
            raise ModelContractError(f"{path}: {message}") from None
        raise ModelContractError(f"{path} has an invalid model card ({where}: {message})") from None
    except ValueError as exc:  # JSON errors and the schema-version check in from_json
        if "schema version" in str(exc):
            raise ModelContractError(f"{path}: {exc}") from None
        raise ModelContractError(f"{path} has an unreadable model card (not JSON: {exc})") from None


def _parse(path: Path, data: bytes) -> onnx.ModelProto:
    proto = onnx.ModelProto()
    try:
        proto.ParseFromString(data)
    except (DecodeError, RuntimeError, ValueError):
        # Serialised ModelProtos start with field 1 (ir_version, varint): tag byte 0x08.
        if data[:1] == b"\x08":
            raise ModelContractError(
                f"{path} is a truncated or corrupted ONNX file ({len(data)} bytes could not be parsed); "
                "copy or export it again"
            ) from None
        raise ModelContractError(f"{path} is not an ONNX model file") from None
    if proto.ir_version == 0 or not proto.HasField("graph"):
        raise ModelContractError(f"{path} is not an ONNX model file (no IR version or graph in it)")
    if not proto.graph.node or not proto.graph.output:
        raise ModelContractError(f"{path} is a truncated or corrupted ONNX file (its graph is incomplete)")
    return proto


def _open_session(
    path: Path, data: bytes, threads: int, providers: tuple[str, ...] = CPU_PROVIDERS
) -> ort.InferenceSession:
    try:
        return ort_session(data, threads, providers)
    except DeviceUnavailable:
        raise
    except Exception as exc:  # ORT raises its own exception types for invalid graphs
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelContractError(
            f"{path} is a truncated or corrupted ONNX file: ONNX Runtime cannot open it ({reason})"
        ) from None


def _shape(shape: list) -> tuple:
    return tuple(d if isinstance(d, int) and d >= 0 else None for d in shape)


def _check_types(path: Path, session: ort.InferenceSession) -> None:
    for kind, args in (("input", session.get_inputs()), ("output", session.get_outputs())):
        for arg in args:
            if arg.type != "tensor(float)":
                raise ModelContractError(
                    f"{path} does not match its card: {kind} {arg.name!r} is {arg.type}, expected tensor(float)"
                )


def _check_signature(path: Path, kind: str, got: dict[str, tuple], want: Signature, card: ModelCard) -> None:
    if set(got) != set(want):
        raise ModelContractError(
            f"{path} does not match its card: a {card.algorithm} model needs {kind}s "
            f"{sorted(want)}, the graph has {sorted(got)}"
        )
    for name, dims in want.items():
        shape = got[name]
        if len(shape) != len(dims):
            raise ModelContractError(
                f"{path} does not match its card: {kind} {name!r} has rank {len(shape)}, expected "
                f"{len(dims)} ({_fmt(dims)})"
            )
        for axis, (have, need) in enumerate(zip(shape, dims, strict=True)):
            ok = (
                have is None
                if need == DYNAMIC
                else (have is not None and have >= 1)
                if need == ANY
                else have == need
            )
            if not ok:
                raise ModelContractError(
                    f"{path} does not match its card: {kind} {name!r} has shape {_fmt(shape)}, expected "
                    f"{_fmt(dims)} (axis {axis}; card obs_dim {card.obs_dim}, act_dim {card.act_dim})"
                )


def _fmt(dims: tuple) -> str:
    return "[" + ", ".join(DYNAMIC if d is None else str(d) for d in dims) + "]"


__all__ = [
    "SCHEMA_VERSION",
    "ModelContractError",
    "ServedModel",
    "expected_signature",
    "load_model",
    "read_card",
]
