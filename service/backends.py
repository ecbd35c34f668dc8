"""Engines that evaluate an energy graph at one precision: the sampler's one small interface to a runtime.

An `Engine` opens the model's ONNX bytes at a precision and binds preallocated numpy arrays to the graph's inputs
and outputs; the runner it returns evaluates the graph in place (no copies, no allocation per step):

    fp32   ONNX Runtime, the graph as exported.
    bf16   OpenVINO (optional extra `openvino`) with INFERENCE_PRECISION_HINT bf16: on a CPU with AMX the dense
           layers run as bf16 tile GEMMs (~8x fp32's arithmetic rate), on AVX512_BF16 with bf16 dot products.
    int8   the graph quantised with ONNX Runtime's tools (static, QDQ, symmetric int8 on every MatMul/Gemm;
           calibration on states drawn from the card's observation statistics and chains uniform in the box,
           seeded, so the same file always gives the same int8 graph), run by OpenVINO where installed (AMX int8,
           VNNI) and by ONNX Runtime otherwise.

Devices: `choose_device` turns `--device auto|cpu|cuda` into ONNX Runtime execution providers. `cuda` runs the
fp32 graph on an NVIDIA GPU through the CUDA execution provider (TensorRT's first where the install has it),
from the optional extra `gpu` (onnxruntime-gpu in place of onnxruntime); bf16 and int8 are CPU engines. There
the sampler keeps the chains in device memory and runs the update inside a step graph (`service.device_steps`).

`choose_precision` turns a request (`fp32`, `bf16`, `int8`, `auto`) into the precision served, from what the CPU
offers (`cpu_features`: amx, avx512_bf16 or none), whether OpenVINO is installed and what the model card says was
validated; it always says why in a sentence the service logs. For `auto` it names the candidates: fp32 and every
reduced precision the card validated that the machine can run. `service.model.load_model` opens each, times them
here (`step_times`) and serves the fastest measured (`fastest_choice`, which words the reason with every timing):
which precision wins depends on the CPU (AVX512_BF16 without AMX runs int8 faster than bf16) and on the net (a
small net's GEMMs are too small for any of them to beat fp32).

Every weight the exporter shares between the forward pass (W^T) and the hand-written backward (W) is given its
own copy before OpenVINO reads the graph: OpenVINO 2026.5 repacks a constant for the first MatMul that reads it
and hands the repacked layout to the second, which then multiplies by the transpose (input gradients off by
20-60%, energies exact; measured on 32x2 to 512x8 nets). With untied weights its fp32 gradients equal ONNX
Runtime's (tests/service/test_backends.py holds them to it). And an OpenVINO infer request goes on addressing the
memory it was last given after its tensors are replaced or dropped: freeing that memory while the compiled model
lives corrupted the heap (seen as `corrupted double-linked list` aborts). So each OpenVINO engine has one request,
every call sets its tensors first, and the engine keeps the arrays of the last call alive until the next.
"""

from __future__ import annotations

import importlib.metadata
import logging
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
import onnx
import onnxruntime as ort

from service.protocol.host import CpuFeatures, cpu_features, has_int8_dot

log = logging.getLogger(__name__)

Precision = Literal["fp32", "bf16", "int8"]
PRECISIONS: tuple[str, ...] = ("fp32", "bf16", "int8")
REQUESTS: tuple[str, ...] = (*PRECISIONS, "auto")
ServeDevice = Literal["cpu", "cuda"]
DEVICES: tuple[str, ...] = ("auto", "cpu", "cuda")
CPU_PROVIDERS = ("CPUExecutionProvider",)
# Where present, TensorRT compiles the graph first; CUDA runs what TensorRT does not take, the CPU the rest.
GPU_PROVIDERS = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")
GPU_EXTRA = "pip install 'irvs[gpu]' (onnxruntime-gpu in place of onnxruntime)"

# Calibration for int8: this many batches of CALIBRATION_SHAPE (states, chains), seeded.
CALIBRATION_BATCHES = 8
CALIBRATION_SHAPE = (8, 64)
CALIBRATION_SEED = 0


class Runner(Protocol):
    def __call__(self) -> None: ...


class Engine(Protocol):
    """One compiled graph at one precision."""

    # "onnxruntime" or "openvino".
    runtime: str
    precision: Precision
    threads: int

    def bind(self, inputs: dict[str, np.ndarray], outputs: dict[str, np.ndarray]) -> Runner:
        """A runner that reads `inputs` and writes `outputs` in place (C-contiguous float32 arrays, kept
        alive by the caller as long as the runner is used)."""
        ...

    def run(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """One call with fresh outputs (checks and one-off calls; not the hot path)."""
        ...


# ------------------------------------------------------------------------------------------------- the CPU


def openvino_version() -> str | None:
    """The installed OpenVINO version, or None where the `openvino` extra is not installed."""
    # From the installed distribution's metadata: importing openvino is slow and starts its telemetry threads in
    # the serving process, whatever precision is served.
    try:
        return importlib.metadata.version("openvino").split("-")[0]
    except importlib.metadata.PackageNotFoundError:
        return None


# States per timed call when `auto` measures its candidates (the chains are the card's).
TIMING_BATCH = 16


@dataclass(frozen=True)
class Choice:
    precision: Precision
    # One sentence: what was asked, what the machine offers, what is served.
    reason: str
    # The precisions to open: `precision` alone, or for `auto` fp32 and every reduced precision the card validated
    # that this machine can run, to be timed against each other here (`step_times`, `fastest_choice`).
    candidates: tuple[Precision, ...] = ()
    # What the machine offers, as the reason words it ("CPU avx512_bf16, OpenVINO 2026.5.0").
    machine: str = ""
    # auto: why a precision the card validated is not a candidate ("; the card validated bf16 but ..."), or "".
    note: str = ""

    @property
    def measured(self) -> bool:
        """Whether the precision served is decided by timing the candidates on this machine."""
        return len(self.candidates) > 1


def choose_precision(
    requested: str,
    *,
    validated: dict[str, bool],
    features: CpuFeatures | None = None,
    openvino: str | None | bool = True,
) -> Choice:
    """The precision to serve, or for `auto` the candidates to time. `validated` maps precisions to whether the
    card records them as passing the export check; `openvino` is its version (True: look it up), None when it is
    not installed. This is the one place that decides what the machine can run: bf16 needs OpenVINO and a CPU
    with AMX or AVX512_BF16; int8 runs anywhere (OpenVINO where installed, else ONNX Runtime).

    An explicit fp32/bf16/int8 is served as asked when the machine can run it, else fp32. `auto` returns fp32
    with `candidates` fp32 and every reduced precision the card validated that the machine can run, in the order
    fp32, bf16, int8; when there is more than one, `service.model.load_model` times them all here and serves the
    fastest measured (`fastest_choice`). fp32 alone is served as it is.
    """
    if requested not in REQUESTS:
        raise ValueError(f"precision must be one of {', '.join(REQUESTS)}, got {requested!r}")
    features = cpu_features() if features is None else features
    ov = openvino_version() if openvino is True else (openvino or None)
    bf16_ok = features != "none" and ov is not None
    machine = f"CPU {features}, OpenVINO {ov or 'not installed'}"
    bf16_lacks = (
        "OpenVINO is not installed (pip install 'irvs[openvino]')" if ov is None else "no AMX or AVX512_BF16"
    )
    if requested == "fp32":
        return Choice("fp32", f"fp32 as asked ({machine})", ("fp32",), machine)
    if requested == "bf16":
        if bf16_ok:
            note = "" if validated.get("bf16") else "; the card does not record a passing bf16 check"
            return Choice("bf16", f"bf16 as asked ({machine}){note}", ("bf16",), machine)
        return Choice("fp32", f"bf16 asked but {bf16_lacks}: serving fp32 ({machine})", ("fp32",), machine)
    if requested == "int8":
        note = "" if validated.get("int8") else "; the card does not record a passing int8 check"
        return Choice("int8", f"int8 as asked ({machine}){note}", ("int8",), machine)
    # auto: every validated reduced precision the machine can run is timed against fp32 (int8 runs anywhere).
    reduced = [p for p, runs in (("bf16", bf16_ok), ("int8", True)) if validated.get(p) and runs]
    candidates: tuple[Precision, ...] = ("fp32", *reduced)  # type: ignore[arg-type]
    lost = bool(validated.get("bf16")) and not bf16_ok
    note = f"; the card validated bf16 but this machine cannot run it: {bf16_lacks}" if lost else ""
    if reduced:
        reason = f"auto: timing {', '.join(candidates)} here{note} ({machine})"
    elif lost:
        reason = f"auto: fp32{note} ({machine})"
    else:
        reason = f"auto: fp32, the card validates no reduced precision ({machine})"
    return Choice("fp32", reason, candidates, machine, note)


def step_times(engines: dict[str, Engine], card, *, rounds: int = 2) -> dict[str, float]:
    """Seconds of one Langevin step at TIMING_BATCH states on each engine (keyed by precision, fp32 among them):
    `time_engine`'s best over `rounds` in which the engines take turns (so a burst of load elsewhere does not
    land on one of them only). A reduced precision computes the final (selecting) energies in fp32, one fp32
    call per K steps: its time is its own call plus 1/K of fp32's."""
    best = dict.fromkeys(engines, float("inf"))
    for _ in range(rounds):
        for name, engine in engines.items():
            best[name] = min(best[name], time_engine(engine, card))
    steps = max(card.sampler.steps if card.sampler is not None else 1, 1)
    t32 = best["fp32"]
    return {name: t if name == "fp32" else t + t32 / steps for name, t in best.items()}


def fastest_choice(choice: Choice, times: dict[str, float], failed: dict[str, str] | None = None) -> Choice:
    """`auto`'s precision once its candidates are timed (`times` from `step_times`; `failed`: candidates that
    did not open, with why): the fastest measured (fp32 on a tie), with a reason that lists every timing."""
    served: Precision = min(times, key=lambda p: (times[p], p != "fp32"))  # type: ignore[assignment]
    timings = ", ".join(f"{p} {1e3 * times[p]:.2f} ms" for p in choice.candidates if p in times)
    skipped = "".join(f"; {p} failed to open ({why})" for p, why in (failed or {}).items())
    return Choice(
        served,
        f"auto: {served}, the fastest measured of {timings} per step at {TIMING_BATCH} states"
        f"{skipped}{choice.note} ({choice.machine})",
        choice.candidates,
        choice.machine,
        choice.note,
    )


# ------------------------------------------------------------------------------------------------ devices


class DeviceUnavailable(ValueError):
    """The device asked for cannot serve here; the message is one sentence saying what to do."""


@dataclass(frozen=True)
class DeviceChoice:
    device: ServeDevice
    # ONNX Runtime execution providers, in order of preference.
    providers: tuple[str, ...]
    # One sentence: what was asked, what ONNX Runtime offers, what is served.
    reason: str


def choose_device(requested: str, available: list[str] | None = None) -> DeviceChoice:
    """The device and providers for `requested` (auto, cpu, cuda), from ONNX Runtime's available providers
    (`available`, default `ort.get_available_providers()`). `cuda` without the CUDA provider raises
    DeviceUnavailable; `auto` takes the GPU when the provider is there and says why it did or did not."""
    if requested not in DEVICES:
        raise ValueError(f"device must be one of {', '.join(DEVICES)}, got {requested!r}")
    available = list(ort.get_available_providers() if available is None else available)
    gpu = tuple(p for p in GPU_PROVIDERS if p in available)
    has_cuda = "CUDAExecutionProvider" in gpu
    offered = ", ".join(p.removesuffix("ExecutionProvider") for p in available) or "none"
    if requested == "cpu":
        return DeviceChoice("cpu", CPU_PROVIDERS, "cpu as asked")
    if requested == "cuda":
        if not has_cuda:
            raise DeviceUnavailable(
                f"--device cuda needs ONNX Runtime's CUDA execution provider, which this install lacks "
                f"(it offers {offered}): {GPU_EXTRA} on a machine with an NVIDIA GPU, or use --device cpu"
            )
        return DeviceChoice("cuda", gpu, f"cuda as asked (providers {', '.join(gpu)})")
    if has_cuda:
        return DeviceChoice("cuda", gpu, f"auto: ONNX Runtime offers CUDA (providers {', '.join(gpu)}): cuda")
    return DeviceChoice(
        "cpu", CPU_PROVIDERS, f"auto: ONNX Runtime offers no CUDA provider here ({offered}): cpu"
    )


# ---------------------------------------------------------------------------------------------- engines


class OrtEngine:
    runtime = "onnxruntime"

    def __init__(self, session: ort.InferenceSession, threads: int, precision: Precision = "fp32") -> None:
        self.session = session
        self.threads, self.precision = threads, precision
        self._names = [o.name for o in self.session.get_outputs()]

    def bind(self, inputs: dict[str, np.ndarray], outputs: dict[str, np.ndarray]) -> Runner:
        binding = self.session.io_binding()
        values: list[ort.OrtValue] = []
        for bind, arrays in ((binding.bind_ortvalue_input, inputs), (binding.bind_ortvalue_output, outputs)):
            for name, arr in arrays.items():
                _check_bindable(name, arr)
                value = ort.OrtValue.ortvalue_from_numpy(arr)
                values.append(value)
                bind(name, value)
        run = self.session.run_with_iobinding

        def runner() -> None:
            _ = values  # the OrtValues live as long as the runner
            run(binding)

        return runner

    def run(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return dict(zip(self._names, self.session.run(None, feeds), strict=True))


class OpenVinoEngine:
    runtime = "openvino"

    def __init__(self, data: bytes, threads: int, precision: Precision) -> None:
        import openvino as ov  # the optional openvino extra: only bf16 and int8 engines need it

        core = ov.Core()
        config: dict[str, Any] = {"INFERENCE_NUM_THREADS": threads, "PERFORMANCE_HINT": "LATENCY"}
        # int8 graphs carry their own QuantizeLinear/DequantizeLinear pairs; the rest of them stays fp32.
        config["INFERENCE_PRECISION_HINT"] = "bf16" if precision == "bf16" else "f32"
        # OpenVINO may keep pointing into the bytes it read the graph from: they live as long as the engine.
        self._graph = untie_weights(data)
        model = core.read_model(self._graph, b"")
        self.compiled = core.compile_model(model, "CPU", config)
        self.threads, self.precision = threads, precision
        self._ov = ov
        # One request for every binding (each call sets its tensors first; a set is a pointer swap).
        self._request = self.compiled.create_infer_request()
        self._lock = threading.Lock()
        self._current: list[tuple[str, Any, np.ndarray | None]] = []
        self._outputs = {out.any_name for out in self.compiled.outputs}

    def bind(self, inputs: dict[str, np.ndarray], outputs: dict[str, np.ndarray]) -> Runner:
        if set(outputs) != self._outputs:
            raise ValueError(
                f"bind every output of the graph ({sorted(self._outputs)}), got {sorted(outputs)}"
            )
        bound: list[tuple[str, Any, np.ndarray]] = []
        for arrays in (inputs, outputs):
            for name, arr in arrays.items():
                _check_bindable(name, arr)
                bound.append((name, self._ov.Tensor(arr, shared_memory=True), arr))
        request = self._request

        def runner() -> None:
            with self._lock:
                for name, tensor, _ in bound:
                    request.set_tensor(name, tensor)
                # The request goes on pointing at the last memory it was given (freeing it while the request
                # lives corrupts the heap): the engine holds the arrays until the next call replaces them.
                self._current = bound
                request.infer()

        return runner

    def run(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        arrays = {name: np.ascontiguousarray(arr, dtype=np.float32) for name, arr in feeds.items()}
        request = self._request
        with self._lock:
            # Outputs into tensors OpenVINO owns and sizes (not the memory of an earlier binding).
            fresh = [
                (
                    out.any_name,
                    self._ov.Tensor(
                        out.element_type, self._ov.Shape([0] * out.partial_shape.rank.get_length())
                    ),
                    None,
                )
                for out in self.compiled.outputs
            ]
            self._current = [
                (n, self._ov.Tensor(a, shared_memory=True), a) for n, a in arrays.items()
            ] + fresh
            for name, tensor, _ in self._current:
                request.set_tensor(name, tensor)
            request.infer()
            return {
                out.any_name: np.array(request.get_tensor(out).data, copy=True)
                for out in self.compiled.outputs
            }


def _check_bindable(name: str, arr: np.ndarray) -> None:
    # A view must be contiguous for a runtime to address it in place.
    if not arr.flags.c_contiguous or arr.dtype != np.float32:
        raise ValueError(f"array {name!r} must be C-contiguous float32 to be bound in place")


def ort_session(
    data: bytes, threads: int, providers: tuple[str, ...] = CPU_PROVIDERS
) -> ort.InferenceSession:
    """A session on `providers`; refuses (DeviceUnavailable) when a GPU provider was asked for and the session
    fell back to the CPU (onnxruntime-gpu lists CUDA on machines whose GPU or CUDA libraries it cannot use)."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    # Idle workers sleep instead of spinning: between two Langevin steps (the update runs in numpy) a spinning
    # worker kept a core from the event loop, the Zenoh threads and every other process. 4 robots at 12.5 Hz on
    # the kitchen model cost the service 1.8x less CPU per action without the spin (`python -m bench.fleet
    # --before-root`, docs/benchmarks.md "A fleet at control rate").
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if "CUDAExecutionProvider" in providers and hasattr(ort, "preload_dlls"):
        # The CUDA and cuDNN libraries of the gpu extra's nvidia-* wheels, which the loader does not search.
        ort.preload_dlls()
    session = ort.InferenceSession(data, sess_options=options, providers=list(providers))
    if "CUDAExecutionProvider" in providers and "CUDAExecutionProvider" not in session.get_providers():
        raise DeviceUnavailable(
            "ONNX Runtime lists the CUDA execution provider but could not open it (no usable NVIDIA GPU, driver "
            "or CUDA libraries; its log above says which): fix that, or use --device cpu"
        )
    return session


def open_engine(data: bytes, precision: Precision, threads: int, *, card=None) -> Engine:
    """The engine for `precision` on `threads` threads (int8 needs the card for its calibration states)."""
    if precision == "fp32":
        return OrtEngine(ort_session(data, threads), threads)
    if precision == "bf16":
        return OpenVinoEngine(data, threads, "bf16")
    if precision == "int8":
        if card is None:
            raise ValueError("int8 needs the model card to calibrate the quantised graph")
        quantised = quantize_int8(data, card)
        if openvino_version() is not None:
            return OpenVinoEngine(quantised, threads, "int8")
        return OrtEngine(ort_session(quantised, threads), threads, "int8")
    raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")


def time_engine(engine: Engine, card, *, batch: int = TIMING_BATCH, repeats: int = 3) -> float:
    """Best seconds of one call at [batch, the card's chains] (the time of one Langevin step's evaluation)."""
    chains = card.sampler.num_samples if card.sampler is not None else 64
    rng = np.random.default_rng(0)
    feeds = {
        "obs": np.tile(np.asarray(card.obs_mean, dtype=np.float32), (batch, 1)),
        "action": rng.uniform(-1, 1, (batch, chains, card.act_dim)).astype(np.float32),
    }
    if card.algorithm == "irvs":
        feeds["ret"] = rng.uniform(-1, 1, (batch, chains, 1)).astype(np.float32)
    engine.run(feeds)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        engine.run(feeds)
        best = min(best, time.perf_counter() - start)
    return best


# ----------------------------------------------------------------------------------------- graph rewrites


def untie_weights(data: bytes) -> bytes:
    """The graph with a separate copy of each initializer for every node that reads it (see the module doc)."""
    proto = onnx.ModelProto()
    proto.ParseFromString(data)
    graph = proto.graph
    inits = {init.name: init for init in graph.initializer}
    uses: dict[str, int] = {}
    for node in graph.node:
        for j, name in enumerate(node.input):
            if name not in inits:
                continue
            uses[name] = uses.get(name, 0) + 1
            if uses[name] > 1:
                copy = onnx.TensorProto()
                copy.CopyFrom(inits[name])
                copy.name = f"{name}__use{uses[name]}"
                graph.initializer.append(copy)
                node.input[j] = copy.name
    return proto.SerializeToString()


def calibration_feeds(card, *, batches: int = CALIBRATION_BATCHES, seed: int = CALIBRATION_SEED):
    """Seeded inputs that cover what the sampler feeds the graph: raw observations around the card's
    statistics, chains uniform in the box."""
    rng = np.random.default_rng(seed)
    batch, chains = CALIBRATION_SHAPE
    mean = np.asarray(card.obs_mean, dtype=np.float32)
    std = np.asarray(card.obs_std, dtype=np.float32)
    box = 1.0 + (card.sampler.boundary_buffer if card.sampler is not None else 0.05)
    feeds = []
    for _ in range(batches):
        feed = {
            "obs": (mean + std * rng.standard_normal((batch, card.obs_dim))).astype(np.float32),
            "action": rng.uniform(-box, box, (batch, chains, card.act_dim)).astype(np.float32),
        }
        if card.algorithm == "irvs":
            feed["ret"] = rng.uniform(-box, box, (batch, chains, 1)).astype(np.float32)
        feeds.append(feed)
    return feeds


def quantize_int8(data: bytes, card) -> bytes:
    """Static int8 quantisation (QDQ) of every MatMul and Gemm, calibrated on `calibration_feeds`."""
    # Here, not at the top: ONNX Runtime's quantisation tools take about 2 s to import (onnx, sympy), which
    # only an int8 load needs.
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    feeds = calibration_feeds(card)

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._it = iter(feeds)

        def get_next(self) -> dict[str, np.ndarray] | None:
            return next(self._it, None)

    # Symmetric s8 x s8 where the CPU has int8 dot products (VNNI, AMX). Without them ONNX Runtime's s8 GEMM
    # adds pairs of u8 x s8 products in 16 bits, which saturates: on an AVX2-only CPU the tiny test models'
    # median action error was 1.07% of the range with s8 (1.39% with 7-bit weights), within 1% with
    # asymmetric u8 x u8, which takes another kernel (tests/service/test_backends.py).
    signed = has_int8_dot()
    qtype = QuantType.QInt8 if signed else QuantType.QUInt8
    with tempfile.TemporaryDirectory(prefix="irvs-int8-") as tmp:
        src, dst = Path(tmp) / "fp32.onnx", Path(tmp) / "int8.onnx"
        src.write_bytes(untie_weights(data))
        # The quantiser logs advice on pre-processing at WARNING through the root logger; keep it quiet.
        root = logging.getLogger()
        level = root.level
        root.setLevel(logging.ERROR)
        try:
            quantize_static(
                str(src),
                str(dst),
                Reader(),
                quant_format=QuantFormat.QDQ,
                op_types_to_quantize=["MatMul", "Gemm"],
                activation_type=qtype,
                weight_type=qtype,
                extra_options={"ActivationSymmetric": signed, "WeightSymmetric": signed},
            )
        finally:
            root.setLevel(level)
        return dst.read_bytes()


__all__ = [
    "PRECISIONS",
    "TIMING_BATCH",
    "REQUESTS",
    "DEVICES",
    "Choice",
    "DeviceChoice",
    "DeviceUnavailable",
    "Engine",
    "OpenVinoEngine",
    "OrtEngine",
    "Runner",
    "calibration_feeds",
    "choose_device",
    "choose_precision",
    "fastest_choice",
    "open_engine",
    "ort_session",
    "openvino_version",
    "quantize_int8",
    "step_times",
    "time_engine",
    "untie_weights",
]
