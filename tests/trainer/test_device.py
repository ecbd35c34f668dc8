"""`trainer fit --device`: the CPU paths for real. A CUDA request on a machine without a GPU is one sentence and
exit 2; auto and cpu train on the CPU and record it (config.json, summary.json, the log); checkpoints hold CPU
tensors and resume under another device setting. On a machine with a GPU the refusal tests are skipped."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from trainer.cli import main as trainer_main
from trainer.config import TrainConfig, merge
from trainer.device import resolve_device
from trainer.experiments.core import config_key

TINY = {
    "network": {"width": 16, "depth": 2},
    "optim": {"batch_size": 16, "steps": 3},
    "ebm": {"num_counter_examples": 2, "train_sampler": {"steps": 2}},
    "log_every": 1,
    "checkpoint_every": 2,
}

no_gpu = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA GPU")


@pytest.fixture(scope="module")
def tiny_overrides(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("cfg") / "tiny.json"
    path.write_text(json.dumps(TINY))
    return path


@no_gpu
def test_cuda_on_a_cpu_only_machine_is_one_sentence_and_exit_2(tiny_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "trainer", "fit", "--algo", "irvs", "--dataset", str(tiny_dataset),
         "--out", str(out), "--device", "cuda", "--steps", "1"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert lines[0].startswith("trainer fit: error: --device cuda needs a CUDA GPU")
    assert "--device cpu" in lines[0]
    assert not out.exists()  # refused before a run folder was made


@no_gpu
def test_resolve_refuses_cuda_and_auto_says_it_took_the_cpu() -> None:
    for request in ("cuda", "cuda:0", "cuda:3"):
        with pytest.raises(ValueError, match="needs a CUDA GPU.*use --device cpu or auto"):
            resolve_device(request)
    auto = resolve_device("auto")
    assert auto.type == "cpu" and auto.autocast is None
    assert auto.why.startswith("auto: no CUDA GPU is available") and auto.why.endswith(": cpu")
    assert resolve_device("cpu").why == "cpu as asked"


def test_bad_device_values_are_refused() -> None:
    with pytest.raises(ValueError, match="device must be auto, cpu, cuda or cuda:N"):
        TrainConfig(device="gpu")
    with pytest.raises(SystemExit) as exit_info:
        trainer_main(["fit", "--algo", "irvs", "--dataset", "x", "--out", "y", "--device", "cuda0"])
    assert exit_info.value.code == 2


@pytest.mark.parametrize("request_device", ["auto", "cpu"])
def test_fit_records_the_device_in_config_summary_and_log(
    tiny_dataset: Path, tiny_overrides: Path, tmp_path: Path, caplog, request_device: str
) -> None:
    out = tmp_path / "run"
    argv = ["fit", "--algo", "irvs", "--dataset", str(tiny_dataset), "--out", str(out), "--config",
            str(tiny_overrides), "--device", request_device, "--quiet", "--threads", "1"]  # fmt: skip
    with caplog.at_level(logging.INFO, logger="trainer.fit"):
        assert trainer_main(argv) == 0
    expected = resolve_device(request_device)
    config = json.loads((out / "config.json").read_text())
    assert config["device"] == str(expected.torch) and config["device_name"] == expected.name
    assert config["device_name"]
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["device"], summary["device_name"]) == (config["device"], config["device_name"])
    device_lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("device ")]
    assert device_lines == [
        f"device {expected.torch} ({expected.name}), {expected.precision}: {expected.why}"
    ]


def test_checkpoint_holds_cpu_tensors_and_resumes_under_another_device_setting(
    tiny_dataset: Path, tiny_overrides: Path, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    base = ["fit", "--algo", "irvs", "--dataset", str(tiny_dataset), "--out", str(out), "--config",
            str(tiny_overrides), "--quiet", "--threads", "1"]  # fmt: skip
    assert trainer_main([*base, "--device", "cpu"]) == 0
    state = torch.load(out / "checkpoint.pt", map_location="cpu", weights_only=False)
    tensors = [v for v in state["model"].values()] + [
        t for s in state["optimizer"]["state"].values() for t in s.values() if isinstance(t, torch.Tensor)
    ]
    assert tensors and all(t.device.type == "cpu" for t in tensors)
    # The saved config says cpu; resuming with auto (another device setting) continues the same run.
    assert trainer_main([*base, "--device", "auto", "--resume", "--steps", "5"]) == 0
    assert torch.load(out / "checkpoint.pt", map_location="cpu", weights_only=False)["step"] == 5


def test_the_device_is_no_part_of_a_cached_runs_key(tmp_path: Path) -> None:
    config = merge(TrainConfig(), {"dataset": "d"})
    placed = merge(config, {"device": "cpu", "device_name": "some CPU"})
    assert config_key(placed, tmp_path) == config_key(config, tmp_path)
    assert config_key(merge(config, {"seed": 1}), tmp_path) != config_key(config, tmp_path)


def test_the_autocast_step_trains(tiny_dataset: Path, tmp_path: Path) -> None:
    """A CUDA step runs its loss under bf16 autocast; CPU autocast stands in here for the code the two share
    (the hand-written input gradient, the Langevin update, the gradient penalty, the metrics' one copy)."""
    import dataclasses
    import math

    from trainer.fit import Trainer

    overrides = {**TINY, "network": {"width": 16, "depth": 2, "spectral_norm": True}, "device": "cpu"}
    overrides["ebm"] = {**TINY["ebm"], "grad_penalty_weight": 1.0}
    trainer = Trainer(
        merge(TrainConfig(), {**overrides, "algo": "irvs", "dataset": str(tiny_dataset)}), tmp_path
    )
    trainer.device = dataclasses.replace(trainer.device, autocast=torch.bfloat16)
    before = [p.detach().clone() for p in trainer.algorithm.parameters()]
    metrics = [trainer.train_step() for _ in range(3)]
    assert all(math.isfinite(v) for m in metrics for v in m.values())
    after = list(trainer.algorithm.parameters())
    assert all(p.dtype == torch.float32 for p in after)  # autocast computes in bf16, the weights stay fp32
    assert any(not torch.equal(a, b) for a, b in zip(after, before, strict=True))
