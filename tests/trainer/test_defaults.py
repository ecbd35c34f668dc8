"""The one definition of each algorithm's default tilt, the gradient-penalty choices and the presets."""

from __future__ import annotations

import pytest
import torch

from service.protocol.sampler import SamplerSpec
from trainer.algos.ebm import EnergyPolicy
from trainer.config import EBMConfig, TrainConfig, default_eta_inv, merge, preset


def test_rvs_samples_with_eta_inv_10_however_the_config_is_built():
    assert TrainConfig(algo="rvs").inference.eta_inv == default_eta_inv("rvs") == 10.0
    assert TrainConfig(algo="irvs").inference.eta_inv == default_eta_inv("irvs") == 1.0
    for name in ("cpu", "paper"):
        assert merge(preset(name), {"algo": "rvs"}).inference.eta_inv == 10.0
    # A tilt the config sets is kept, and merging never changes the base.
    base = preset("cpu")
    assert merge(base, {"algo": "rvs", "inference": {"eta_inv": 3.0}}).inference.eta_inv == 3.0
    assert merge(merge(base, {"inference": {"eta_inv": 2.0}}), {"algo": "rvs"}).inference.eta_inv == 2.0
    assert base.algo == "irvs" and base.inference.eta_inv == 1.0
    # Saved and loaded, the resolved tilt stays.
    assert TrainConfig.from_dict(TrainConfig(algo="rvs").to_dict()).inference.eta_inv == 10.0


def test_cpu_preset_is_the_dataclass_defaults_and_paper_keeps_spectral_norm():
    assert preset("cpu").to_dict() == TrainConfig().to_dict()
    cpu, paper = preset("cpu"), preset("paper")
    assert not cpu.network.spectral_norm and cpu.ebm.grad_penalty_weight == 0.0
    assert paper.network.spectral_norm and paper.network.depth == 8 and paper.ebm.grad_penalty_weight > 0


def test_unknown_penalty_choices_are_refused():
    with pytest.raises(ValueError, match="grad_penalty_coords"):
        EBMConfig(grad_penalty_coords="G")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="grad_penalty_samples"):
        EBMConfig(grad_penalty_samples="positives")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown key"):
        TrainConfig.from_dict({"inference": {"stepz": 3}})


def _loss_parts(ebm: dict) -> dict[str, float]:
    config = merge(
        preset("cpu"),
        {
            "network": {"width": 16, "depth": 2},
            "ebm": {"num_counter_examples": 4, "train_sampler": {"steps": 2}, **ebm},
        },
    )
    torch.manual_seed(0)
    policy = EnergyPolicy(config, obs_dim=3, act_dim=2)
    # Scale the output so the energy is steep: every norm exceeds a small margin.
    with torch.no_grad():
        policy.net.head.weight.mul_(50.0)
    gen = torch.Generator().manual_seed(0)
    obs, action, ret = torch.randn(8, 3), torch.rand(8, 2) * 2 - 1, torch.rand(8, 1) * 2 - 1
    _, metrics = policy.loss(obs, action, ret, gen)
    return metrics


def test_penalty_covers_the_coordinates_and_samples_it_names():
    off = _loss_parts({"grad_penalty_weight": 0.0})
    assert off["loss"] == pytest.approx(off["infonce"])
    action_all = _loss_parts(
        {"grad_penalty_weight": 1.0, "grad_margin": 0.0, "grad_penalty_coords": "action"}
    )
    y_all = _loss_parts({"grad_penalty_weight": 1.0, "grad_margin": 0.0, "grad_penalty_coords": "all"})
    # The norm over (a, G) is at least the norm over a alone, at the same points.
    assert y_all["grad_penalty"] >= action_all["grad_penalty"] > 0
    assert action_all["loss"] == pytest.approx(action_all["infonce"] + action_all["grad_penalty"], rel=1e-5)
    # Diagnostics are logged whatever the penalty.
    for key in ("grad_norm_pos", "grad_norm_neg", "energy_range", "grad_return_abs"):
        assert key in off and off[key] >= 0


def test_return_chains_start_and_stay_in_the_data_range():
    config = merge(preset("cpu"), {"network": {"width": 16, "depth": 2}})
    policy = EnergyPolicy(config, obs_dim=3, act_dim=2)
    spec = SamplerSpec(steps=5, num_samples=64, eta_inv=50.0)
    y, _ = policy.sample_chains(torch.randn(4, 3), spec, torch.Generator().manual_seed(0))
    # A strong tilt drives G to the top of [-1, 1], never into the action's buffer.
    assert float(y[..., -1].max()) == pytest.approx(1.0)
    assert float(y[..., -1].min()) >= -1.0


def test_percentile_return_scaling_uses_the_range_and_is_recorded(tiny_dataset):
    import numpy as np

    from trainer.config import DataConfig
    from trainer.data.loaders import load_offline_dataset
    from trainer.data.transitions import build_transitions

    data = load_offline_dataset(str(tiny_dataset))
    minmax = build_transitions(data, DataConfig(return_definition="cumulative"))
    robust = build_transitions(
        data,
        DataConfig(return_definition="cumulative", return_scaling="percentile", return_percentiles=[10, 90]),
    )
    raw = minmax.normalization.denormalize_return(minmax.returns[:, 0].numpy())
    low, high = np.percentile(raw, [10, 90])
    assert robust.normalization.return_low == pytest.approx(low, abs=1e-5)
    assert robust.normalization.return_high == pytest.approx(high, abs=1e-5)
    assert float(robust.returns.min()) >= -1.0 and float(robust.returns.max()) <= 1.0
    # The kept range is stretched over [-1, 1]: the normalised returns spread wider than under min-max.
    assert float(robust.returns.abs().mean()) >= float(minmax.returns.abs().mean()) - 1e-6
    with pytest.raises(ValueError, match="return_scaling"):
        DataConfig(return_scaling="rank")  # type: ignore[arg-type]


def test_conditional_counter_examples_keep_the_positives_return():
    config = merge(
        preset("cpu"),
        {
            "network": {"width": 16, "depth": 2},
            "ebm": {"num_counter_examples": 4, "conditional_counter_examples": 3},
        },
    )
    policy = EnergyPolicy(config, obs_dim=3, act_dim=2)
    ret = torch.rand(8, 1) * 2 - 1
    feat = policy.net.encode_obs(torch.randn(8, 3)).detach()
    with torch.no_grad():
        y = policy._conditional_counter_examples(feat, ret, 3, torch.Generator().manual_seed(0))
    assert y.shape == (8, 3, 3)
    assert torch.equal(y[..., -1], ret.expand(8, 3))
    low, high = config.ebm.train_sampler.box
    assert float(y[..., :2].min()) >= low and float(y[..., :2].max()) <= high
    # The loss trains on them beside the joint ones.
    loss, _ = policy.loss(torch.randn(8, 3), torch.rand(8, 2) * 2 - 1, ret, torch.Generator().manual_seed(0))
    assert torch.isfinite(loss)
    with pytest.raises(ValueError, match="conditional_counter_examples"):
        EBMConfig(num_counter_examples=4, conditional_counter_examples=5)
