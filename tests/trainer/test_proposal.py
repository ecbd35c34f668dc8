"""Ranking NCE's proposal: a density that integrates to one, draws that follow it, and a loss whose optimum is the
data's density even where the proposal's centres sit off the data."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from trainer.algos.ebm import EnergyPolicy
from trainer.algos.proposal import proposal_draws, proposal_log_density
from trainer.config import EBMConfig, merge, preset

LOW, HIGH = torch.tensor([-1.0]), torch.tensor([1.0])


def test_the_density_integrates_to_one_inside_and_outside_the_box():
    centres = torch.tensor([[[0.3], [0.95]]])
    x = torch.linspace(-3, 3, 60_001).view(1, -1, 1)
    density = proposal_log_density(x, centres, 0.2, 0.3, LOW, HIGH).exp()
    assert float(density.sum() * 6 / 60_000) == pytest.approx(1.0, abs=1e-3)


def test_draws_follow_the_density():
    centres = torch.tensor([[[0.3], [0.95]]])
    draws = proposal_draws(centres, 200_000, 0.2, 0.3, LOW, HIGH, torch.Generator().manual_seed(0))
    x = torch.linspace(-3, 3, 60_001).view(1, -1, 1)
    density = proposal_log_density(x, centres, 0.2, 0.3, LOW, HIGH).exp()[0]
    # P(y > 1): the Gaussian tails past the box, which the draws must not clip onto its face.
    expected = float(density[x[0, :, 0] > 1].sum() * 6 / 60_000)
    assert float((draws > 1).float().mean()) == pytest.approx(expected, abs=0.005)
    assert expected > 0.05


def test_ranking_nce_recovers_the_data_density_from_a_proposal_off_the_data():
    # 1-D: data y ~ N(0.3, 0.1^2); a quadratic energy (y - mu)^2 / (2 s^2); a proposal centred at 0.5 with std
    # 0.15. With the -log q correction the fit finds mu 0.3 and s 0.1; without it, it learns p / q (mu near 0.15).
    gen = torch.Generator().manual_seed(0)
    mu = torch.zeros((), requires_grad=True)
    log_s = torch.zeros((), requires_grad=True)
    opt = torch.optim.Adam([mu, log_s], lr=0.05)
    centres = torch.full((256, 1, 1), 0.5)
    for _ in range(600):
        pos = 0.3 + 0.1 * torch.randn(256, 1, 1, generator=gen)
        neg = proposal_draws(centres, 16, 0.15, 0.2, LOW, HIGH, gen)
        y = torch.cat([pos, neg], dim=1)
        log_q = proposal_log_density(y, centres, 0.15, 0.2, LOW, HIGH)
        energy = ((y[..., 0] - mu) ** 2) / (2 * torch.exp(2 * log_s))
        loss = F.cross_entropy(-energy - log_q, torch.zeros(256, dtype=torch.long))
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert mu.item() == pytest.approx(0.3, abs=0.02)
    assert log_s.exp().item() == pytest.approx(0.1, abs=0.02)


def test_the_energy_policy_trains_on_proposal_draws():
    config = merge(
        preset("cpu"),
        {
            "network": {"width": 16, "depth": 2},
            "ebm": {"num_counter_examples": 4, "proposal_scale": 0.1, "proposal_samples": 12},
        },
    )
    policy = EnergyPolicy(config, obs_dim=3, act_dim=2)
    gen = torch.Generator().manual_seed(0)
    loss, metrics = policy.loss(torch.randn(8, 3), torch.rand(8, 2) * 2 - 1, torch.rand(8, 1) * 2 - 1, gen)
    assert torch.isfinite(loss)
    loss.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.parameters())


@pytest.mark.parametrize(
    "settings",
    [
        {"proposal_scale": -0.1},
        {"proposal_samples": 0},
        {"proposal_uniform": 0.0},
        {"proposal_scale": 0.1, "num_counter_examples": 4, "conditional_counter_examples": 2},
    ],
)
def test_bad_proposal_settings_are_refused(settings):
    with pytest.raises(ValueError, match="proposal"):
        EBMConfig(**settings)
