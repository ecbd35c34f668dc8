"""The episode runner every rollout uses (irvs-sim, LocalPolicy runs, trainer eval): lockstep and one-at-a-time
give the same episodes, and success follows each env's own rule, FrankaKitchen's task list included."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from clients.envs import FOUR_GOAL_ROOM
from clients.envs.four_goal_room import BEST_GOAL, GOAL_REWARDS, GOALS
from clients.policy import ActResult, as_observation_batch
from clients.rollout import RolloutSettings, is_success, normalized_score, run_episodes

ROOM_CARD = {"obs_dim": 2, "obs_keys": None, "env_id": FOUR_GOAL_ROOM}


class HeadFor:
    """Full speed toward one corner of the four-goal room; counts its calls and the rows per call."""

    def __init__(self, goal: int) -> None:
        self.goal = goal
        self.rows_per_call: list[int] = []
        self.seeds: list[int] = []

    def infer(self, observations: Any, *, seed: int | None = None, **settings: Any) -> ActResult:
        batch = as_observation_batch(observations)
        self.rows_per_call.append(len(batch))
        self.seeds.append(seed)
        direction = GOALS[self.goal] - batch
        direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-8)
        return ActResult(direction.astype(np.float32), None, None, "head-for")

    def reset(self) -> None:
        pass


@pytest.mark.parametrize("goal", range(len(GOALS)))
def test_lockstep_and_one_at_a_time_give_the_same_episodes(goal: int) -> None:
    one, lockstep = HeadFor(goal), HeadFor(goal)
    alone = run_episodes(one, FOUR_GOAL_ROOM, ROOM_CARD, RolloutSettings(episodes=5, seed=3, progress=False))
    together = run_episodes(
        lockstep, FOUR_GOAL_ROOM, ROOM_CARD, RolloutSettings(episodes=5, seed=3, parallel=3, progress=False)
    )
    key = [(r.episode, r.seed, r.total_return, r.success, r.steps, r.outcome) for r in alone.results]
    assert key == [
        (r.episode, r.seed, r.total_return, r.success, r.steps, r.outcome) for r in together.results
    ]
    # Every episode reaches the corner it heads for: that goal's reward, success only at the +1 goal.
    assert all(r.outcome == goal and r.total_return == GOAL_REWARDS[goal] for r in alone.results)
    assert alone.success_rate == (1.0 if goal == BEST_GOAL else 0.0)
    # One row per call alone; lockstep asks for up to 3 rows at once, in fewer calls.
    assert set(one.rows_per_call) == {1} and max(lockstep.rows_per_call) == 3
    assert len(lockstep.rows_per_call) < len(one.rows_per_call)
    assert sum(lockstep.rows_per_call) == sum(one.rows_per_call) == sum(r.steps for r in alone.results)


def test_one_at_a_time_seeds_are_fixed_by_episode_and_step() -> None:
    first, again = HeadFor(0), HeadFor(0)
    run_episodes(first, FOUR_GOAL_ROOM, ROOM_CARD, RolloutSettings(episodes=2, seed=7, progress=False))
    run_episodes(again, FOUR_GOAL_ROOM, ROOM_CARD, RolloutSettings(episodes=2, seed=7, progress=False))
    assert first.seeds == again.seeds and len(set(first.seeds)) == len(first.seeds)


def test_success_rule_reads_each_envs_own_flag() -> None:
    assert is_success({"is_success": True}) and not is_success({"is_success": False})
    assert is_success({"success": np.array([False, True])})
    assert is_success({"tasks_to_complete": []}) and not is_success({"tasks_to_complete": ["kettle"]})
    # The env's own flag wins over the task list.
    assert not is_success({"success": False, "tasks_to_complete": []})
    assert not is_success({})


def test_normalized_score_follows_d4rl() -> None:
    assert normalized_score(2.0, 0.0, 4.0) == 50.0
    assert normalized_score(23.85, 23.85, 161.86) == 0.0
    assert normalized_score(1.0, None, 4.0) is None and normalized_score(1.0, 2.0, 2.0) is None


class Replay:
    """Plays back a recorded action sequence (then zeros): with the same env seed, the same episode."""

    def __init__(self, actions: np.ndarray) -> None:
        self.actions, self.step = actions, 0

    def infer(self, observations: Any, **settings: Any) -> ActResult:
        action = self.actions[self.step] if self.step < len(self.actions) else np.zeros(self.actions.shape[1])
        self.step += 1
        return ActResult(np.asarray(action, np.float32)[None], None, None, "replay")

    def reset(self) -> None:
        self.step = 0


@pytest.fixture(scope="module")
def microwave_actions() -> np.ndarray:
    """The scripted controller's actions that open the microwave from reset seed 0 in the real FrankaKitchen."""
    from trainer.datagen.kitchen import make_kitchen_env, run_episode

    env = make_kitchen_env()
    record = run_episode(env, ["microwave"], seed=0, rng=np.random.default_rng(0))
    env.close()
    assert record.rewards.sum() == 1.0
    return record.actions


def _kitchen_card(tasks: list[str], **env_kwargs: Any) -> dict[str, Any]:
    """A card for FrankaKitchen with `tasks` (the observation keys as that env gives them)."""
    from clients.envs import make_env
    from service.protocol.observations import flatten_dict_keys, flatten_observation
    from trainer.datagen.kitchen import ENV_ID

    kwargs = {"tasks_to_complete": tasks, **env_kwargs}
    env = make_env(ENV_ID, **kwargs)
    obs, _ = env.reset(seed=0)
    env.close()
    keys = flatten_dict_keys(obs)
    dim = flatten_observation(obs, keys).shape[0]
    return {"obs_dim": dim, "obs_keys": keys, "env_id": ENV_ID, "env_kwargs": kwargs}


def test_kitchen_success_is_an_empty_task_list(microwave_actions: np.ndarray) -> None:
    """FrankaKitchen reports no success flag: an episode succeeds when every task it was given is done."""
    card = _kitchen_card(["microwave"])
    report = run_episodes(
        Replay(microwave_actions), card["env_id"], card, RolloutSettings(episodes=1, seed=0, progress=False)
    )
    (episode,) = report.results
    # The env ends the episode once its only task is done (the script goes on to let go of the door).
    assert episode.success and episode.total_return == 1.0 and episode.steps <= len(microwave_actions)
    assert report.success_rate == 1.0


def test_kitchen_with_a_task_left_is_no_success(microwave_actions: np.ndarray) -> None:
    card = _kitchen_card(["microwave", "kettle"], max_episode_steps=len(microwave_actions) + 5)
    report = run_episodes(
        Replay(microwave_actions), card["env_id"], card, RolloutSettings(episodes=1, seed=0, progress=False)
    )
    (episode,) = report.results
    assert episode.total_return == 1.0 and not episode.success and report.success_rate == 0.0


class Sessions:
    """A real local policy (the service's sampler and session store) that records what each request asked."""

    def __init__(self, model) -> None:
        from clients.local import LocalPolicy

        self.policy = LocalPolicy(model, threads=1)
        self.asked: list[tuple[str, int, float]] = []

    def infer(self, observations: Any, **settings: Any) -> ActResult:
        result = self.policy.infer(observations, **settings)
        self.asked.append((settings["session"], settings["steps"], result.timing["warm_rows"]))
        return result

    def reset(self) -> None:
        self.policy.reset()


def test_sessions_give_each_episode_its_own_warm_started_requests(tiny_models) -> None:
    policy = Sessions(tiny_models["irvs"])
    settings = RolloutSettings(
        episodes=3,
        parallel=2,
        progress=False,
        sessions="run",
        first_steps=7,
        sampler={"steps": 2, "num_samples": 4},
    )
    report = run_episodes(policy, FOUR_GOAL_ROOM, ROOM_CARD, settings)
    assert report.settings["sessions"] == "run" and report.settings["first_steps"] == 7
    for episode in report.results:
        asked = [
            (steps, warm) for session, steps, warm in policy.asked if session == f"run/{episode.episode}"
        ]
        # One one-row request per step: the first cold at first_steps, every later one warm at steps.
        assert len(asked) == episode.steps
        assert asked[0] == (7, 0) and all(item == (2, 1) for item in asked[1:])
