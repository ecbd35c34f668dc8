"""The hand-written input gradient of the energy net equals torch autograd."""

import pytest
import torch
from torch.nn.utils import parametrize

from trainer.models.energy import EnergyNet


@pytest.mark.parametrize("activation", ["relu", "silu"])
@pytest.mark.parametrize("depth", [0, 2, 4])
@pytest.mark.parametrize("batch,chains", [(1, 1), (3, 5)])
def test_hand_written_gradient_matches_autograd(depth, batch, chains, activation):
    torch.manual_seed(depth)
    net = EnergyNet(obs_dim=4, y_dim=3, width=32, depth=depth, activation=activation).eval()
    obs = torch.randn(batch, 4)
    y = torch.randn(batch, chains, 3, requires_grad=True)
    energy, grad = net(obs, y)
    (auto,) = torch.autograd.grad(net.energy(net.encode_obs(obs), y).sum(), y)
    torch.testing.assert_close(energy, net.energy(net.encode_obs(obs), y), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(grad, auto, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("activation", ["relu", "silu"])
def test_gradient_stays_differentiable_in_the_parameters(activation):
    net = EnergyNet(obs_dim=2, y_dim=2, width=16, depth=2, activation=activation)
    _, grad = net(torch.randn(2, 2), torch.randn(2, 4, 2))
    grad.abs().amax(-1).sum().backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters())


def test_silu_gradient_penalty_backward_matches_autograd_of_autograd():
    # SiLU's slope moves with the parameters (ReLU's masks are constants), so a penalty on the hand-written
    # gradient gets the same parameter gradient as one on autograd's double backward.
    torch.manual_seed(3)
    net = EnergyNet(obs_dim=3, y_dim=2, width=16, depth=2, spectral_norm=False, activation="silu")
    obs, y = torch.randn(4, 3), torch.randn(4, 5, 2, requires_grad=True)
    _, grad = net(obs, y)
    hand = torch.autograd.grad(grad.pow(2).sum(), list(net.parameters()), allow_unused=True)
    (auto,) = torch.autograd.grad(net.energy(net.encode_obs(obs), y).sum(), y, create_graph=True)
    reference = torch.autograd.grad(auto.pow(2).sum(), list(net.parameters()), allow_unused=True)
    for got, want in zip(hand, reference, strict=True):
        if want is None:
            assert got is None or not got.abs().sum()
        else:
            torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-6)


def test_odd_depth_is_refused():
    with pytest.raises(ValueError, match="even"):
        EnergyNet(2, 2, 8, 3)


def test_unknown_activation_is_refused():
    with pytest.raises(ValueError, match="relu, silu"):
        EnergyNet(2, 2, 8, 2, activation="tanh")


def test_relu_masks_are_exactly_the_compare_and_cast():
    # sign(relu(x)) stands in for (x > 0).float() in the hand-written backward: the same float bits everywhere.
    special = [0.0, -0.0, float("nan"), float("inf"), -float("inf"), 1e-40, -1e-40, 1.0, -1.0]
    x = torch.cat([torch.tensor(special * 3), torch.randn(1000)])
    assert torch.equal(torch.sign(torch.relu(x)).view(torch.int32), (x > 0).float().view(torch.int32))


@pytest.mark.parametrize("spectral_norm,activation", [(False, "relu"), (True, "relu"), (False, "silu")])
def test_gradient_only_and_energy_only_are_bit_equal_to_energy_and_grad(spectral_norm, activation):
    torch.manual_seed(1)
    net = EnergyNet(obs_dim=4, y_dim=3, width=32, depth=4, spectral_norm=spectral_norm, activation=activation)
    feat = net.encode_obs(torch.randn(6, 4))
    y = torch.rand(6, 9, 3) * 2 - 1
    # Spectral norm's weights fixed while reading them (as in the training loss): in training mode each read
    # of a parametrised weight outside parametrize.cached() runs one more power iteration.
    with torch.no_grad(), parametrize.cached():
        energy, grad = net.energy_and_grad(feat, y)
        assert torch.equal(net.trunk_energy(feat, y).view(torch.int32), energy.view(torch.int32))
        assert torch.equal(net.input_grad(feat, y).view(torch.int32), grad.view(torch.int32))
