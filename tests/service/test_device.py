"""`irvs-service --device`: which ONNX Runtime providers each request gets, and the CPU paths for real: `cuda`
without the CUDA provider is one sentence and exit 2 (before any port opens), `auto` serves on the CPU and says
why. Where the CUDA provider is installed the refusal test is skipped."""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from service.backends import DeviceUnavailable, choose_device
from service.model import load_model
from service.sampler import Sampler

no_cuda_provider = pytest.mark.skipif(
    "CUDAExecutionProvider" in ort.get_available_providers(), reason="ONNX Runtime here has the CUDA provider"
)


def test_providers_per_request() -> None:
    cpu_only = ["AzureExecutionProvider", "CPUExecutionProvider"]
    gpu = ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"]
    assert choose_device("cpu", gpu).providers == ("CPUExecutionProvider",)
    cuda = choose_device("cuda", gpu)
    assert cuda.device == "cuda" and cuda.providers == tuple(gpu)  # TensorRT first, the CPU last
    no_trt = choose_device("auto", ["CUDAExecutionProvider", "CPUExecutionProvider"])
    assert no_trt.device == "cuda" and no_trt.providers == ("CUDAExecutionProvider", "CPUExecutionProvider")
    assert no_trt.reason.startswith("auto: ONNX Runtime offers CUDA")
    auto = choose_device("auto", cpu_only)
    assert auto.device == "cpu" and auto.providers == ("CPUExecutionProvider",)
    assert auto.reason == "auto: ONNX Runtime offers no CUDA provider here (Azure, CPU): cpu"
    with pytest.raises(DeviceUnavailable, match=r"lacks \(it offers Azure, CPU\): pip install 'irvs\[gpu\]'"):
        choose_device("cuda", cpu_only)
    with pytest.raises(ValueError, match="device must be one of auto, cpu, cuda"):
        choose_device("gpu", gpu)


@no_cuda_provider
def test_cuda_without_the_provider_is_one_sentence_and_exit_2(tiny_models: dict[str, Path]) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "service.cli", "--model", str(tiny_models["irvs"]), "--device", "cuda",
         "--port", "0", "--no-zenoh"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert lines[0].startswith(
        "irvs-service: error: --device cuda needs ONNX Runtime's CUDA execution provider"
    )
    assert "--device cpu" in lines[0] and "irvs[gpu]" in lines[0]


@no_cuda_provider
def test_auto_serves_on_the_cpu_and_logs_why(tiny_models: dict[str, Path], caplog) -> None:
    with caplog.at_level(logging.INFO, logger="service.model"):
        model = load_model(tiny_models["irvs"], threads=1, device="auto")
    assert model.device == "cpu" and model.device_reason.startswith("auto: ONNX Runtime offers no CUDA")
    assert model.session.get_providers() == ["CPUExecutionProvider"]
    assert any(model.device_reason in r.getMessage() for r in caplog.records)
    # The same graph and engines as --device cpu: the same actions for the same seed.
    cpu = load_model(tiny_models["irvs"], threads=1, device="cpu")
    obs = np.zeros((2, cpu.card.obs_dim), dtype=np.float32)
    a = Sampler(model).sample(obs, seed=3).actions
    b = Sampler(cpu).sample(obs, seed=3).actions
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("algo", ["irvs", "ibc"])
def test_step_graph_chains_equal_the_numpy_samplers(tiny_models: dict[str, Path], algo: str) -> None:
    """The GPU path (chains in device memory, the update inside the step graph) run on the CPU provider: the same
    seeds, segments and tilts give the numpy sampler's actions, returns and energies."""
    import dataclasses

    from service.backends import ort_session
    from service.device_steps import StepEngine, step_graph
    from service.sampler import segment_for

    host = load_model(tiny_models[algo], threads=1, device="cpu")
    engine = StepEngine(ort_session(step_graph(host.path.read_bytes()), 1), "cpu")
    on_device = dataclasses.replace(host, step_engine=engine)
    obs = np.asarray(host.card.obs_mean) + np.random.default_rng(1).standard_normal((5, host.card.obs_dim))
    obs = obs.astype(np.float32)
    for select in ("argmin", "softmax", "sample"):
        spec = Sampler(host).default_spec.replace(steps=7, num_samples=6, select=select)
        results = []
        for model in (host, on_device):
            segments = [segment_for(2, 0.0, seed=11), segment_for(3, 2.5, seed=12)]
            results.append(Sampler(model).sample_segments(obs, spec, segments))
        want, got = results
        np.testing.assert_allclose(got.actions, want.actions, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(got.energies, want.energies, rtol=1e-5, atol=1e-6)
        if algo == "irvs":
            np.testing.assert_allclose(got.returns, want.returns, rtol=1e-5, atol=1e-6)
        assert got.steps == want.steps == 7
