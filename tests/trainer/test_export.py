"""`trainer export`: valid ONNX for every algorithm, graphs equal to the training modules, a card that says what
the service needs, and a paper-sized export that stays small."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from torch.nn.utils import parametrize

from service.model import load_model
from service.protocol.card import CARD_KEY
from service.protocol.normalization import Normalization
from service.protocol.repository import scan_repository
from service.protocol.sampler import SamplerSpec
from trainer.algos import build_algorithm
from trainer.cli import main as trainer_main
from trainer.config import NetworkConfig, merge, preset
from trainer.export import export_policy, parity_error
from trainer.run import DatasetInfo, TrainedPolicy, load_policy

ALGOS = ("irvs", "ibc", "bc", "rvs", "rvs-target")
OBS_DIM, ACT_DIM = 5, 3


def _untrained_policy(algo: str, network: NetworkConfig, tmp_path: Path) -> TrainedPolicy:
    """A freshly initialised policy with non-trivial normalisation: parity needs no training."""
    rng = np.random.default_rng(1)
    norm = Normalization(
        obs_mean=tuple(float(x) for x in rng.normal(size=OBS_DIM)),
        obs_std=tuple(float(x) for x in rng.uniform(0.5, 2.0, size=OBS_DIM)),
        action_low=(-2.0,) * ACT_DIM,
        action_high=(3.0,) * ACT_DIM,
        return_low=-1.5,
        return_high=4.0,
    )
    config = merge(preset("cpu"), {"algo": algo, "dataset": "synthetic", "network": vars(network)})
    torch.manual_seed(0)
    algorithm = build_algorithm(config, OBS_DIM, ACT_DIM, norm).eval()
    info = DatasetInfo(
        dataset_id="synthetic", source="synthetic", env_id=None, obs_dim=OBS_DIM, act_dim=ACT_DIM, horizon=50
    )
    return TrainedPolicy(config, algorithm, norm, info, step=0, run_dir=tmp_path)


SIZES = {"cpu": preset("cpu").network, "paper": preset("paper").network}


@pytest.fixture(scope="module")
def energy_exports(
    tmp_path_factory: pytest.TempPathFactory,
) -> dict[tuple[str, str], tuple[TrainedPolicy, Path]]:
    root = tmp_path_factory.mktemp("energy_exports")
    out = {}
    for algo in ("irvs", "ibc"):
        for size, network in SIZES.items():
            policy = _untrained_policy(algo, network, root)
            out[algo, size] = policy, export_policy(policy, root / f"{algo}-{size}.onnx")
    return out


def test_every_algorithm_passes_the_full_onnx_check(tiny_models):
    assert set(tiny_models) == set(ALGOS)
    for algo, path in tiny_models.items():
        proto = onnx.load(str(path))
        onnx.checker.check_model(proto, full_check=True)
        card = json.loads({p.key: p.value for p in proto.metadata_props}[CARD_KEY])
        assert card["algorithm"] == algo


@pytest.mark.parametrize("size", sorted(SIZES))
@pytest.mark.parametrize("algo", ["irvs", "ibc"])
def test_energy_and_gradients_equal_torch_autograd(energy_exports, algo, size):
    """The project's own check (`trainer export --check`): energy and both input gradients against torch
    autograd of the training module, B in {1, 7}, N in {1, 16}."""
    policy, path = energy_exports[algo, size]
    assert parity_error(policy, path) < 1e-4
    outputs = {o.name: o.shape for o in load_model(path).session.get_outputs()}
    assert set(outputs) == (
        {"energy", "grad_action", "grad_ret"} if algo == "irvs" else {"energy", "grad_action"}
    )


def test_a_silu_energy_net_exports_equal_to_torch_autograd(tmp_path):
    policy = _untrained_policy("irvs", NetworkConfig(width=32, depth=2, activation="silu"), tmp_path)
    path = export_policy(policy, tmp_path / "silu.onnx")
    assert parity_error(policy, path) < 1e-4
    assert load_model(path).card.training.config["network"]["activation"] == "silu"


def test_the_parity_check_catches_a_graph_that_differs(tmp_path):
    policy = _untrained_policy("irvs", NetworkConfig(width=16, depth=2), tmp_path)
    path = export_policy(policy, tmp_path / "m.onnx")
    assert parity_error(policy, path) < 1e-4
    with torch.no_grad():  # the module moves on; the file does not
        policy.algorithm.net.proj_obs.bias.add_(0.5)
    assert parity_error(policy, path) > 1e-2


def test_paper_size_export_is_under_10_mb(energy_exports):
    for algo in ("irvs", "ibc"):
        policy, path = energy_exports[algo, "paper"]
        assert (policy.config.network.width, policy.config.network.depth) == (512, 8)
        size = path.stat().st_size
        # Weights alone are 512*512*8*4 bytes = 8.4 MB: a stored duplicate (e.g. a folded transpose) would fail this.
        assert 8.0e6 < size < 10e6, size


def test_export_leaves_the_training_module_intact(tmp_path):
    policy = _untrained_policy("irvs", NetworkConfig(width=16, depth=2, spectral_norm=True), tmp_path)
    net = policy.algorithm.net
    obs, y = torch.randn(2, OBS_DIM), torch.rand(2, 3, ACT_DIM + 1)
    before = net(obs, y)
    export_policy(policy, tmp_path / "m.onnx")
    # Spectral norm is folded in a copy only: the training module keeps its parametrisation and its values.
    assert parametrize.is_parametrized(net.proj_obs, "weight")
    after = net(obs, y)
    torch.testing.assert_close(after, before, rtol=0, atol=0)


def test_explicit_graphs_equal_the_torch_policies(tiny_runs, tiny_models):
    rng = np.random.default_rng(3)
    for algo in ("bc", "rvs", "rvs-target"):
        policy = load_policy(tiny_runs[algo])
        session = load_model(tiny_models[algo]).session
        for batch in (1, 7):
            obs = rng.normal(size=(batch, policy.dataset.obs_dim)).astype(np.float32)
            for eta_inv in (0.0, 10.0):
                feeds = {"obs": obs}
                if algo == "rvs":
                    feeds["eta_inv"] = np.array([eta_inv], dtype=np.float32)
                names = [o.name for o in session.get_outputs()]
                outputs = dict(zip(names, session.run(None, feeds), strict=True))
                want = policy.algorithm.act(torch.tensor(obs), SamplerSpec(eta_inv=eta_inv))
                np.testing.assert_allclose(outputs["action"], want.action.numpy(), atol=1e-5)
                assert outputs["action"].shape == (batch, policy.dataset.act_dim)
                if algo == "bc":
                    assert names == ["action"]
                    continue
                np.testing.assert_allclose(outputs["ret"], want.ret.numpy(), atol=1e-6)
                if algo == "rvs":
                    logits = policy.algorithm.return_logits(torch.tensor(obs)).detach().numpy()
                    np.testing.assert_allclose(outputs["return_logits"], logits, atol=1e-5)


def test_card_records_the_run(tiny_runs, tiny_models):
    for algo in ALGOS:
        policy = load_policy(tiny_runs[algo])
        card = load_model(tiny_models[algo]).card
        assert card.algorithm == algo
        assert (card.obs_dim, card.act_dim) == (policy.dataset.obs_dim, policy.dataset.act_dim)
        norm = policy.normalization
        assert (card.obs_mean, card.obs_std) == (list(norm.obs_mean), list(norm.obs_std))
        assert (card.action_low, card.action_high) == (list(norm.action_low), list(norm.action_high))
        assert card.training.steps == policy.step == 20
        assert card.training.seed == policy.config.seed
        # Everything as trained, but the dataset by its id: the training machine's path stays there.
        trained = policy.config.to_dict()
        assert Path(trained["dataset"]).is_absolute()
        assert card.training.config == {**trained, "dataset": policy.dataset.dataset_id}
        assert str(Path(trained["dataset"]).parent) not in json.dumps(card.model_dump(mode="json"))
        assert card.dataset_id == policy.dataset.dataset_id
        assert card.env_id == "irvs/FourGoalRoom-v0"
        assert card.created_at
        if algo in ("irvs", "ibc"):
            assert card.sampler == policy.config.inference
            assert (card.width, card.depth) == (policy.config.network.width, policy.config.network.depth)
        if algo == "rvs":
            assert card.sampler.eta_inv == 10.0
        if algo in ("irvs", "rvs", "rvs-target"):
            assert card.returns.definition == "average"
            assert card.returns.horizon == policy.dataset.horizon
            assert card.normalization == norm
        else:
            assert card.returns is None


def test_trainer_export_command(tiny_runs, tmp_path, capsys):
    out = tmp_path / "model.onnx"
    assert trainer_main(["export", str(tiny_runs["irvs"]), "-o", str(out)]) == 0
    assert load_model(out).card.algorithm == "irvs"
    out_text, err = capsys.readouterr()
    assert "exported irvs" in out_text and (out_text + err).count("exported") == 1  # one line per event
    assert ".tmp" not in out_text + err  # the file checked before it is kept is not named
    # An existing file is kept unless --force.
    assert trainer_main(["export", str(tiny_runs["ibc"]), "-o", str(out)]) == 2
    assert "--force" in capsys.readouterr().err
    assert load_model(out).card.algorithm == "irvs"
    assert trainer_main(["export", str(tiny_runs["ibc"]), "-o", str(out), "--force", "--check"]) == 0
    assert load_model(out).card.algorithm == "ibc"
    error = float(capsys.readouterr().out.strip().rsplit(" ", 1)[-1])
    assert 0 <= error < 1e-4


def test_trainer_export_writes_the_next_version_into_a_repository(tiny_runs, tmp_path, capsys):
    repo = tmp_path / "repo"
    repo.mkdir()
    for version in (1, 2):
        assert (
            trainer_main(["export", str(tiny_runs["irvs"]), "--repository", str(repo), "--name", "room"]) == 0
        )
        path = repo / "room" / str(version) / "model.onnx"
        assert load_model(path).card.algorithm == "irvs"
        assert f"(model room, version {version})" in capsys.readouterr().out
    # Nothing but the version folders: the hidden folder each was written in is gone.
    assert sorted(p.name for p in (repo / "room").iterdir()) == ["1", "2"]
    assert sorted(scan_repository(repo)["room"].versions) == [1, 2]
    # The run folder's name by default; names follow the model-name rule; --name only with --repository.
    assert trainer_main(["export", str(tiny_runs["bc"]), "--repository", str(repo)]) == 0
    assert list(scan_repository(repo)[tiny_runs["bc"].name].versions) == [1]
    assert trainer_main(["export", str(tiny_runs["bc"]), "--repository", str(repo), "--name", "a b"]) == 2
    assert "cannot be used in URLs" in capsys.readouterr().err
    assert trainer_main(["export", str(tiny_runs["bc"]), "-o", str(tmp_path / "m.onnx"), "--name", "x"]) == 2
    assert trainer_main(["export", str(tiny_runs["bc"]), "--repository", str(tmp_path / "none")]) == 2
    assert "is not a folder" in capsys.readouterr().err


def test_trainer_export_refuses_a_folder_without_a_run(tmp_path, capsys):
    assert trainer_main(["export", str(tmp_path), "-o", str(tmp_path / "m.onnx")]) == 2
    assert "checkpoint.pt" in capsys.readouterr().err
    assert not (tmp_path / "m.onnx").exists()


def test_export_records_a_reduced_precision_only_when_it_passes(tiny_runs, tmp_path):
    """`trainer export --precision`: the check runs the service's own engine on the dataset's states; a
    precision that meets its bars is recorded in the card (and `auto` may serve it), one that misses is not."""
    from trainer.export import check_precision, dataset_states, export_policy, record_precisions
    from trainer.run import load_policy

    policy = load_policy(tiny_runs["irvs"])
    out = export_policy(policy, tmp_path / "irvs.onnx")
    states = dataset_states(policy, count=40)
    assert states.shape == (40, policy.dataset.obs_dim)
    loose = check_precision(
        out, states, "int8", chains=16, steps=5, min_ranking_agreement=0.0, max_action_error_p90=1.0
    )
    strict = check_precision(out, states, "int8", chains=16, steps=5, min_ranking_agreement=1.01)
    assert loose.passed and not strict.passed
    assert 0.5 < loose.ranking_agreement <= 1.0 and loose.action_error_median >= 0.0
    # The failing check is not recorded; the passing one is, and auto serves it.
    card = record_precisions(out, [strict])
    assert card.precisions == {} and load_model(out).card.precisions == {}
    card = record_precisions(out, [loose])
    assert card.precisions["int8"].passed and load_model(out).card.validated_precisions()["int8"]
    served = load_model(out, threads=1, precision="auto")
    # auto times it against fp32 here and serves the faster (a tiny net's GEMMs are often too small to gain).
    assert set(served.precision_times) == {"fp32", "int8"}, served.precision_reason
    times = served.precision_times
    assert served.precision == min(times, key=times.get), served.precision_reason


def test_export_cli_refuses_to_record_a_failing_precision(tiny_runs, tmp_path, monkeypatch, capsys):
    import trainer.export as export
    from trainer.cli import main

    out = tmp_path / "irvs.onnx"
    # Bars no graph meets: the command writes the fp32 file, records nothing and exits 1 saying why.
    monkeypatch.setattr(
        export.check_precision,
        "__kwdefaults__",
        {**export.check_precision.__kwdefaults__, "min_ranking_agreement": 1.01, "steps": 3, "chains": 8},
    )
    code = main(["export", str(tiny_runs["irvs"]), "-o", str(out), "--precision", "int8"])
    assert code == 1
    assert "int8 missed its bars" in capsys.readouterr().err
    assert load_model(out).card.precisions == {}
