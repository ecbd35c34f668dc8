"""Observation standardisation: the floor on a coordinate's standard deviation, constants, bad floors."""

import numpy as np
import pytest

from service.protocol.normalization import Normalization
from trainer.config import DataConfig


def _fit(obs, floor=0.0):
    n = len(obs)
    return Normalization.fit(obs, np.zeros((n, 1)), np.arange(n, dtype=np.float64), obs_std_floor=floor)


def test_a_nearly_constant_coordinate_is_standardised_by_the_floor():
    rng = np.random.default_rng(0)
    obs = np.stack([rng.normal(0, 2.0, 1000), 0.5 + rng.normal(0, 3.6e-5, 1000), np.full(1000, 7.0)], 1)
    plain, floored = _fit(obs), _fit(obs, floor=0.01)
    # The moving coordinate keeps its own std; the one that barely moves gets the floor; a constant maps to 0.
    assert floored.obs_std[0] == pytest.approx(plain.obs_std[0])
    assert plain.obs_std[1] < 1e-4 and floored.obs_std[1] == 0.01
    assert plain.obs_std[2] == floored.obs_std[2] == 1.0
    off = np.array([[0.0, 0.5 + 0.27, 7.0]])
    assert abs(plain.normalize_obs(off)[0, 1]) > 5000
    assert abs(floored.normalize_obs(off)[0, 1]) == pytest.approx(27.0, rel=0.01)
    assert floored.normalize_obs(off)[0, 2] == 0.0


def test_a_negative_floor_is_refused():
    with pytest.raises(ValueError, match="obs_std_floor must be >= 0, got -1"):
        _fit(np.zeros((3, 1)), floor=-1)
    with pytest.raises(ValueError, match="obs_std_floor must be >= 0, got -0.1"):
        DataConfig(obs_std_floor=-0.1)
