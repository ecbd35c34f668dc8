"""The serving sampler on real exported models: seeds, merged batches, explicit models, input checks."""

from __future__ import annotations

import numpy as np
import pytest

from service.model import load_model
from service.protocol.sampler import SamplerSpec
from service.sampler import Sampler, segment_for

SPEC = SamplerSpec(steps=10, num_samples=8)


@pytest.fixture(scope="module")
def irvs(tiny_models) -> Sampler:
    return Sampler(load_model(tiny_models["irvs"], threads=1))


def test_a_request_gets_the_same_answer_alone_and_merged(irvs):
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((2, 2)).astype(np.float32), rng.standard_normal((3, 2)).astype(np.float32)
    alone_a = irvs.sample(a, SPEC.replace(eta_inv=0.0), seed=11)
    alone_b = irvs.sample(b, SPEC.replace(eta_inv=2.0), seed=12)
    merged = irvs.sample_segments(
        np.concatenate([a, b]), SPEC, [segment_for(2, 0.0, 11), segment_for(3, 2.0, 12)]
    )
    np.testing.assert_array_equal(merged.actions, np.concatenate([alone_a.actions, alone_b.actions]))
    np.testing.assert_array_equal(merged.returns, np.concatenate([alone_a.returns, alone_b.returns]))
    assert not np.array_equal(irvs.sample(a, SPEC, seed=13).actions, alone_a.actions)


def test_softmax_selection_is_seeded_and_tilt_raises_the_predicted_return(irvs):
    obs = np.zeros((16, 2), dtype=np.float32)
    spec = SPEC.replace(select="softmax", num_samples=16)
    one, two = irvs.sample(obs, spec, seed=1), irvs.sample(obs, spec, seed=1)
    np.testing.assert_array_equal(one.actions, two.actions)
    flat = irvs.sample(obs, SPEC.replace(eta_inv=0.0, steps=30), seed=2).returns
    tilted = irvs.sample(obs, SPEC.replace(eta_inv=50.0, steps=30), seed=2).returns
    assert tilted.mean() > flat.mean()


def test_sample_selection_weighs_the_first_evaluation_and_is_seeded(irvs):
    obs = np.random.default_rng(3).standard_normal((32, 2)).astype(np.float32)
    spec = SPEC.replace(select="sample", num_samples=16)
    one, two = irvs.sample(obs, spec, seed=4), irvs.sample(obs, spec, seed=4)
    np.testing.assert_array_equal(one.actions, two.actions)
    # With no step the chains' starts are their ends: the same draw as softmax from the same generator.
    still = irvs.sample(obs, spec.replace(steps=0), seed=5)
    softmax = irvs.sample(obs, spec.replace(steps=0, select="softmax"), seed=5)
    np.testing.assert_array_equal(still.actions, softmax.actions)
    # After steps the weights are the starts', not the ends': some states draw another chain than softmax does.
    moved = irvs.sample(obs, spec, seed=6).actions
    assert not np.array_equal(moved, irvs.sample(obs, spec.replace(select="softmax"), seed=6).actions)


@pytest.mark.parametrize("algo", ["bc", "rvs", "rvs-target", "ibc"])
def test_every_algorithm_gives_raw_actions_within_bounds(tiny_models, algo):
    sampler = Sampler(load_model(tiny_models[algo], threads=1))
    card = sampler.card
    obs = np.random.default_rng(0).standard_normal((5, card.obs_dim)).astype(np.float32)
    result = sampler.sample_segments(
        obs, sampler.default_spec, [segment_for(2, 0.0, 1), segment_for(3, 10.0, 2)]
    )
    assert result.actions.shape == (5, card.act_dim)
    assert (result.actions >= np.asarray(card.action_low)).all()
    assert (result.actions <= np.asarray(card.action_high)).all()
    assert (result.returns is not None) == card.uses_return
    assert (result.energies is not None) == card.is_energy_model
    if algo == "rvs":
        # The tilt reaches the graph per segment: each segment equals its own call.
        alone = sampler.sample(obs[2:], sampler.default_spec.replace(eta_inv=10.0))
        np.testing.assert_allclose(result.actions[2:], alone.actions, rtol=1e-6)


@pytest.mark.parametrize(
    ("obs", "fragment"),
    [
        (np.zeros((2, 3)), "shape [B, 2]"),
        (np.zeros((0, 2)), "at least one row"),
        (np.array([[0.0, np.nan]]), "finite"),
        (np.zeros(2), "shape [B, 2]"),
    ],
)
def test_bad_observations_are_refused_with_a_message(irvs, obs, fragment):
    with pytest.raises(ValueError, match=fragment.replace("[", r"\[").replace("]", r"\]")):
        irvs.sample(obs, SPEC)


def test_explicit_init_and_noise_must_have_the_chain_shape(irvs):
    obs = np.zeros((2, 2), dtype=np.float32)
    with pytest.raises(ValueError, match="init must have shape"):
        irvs.sample(obs, SPEC, init=np.zeros((2, 8, 2), dtype=np.float32))
    with pytest.raises(ValueError, match="noise must have shape"):
        irvs.sample(obs, SPEC, noise=np.zeros((9, 2, 8, 3), dtype=np.float32))
