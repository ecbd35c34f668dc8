"""The numpy sampler's softmax selection draws chain n with probability softmax(-(E - eta_inv * G))_n, and
argmin takes the lowest tilted energy: checked on chains whose energies and returns are set by the test."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from service.model import load_model
from service.sampler import Sampler, segment_for

# One state's chains, repeated over many rows: distinct energies, so the selected energy names the chain.
ENERGIES = np.array([0.0, 0.5, 1.0, 2.0, 4.0], dtype=np.float32)
RETURNS = np.array([0.0, 0.4, 0.8, 0.2, 1.0], dtype=np.float32)
ROWS = 40_000


@pytest.fixture(scope="module")
def sampler(tiny_models) -> Sampler:
    return Sampler(load_model(tiny_models["irvs"], threads=1))


def _chains(sampler: Sampler, eta_inv: float) -> SimpleNamespace:
    shape = (ROWS, len(ENERGIES))
    return SimpleNamespace(
        energy=np.broadcast_to(ENERGIES, shape).copy(),
        ret=np.broadcast_to(RETURNS[:, None], (*shape, 1)).copy(),
        action=np.zeros((*shape, sampler.act_dim), dtype=np.float32),
        tilt=np.full((ROWS, 1, 1), -eta_inv, dtype=np.float32),
    )


def _frequencies(sampler: Sampler, eta_inv: float, rule: str, seed: int = 0) -> np.ndarray:
    chains = _chains(sampler, eta_inv)
    result = sampler._select(chains, [segment_for(ROWS, eta_inv, seed)], [(0, ROWS)], rule)
    picked = np.searchsorted(ENERGIES, result.energies)
    np.testing.assert_array_equal(ENERGIES[picked], result.energies)
    return np.bincount(picked, minlength=len(ENERGIES)) / ROWS


@pytest.mark.parametrize("eta_inv", [0.0, 3.0])
def test_softmax_draws_follow_the_tilted_boltzmann_weights(sampler: Sampler, eta_inv: float) -> None:
    tilted = ENERGIES.astype(np.float64) - eta_inv * RETURNS
    want = np.exp(-(tilted - tilted.min()))
    want /= want.sum()
    got = _frequencies(sampler, eta_inv, "softmax")
    # Binomial standard error per chain; 5 of them is far outside what a correct draw gives (seeded: no flakes).
    error = np.sqrt(want * (1 - want) / ROWS)
    assert np.all(np.abs(got - want) < 5 * error + 1e-12), (got, want)
    # Every chain with a weight is drawn sometimes, not only the best one.
    assert np.all(got > 0)


def test_argmin_takes_the_lowest_tilted_energy(sampler: Sampler) -> None:
    assert _frequencies(sampler, 0.0, "argmin").tolist() == [1.0, 0.0, 0.0, 0.0, 0.0]
    # With a tilt the return counts: E - 10 * G = [0, -3.5, -7, 0, -6] is lowest for the third chain.
    assert _frequencies(sampler, 10.0, "argmin").tolist() == [0.0, 0.0, 1.0, 0.0, 0.0]


def test_softmax_draws_are_seeded(sampler: Sampler) -> None:
    one = _frequencies(sampler, 3.0, "softmax", seed=5)
    again = _frequencies(sampler, 3.0, "softmax", seed=5)
    np.testing.assert_array_equal(one, again)


@pytest.mark.parametrize("eta_inv", [0.0, 3.0])
def test_sample_draws_follow_the_tilted_weights_at_the_chains_starts(
    sampler: Sampler, eta_inv: float
) -> None:
    chains = _chains(sampler, eta_inv)
    # Start energies that rank the chains the other way round from their final ones.
    start = ENERGIES[::-1].astype(np.float64)
    start_score = np.broadcast_to(start - eta_inv * RETURNS, (ROWS, len(ENERGIES))).astype(np.float32)
    result = sampler._select(chains, [segment_for(ROWS, eta_inv, 0)], [(0, ROWS)], "sample", start_score)
    got = np.bincount(np.searchsorted(ENERGIES, result.energies), minlength=len(ENERGIES)) / ROWS
    want = np.exp(-(start - eta_inv * RETURNS - (start - eta_inv * RETURNS).min()))
    want /= want.sum()
    error = np.sqrt(want * (1 - want) / ROWS)
    assert np.all(np.abs(got - want) < 5 * error + 1e-12), (got, want)
