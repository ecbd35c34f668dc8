"""Training: the loss falls, resume continues exactly, and every algorithm fits and evaluates in seconds."""

import json

import pytest
import torch

from trainer.cli import main as trainer_main
from trainer.config import ALGORITHMS, TrainConfig, merge
from trainer.fit import Trainer, fit
from trainer.run import load_policy

TINY = {
    "network": {"width": 32, "depth": 2},
    "optim": {"batch_size": 64, "steps": 10},
    "ebm": {"num_counter_examples": 4, "train_sampler": {"steps": 5}},
    "rvs": {"width": 32, "depth": 1, "num_atoms": 21},
    "inference": {"steps": 5, "num_samples": 8},
    "log_every": 1,
    "checkpoint_every": 5,
}


@pytest.fixture(scope="module")
def didactic_data(tmp_path_factory):
    from trainer.datagen.didactic import generate_didactic

    return str(generate_didactic(str(tmp_path_factory.mktemp("data")), episodes=60, progress=False))


def tiny_config(algo, dataset, **extra):
    return merge(TrainConfig(), {**TINY, "algo": algo, "dataset": dataset, **extra})


@pytest.mark.parametrize("algo", ["irvs", "bc", "rvs"])
def test_loss_falls_on_a_tiny_dataset(didactic_data, algo, tmp_path):
    config = tiny_config(algo, didactic_data, optim={"batch_size": 64, "steps": 60, "lr": 3e-3})
    trainer = Trainer(config, tmp_path)
    losses = [m["loss"] for _, m in trainer.fitter()]
    first, last = sum(losses[:10]) / 10, sum(losses[-10:]) / 10
    assert last < 0.9 * first, (first, last)


def test_resume_gives_the_same_next_step_as_an_uninterrupted_run(didactic_data, tmp_path):
    straight = fit(tiny_config("irvs", didactic_data), tmp_path / "straight", progress=False)
    half = tiny_config("irvs", didactic_data, optim={"batch_size": 64, "steps": 5})
    fit(half, tmp_path / "resumed", progress=False)
    resumed = fit(tiny_config("irvs", didactic_data), tmp_path / "resumed", resume=True, progress=False)
    assert resumed.step == straight.step == 10
    for (name, a), (_, b) in zip(
        straight.algorithm.state_dict().items(), resumed.algorithm.state_dict().items(), strict=True
    ):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=name)
    lines = (tmp_path / "resumed" / "metrics.jsonl").read_text().splitlines()
    # Step 0 is the untrained net's learning check (trainer/summary.py), then one line per step.
    assert [json.loads(line)["step"] for line in lines] == list(range(0, 11))


@pytest.mark.parametrize("spectral_norm", [False, True])
def test_weight_average_is_what_a_loaded_policy_uses_and_resumes_exactly(
    didactic_data, tmp_path, spectral_norm
):
    ema = {
        "optim": {"batch_size": 64, "steps": 10, "ema_decay": 0.5},
        "network": {"spectral_norm": spectral_norm},
    }
    straight = fit(tiny_config("irvs", didactic_data, **ema), tmp_path / "straight", progress=False)
    # The loaded policy holds the average, not the last step's weights, and it follows the weights it averages.
    loaded = load_policy(tmp_path / "straight").algorithm.state_dict()
    trained = straight.algorithm.state_dict()
    moved = [name for name in trained if not torch.equal(loaded[name], trained[name])]
    assert moved and all(torch.isfinite(loaded[name]).all() for name in moved)
    # Resumed from a checkpoint at step 5: the same weights and the same average as the run without a stop.
    half = {**ema, "optim": {**ema["optim"], "steps": 5}}
    fit(tiny_config("irvs", didactic_data, **half), tmp_path / "resumed", progress=False)
    fit(tiny_config("irvs", didactic_data, **ema), tmp_path / "resumed", resume=True, progress=False)
    first = torch.load(tmp_path / "straight" / "checkpoint.pt", weights_only=True)
    second = torch.load(tmp_path / "resumed" / "checkpoint.pt", weights_only=True)
    assert first["ema_count"] == second["ema_count"] == 10
    for part in ("model", "trained_model"):
        for name, value in first[part].items():
            torch.testing.assert_close(value, second[part][name], rtol=0, atol=0, msg=f"{part} {name}")
    # A checkpoint without an average cannot resume a run that keeps one.
    fit(
        tiny_config("irvs", didactic_data, optim={"batch_size": 64, "steps": 5}),
        tmp_path / "plain",
        progress=False,
    )
    (tmp_path / "plain" / "config.json").write_text(
        json.dumps(tiny_config("irvs", didactic_data, **half).to_dict())
    )
    with pytest.raises(ValueError, match="moving average"):
        fit(tiny_config("irvs", didactic_data, **ema), tmp_path / "plain", resume=True, progress=False)


def test_resume_refuses_a_changed_config(didactic_data, tmp_path):
    fit(tiny_config("bc", didactic_data), tmp_path, progress=False)
    with pytest.raises(ValueError, match="config differs"):
        fit(tiny_config("bc", didactic_data, seed=3), tmp_path, resume=True, progress=False)


@pytest.mark.parametrize("algo", ALGORITHMS)
def test_fit_then_eval_from_the_command_line(didactic_data, algo, tmp_path):
    config_file = tmp_path / "tiny.json"
    config_file.write_text(json.dumps(TINY))
    run = tmp_path / "run"
    assert (
        trainer_main(
            [
                "fit",
                "--algo",
                algo,
                "--dataset",
                didactic_data,
                "--out",
                str(run),
                "--config",
                str(config_file),
                "--quiet",
            ]
        )
        == 0
    )
    saved = json.loads((run / "config.json").read_text())
    assert saved["algo"] == algo and saved["network"]["width"] == 32
    assert trainer_main(["eval", str(run), "--episodes", "3", "--quiet"]) == 0
    report = json.loads((run / "eval.json").read_text())
    assert report["episodes"] == 3 and len(report["results"]) == 3
    assert report["normalized_score"] is not None
    policy = load_policy(run)
    assert policy.step == 10 and policy.config.algo == algo


def test_cli_errors_are_one_line_without_traceback(tmp_path, capsys):
    code = trainer_main(
        ["fit", "--algo", "irvs", "--dataset", str(tmp_path / "none.hdf5"), "--out", str(tmp_path)]
    )
    assert code == 2
    err = capsys.readouterr().err
    assert "does not exist" in err and "Traceback" not in err


def test_the_cosine_schedule_follows_the_progress_it_is_given(didactic_data, tmp_path):
    config = tiny_config("bc", didactic_data, optim={"batch_size": 64, "steps": 10, "lr_schedule": "cosine"})
    trainer = Trainer(config, tmp_path)
    # By steps when no budget is given: step 5 of 10 is half-way.
    rates = [m["lr"] for _, m in trainer.fitter()]
    assert rates[0] == pytest.approx(config.optim.lr)
    assert rates[5] == pytest.approx(config.optim.lr / 2)
    # A CPU-second budget passes its own fraction spent, whatever the step count.
    assert trainer.train_step(progress=0.5)["lr"] == pytest.approx(config.optim.lr / 2)
