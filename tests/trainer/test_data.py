"""Returns on hand-made episodes, the loaders (D4RL HDF5 and Minari) and their errors."""

import gymnasium as gym
import h5py
import minari
import numpy as np
import pytest
from minari.data_collector import EpisodeBuffer

from trainer.config import DataConfig
from trainer.data.episodes import returns_to_go
from trainer.data.loaders import DatasetError, load_offline_dataset
from trainer.data.transitions import build_transitions


def test_cumulative_and_average_returns_on_a_hand_made_episode():
    rewards = np.array([1.0, 0.0, 2.0])
    np.testing.assert_allclose(returns_to_go(rewards, "cumulative"), [3.0, 2.0, 2.0])
    # Average future reward over the remaining horizon H_max - t with H_max = 5.
    np.testing.assert_allclose(returns_to_go(rewards, "average", 5), [3 / 5, 2 / 4, 2 / 3])
    # Without a horizon the episode's own length is used.
    np.testing.assert_allclose(returns_to_go(rewards, "average"), [1.0, 1.0, 2.0])
    with pytest.raises(ValueError, match="shorter than an episode"):
        returns_to_go(rewards, "average", 2)
    with pytest.raises(ValueError, match="unknown return definition"):
        returns_to_go(rewards, "discounted")


def write_hdf5(path, n=10, *, terminals=None, timeouts=None, drop=None, obs=None, short_rewards=False):
    arrays = {
        "observations": obs if obs is not None else np.arange(n * 2, dtype=np.float32).reshape(n, 2),
        "actions": np.zeros((n, 1), dtype=np.float32),
        "rewards": np.ones(n - 1 if short_rewards else n, dtype=np.float32),
        "terminals": terminals if terminals is not None else np.zeros(n, dtype=bool),
        "timeouts": timeouts if timeouts is not None else np.zeros(n, dtype=bool),
    }
    with h5py.File(path, "w") as f:
        for key, value in arrays.items():
            if key != drop:
                f[key] = value
    return path


def test_hdf5_episodes_split_at_terminals_and_timeouts(tmp_path):
    terminals = np.zeros(10, dtype=bool)
    timeouts = np.zeros(10, dtype=bool)
    terminals[2] = True  # episode 0: steps 0-2, ended by the environment
    timeouts[6] = True  # episode 1: steps 3-6, ended by the time limit; episode 2: steps 7-9
    data = load_offline_dataset(
        str(write_hdf5(tmp_path / "toy.hdf5", terminals=terminals, timeouts=timeouts))
    )
    assert [len(e) for e in data.episodes] == [3, 4, 3]
    assert [e.terminated for e in data.episodes] == [True, False, False]
    trans = build_transitions(data, DataConfig(return_definition="cumulative"))
    # Cumulative returns-to-go of unit rewards per episode: 3,2,1 | 4,3,2,1 | 3,2,1, scaled from [1, 4] to [-1, 1].
    raw = trans.normalization.denormalize_return(trans.returns.numpy().ravel())
    np.testing.assert_allclose(raw, [3, 2, 1, 4, 3, 2, 1, 3, 2, 1], atol=1e-5)
    average = build_transitions(data, DataConfig(return_definition="average", max_episode_steps=4))
    raw = average.normalization.denormalize_return(average.returns.numpy().ravel())
    np.testing.assert_allclose(raw[:3], [3 / 4, 2 / 3, 1 / 2], atol=1e-5)


@pytest.mark.parametrize(
    "kwargs,message",
    [
        ({"drop": "timeouts"}, "lacks the D4RL key"),
        ({"short_rewards": True}, "mismatched lengths"),
        ({"obs": np.full((10, 2), np.nan, dtype=np.float32)}, "NaN"),
        ({"n": 0}, "no transitions"),
    ],
)
def test_hdf5_errors_are_clear(tmp_path, kwargs, message):
    path = write_hdf5(tmp_path / "bad.hdf5", **kwargs)
    with pytest.raises(DatasetError, match=message):
        load_offline_dataset(str(path))


def test_truncated_hdf5_and_missing_datasets_are_clear(tmp_path):
    path = write_hdf5(tmp_path / "ok.hdf5")
    truncated = tmp_path / "cut.hdf5"
    truncated.write_bytes(path.read_bytes()[:300])
    with pytest.raises(DatasetError, match="truncated"):
        load_offline_dataset(str(truncated))
    with pytest.raises(DatasetError, match="does not exist"):
        load_offline_dataset(str(tmp_path / "absent.hdf5"))
    with pytest.raises(DatasetError, match="local store"):
        load_offline_dataset("nobody/nothing/none-v0")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="not a Minari dataset"):
        load_offline_dataset(str(tmp_path / "empty"))


def test_minari_dict_observations_flatten_in_a_recorded_order(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    obs_space = gym.spaces.Dict(
        {"velocity": gym.spaces.Box(-1, 1, (1,)), "achieved": gym.spaces.Box(-1, 1, (2,))}
    )
    act_space = gym.spaces.Box(-1, 1, (1,))
    n = 4
    buffer = EpisodeBuffer(
        id=0,
        observations={
            "velocity": np.arange(n + 1, dtype=np.float32).reshape(n + 1, 1),
            "achieved": np.full((n + 1, 2), 7.0, dtype=np.float32),
        },
        actions=np.zeros((n, 1), dtype=np.float32),
        rewards=[0.0] * n,
        terminations=[False] * (n - 1) + [True],
        truncations=[False] * n,
    )
    minari.create_dataset_from_buffers(
        "test/dict/obs-v0", [buffer], observation_space=obs_space, action_space=act_space
    )
    data = load_offline_dataset("test/dict/obs-v0")
    assert data.obs_keys == ["achieved", "velocity"]
    episode = data.episodes[0]
    # N + 1 Minari observations become the N states the actions were taken in.
    assert episode.observations.shape == (n, 3)
    np.testing.assert_array_equal(episode.observations[:, 2], np.arange(n))
    np.testing.assert_array_equal(episode.observations[:, :2], 7.0)
    assert data.action_low == [-1.0] and data.action_high == [1.0]
