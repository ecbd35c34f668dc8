"""The service's sampler (numpy + ONNX Runtime on the exported file) and the trainer's torch sampler (on the
training module), given the same initial chains and the same noise, pick the same actions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from service.model import load_model
from service.protocol.sampler import SamplerSpec
from service.sampler import Sampler
from trainer.langevin import langevin, select_chains
from trainer.run import load_policy

BATCH, CHAINS, STEPS = 7, 16, 30


def _torch_pick(policy, obs, init, noise, spec):
    """Run the torch sampler on the training module; return normalised (action, ret or None, energy)."""
    net, has_return = policy.algorithm.net, policy.config.algo == "irvs"
    with torch.no_grad():
        feat = net.encode_obs(torch.from_numpy(obs))
        y, energy = langevin(
            lambda y: net.energy_and_grad(feat, y),
            torch.from_numpy(init),
            spec,
            has_return=has_return,
            noise=torch.from_numpy(noise),
        )
        chosen, chosen_energy = select_chains(
            y, energy, has_return=has_return, eta_inv=spec.eta_inv, rule="argmin"
        )
    act_dim = policy.dataset.act_dim
    ret = chosen[:, -1].numpy() if has_return else None
    return chosen[:, :act_dim].numpy(), ret, chosen_energy.numpy()


@pytest.mark.parametrize("eta_inv", [0.0, 1.0])
@pytest.mark.parametrize("algo", ["irvs", "ibc"])
def test_service_and_torch_samplers_pick_the_same_actions(tiny_runs, tiny_models, algo, eta_inv):
    policy = load_policy(tiny_runs[algo])
    model = load_model(tiny_models[algo], threads=1)
    card, norm = model.card, model.card.normalization
    spec = SamplerSpec(steps=STEPS, num_samples=CHAINS, eta_inv=eta_inv)
    dim = card.act_dim + (1 if algo == "irvs" else 0)
    rng = np.random.default_rng(4)
    obs = rng.normal(size=(BATCH, card.obs_dim)).astype(np.float32) * np.asarray(card.obs_std, np.float32)
    low, high = spec.box
    init = rng.uniform(low, high, size=(BATCH, CHAINS, dim)).astype(np.float32)
    if algo == "irvs":
        # The return coordinate lives in its own box; start some chains on its edges so the clip is exercised.
        init[..., -1] = rng.uniform(*spec.return_box, size=(BATCH, CHAINS)).astype(np.float32)
        init[:, :2, -1] = np.float32(spec.return_box[1])
    noise = rng.standard_normal(size=(STEPS, BATCH, CHAINS, dim)).astype(np.float32)

    served = Sampler(model).sample(obs, spec, init=init.copy(), noise=noise)
    action, ret, energy = _torch_pick(policy, obs, init, noise, spec)

    want_actions = np.clip(norm.denormalize_action(action), card.action_low, card.action_high)
    np.testing.assert_allclose(served.actions, want_actions, atol=1e-4)
    np.testing.assert_allclose(served.energies, energy, atol=1e-4)
    if algo == "irvs":
        want_ret = np.clip(norm.denormalize_return(ret), card.returns.low, card.returns.high)
        np.testing.assert_allclose(served.returns, want_ret, atol=1e-4)
    else:
        assert served.returns is None

    # The chains really moved: other noise leads elsewhere, so agreement above is not the initial draw's.
    other = Sampler(model).sample(obs, spec, init=init.copy(), noise=noise[::-1].copy())
    assert np.abs(other.actions - served.actions).max() > 1e-3
