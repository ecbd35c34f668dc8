"""The hand-written input gradient of the energy net equals torch autograd."""

import pytest
import torch

from trainer.models.energy import EnergyNet


@pytest.mark.parametrize("depth", [0, 2, 4])
@pytest.mark.parametrize("batch,chains", [(1, 1), (3, 5)])
def test_hand_written_gradient_matches_autograd(depth, batch, chains):
    torch.manual_seed(depth)
    net = EnergyNet(obs_dim=4, y_dim=3, width=32, depth=depth).eval()
    obs = torch.randn(batch, 4)
    y = torch.randn(batch, chains, 3, requires_grad=True)
    energy, grad = net(obs, y)
    (auto,) = torch.autograd.grad(net.energy(net.encode_obs(obs), y).sum(), y)
    torch.testing.assert_close(energy, net.energy(net.encode_obs(obs), y), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(grad, auto, rtol=1e-5, atol=1e-6)


def test_gradient_stays_differentiable_in_the_parameters():
    net = EnergyNet(obs_dim=2, y_dim=2, width=16, depth=2)
    _, grad = net(torch.randn(2, 2), torch.randn(2, 4, 2))
    grad.abs().amax(-1).sum().backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters())


def test_odd_depth_is_refused():
    with pytest.raises(ValueError, match="even"):
        EnergyNet(2, 2, 8, 3)
