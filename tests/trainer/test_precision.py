"""Training precision: bf16 only where the CPU has bf16 instructions, refused in one sentence elsewhere; `auto`
says what it chose; a bf16 autocast step trains; the CLI and the benchmark on this machine."""

from __future__ import annotations

import json
import math

import pytest

from bench.train_precision import main as bench_main
from service.protocol.host import cpu_features
from trainer.cli import EXIT_USAGE, main
from trainer.precision import resolve_precision

TINY = {
    "network": {"width": 32, "depth": 2},
    "optim": {"batch_size": 32, "steps": 4},
    "ebm": {"num_counter_examples": 4, "train_sampler": {"steps": 3}},
    "inference": {"steps": 3, "num_samples": 4},
    "log_every": 2,
}


def _cpuinfo(tmp_path, flags: str):
    path = tmp_path / "cpuinfo"
    path.write_text(f"processor\t: 0\nflags\t\t: fpu sse2 avx2 {flags}\n")
    return path


def test_bf16_where_the_cpu_has_it_and_a_one_sentence_refusal_where_not(tmp_path):
    amx = _cpuinfo(tmp_path, "amx_tile amx_bf16 avx512f")
    plain = tmp_path / "plain"
    plain.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx2\n")
    assert resolve_precision("bf16", amx)[0] == "bf16"
    assert resolve_precision("auto", amx)[0] == "bf16"
    assert resolve_precision("fp32", amx) == ("fp32", "fp32 as asked")
    with pytest.raises(ValueError, match="needs a CPU with bf16 instructions") as refused:
        resolve_precision("bf16", plain)
    assert str(refused.value).count(". ") == 0  # one sentence
    precision, why = resolve_precision("auto", plain)
    assert precision == "fp32" and "no bf16 instructions" in why


def test_a_bf16_autocast_step_trains(tmp_path):
    # Autocast runs on any CPU (emulated without the instructions): the step itself is checked here, its speed
    # only where the CPU has bf16 (bench.train_precision).
    from trainer.config import merge, preset
    from trainer.datagen.didactic import generate_didactic
    from trainer.fit import Trainer

    data = generate_didactic(str(tmp_path / "data"), episodes=20, seed=0, progress=False)
    config = merge(preset("cpu"), {**TINY, "algo": "irvs", "dataset": str(data), "threads": 1})
    trainer = Trainer(config, tmp_path / "run", "bf16")
    before = [p.detach().clone() for p in trainer.algorithm.parameters()]
    metrics = trainer.train_step()
    assert math.isfinite(metrics["loss"]) and trainer.step == 1
    after = list(trainer.algorithm.parameters())
    assert all(p.dtype == before[0].dtype for p in after)  # master weights stay fp32
    assert any(not (a == b).all() for a, b in zip(after, before, strict=True))


@pytest.mark.skipif(cpu_features() != "none", reason="this CPU has bf16: nothing to refuse")
def test_the_cli_and_the_benchmark_say_so_on_a_cpu_without_bf16(tmp_path, capsys):
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(TINY))
    out = tmp_path / "run"
    code = main(["fit", "--algo", "irvs", "--dataset", str(tmp_path / "none"), "--config", str(config),
                 "--out", str(out), "--precision", "bf16"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == EXIT_USAGE and "needs a CPU with bf16 instructions" in err and not out.exists()
    assert bench_main(["--json", str(tmp_path / "bench.json")]) == 0
    assert "nothing to compare on this machine" in capsys.readouterr().out
    assert not (tmp_path / "bench.json").exists()


@pytest.mark.skipif(cpu_features() != "none", reason="auto trains bf16 on this CPU")
def test_auto_trains_fp32_here_and_the_log_records_precision_and_rate(tmp_path, caplog):
    import logging

    from trainer.config import merge, preset
    from trainer.datagen.didactic import generate_didactic
    from trainer.fit import fit

    data = generate_didactic(str(tmp_path / "data"), episodes=20, seed=0, progress=False)
    config = merge(preset("cpu"), {**TINY, "algo": "irvs", "dataset": str(data), "threads": 1})
    with caplog.at_level(logging.INFO, logger="trainer.fit"):
        trainer = fit(config, tmp_path / "run", progress=False, precision="auto")
    assert trainer.precision == "fp32"
    text = caplog.text
    assert "precision fp32 (auto: fp32, this CPU has no bf16 instructions" in text
    assert "precision fp32:" in text and "steps/s" in text
