"""The torch Langevin step against the spec: schedule values, the clip on u, the box, the tilt."""

import numpy as np
import pytest
import torch

from service.protocol.sampler import SamplerSpec
from trainer.langevin import langevin, select_chains, uniform_init


def test_schedule_is_polynomial_decay_from_init_to_final():
    spec = SamplerSpec(steps=5, step_size_init=0.5, step_size_final=1e-5, decay_power=2.0)
    sizes = spec.step_sizes()
    expected = [(0.5 - 1e-5) * (1 - k / 4) ** 2 + 1e-5 for k in range(5)]
    np.testing.assert_allclose(sizes, expected, rtol=1e-12)
    assert sizes[0] == pytest.approx(0.5) and sizes[-1] == pytest.approx(1e-5)
    assert SamplerSpec(steps=1).step_sizes().tolist() == [0.5]
    assert SamplerSpec(steps=0).step_sizes().size == 0


@pytest.mark.parametrize(
    "bad",
    [
        {"steps": -1},
        {"num_samples": 0},
        {"delta_clip": 0},
        {"eta_inv": -1},
        {"select": "max"},
        {"step_size_init": 0.1, "step_size_final": 0.2},
    ],
)
def test_spec_refuses_bad_values(bad):
    with pytest.raises(ValueError):
        SamplerSpec(**bad)


def constant_grad(value: float):
    def energy_grad(y):
        return y.sum(-1), torch.full_like(y, value)

    return energy_grad


def test_update_is_clipped_to_delta_clip():
    spec = SamplerSpec(steps=1, step_size_init=0.1, step_size_final=0.1, noise_scale=0.0, delta_clip=0.5)
    y0 = torch.zeros(2, 3, 2)
    y, _ = langevin(constant_grad(100.0), y0, spec, has_return=False)
    # u = clip(0.5 * 100, -0.5, 0.5) = 0.5, so y moves by exactly alpha * c.
    torch.testing.assert_close(y, torch.full_like(y0, -0.05))


def test_unclipped_update_is_half_the_gradient_plus_scaled_noise():
    spec = SamplerSpec(steps=1, step_size_init=0.1, step_size_final=0.1, noise_scale=0.5, delta_clip=10.0)
    y0 = torch.zeros(1, 2, 2)
    noise = torch.tensor([[[[0.2, -0.4], [0.0, 1.0]]]])
    y, _ = langevin(constant_grad(0.6), y0, spec, has_return=False, noise=noise)
    expected = -0.1 * (0.5 * 0.6 + 0.5 * noise[0])
    torch.testing.assert_close(y, expected)


def test_chains_stay_in_the_box():
    spec = SamplerSpec(steps=20, boundary_buffer=0.05, noise_scale=5.0)
    y0 = uniform_init(4, 8, 3, spec, torch.Generator().manual_seed(0))
    assert float(y0.min()) >= -1.05 and float(y0.max()) <= 1.05
    y, _ = langevin(
        constant_grad(-50.0), y0, spec, has_return=True, generator=torch.Generator().manual_seed(1)
    )
    assert float(y.max()) == pytest.approx(1.05) and float(y.min()) >= -1.05
    # The return coordinate (last) lives in the data's [-1, 1], the actions in the buffered box.
    assert float(y[..., :-1].max()) == pytest.approx(1.05)
    assert float(y[..., -1].max()) == pytest.approx(1.0)


def test_return_coordinate_starts_in_its_own_box():
    spec = SamplerSpec(boundary_buffer=0.05)
    y0 = uniform_init(64, 64, 3, spec, torch.Generator().manual_seed(0), has_return=True)
    assert float(y0[..., -1].max()) <= 1.0 and float(y0[..., -1].min()) >= -1.0
    assert float(y0[..., :-1].max()) > 1.0 and float(y0[..., :-1].min()) < -1.0


def test_tilt_pushes_only_the_return_coordinate_up():
    spec = SamplerSpec(steps=10, noise_scale=0.0, step_size_init=0.1, step_size_final=0.1)
    y0 = torch.zeros(1, 1, 3)
    y, _ = langevin(constant_grad(0.0), y0, spec, has_return=True, eta_inv=1.0)
    assert y[0, 0, :2].abs().max() == 0
    assert float(y[0, 0, 2]) == pytest.approx(10 * 0.1 * 0.5)


def test_selection_argmin_of_tilted_energy_and_softmax_draws():
    y = torch.tensor([[[0.0, -1.0], [0.0, 1.0]]])
    energy = torch.tensor([[0.0, 0.5]])
    # Without tilt the first chain is lowest; eta_inv = 1 makes E - G lower for the second (0.5 - 1 < 0 + 1).
    chosen, _ = select_chains(y, energy, has_return=True, eta_inv=0.0, rule="argmin")
    assert chosen[0, 1] == -1.0
    chosen, _ = select_chains(y, energy, has_return=True, eta_inv=1.0, rule="argmin")
    assert chosen[0, 1] == 1.0
    gen = torch.Generator().manual_seed(0)
    draws = [
        float(select_chains(y, energy, has_return=True, eta_inv=0.0, rule="softmax", generator=gen)[0][0, 1])
        for _ in range(400)
    ]
    share_first = np.mean(np.array(draws) == -1.0)
    assert abs(share_first - 1 / (1 + np.exp(-0.5))) < 0.08


def test_sample_selection_weighs_the_chains_at_their_starts():
    # Final energies favour the first chain; the start energies favour the second 3:1 (log 3 apart).
    y = torch.tensor([[[0.0, -1.0], [0.0, 1.0]]])
    energy = torch.tensor([[0.0, 5.0]])
    y0 = torch.zeros(1, 2, 2)
    start_energy = torch.tensor([[float(np.log(3.0)), 0.0]])
    gen = torch.Generator().manual_seed(0)
    draws = [
        float(
            select_chains(
                y,
                energy,
                has_return=True,
                eta_inv=0.0,
                rule="sample",
                generator=gen,
                start=(y0, start_energy),
            )[0][0, 1]
        )
        for _ in range(2000)
    ]
    # One binomial standard error is 0.0097: 4 of them.
    assert abs(np.mean(np.array(draws) == 1.0) - 0.75) < 0.04
    with pytest.raises(ValueError, match="starts"):
        select_chains(y, energy, has_return=True, eta_inv=0.0, rule="sample")


def test_gradient_only_and_energy_only_parts_change_no_chain():
    from trainer.models.energy import EnergyNet

    torch.manual_seed(2)
    net = EnergyNet(obs_dim=3, y_dim=2, width=16, depth=2, spectral_norm=True).eval()
    feat = net.encode_obs(torch.randn(4, 3))
    spec = SamplerSpec(steps=6)
    y0 = torch.rand(4, 5, 2) * 2 - 1
    runs = []
    with torch.no_grad():
        for parts in (
            {},
            {
                "grad_only": lambda y: net.input_grad(feat, y),
                "energy_only": lambda y: net.trunk_energy(feat, y),
            },
        ):
            generator = torch.Generator().manual_seed(7)
            runs.append(
                langevin(
                    lambda y: net.energy_and_grad(feat, y),
                    y0,
                    spec,
                    has_return=True,
                    generator=generator,
                    **parts,
                )
            )
    (y_a, e_a), (y_b, e_b) = runs
    assert torch.equal(y_a, y_b) and torch.equal(e_a, e_b)
