"""The out-of-distribution flag: the card's training energy quantiles (both tails) and observation range (written at
export), the answers' `ood` (far states flagged whatever the energy; the energy check at the card's defaults
only), the settings' checks, and the controller's fallback on it."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from clients.controller import ControllerConfig, FixedRateController
from clients.local import LocalPolicy
from service.model import load_model
from service.protocol.card import ENERGY_QUANTILE_LEVELS, EnergyQuantiles
from service.protocol.ood import OOD_SIGMA, OodRule
from service.settings import ServiceSettings
from tests.service.conftest import live_server


def _states(card, rows: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    mean, std = np.asarray(card.obs_mean), np.asarray(card.obs_std)
    return (mean + std * rng.standard_normal((rows, card.obs_dim))).astype(np.float32)


def test_export_records_both_energy_tails_and_the_training_observations_range(tiny_models, tiny_runs):
    from trainer.export import training_observations
    from trainer.run import load_policy

    card = load_model(tiny_models["irvs"], threads=1).card
    quantiles = card.energy_quantiles
    assert quantiles is not None and quantiles.states > 0
    values = [quantiles.threshold(level) for level in ENERGY_QUANTILE_LEVELS]
    assert values == sorted(values) and {0.01, 0.99} <= set(ENERGY_QUANTILE_LEVELS)
    with pytest.raises(ValueError, match="not at 0.42"):
        quantiles.threshold(0.42)
    obs = training_observations(load_policy(tiny_runs["irvs"]))
    assert card.obs_low == obs.min(axis=0).tolist() and card.obs_high == obs.max(axis=0).tolist()
    explicit = load_model(tiny_models["bc"], threads=1).card
    assert explicit.energy_quantiles is None and explicit.obs_low is not None


def test_the_energy_check_flags_both_tails():
    quantiles = EnergyQuantiles(states=100, quantiles={"0.01": -5.0, "0.5": 0.0, "0.99": 3.0})
    assert quantiles.flags([-1e6, -5.5, -4.0, 0.0, 2.9, 3.5], 0.99).tolist() == [
        True, True, False, False, False, True,
    ]  # fmt: skip
    # A card of schema 1 recorded the upper levels only: the upper tail alone.
    upper = EnergyQuantiles(states=100, quantiles={"0.5": 0.0, "0.99": 3.0})
    assert upper.flags([-1e6, 3.5], 0.99).tolist() == [False, True]


def _far(card, rows: int, sigmas: float, seed: int = 0) -> np.ndarray:
    """States of the training range with one coordinate each `sigmas` standard deviations beyond it (either side)."""
    rng = np.random.default_rng(seed)
    low, high, std = (np.asarray(v, dtype=np.float64) for v in (card.obs_low, card.obs_high, card.obs_std))
    obs = low + (high - low) * rng.random((rows, card.obs_dim))
    for row in range(rows):
        j = rng.integers(card.obs_dim)
        obs[row, j] = high[j] + sigmas * std[j] if row % 2 else low[j] - sigmas * std[j]
    return obs


@pytest.mark.parametrize("algo", ["irvs", "bc"])
def test_far_states_are_flagged_whatever_the_energy_and_the_settings(tiny_models, algo):
    with live_server(tiny_models[algo]) as server, server.client() as client:
        card = server.runtime.model.card
        for settings in ({}, {"eta_inv": 5.0, "num_samples": 64, "steps": 30}):
            far = client.post("/act", json={"observations": _far(card, 8, 20.0).tolist(), **settings}).json()
            assert far["ood"] == [True] * 8, (settings, far)
            # Far beyond what any energy says: a ReLU net's energy falls without bound away from the data.
            huge = client.post("/act", json={"observations": [[1000.0, -1000.0], [1e38, -1e38]], **settings})
            assert huge.json()["ood"] == [True, True], huge.json()
        # Just inside the observation check: only the energy check could flag them (and only at the defaults).
        near = _far(card, 8, 0.5 * server.settings.ood_sigma)
        tilted = client.post("/act", json={"observations": near.tolist(), "eta_inv": 5.0}).json()
        assert tilted["ood"] == [False] * 8


def test_the_energy_check_counts_at_the_card_defaults_only(tiny_models):
    with live_server(tiny_models["irvs"], ood_quantile=0.9) as server, server.client() as client:
        card = server.runtime.model.card
        obs = _states(card, 32)
        rule = OodRule.from_card(card, 0.9)
        body = client.post("/act", json={"observations": obs.tolist(), "seed": 0}).json()
        upper, lower = card.energy_quantiles.threshold(0.9), card.energy_quantiles.threshold(0.1)
        expected = [
            bool(far) or e > upper or e < lower
            for far, e in zip(rule.distance(obs) > rule.sigma, body["energies"], strict=True)
        ]
        assert body["ood"] == expected and any(e > upper or e < lower for e in body["energies"])
        # Tilted, the chosen energy moves for its own reasons: the observation check alone.
        tilted = client.post("/act", json={"observations": obs.tolist(), "seed": 0, "eta_inv": 5.0}).json()
        assert tilted["ood"] == (rule.distance(obs) > rule.sigma).tolist()
    with live_server(tiny_models["irvs"], ood_quantile=0, ood_sigma=0) as server, server.client() as client:
        assert client.post("/act", json={"observations": obs.tolist()}).json()["ood"] is None
    with live_server(tiny_models["bc"], ood_quantile=0.99) as server, server.client() as client:
        flags = client.post("/act", json={"observations": obs.tolist()}).json()["ood"]
        assert (
            flags == (OodRule.from_card(server.runtime.model.card, 0.99).distance(obs) > OOD_SIGMA).tolist()
        )


def test_by_default_the_observation_check_alone_and_it_flags_20_sigma(tiny_models):
    # The energy check is opt-in (its level across states is untrained); far states are the observation check's.
    settings = ServiceSettings(model=tiny_models["irvs"])
    assert settings.ood_quantile == 0 and 0 < settings.ood_sigma < 20
    card = load_model(tiny_models["irvs"], threads=1).card
    rule = OodRule.from_card(card, settings.ood_quantile, settings.ood_sigma)
    assert rule is not None and rule.quantiles is None
    assert rule.flags(_far(card, 16, 20.0), energies=np.zeros(16), at_defaults=True).all()
    assert not rule.flags(_far(card, 16, 0.0), energies=np.full(16, 1e9), at_defaults=True).any()


def test_the_level_must_be_one_the_card_records_both_tails_of(tiny_models):
    with pytest.raises(
        ValidationError, match="0 \\(off\\) or a level model cards record both tails of: 0.9, 0.95"
    ):
        ServiceSettings(model=tiny_models["irvs"], ood_quantile=0.42)
    with pytest.raises(ValidationError, match="0.5"):
        ServiceSettings(model=tiny_models["irvs"], ood_quantile=0.5)


class _Recording:
    """A real local policy whose answers' flags are remembered, tick by tick."""

    def __init__(self, policy: LocalPolicy) -> None:
        self.policy = policy
        self.flags: list[bool] = []

    def infer(self, observations, **settings):
        result = self.policy.infer(observations, **settings)
        self.flags.append(bool(result.ood[0]))
        return result

    def reset(self) -> None:
        self.policy.reset()


def test_the_controller_applies_its_fallback_instead_of_a_flagged_answer(tiny_models):
    policy = _Recording(LocalPolicy(tiny_models["irvs"], threads=1, ood_quantile=0.9))
    card = policy.policy._sampler.card
    states = iter(_states(card, 12, seed=3))
    applied: list[np.ndarray] = []
    # A deadline no busy machine misses: every answer counts, flagged or not.
    config = ControllerConfig(
        rate_hz=100.0, act_dim=card.act_dim, deadline_s=300.0, fallback="zero", ood_fallback=True
    )
    with FixedRateController(policy, lambda: next(states), applied.append, config, seed=0) as controller:
        stats = controller.run(ticks=12)
    assert len(policy.flags) == 12 and stats.ood == sum(policy.flags)
    assert stats.applied == 12 - stats.ood and stats.misses == stats.ood
    for flagged, action in zip(policy.flags, applied, strict=True):
        if flagged:
            assert not action.any()
