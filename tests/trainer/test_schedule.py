"""The learning-rate schedules: the paper's step decay by step count, cosine and constant over the budget."""

import math

import pytest

from trainer.config import OptimConfig
from trainer.schedule import LearningRateSchedule


def test_step_decays_by_step_count_whatever_the_budget():
    schedule = LearningRateSchedule("step", 1e-3, decay=0.99, decay_steps=100)
    assert schedule.at(0, 0.9) == 1e-3
    assert schedule.at(99, 0.0) == 1e-3
    assert schedule.at(100, 0.0) == pytest.approx(0.99e-3)
    assert schedule.at(72_000, 0.1) == pytest.approx(1e-3 * 0.99**720)


def test_cosine_follows_the_budget_spent_not_the_steps():
    schedule = LearningRateSchedule("cosine", 1e-3)
    assert schedule.at(10_000, 0.0) == 1e-3
    assert schedule.at(5, 0.5) == pytest.approx(0.5e-3)
    assert schedule.at(5, 1.0) == pytest.approx(0.0, abs=1e-15)
    assert schedule.at(5, 1.7) == pytest.approx(0.0, abs=1e-15)  # past the budget: stays at its end
    assert schedule.at(5, 0.25) == pytest.approx(1e-3 * 0.5 * (1 + math.cos(math.pi / 4)))


def test_constant_is_constant():
    schedule = LearningRateSchedule("constant", 3e-4)
    assert {schedule.at(s, p) for s, p in [(0, 0.0), (10**6, 0.99)]} == {3e-4}


def test_an_unknown_schedule_is_refused_with_the_choices():
    with pytest.raises(ValueError, match="lr_schedule must be one of step, cosine, constant"):
        OptimConfig(lr_schedule="linear")
