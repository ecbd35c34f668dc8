"""The out-of-distribution flag: the card's training energy quantiles (written at export), the answers' `ood`, the
setting's check, and the controller's fallback on it."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from clients.controller import ControllerConfig, FixedRateController
from clients.local import LocalPolicy
from service.model import load_model
from service.protocol.card import ENERGY_QUANTILE_LEVELS
from service.settings import ServiceSettings
from tests.service.conftest import live_server


def _states(card, rows: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    mean, std = np.asarray(card.obs_mean), np.asarray(card.obs_std)
    return (mean + std * rng.standard_normal((rows, card.obs_dim))).astype(np.float32)


def test_export_records_the_training_energy_quantiles_of_energy_models_only(tiny_models):
    card = load_model(tiny_models["irvs"], threads=1).card
    quantiles = card.energy_quantiles
    assert quantiles is not None and quantiles.states > 0
    values = [quantiles.threshold(level) for level in ENERGY_QUANTILE_LEVELS]
    assert values == sorted(values)
    with pytest.raises(ValueError, match="not at 0.42"):
        quantiles.threshold(0.42)
    assert load_model(tiny_models["bc"], threads=1).card.energy_quantiles is None


def test_answers_flag_rows_past_the_quantile_the_service_is_set_to(tiny_models):
    with live_server(tiny_models["irvs"], ood_quantile=0.5) as server, server.client() as client:
        card = server.runtime.model.card
        obs = _states(card, 16)
        body = client.post("/act", json={"observations": obs.tolist(), "seed": 0}).json()
        threshold = card.energy_quantiles.threshold(0.5)
        assert body["ood"] == [energy > threshold for energy in body["energies"]]
    with live_server(tiny_models["irvs"], ood_quantile=0) as server, server.client() as client:
        assert client.post("/act", json={"observations": obs.tolist()}).json()["ood"] is None
    with live_server(tiny_models["bc"]) as server, server.client() as client:
        assert client.post("/act", json={"observations": obs.tolist()}).json()["ood"] is None


def test_the_level_must_be_one_the_card_records(tiny_models):
    with pytest.raises(ValidationError, match="0 \\(off\\) or a level model cards record: 0.5, 0.75"):
        ServiceSettings(model=tiny_models["irvs"], ood_quantile=0.42)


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
    policy = _Recording(LocalPolicy(tiny_models["irvs"], threads=1, ood_quantile=0.5))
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
