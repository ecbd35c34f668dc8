"""`torchrun --nproc-per-node 2 -m trainer fit` on CPU: DistributedDataParallel over gloo keeps the ranks' networks
identical, rank 0 alone writes the run folder, and its checkpoint resumes in a plain single process."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from trainer.config import TrainConfig
from trainer.fit import DistributedContext, Trainer, fit

pytestmark = pytest.mark.slow

TINY = {
    "network": {"width": 32, "depth": 2},
    "optim": {"batch_size": 32},
    "ebm": {"num_counter_examples": 4, "train_sampler": {"steps": 5}},
    "checkpoint_every": 3,
    "log_every": 2,
}

# Runs `trainer fit` exactly as `python -m trainer fit ...` does, then leaves each rank's parameters beside the run
# so the test can compare them (rank 0's checkpoint alone cannot show that rank 1 agrees).
DRIVER = """
import os, sys
import torch
import trainer.fit
from trainer.cli import main

trained = {}
plain_fit = trainer.fit.fit

def fit_and_keep(*args, **kwargs):
    trained["trainer"] = plain_fit(*args, **kwargs)
    return trained["trainer"]

trainer.fit.fit = fit_and_keep
code = main(sys.argv[1:])
out = sys.argv[sys.argv.index("--out") + 1]
if "trainer" in trained:
    params = trained["trainer"].algorithm.state_dict()
    torch.save(params, os.path.join(out, f"rank{os.environ['RANK']}.params.pt"))
raise SystemExit(code)
"""


@pytest.fixture(scope="module")
def dataset(tiny_dataset: Path) -> Path:
    """The session's tiny didactic dataset (the suite generates it once; `trainer datagen` runs in test_readme)."""
    return tiny_dataset


def _torchrun(tmp_path: Path, dataset: Path, run: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(TINY))
    driver = tmp_path / "driver.py"
    driver.write_text(DRIVER)
    # gloo on the loopback interface only; one intra-op thread per rank on a small machine.
    env = {**os.environ, "GLOO_SOCKET_IFNAME": "lo", "OMP_NUM_THREADS": "1"}
    command = [
        *(sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"),
        *(str(driver), "fit", "--algo", "irvs", "--dataset", str(dataset), "--out", str(run)),
        *("--config", str(config), "--quiet", *extra),
    ]
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    if done.returncode and "terminate called" in done.stderr and "--resume" not in extra:
        # Rarely (twice in many launches on 2-core machines), a rank dies in C++ ("terminate called without an
        # active exception", SIGABRT) right after joining the gloo process group, before the first step; not
        # understood, and gloo has aborts of this kind of its own (pytorch/gloo#514). A fresh run is launched
        # once more; a second failure, or any other, fails the test.
        shutil.rmtree(run, ignore_errors=True)
        done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    return done


def test_two_ranks_stay_equal_and_resume_in_one_process(tmp_path: Path, dataset: Path) -> None:
    run = tmp_path / "run"
    done = _torchrun(tmp_path, dataset, run, "--steps", "6")
    assert done.returncode == 0, done.stderr[-3000:]

    rank0 = torch.load(run / "rank0.params.pt")
    rank1 = torch.load(run / "rank1.params.pt")
    assert rank0.keys() == rank1.keys()
    for name in rank0:
        assert torch.equal(rank0[name], rank1[name]), f"{name} differs between the ranks"

    # Rank 0 alone wrote the run: the untrained net's learning check (step 0), one metric line per logged step,
    # a checkpoint of step 6 holding both streams.
    lines = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [line["step"] for line in lines] == [0, 2, 4, 6]
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    assert state["step"] == 6
    assert len(state["rank_generators"]) == 2
    assert not torch.equal(state["rank_generators"][0], state["rank_generators"][1])
    trained = state["model"]
    for name in trained:
        assert torch.equal(trained[name], rank0[name]), f"checkpoint's {name} is not the trained one"
    initial = Trainer(TrainConfig.load(run / "config.json"), tmp_path / "fresh").algorithm.state_dict()
    assert any(not torch.equal(initial[k], trained[k]) for k in trained), "six steps changed no parameter"

    # The same run folder continues in one plain process, from step 6 to 9, with the same config.
    assert DistributedContext.from_env().world_size == 1
    config = TrainConfig.load(run / "config.json")
    config.optim.steps = 9
    resumed = fit(config, run, resume=True, progress=False)
    assert resumed.step == 9
    assert [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()][-1] == 9
    assert torch.load(run / "checkpoint.pt", weights_only=False)["step"] == 9

    # And it exports to a model the service loads, like any single-process run.
    from service.model import load_model
    from trainer.export import export_run

    served = load_model(export_run(run, tmp_path / "ddp.onnx"))
    assert served.card.algorithm == "irvs"


def test_uneven_batch_split_is_refused(
    tmp_path: Path, dataset: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # As torchrun would set them for rank 0 of 2; the check runs before any process group is joined.
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "0")
    config = TrainConfig.from_dict(
        {**TINY, "algo": "irvs", "dataset": str(dataset), "optim": {"batch_size": 33}}
    )
    with pytest.raises(ValueError, match="batch_size 33 does not split evenly over 2 processes"):
        Trainer(config, tmp_path / "run")


# Rank 1 stops answering at its third step (as a rank stalled under load, stopped, or stuck in a native call
# does); rank 0 then waits for it at the gradient average.
HELD_BACK = """
import os, sys, time
import trainer.fit
from trainer.cli import main

plain_step = trainer.fit.Trainer.train_step

def held_back(self, *args, **kwargs):
    if os.environ["RANK"] == "1" and self.step == 2:
        time.sleep(3600)
    return plain_step(self, *args, **kwargs)

trainer.fit.Trainer.train_step = held_back
raise SystemExit(main(sys.argv[1:]))
"""


def test_a_rank_held_back_ends_the_run_with_one_sentence_within_the_timeout(
    tmp_path: Path, dataset: Path
) -> None:
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(TINY))
    driver = tmp_path / "held_back.py"
    driver.write_text(HELD_BACK)
    run = tmp_path / "run"
    env = {**os.environ, "GLOO_SOCKET_IFNAME": "lo", "OMP_NUM_THREADS": "1"}
    command = [
        *(sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"),
        *(str(driver), "fit", "--algo", "irvs", "--dataset", str(dataset), "--out", str(run)),
        *("--config", str(config), "--quiet", "--steps", "6", "--dist-timeout-s", "10"),
    ]
    # The bound: 10 s of waiting plus start-up and teardown, far inside gloo's own 30 minutes; the limit here
    # only turns a hang into a failure.
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode != 0, done.stderr[-3000:]
    lines = [line for line in done.stderr.splitlines() if line.startswith("trainer fit: error: rank 0 of 2")]
    assert lines, done.stderr[-3000:]
    assert "at step 2" in lines[0] and "within 10 s" in lines[0] and "--resume" in lines[0], lines[0]
